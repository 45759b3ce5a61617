name: observer_short
title: Observer (12) on the short 5 deg joint-1 move (De Luca et al. Fig. 3)
kind: observer
controller: full_state
trajectory: {joint: 1, amplitude_deg: 5, duration_s: 0.3, start_s: 0.2}
noise: true
seed: 1
run_s: 1.5
clock: lockstep
