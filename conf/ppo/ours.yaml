# Our PPO settings (SPEC 14's levers): the paper's gamma, clip and [64, 64] ReLU networks, with ours for the rest.
defaults:
  - ppo_schema
  - _self_

# initial Adam learning rate, then adapted to desired_kl (ours: 1e-3; paper: 3e-4 fixed)
learning_rate: 1.0e-3
# discount (paper: 0.99)
gamma: 0.99
# GAE lambda (ours)
lam: 0.95
# PPO clip epsilon (paper: 0.2)
clip_param: 0.2
# clip each update's change of the critic's values to clip_param, as rsl-rl does by default (paper: not said; rsl-rl's true)
clip_value_loss: true
# epochs per update, count (ours)
num_learning_epochs: 5
# mini-batches per epoch, count (ours)
num_mini_batches: 4
# entropy bonus coefficient (ours)
entropy_coef: 0.0
# value loss weight (ours)
value_loss_coef: 1.0
# factor on the learner's reward before PPO stores it; logs keep the unscaled reward (ours; 1 = the reward as it is)
reward_scale: 1.0
# gradient-norm clip (ours)
max_grad_norm: 1.0
# learning-rate schedule: fixed | adaptive (ours: rsl-rl's KL-based schedule; paper: one learning rate)
schedule: adaptive
# target KL of the adaptive schedule (ours)
desired_kl: 0.01
# actor and critic hidden layers (paper: [64, 64])
hidden_dims: [64, 64]
# hidden activation (paper: ReLU)
activation: relu
# initial std of the Gaussian policy, m/s (ours: 0.3, fitted to the +-0.4 action range; rsl-rl: 1.0)
init_std: 0.3
# exploration std: axis (one learned std per action axis) | state (the actor outputs a log std per state) (ours: axis)
std: axis
# floor on the exploration std, m/s, in [0, init_std] (ours: 0, no floor)
min_std: 0.0
# correlation of the exploration noise from one rollout step to the next, in [0, 1) (ours: 0)
noise_correlation: 0.0
# empirical observation normalisation, bool (ours: on)
obs_normalization: true
# the actor's observation normaliser keeps the imitation fit's statistics through PPO, bool (needs
# obs_normalization and chain.imitation_steps; ours: off)
freeze_normalizer: false
# GRU memory before the MLP, hidden units (ours: 0 = none, the paper's feed-forward policy)
rnn_hidden_dim: 0
# base the policy's action is added to: none | apf (ours: none, the paper's; apf learns a correction to the APF)
residual: none
# a residual policy also observes its base's action (33 + 3 inputs), bool (ours: off)
observe_base: false
# the policies also observe the escape state of an APF stepped along their own flight (+3 inputs: the
# escape's turn, the fraction of its steps left, the turn kept for the next), bool (ours: off)
observe_escape: false
# a residual policy's correction counts from this step of each episode on, before it the APF flies alone, steps
# (ours: 0, from the start)
residual_from_step: 0
# bfloat16 autocast in the PPO update, bool (ours: off; on is faster on CPUs with AMX/AVX-512 bf16)
mixed_precision: false
# the actor's and critic's linear layers on oneDNN instead of MKL, bool (ours: on; the same network to float32
# rounding, faster on this project's AMD CPUs; false gives the runs made before 2026-12-25, third session)
onednn: true
# parallel envs of the learner, count (ours: 256, so a 1 M stage gets 163 updates instead of 41)
num_envs: 256
# rollout steps per env and iteration, count (ours)
num_steps_per_env: 24
# iterations between checkpoints inside a stage, count (ours)
save_interval: 50
