# @package _global_
# The paper's task, metrics, chain budget and heuristic, with the options of ours that make PPO learn
# (README, "What makes the chain learn"): our reward additions and our PPO settings.
defaults:
  - override /reward: ours
  - override /heuristic: paper
  - override /chain: paper
  - override /ppo: ours
