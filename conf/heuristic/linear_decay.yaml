# The paper's heuristic, fading linearly to zero over each stage (ours: one reading of "gradually fading").
defaults:
  - heuristic_schema
  - _self_

# lambda at the start of a stage, m/s (paper: 0.05)
lam: 0.05
# constant | linear_decay | off
schedule: linear_decay
# guard on the Frobenius-norm denominator, m (ours)
eps: 1.0e-6
