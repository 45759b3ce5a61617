name: lwr_axis2_pd
title: Motor PD with gravity compensation (Tomei) at the same bandwidth on the LWR axis-2 testbed (their Figs. 5-6)
kind: control
robot:
  robot: robots/lwr_axis2.yaml
  joints_simulated: 1
gateway:
  robot: robots/lwr_axis2.yaml
  joints_observed: 1
  nominal_scale: {link_mass: 1.0, stiffness: 1.0, friction: 1.0}
  controller: {torque_source: sensor}
controller: motor_pd
feedforward: gravity
bandwidth_rad_s: 20
trajectory: {joint: 1, amplitude_deg: 5, duration_s: 0.02, start_s: 0.2}   # a set-point step, as in their Figs. 5-6
noise: true
seed: 1
run_s: 1.5
clock: lockstep
