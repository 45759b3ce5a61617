# The observer (12) against a plant whose K, B and link masses differ from its nominal model.
# De Luca et al., Remark 1: the observer needs no link dynamics, only B, K, D per joint, so its
# error stays flat in the link-mass mismatch and rises with the stiffness mismatch.
# 5 x 3 x 2 = 30 runs of 1.5 s (about 1 min on 2 cores, measured with the machine shared). Scale it: more values per axis, more
# seeds (add `seed: [1, 2, 3]` to the grid), or `samples:` with per_joint draws.
name: observer_robustness
title: Observer (12) vs plant mismatch in K, B and link mass (Remark 1)
base: observer_short
lockstep_timeout_s: 10          # no frame drops here: a long lock-step wait keeps a stalled host from changing a run
scenario:
  gateway: {nominal_scale: {link_mass: 1.0, stiffness: 1.0, motor_inertia: 1.0, damping: 1.0, friction: 1.0}}
keep: worst 3
worst_by: rms_err_torsion_j1
grid:
  stiffness: [0.8, 0.9, 1.0, 1.1, 1.2]      # plant K / nominal K, every joint
  link_mass: [0.8, 1.0, 1.25]               # plant link masses / nominal
  motor_inertia: [1.0, 1.1]                 # plant B / nominal B
report:
  maps:
    - {x: stiffness, y: rms_err_torsion_j1, by: link_mass, title: "Remark 1: torsion error of joint 1 vs K mismatch, one line per link-mass scale"}
    - {x: link_mass, y: rms_err_torsion_j1, by: stiffness, title: "torsion error of joint 1 vs link-mass mismatch (flat), one line per K scale"}
    - {x: stiffness, y: rms_err_torsion_j1, by: motor_inertia, title: "torsion error of joint 1 vs K mismatch, one line per B scale"}
    - {x: stiffness, y: rms_err_dq_j1, by: link_mass, title: "q' error of joint 1 (noise-dominated) vs K mismatch, one line per link-mass scale"}
    - {x: stiffness, y: link_mass, z: rms_err_torsion_j1, title: "torsion error of joint 1 over K and link-mass mismatch"}
