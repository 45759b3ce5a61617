# Albu-Schaeffer gains (14) that minimize the worst-case residual vibration of the 30 deg joint-1
# move over payloads of 0-15 kg. Every trial is checked against (24), (27), (36) and closed-loop
# stability first (unsafe ones are pruned, never run); a safe one runs the 3 payloads.
# 12 trials x 3 runs of 2 s (about 2 min on 2 idle cores). Scale it: trials, per_joint: true, payloads.
name: tune_albu_payload
title: Albu-Schaeffer (14) gains for the worst case over 0-15 kg payload
base: control_long_fullstate
lockstep_timeout_s: 10          # no frame drops here: a long lock-step wait keeps a stalled host from changing a run
controller: {kind: albu_schaeffer, bandwidth_rad_s: 30, feedforward: elastic}
over:
  payload_kg: [0, 7.5, 15]
search:                       # factors on the gateway's own (14) design at 30 rad/s, one factor for joints 1-3
  kP: {low: 0.5, high: 2.0, log: true, relative: true}
  kD: {low: 0.3, high: 3.0, log: true, relative: true}
  kT: {low: 0.3, high: 3.0, log: true, relative: true}
  kS: {low: 0.1, high: 300.0, log: true, relative: true}   # large k_S breaks (36): pruned, not run
cost: {figure: residual_p2p, reduce: max}
trials: 12
seed: 0
