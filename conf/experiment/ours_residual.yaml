# @package _global_
# experiment=ours with residual policies: each UAV flies the APF's action plus its policy's, in training and in
# evaluation (ppo.residual=apf); a fresh policy outputs zero, so every stage starts from the APF exactly.
defaults:
  - ours
  - override /heuristic: "off"
  - _self_

ppo:
  # the policy's action is added to the APF's (ours)
  residual: apf
  # initial std of the Gaussian policy, m/s (ours: small, so exploring does not undo the APF; probes below)
  init_std: 0.05
