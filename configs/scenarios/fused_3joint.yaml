name: fused_3joint
title: Estimators on a three-joint move (20, -15, 25 deg in 0.8 s), the gateway's model matched to the plant
kind: control
controller: full_state
bandwidth_rad_s: 30
feedforward: elastic
trajectory: {amplitude_deg: [20, -15, 25], duration_s: 0.8, start_s: 0.2}
gateway: {nominal_scale: {link_mass: 1.0, stiffness: 1.0, motor_inertia: 1.0, damping: 1.0, friction: 1.0}}
noise: true
seed: 2
run_s: 2.0
clock: lockstep
