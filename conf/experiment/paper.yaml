# @package _global_
# The paper's protocol as written: its reward, heuristic, chain and PPO values.
defaults:
  - override /reward: paper
  - override /heuristic: paper
  - override /chain: paper
  - override /ppo: paper
