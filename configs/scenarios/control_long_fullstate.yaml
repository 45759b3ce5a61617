name: control_long_fullstate
title: Observer-based full-state control (13) with elastic INVDYN feedforward on the 30 deg move (De Luca et al. Figs. 4, 6)
kind: control
controller: full_state
bandwidth_rad_s: 30
feedforward: elastic
trajectory: {joint: 1, amplitude_deg: 30, duration_s: 0.6, start_s: 0.2}
noise: true
seed: 1
run_s: 2.0
clock: lockstep
