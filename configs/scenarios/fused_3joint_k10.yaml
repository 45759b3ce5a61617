name: fused_3joint_k10
title: Estimators on the three-joint move, the gateway's K off by 10 % on every joint (+10, -10, +10 %), the rest matched
kind: control
controller: full_state
bandwidth_rad_s: 30
feedforward: elastic
trajectory: {amplitude_deg: [20, -15, 25], duration_s: 0.8, start_s: 0.2}
gateway: {nominal_scale: {link_mass: 1.0, stiffness: [1.1, 0.9, 1.1], motor_inertia: 1.0, damping: 1.0, friction: 1.0}}
noise: true
seed: 2
run_s: 2.0
clock: lockstep
