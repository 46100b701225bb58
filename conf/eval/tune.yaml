# Evaluation on the training split, for tuning (the APF gain sweep): never used for reported figures.
defaults:
  - eval_schema
  - _self_

# episodes per configuration, count (ours)
episodes: 300
# tuning seed (ours)
seed: 0
# the training split: disjoint from every evaluation episode
split: train
# episodes simulated at once, count
batch_size: 300
# show a progress bar, bool
progress: false
# no rollout logs for tuning sweeps, bool
rollouts: false
