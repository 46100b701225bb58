# No heuristic: the paper's ablation (SPEC 9, no_heuristic).
defaults:
  - heuristic_schema
  - _self_

# lambda, m/s (unused when off)
lam: 0.0
# constant | linear_decay | off
schedule: "off"
# guard on the Frobenius-norm denominator, m (ours)
eps: 1.0e-6
