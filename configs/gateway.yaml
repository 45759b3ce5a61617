# The gateway. `elastic-hil gateway --config configs/gateway.yaml [-i socketcan -c vcan0] [--log run.mcap]`
robot: robots/kr15_2.yaml          # the NOMINAL robot the gateway assumes (the virtual robot has its own truth)
engine: native                     # native (the compiled cycle, gateway/native) | python (the reference it is tested against)
joints_observed: 3                 # the KUKA setup: three extra signals -> joints 1-3 observed
nominal_scale:                     # nominal = file x scale: how far the gateway's model is off, on purpose
                                   # (each a number for all joints or a list, one per observed joint; coupling scales S)
  link_mass: 1.05
  stiffness: 0.95
  motor_inertia: 1.0
  damping: 1.0
  friction: 0.8
bus:
  interface: virtual
  channel: elastic-hil
  bitrate: 1000000
  fd: false
  layout: classical
  cycle_hz: 1000
  fast_io: auto                    # per-frame recv/send natively on socketcan and udp_multicast (drivers.fast_io); off: python-can's
observer:
  kind: deluca                     # deluca (12) | fused | fused_link | fused_k (docs/estimators.md)
  omega_rad_s: 250                 # |lambda| of the four observer eigenvalues per joint (De Luca et al. Sec. V.A)
  sigma_min_threshold: 0.05        # below: T_A near singular, damped inverse and a flag
controller:
  kind: full_state                 # full_state (13) | motor_pd | albu_schaeffer (6) | external | none
  bandwidth_rad_s: 30              # slowest closed-loop poles (gains designed before the first cycle, at the robot's initial_q_rad)
  torque_source: observer          # albu_schaeffer: joint torque from the observer or the sensor
  friction_compensation: true
move:                              # rest-to-rest move of one joint, relative to the start pose (planned off the cycle)
  joint: 1
  amplitude_deg: 30
  duration_s: 0.6
  start_s: 0.2                     # the robot holds its start pose until then (the planning time)
safety:
  torque_rate_limit_nm_per_cycle: 200
  stale_cycles: 5                  # sensors missing this many cycles in a row -> FAULT, safe command
  auto_arm: true                   # arm at start-up (false: wait for an arm request on Zenoh)
  external_timeout_cycles: 20      # external mode: no fresh torque from Zenoh for this long -> FAULT
zenoh:
  enabled: true
  prefix: elastic-hil
  mode: peer
  listen: []
  connect: ["tcp/127.0.0.1:7447"]  # the robot's endpoint (a router in multi-machine set-ups)
  # access_control, auth, tls: Zenoh's own sections (ACL, user/password, TLS/mTLS), passed to Zenoh;
  # configs/zenoh-secure.yaml is a block where only named operators may put on .../gateway/cmd/**
authority:                         # one controlling client at a time: cmd/mode {"mode": "arm", "client": "<id>"}
  lease_s: 1.0                     # the holder loses control after this long without a request (cmd/heartbeat)
  required: false                  # true: nobody commands without holding control (false: anonymous while none does)
log:
  mcap: null                       # or a path; --log on the command line overrides (written by a separate process)
  flush_s: 0.5                     # chunks flushed this often; the file is finalized even after a hard kill
