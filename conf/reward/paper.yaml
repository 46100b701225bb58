# The paper's reward, exactly (SPEC 5): R = R_obs + R_pc + R_fc + R_vs. Options of ours stay at their no-op.
defaults:
  - reward_schema
  - _self_

# clearance at or below which the near band starts, m (paper: 0.35)
near_band: 0.35
# clearance below which the danger band starts, m (paper: 0.22)
danger_band: 0.22
# penalty per path sample inside the near band, reward units (paper: -10)
near_penalty: -10.0
# penalty per path sample inside the danger band, reward units (paper: -50)
danger_penalty: -50.0
# apply the same banded penalty to UAV clearance, bool (paper: "similarly")
uav_penalties: true
# path-cost weight alpha, per m/s of executed action (paper: 0.1)
alpha: 0.1
# formation-keeping weight beta, m (paper: 0.05)
beta: 0.05
# the constant in R_fc's denominator, m (paper: 0.01)
formation_eps: 0.01
# velocity-sync bonus R_vs, reward units (paper: 1.5)
velocity_bonus: 1.5
# velocity-sync tolerance |v - v_leader|, m/s (paper: 0.05)
velocity_tolerance: 0.05
# multiplier on R_obs, factor (ours; paper: 1)
obstacle_scale: 1.0
# extra reward on the learner's collision step, reward units (ours; paper: 0)
collision_penalty: 0.0
# weight of the progress term (reduction of distance to target per step), per m (ours; paper: 0)
progress_weight: 0.0
# reward on a successful episode end, reward units (ours; paper: 0)
arrival_bonus: 0.0
# a learner collision ends its training episode, bool (ours: the paper does not say)
collision_ends_episode: true
# a training episode that another UAV's collision ended is, to a learner that did not collide, terminal (no
# bootstrap) or cutoff (bootstrapped like the step limit), terminal|cutoff (ours: terminal; the paper does not say)
teammate_crash: terminal
