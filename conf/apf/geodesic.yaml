# A privileged planner (ours): the APF whose target attraction follows each UAV's shortest path around every tree
# of the forest (formation/geodesic.py), not the straight line. It knows the whole forest, so it is a reference for
# what a controller could fly and a teacher for the imitation (apf@expert=geodesic), not the paper's baseline.
# Gains chosen on 500 episodes of the training split (docs/apf.md, "A planner that knows the forest").
defaults:
  - tuned
  - _self_

# the target attraction: target (straight, SPEC 9) | geodesic (around the trees) (ours)
goal: geodesic
# attraction toward the own target along the geodesic, m/s (ours, chosen)
k_target: 0.4
# attraction to the formation slot p_des, 1/s (ours, chosen: 0.2 costs 1.2 points of success for +0.03 stability)
k_slot: 0.0
# UAV-surface to tree-surface gap below which tree repulsion acts, m (ours, chosen: the path keeps off the trees)
tree_influence: 0.03
# the escape from local minima, bool (ours: the geodesic has none of its own)
escape: false
# grid cell of the geodesic fields, m (ours)
geodesic_cell: 0.1
# clearance within which the path pays extra per metre, m (ours)
geodesic_band: 0.3
# extra cost per metre at zero clearance, falling quadratically to 0 at the band's edge (ours)
geodesic_cost: 3.0
# what the fields know: forest (every tree, privileged) | sensed (the trees the formation has sensed so far) |
# own (the trees each UAV has sensed itself) (ours)
geodesic_map: forest
