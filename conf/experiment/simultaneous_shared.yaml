# @package _global_
# Baseline: every UAV learns at once with one shared policy, at the chain's total learner-sample budget.
defaults:
  - override /chain: paper
  - override /ppo: paper

chain:
  # one policy for all UAVs; rsl-rl sees num_envs x num_uavs envs
  mode: simultaneous_shared
