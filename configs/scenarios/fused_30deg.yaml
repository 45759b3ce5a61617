name: fused_30deg
title: Estimators on the 30 deg move, the gateway's model matched to the plant
kind: control
controller: full_state
bandwidth_rad_s: 30
feedforward: elastic
trajectory: {joint: 1, amplitude_deg: 30, duration_s: 0.6, start_s: 0.2}
gateway: {nominal_scale: {link_mass: 1.0, stiffness: 1.0, motor_inertia: 1.0, damping: 1.0, friction: 1.0}}
noise: true
seed: 1
run_s: 2.0
clock: lockstep
