name: fused_fd6
title: Six elastic joints on the FD layout, all six estimated by the fused estimator (joints 4-6 from encoder and torque alone) and controlled
kind: control
controller: full_state
bandwidth_rad_s: 30
feedforward: elastic
trajectory: {amplitude_deg: [5, 5, -5, 15, 15, 15], duration_s: 0.5, start_s: 0.1}
robot: {joints_simulated: 6, node: {substeps: 2}}
gateway:
  joints_observed: 6
  observer: {kind: fused}
  nominal_scale: {link_mass: 1.0, stiffness: 1.0, motor_inertia: 1.0, damping: 1.0, friction: 1.0}
bus: {fd: true, layout: fd}
noise: true
seed: 3
run_s: 1.0
clock: lockstep
