name: control_long_pd
title: Motor-only PD with the rigid-model feedforward at the same slowest closed-loop bandwidth on the 30 deg move (an industrial controller)
kind: control
controller: motor_pd
bandwidth_rad_s: 30
feedforward: rigid
trajectory: {joint: 1, amplitude_deg: 30, duration_s: 0.6, start_s: 0.2}
noise: true
seed: 1
run_s: 2.0
clock: lockstep
