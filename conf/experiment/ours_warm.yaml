# @package _global_
# experiment=ours, and each UAV's first stage starts from the policy trained just before it (ours).
defaults:
  - ours
  - _self_

chain:
  # a UAV's first stage starts from the weights of the policy trained last (ours; paper: from scratch)
  warm_start: true
