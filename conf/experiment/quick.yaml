# @package _global_
# A few minutes on a laptop CPU: the paper's task, a short chain and a small final evaluation (not the paper's budget).
defaults:
  - override /chain: quick
  - override /ppo: paper

eval:
  # episodes of the final evaluation, count (ours: small for a quick look)
  episodes: 200
  # episodes simulated at once, count
  batch_size: 200
