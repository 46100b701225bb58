# The paper's heuristic velocity, added to the learner's action in training only (SPEC 6).
defaults:
  - heuristic_schema
  - _self_

# lambda, m/s (paper: 0.05)
lam: 0.05
# constant | linear_decay (to 0 over a stage) | off (ours: the paper says it fades, not how)
schedule: constant
# guard on the Frobenius-norm denominator, m (ours)
eps: 1.0e-6
