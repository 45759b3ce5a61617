# Albu-Schaeffer gains (14) that minimize the worst-case residual vibration of the 30 deg joint-1
# move over payloads of 0-15 kg. Every trial is checked against (24), (27), (36) and closed-loop
# stability first (unsafe ones are pruned, never run); a safe one runs the 3 payloads.
# 16 trials x 3 runs of 2 s (a few minutes on 2 cores). Scale it: trials, per_joint: true, payloads.
name: tune_albu_payload
title: Albu-Schaeffer (14) gains for the worst case over 0-15 kg payload
base: control_long_fullstate
controller: {kind: albu_schaeffer, bandwidth_rad_s: 30, feedforward: elastic}
over:
  payload_kg: [0, 7.5, 15]
search:                       # one value for joints 1-3 each (per_joint: true tunes them one by one)
  kP: {low: 2.0e+4, high: 2.0e+5, log: true}
  kD: {low: 5.0e+2, high: 2.0e+4, log: true}
  kT: {low: 1.0e+3, high: 6.0e+4, log: true}
  kS: {low: 1.0, high: 2.0e+3, log: true}
cost: {figure: residual_p2p, reduce: max}
trials: 16
seed: 0
