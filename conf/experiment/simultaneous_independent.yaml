# @package _global_
# Baseline: every UAV learns at once with its own PPO, at the chain's total learner-sample budget.
defaults:
  - override /chain: paper
  - override /ppo: paper

chain:
  # one PPO per UAV, all learning at the same time
  mode: simultaneous_independent
