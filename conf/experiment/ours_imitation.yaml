# @package _global_
# experiment=ours, and each UAV's first stage starts from an actor fitted to the APF (formation/imitation.py).
defaults:
  - ours
  - _self_

chain:
  # APF demonstration env steps (256 envs x 500 steps; every UAV's sample) fitted before a UAV's first stage (ours)
  imitation_steps: 128000
  # passes over the demonstrations when fitting, count (ours)
  imitation_epochs: 10
  # PPO iterations in which only the critic learns before the fitted actor moves, count (ours)
  critic_warmup: 10
