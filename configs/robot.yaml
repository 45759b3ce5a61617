# The virtual robot's node. `elastic-hil robot --config configs/robot.yaml [-i socketcan -c vcan0]`
robot: robots/kr15_2.yaml        # the "true" robot: URDF + elastic data + sensors
joints_simulated: 3              # 3 (joints 4-6 locked) on the classical layout; 6 needs layout: fd
bus:
  interface: virtual
  channel: elastic-hil
  bitrate: 1000000
  fd: false
  layout: classical
  cycle_hz: 1000
  fast_io: auto                    # per-frame recv/send natively on socketcan and udp_multicast (drivers.fast_io); off: python-can's
node:
  watchdog_cycles: 20            # no valid command for 20 cycles -> zero torque until re-armed
  lockstep: false                # true: advance a cycle when its command arrives (or the timeout passes)
  lockstep_timeout_s: 1.0
  substeps: 2                    # RK4 substeps per cycle, 3 and 6 joints (friction (4) as events: plant.py, "Substeps")
  seed: 0                        # all sensor noise from this seed
  noise: true
  friction: true
  engine: native                 # plant + sensors in C++ (virtual_robot/native); python: the reference engine
zenoh:                           # ground truth under <prefix>/<robot>/truth, one JSON message per cycle
  enabled: true
  prefix: elastic-hil
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
  connect: []
faults: []                       # e.g. - {kind: drop_frame, frame: ROBOT_ACCEL, start: 500, end: 501}
