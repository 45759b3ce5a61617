# KUKA KR15/2-class arm with visco-elastic joints (De Luca et al. model (1)/(2)).
# Every number names its source or says ESTIMATE. Link-side units throughout: motor inertia B,
# stiffness K and damping D are reflected through the gear (theta = motor angle / gear ratio).
name: kr15_2
urdf: kr15_2.urdf                 # KR16-2 kinematics (kuka_experimental), estimated masses/inertias
gravity_mps2: [0.0, 0.0, -9.81]
joints_simulated: 3               # 3: A4-A6 locked at their initial_q_rad (the seed's 3 observed joints); 6: all elastic
initial_q_rad: [0.0, -1.5708, 1.5708, 0.0, 0.0, 0.0]   # KUKA home: upper arm up, forearm horizontal, wrist straight
joints:                           # A1 .. A6
  # ESTIMATE: rotor inertia about 1.1e-4, 1.1e-4, 3.3e-5, 1e-4, 1e-4, 1.2e-4 kg m^2 times gear ratio^2,
  # chosen with K so that the lowest elastic modes of A1-A3 lie in 25-70 rad/s (robot-parameters.md)
  motor_inertia_kgm2: [40.0, 40.0, 12.0, 1.0, 1.0, 0.3]
  # ESTIMATE: cycloidal gear plus structure; `elastic-hil robot-modes` prints the resulting modes
  stiffness_nm_per_rad: [1.0e+5, 1.2e+5, 4.0e+4, 4.0e+3, 4.0e+3, 1.5e+3]
  # ESTIMATE: about 3 % modal damping of the joint mode, 2 zeta sqrt(K B)
  damping_nms_per_rad: [120.0, 130.0, 40.0, 3.0, 3.0, 1.0]
  gear_ratio: [600, 600, 600, 100, 100, 50]          # robot-parameters.md (about; no source given there)
  encoder_counts_per_rev: [16384, 16384, 16384, 16384, 16384, 16384]   # 14-bit per motor rev (robot-parameters.md: 13-16 bits fair)
  torque_limit_nm: [1500.0, 2000.0, 1200.0, 300.0, 300.0, 150.0]       # ESTIMATE, link side; within the wire's +-2048 N m
friction:                         # Albu-Schaeffer (4), motor side, link-side units; ESTIMATES
  coulomb_nm: [20.0, 25.0, 12.0, 2.0, 2.0, 1.0]                 # tau_C
  torque_coeff: [0.01, 0.01, 0.01, 0.01, 0.01, 0.01]            # mu, torque-dependent Coulomb
  viscous_nms_per_rad: [40.0, 40.0, 15.0, 1.0, 1.0, 0.5]        # d_1 (LWR axis 2 has 42: Table 1)
  stiction_nm: [28.0, 34.0, 16.0, 2.5, 2.5, 1.2]                # breakaway torque at rest (>= tau_C)
  stribeck_velocity_rad_s: [0.01, 0.01, 0.01, 0.02, 0.02, 0.02] # v_s
coupling:                         # constant S of De Luca (2): only (2,3), the rotor of motor 3 (on link 2)
  - {row: 2, col: 3, value_kgm2: 0.02}   # rotor inertia 3.3e-5 kg m^2 times gear 600 (ESTIMATE, = B3 / n3)
accelerometer:                    # 3-axis MEMS on link 4 (De Luca et al. Sec. V); ADXL355-class figures
  link: link_4
  xyz_m: [0.35, 0.0, 0.09]        # ESTIMATE: on top of the forearm, 0.35 m past axis 4
  rpy_rad: [0.0, 0.0, 0.0]
  range_mps2: 39.2                # +-4 g range (ADXL355 offers +-2/4/8 g)
  noise_density_ug_per_sqrt_hz: 25.0   # ADXL355: 22.5 ug/sqrt(Hz)
  bias_mps2: [0.02, -0.015, 0.03] # ESTIMATE (ADXL355 0 g offset is up to +-25 mg)
  sample_rate_hz: 1000.0
  resolution_bits: 20             # ADXL355: 20-bit output
torque_sensor:                    # joint torque sensors (the KR15/2 has none; the HIL offers them, as on the DLR LWR)
  noise_nm: [0.5, 0.5, 0.3, 0.05, 0.05, 0.02]   # ESTIMATE, RMS per sample
  offset_nm: [1.0, -2.0, 0.5, 0.0, 0.0, 0.0]    # ESTIMATE
