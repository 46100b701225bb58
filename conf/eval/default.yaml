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
# a safety filter on every UAV's requested velocity before it flies (one linear bound per tree, the ground and each
# other UAV that keeps the step off it; formation/shield.py): none (the paper's evaluation) | filter | filter_apf
# (a UAV the filter blocks flies the APF for shield_fallback steps) (ours)
shield: none
# gap the filter keeps, surface to surface, m (ours; tuned on the training split)
shield_margin: 0.003
# share of the gap beyond the margin a UAV may close in one step, in (0, 1] (ours; 1: the plain one-step filter)
shield_gamma: 1.0
# sweeps of Dykstra's projections per step, count (ours)
shield_sweeps: 10
# steps a UAV the filter blocks flies the APF instead of its own controller with shield=filter_apf, count (ours;
# tuned on the training split)
shield_fallback: 150
# a UAV is blocked when the filter cuts its request by more than this share of its length, in (0, 1] (ours)
shield_cut: 0.5
