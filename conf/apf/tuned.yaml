# Artificial potential field baseline (SPEC 9, 13); gains from benchmarks/tune_apf.sh on the training split.
defaults:
  - apf_schema
  - _self_

# attraction to the formation slot p_des, 1/s (ours, tuned)
k_slot: 1.2
# attraction toward the own target, m/s (unit vector beyond 1 m) (ours, tuned)
k_target: 0.15
# tree repulsion gain (Khatib), m^3/s (ours)
k_tree: 0.05
# UAV-surface to tree-surface gap below which tree repulsion acts, m (ours, tuned; <= sense radius 1.5)
tree_influence: 0.1
# tree repulsion is scaled by min(1, distance to target / goal_taper)^2, m; 0 disables (ours, tuned: 0 and 0.5 tied)
goal_taper: 0.0
# UAV repulsion gain (Khatib), m^3/s (ours)
k_uav: 0.03
# UAV surface gap below which UAV repulsion acts, m (ours, <= sense radius 1.5)
uav_influence: 0.4
# bug-style boundary-following escape from local minima, bool (ours, SPEC 13)
escape: true
# window over which progress is measured, steps (ours, SPEC 13: 20)
escape_window: 20
# progress toward the target over the window under which the escape triggers, m (ours, SPEC 13: 0.19)
escape_progress: 0.19
# no escape this close to the target, m (ours, SPEC 13: 0.3)
escape_min_distance: 0.3
# longest escape, steps (ours, SPEC 13: 100)
escape_steps: 100
# an escape ends once the UAV is this much closer to its target than where it began, m (ours)
escape_leave: 0.19
# UAV-surface to tree-surface gap the escape keeps from the soft-nearest trees, m (ours, tuned)
escape_gap: 0.05
# temperature of the soft minimum over tree gaps that defines the followed boundary, m (ours, tuned)
escape_softness: 0.02
# radial gain holding the escape on its boundary, 1/s (ours)
escape_gain: 2.0
# scale (shrink the vector so its largest axis fits the bound) | clip (per axis) (ours, SPEC 13: scale)
output: scale
