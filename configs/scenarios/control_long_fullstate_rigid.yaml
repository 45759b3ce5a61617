name: control_long_fullstate_rigid
title: Full-state control (13) with the rigid-model feedforward on the 30 deg move (feedback of (13), feedforward of a rigid robot)
kind: control
controller: full_state
bandwidth_rad_s: 30
feedforward: rigid
trajectory: {joint: 1, amplitude_deg: 30, duration_s: 0.6, start_s: 0.2}
noise: true
seed: 1
run_s: 2.0
clock: lockstep
