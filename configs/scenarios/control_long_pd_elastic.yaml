name: control_long_pd_elastic
title: Motor-only PD with the elastic INVDYN feedforward of (13) at the same bandwidth on the 30 deg move (feedback of a PD, feedforward of De Luca et al.)
kind: control
controller: motor_pd
bandwidth_rad_s: 30
feedforward: elastic
trajectory: {joint: 1, amplitude_deg: 30, duration_s: 0.6, start_s: 0.2}
noise: true
seed: 1
run_s: 2.0
clock: lockstep
