# Motor PD vs full-state (13) vs Albu-Schaeffer (6)/(14) on the 30 deg joint-1 move, at equal slowest
# closed-loop pole, over payloads the gateway does not know and two bandwidths.
# 3 controllers x 4 payloads x 2 bandwidths = 24 runs of 2 s (3.3 CPU-s each: about 1.5 min on 2 idle
# cores, 3.5 min measured with the machine shared; the (14) gain search runs once per worker and bandwidth). Scale it: more payloads and bandwidths, seeds, or
# `samples:` over payload_kg and stiffness.
name: controllers_payload
title: Motor PD vs full-state (13) vs Albu-Schaeffer (14) over payload and bandwidth
base: control_long_fullstate
lockstep_timeout_s: 10          # no frame drops here: a long lock-step wait keeps a stalled host from changing a run
keep: worst 3
worst_by: residual_p2p
grid:
  controller:
    - {kind: motor_pd, feedforward: rigid}
    - {kind: full_state, feedforward: elastic}
    - {kind: albu_schaeffer, feedforward: elastic}
  payload_kg: [0, 5, 10, 15]
  bandwidth_rad_s: [20, 30]
report:
  maps:
    - {x: payload_kg, y: residual_p2p, by: controller, title: "residual vibration vs payload, per controller (band: both bandwidths)"}
    - {x: bandwidth_rad_s, y: payload_kg, z: residual_p2p, by: controller, title: "residual vibration over bandwidth and payload, per controller"}
    - {x: payload_kg, y: overshoot, by: controller, title: "overshoot vs payload, per controller"}
