name: observer_long
title: Observer (12) on the long 30 deg joint-1 move (De Luca et al. Fig. 4)
kind: observer
controller: full_state
trajectory: {joint: 1, amplitude_deg: 30, duration_s: 0.6, start_s: 0.2}
noise: true
seed: 1
run_s: 2.0
clock: lockstep
