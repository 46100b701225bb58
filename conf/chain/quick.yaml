# A short chain for a first look (a few minutes on a laptop CPU): not the paper's budget.
defaults:
  - chain_schema
  - _self_

# chain | simultaneous_shared | simultaneous_independent
mode: chain
# UAV training order; null = the formation centre first, then the rest by index (ours)
order: null
# learner env steps per stage, count (ours: 1/10 of the paper's)
steps_per_stage: 100000
# refinement passes after the first pass (ours)
rounds: 1
# episodes of the quick evaluation after each stage, count (ours)
stage_eval_episodes: 50
# each stage's quick evaluation and selection scores fly episodes of their own (stage k: episodes k E .. (k + 1) E - 1
# of the quick stream), bool (ours; false: every stage the same E episodes)
stage_eval_fresh: false
# a UAV's first stage starts from the weights of the policy trained last, bool (ours; paper: from scratch)
warm_start: false
# APF demonstration env steps the actor is fitted to before a UAV's first stage, count (ours; 0 = off: from scratch)
imitation_steps: 0
# passes over the demonstrations when fitting, count (ours)
imitation_epochs: 10
# DAgger rounds after the APF fit: the fitted actor flies, the APF labels its states, the fit continues, count
# (ours; 0 = the APF's demonstrations only)
imitation_rounds: 0
# passes over all samples gathered so far after each DAgger round, count (ours)
imitation_round_epochs: 5
# imitation during PPO: learning rate of the least-squares steps toward the APF's action on each rollout's states,
# after every PPO update, falling linearly to 0 at anchor_until, Adam lr (ours; 0 = off: PPO alone)
anchor_lr: 0.0
# fraction of the run's PPO iterations (all stages) at which anchor_lr has fallen to 0, fraction (ours)
anchor_until: 1.0
# passes over each rollout's samples in the anchor step, count (ours)
anchor_epochs: 1
# PPO iterations at the start of an imitated stage in which only the critic learns, count (ours)
critic_warmup: 0
# log env 0's episodes to stages/<stage>/rollouts.mcap|.rrd every K PPO iterations, count (ours; 0 = off)
rollout_every: 0
# score the learner on the quick evaluation every K PPO iterations and at the stage start; keep the best, count
# (ours; 0 = off: the stage keeps its last policy, as the paper)
select_every: 0
# a later policy replaces the stage's best only when it scores more than this much higher, success rate (ours; 0:
# any higher score)
select_margin: 0.0
# fraction of training episodes drawn from the forests where the APF fails, in [0, 1] (ours; 0 = off: every
# training episode fresh, as the paper)
hard_fraction: 0.0
# training episodes the APF flies once per run to find its failures, count (ours; used when hard_fraction > 0)
hard_screen: 4000
# a finished run dir whose policies/uav<i>.pt start each UAV's first stage, path (ours; null = off: fresh
# actors or the imitation fit); needs imitation_steps 0, and ppo.freeze_normalizer where the actor normalises
init_run: null
# each stage goes on with the episodes the last one left in flight; needs mode simultaneous_shared (ours; false = every stage starts its envs at step 0)
continue_episodes: false
