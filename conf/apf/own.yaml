# The planner of apf/geodesic.yaml over each UAV's own map built in flight (ours): a UAV's field knows only the trees
# that UAV itself has had within env.sense_radius so far, recomputed for it alone when its map grows
# (formation/geodesic.py). Unlike apf=sensed nothing is shared between the UAVs: each one plans over its own sensing
# and its memory of it; the paper's policies keep no memory.
defaults:
  - geodesic
  - _self_

# what the fields know: forest (every tree, privileged) | sensed (the trees the formation has sensed so far) |
# own (the trees each UAV has sensed itself) (ours)
geodesic_map: own
