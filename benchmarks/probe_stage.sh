#!/usr/bin/env bash
# Single-stage learning probes (README "What makes the chain learn"): UAV 4 learns for 1 M of its steps with
# 8 APF teammates, then flies its mean action with them on 200 episodes of evaluation seed 0 (the tuning seed).
#   bash benchmarks/probe_stage.sh            # every probe, training seeds 0 and 1 (about 2 min each here)
#   PROBES="ours ours_imitation" bash benchmarks/probe_stage.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-outputs/probes}
SEEDS=${SEEDS:-0 1}
declare -A PROBE=(
  [ours]="experiment=ours"
  [entropy_005]="experiment=ours ppo.entropy_coef=0.005"
  [entropy_01]="experiment=ours ppo.entropy_coef=0.01"
  [arrival_100]="experiment=ours reward.arrival_bonus=100"
  [entropy_arrival]="experiment=ours ppo.entropy_coef=0.005 reward.arrival_bonus=100"
  [collision_300]="experiment=ours reward.collision_penalty=-300"
  [obstacle_02_collision_300]="experiment=ours reward.obstacle_scale=0.02 reward.collision_penalty=-300"
  [epochs_10]="experiment=ours ppo.num_learning_epochs=10 ppo.num_mini_batches=8"
  [imitation_alone]="experiment=ours_imitation chain.critic_warmup=1000 chain.steps_per_stage=6144"
  [imitation_std_01]="experiment=ours_imitation ppo.init_std=0.1"
  [ours_imitation]="experiment=ours_imitation"
  [imitation_entropy]="experiment=ours_imitation ppo.entropy_coef=0.005"
  [imitation_no_heuristic]="experiment=ours_imitation heuristic=off"
  [ours_no_heuristic]="experiment=ours heuristic=off"
  [imitation_bf16]="experiment=ours_imitation ppo.mixed_precision=true"
  [ours_gru]="experiment=ours ppo.rnn_hidden_dim=64"
  [residual]="experiment=ours ppo.residual=apf"
  [residual_no_heuristic]="experiment=ours ppo.residual=apf heuristic=off"
  [residual_std_01]="experiment=ours ppo.residual=apf ppo.init_std=0.1"
  [residual_std_01_no_heuristic]="experiment=ours ppo.residual=apf ppo.init_std=0.1 heuristic=off"
  [residual_std_005_no_heuristic]="experiment=ours ppo.residual=apf ppo.init_std=0.05 heuristic=off"
  [residual_shared]="experiment=ours chain.mode=simultaneous_shared ppo.residual=apf ppo.init_std=0.1 heuristic=off"
  [residual_arrival_300]="experiment=ours_residual reward.arrival_bonus=300"
  [residual_arrival_1000]="experiment=ours_residual reward.arrival_bonus=1000"
  [residual_no_step_bonus]="experiment=ours_residual reward.beta=0 reward.velocity_bonus=0 reward.arrival_bonus=100"
)
PROBES=${PROBES:-ours entropy_005 entropy_01 arrival_100 entropy_arrival collision_300 obstacle_02_collision_300
                  epochs_10 imitation_alone imitation_std_01 ours_imitation imitation_entropy imitation_no_heuristic
                  ours_no_heuristic imitation_bf16 ours_gru residual residual_no_heuristic
                  residual_std_01 residual_std_01_no_heuristic residual_std_005_no_heuristic residual_shared
                  residual_arrival_300 residual_arrival_1000 residual_no_step_bonus}
for name in $PROBES; do
  for seed in $SEEDS; do
    dir="$OUT/$name/seed$seed"
    [[ -f "$dir/eval/ppo/metrics.json" ]] || $PY runners/run.py ${PROBE[$name]} 'chain.order=[4]' chain.rounds=0 \
      seed="$seed" eval.episodes=200 eval.seed=0 eval.rollouts=false sim.threads=1 hydra.run.dir="$dir" overwrite=true
    $PY -c "import json, sys; m = json.load(open('$dir/eval/ppo/metrics.json')); lo, hi = m['success_ci95']
print(f\"{'$name':<28} seed $seed  {m['success_rate']:.1%} [{lo:.1%}, {hi:.1%}]  tree {m['collision_rate']['tree']:.0%}  time-out {m['timeout_rate']:.0%}\")"
  done
done
