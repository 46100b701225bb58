# Artificial potential field baseline (SPEC 9, 13); gains from the sweep in the README ("APF baseline").
defaults:
  - apf_schema
  - _self_

# attraction to the formation slot p_des, 1/s (ours, tuned)
k_slot: 0.8
# attraction toward the own target, m/s (unit vector beyond 1 m) (ours, tuned)
k_target: 0.3
# tree repulsion gain, m^3/s (ours, tuned)
k_tree: 0.05
# tree surface gap below which repulsion acts, m (ours, <= sense radius 1.5)
tree_influence: 0.6
# UAV repulsion gain, m^3/s (ours, tuned)
k_uav: 0.03
# UAV surface gap below which repulsion acts, m (ours, <= sense radius 1.5)
uav_influence: 0.4
# bug-style wall-following escape from local minima, bool (ours, SPEC 13)
escape: true
# window over which progress is measured, steps (ours, SPEC 13: 20)
escape_window: 20
# progress toward the target over the window under which the escape triggers, m (ours, SPEC 13: 0.19)
escape_progress: 0.19
# no escape this close to the target, m (ours, SPEC 13: 0.3)
escape_min_distance: 0.3
# longest escape, steps (ours, SPEC 13: 100)
escape_steps: 100
# clearance the wall-following keeps from the followed tree, m (ours)
escape_gap: 0.35
# scale (shrink the vector so its largest axis fits the bound) | clip (per axis) (ours, SPEC 13: scale)
output: scale
