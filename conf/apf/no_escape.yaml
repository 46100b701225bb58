# Ablation (SPEC 13): the tuned APF without its local-minimum escape; every other gain as in apf/tuned.
defaults:
  - tuned
  - _self_

# bug-style boundary-following escape from local minima, bool (ours, ablation: off)
escape: false
