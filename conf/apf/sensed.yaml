# The planner of apf/geodesic.yaml over a map built in flight (ours): its fields know only the trees that a UAV of
# the formation has had within env.sense_radius so far, recomputed when the map grows (formation/geodesic.py).
# No tree it has not sensed, so not privileged the way apf=geodesic is; but the formation shares what it senses and
# remembers it, which the paper's policies do not.
defaults:
  - geodesic
  - _self_

# what the fields know: forest (every tree, privileged) | sensed (the trees the formation has sensed so far) |
# own (the trees each UAV has sensed itself) (ours)
geodesic_map: sensed
