# Evaluation protocol (SPEC 10).
defaults:
  - eval_schema
  - _self_

# episodes to run, count (ours; paper: 50)
episodes: 1000
# evaluation seed; episode k's forest depends on (split, seed, k) only (ours)
seed: 0
# eval for reported figures | train for tuning; the two splits never share an episode (ours)
split: eval
# episodes simulated at once, count (ours)
batch_size: 1000
# show a progress bar, bool
progress: true
# write every episode to rollouts.mcap and rollouts.rrd in the run dir, bool (ours; docs/rollout-format.md)
rollouts: true
# zstd of the MCAP chunks: fast (level 1) | small (about 15% smaller MCAP, several times the compression time) (ours)
mcap_compression: fast
