# @package _global_
# The paper's ablation: the chain without the heuristic (paper: 88% success, training 30% longer).
defaults:
  - override /reward: paper
  - override /heuristic: "off"
  - override /chain: paper
  - override /ppo: paper
