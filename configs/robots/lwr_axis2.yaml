# DLR lightweight robot II, axis 2 testbed (Albu-Schaeffer and Hirzinger, Table 1): one elastic joint
# driving a gravity-loaded link. Free mode sqrt(k (1/J + 1/m22)) = 66.9 rad/s.
name: lwr_axis2
urdf: lwr_axis2.urdf              # m22 = 10.277 kg m^2, g max = 105.1 N m (Table 1)
gravity_mps2: [0.0, 0.0, -9.81]
joints_simulated: 1
initial_q_rad: [0.0]              # link horizontal: full gravity load g max
joints:
  motor_inertia_kgm2: [4.44]      # J (Table 1)
  stiffness_nm_per_rad: [1.4e+4]   # k (Table 1)
  damping_nms_per_rad: [0.1075]   # d (Table 1)
  gear_ratio: [160]               # Sec. 3: 160 (up to 606 in the first version)
  encoder_counts_per_rev: [16384] # ESTIMATE
  torque_limit_nm: [400.0]        # ESTIMATE
friction:
  coulomb_nm: [2.0]               # ESTIMATE
  torque_coeff: [0.005]           # ESTIMATE
  viscous_nms_per_rad: [41.995]   # f_v (Table 1)
  stiction_nm: [2.5]              # ESTIMATE
  stribeck_velocity_rad_s: [0.01] # ESTIMATE
coupling: []
accelerometer:                    # on the link, 0.5 m out (ESTIMATE); unused by the LWR scenarios
  link: link_1
  xyz_m: [0.5, 0.0, 0.0]
  rpy_rad: [0.0, 0.0, 0.0]
  range_mps2: 39.2
  noise_density_ug_per_sqrt_hz: 25.0
  bias_mps2: [0.0, 0.0, 0.0]
  sample_rate_hz: 1000.0
  resolution_bits: 20
torque_sensor:
  noise_nm: [0.05]                # ESTIMATE (strain-gauge sensor)
  offset_nm: [0.0]
