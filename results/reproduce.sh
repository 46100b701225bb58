#!/usr/bin/env bash
# Regenerate results/: every arm of the paper's Table 2 and our ablations, at the paper's budget, on
# evaluation episodes never used for training or tuning (eval split, seed 2), then the report.
#
#   bash results/reproduce.sh                  # every arm, seeds 0 1 2 (hours on a 2-core CPU)
#   ARMS="chain_paper chain_best" SEEDS="0" bash results/reproduce.sh   # a subset
#   SMOKE=1 bash results/reproduce.sh          # tiny sizes, into /tmp: checks the pipeline in a minute
#   ARGS="sim.threads=1" ARMS=chain_paper bash results/reproduce.sh &   # two arms side by side on 2 cores
#                                                                       (REPORT=0 on all but the last)
#
# Resumable: a finished job is skipped, a killed one continues (resume=true). Full run dirs (checkpoints,
# TensorBoard events, MCAP/RRD recordings) stay under outputs/reproduce/; the small files are copied to
# results/<arm>/ (seed 0) and results/<arm>/seed<S>/ (the others; seeds can run side by side); the APF flew the same episodes in every
# job (the report counts it once). Wall-clock per job: results/timings.tsv.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
EXTRA=()
if [[ -n "${SMOKE:-}" ]]; then
  RUNS=/tmp/reproduce-smoke/runs OUT=/tmp/reproduce-smoke/results EPISODES=6 SEEDS=${SEEDS:-0}
  EXTRA=(env.num_uavs=3 chain.steps_per_stage=512 chain.rounds=1 ppo.num_envs=32 ppo.num_steps_per_env=8
         chain.stage_eval_episodes=0 eval.batch_size=6 env.max_steps=60 sim.compile=off)
fi
SEEDS=${SEEDS:-0 1 2}
# shellcheck disable=SC2206
EXTRA+=(${ARGS:-})           # more overrides for every job (threads, device); they are not part of the arm
EVAL_SEED=${EVAL_SEED:-2}     # seed 0 of the eval split tuned the probes; seed 1 compared presets; 2 is fresh
EPISODES=${EPISODES:-1000}
RUNS=${RUNS:-outputs/reproduce}
OUT=${OUT:-results}

# arm name -> overrides (see README "Results" for what each one is)
declare -A ARM=(
  [chain_paper]="experiment=paper"
  [no_heuristic]="experiment=no_heuristic"
  [simultaneous_shared]="experiment=simultaneous_shared"
  [simultaneous_independent]="experiment=simultaneous_independent"
  [chain_ours]="experiment=ours"
  [chain_best]="experiment=ours_imitation"
  [best_no_heuristic]="experiment=ours_imitation heuristic=off"
  [chain_select]="experiment=ours_imitation chain.select_every=50"
  [ours_shared]="experiment=ours chain.mode=simultaneous_shared"
  [ours_shared_imitation]="experiment=ours_imitation chain.mode=simultaneous_shared"
  [ours_shared_imitation_2x]="experiment=ours_imitation chain.mode=simultaneous_shared chain.steps_per_stage=2000000"
  [ours_shared_imitation_no_heuristic]="experiment=ours_imitation chain.mode=simultaneous_shared heuristic=off"
  [ours_independent]="experiment=ours chain.mode=simultaneous_independent"
  [ours_shared_gru]="experiment=ours chain.mode=simultaneous_shared ppo.rnn_hidden_dim=64"
  [ours_shared_gru_imitation]="experiment=ours_imitation chain.mode=simultaneous_shared ppo.rnn_hidden_dim=64"
  [ours_shared_dagger]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4"
  [ours_shared_dagger_escape]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true"
  [ours_shared_dagger_escape_select]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true chain.select_every=50"
  [ours_shared_dagger_escape_select_anchor]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true chain.select_every=50 chain.anchor_lr=1e-3"
  [ours_shared_dagger_escape_select_kl]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true chain.select_every=50 ppo.desired_kl=0.001"
  [ours_shared_dagger_escape_frozen_norm]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true"
  [ours_shared_dagger_escape_select_frozen_norm]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true chain.select_every=50"
  [ours_shared_dagger_escape_frozen_norm_bonus300]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true reward.arrival_bonus=300"
  [ours_shared_dagger_escape_select_bonus300]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true chain.select_every=50 reward.arrival_bonus=300"
  [ours_shared_dagger_escape_frozen_norm_rscale]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true ppo.reward_scale=0.05"
  [ours_shared_dagger_escape_frozen_norm_rscale_vfree]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true ppo.reward_scale=0.05 ppo.clip_value_loss=false"
  [ours_shared_dagger_escape_frozen_norm_64]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true ppo.num_envs=64"
  [ours_shared_dagger_escape_frozen_norm_continue]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true chain.continue_episodes=true"
  [ours_shared_dagger_escape_frozen_norm_continue_1024]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true chain.continue_episodes=true ppo.num_envs=1024"
  [ours_shared_dagger_escape_frozen_norm_gentle]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05"
  [ours_shared_dagger_escape_frozen_norm_gentle_continue_1024]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 chain.continue_episodes=true ppo.num_envs=1024"
  [ours_shared_dagger_escape_frozen_norm_gentle_lr]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4"
  [ours_shared_dagger_escape_frozen_norm_lr]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true ppo.learning_rate=1e-4"
  [ours_shared_dagger_escape_frozen_norm_gentle_lr_sparse]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4 reward.beta=0 reward.velocity_bonus=0 reward.obstacle_scale=0 reward.alpha=0 reward.progress_weight=0 reward.arrival_bonus=100"
  [ours_shared_dagger_escape_frozen_norm_gentle_lr_crash1000]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4 reward.collision_penalty=-1000"
  [ours_shared_dagger_escape_frozen_norm_gentle_lr_cutoff]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4 reward.teammate_crash=cutoff"
  [ours_shared_dagger_escape_frozen_norm_gentle_lr_continue_1024]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4 chain.continue_episodes=true ppo.num_envs=1024"
  [ours_shared_dagger_escape_frozen_norm_gentle_lr_no_formation]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4 reward.beta=0 reward.velocity_bonus=0 reward.arrival_bonus=100"
  [ours_shared_dagger_escape_no_formation]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.observe_escape=true reward.beta=0 reward.velocity_bonus=0 reward.arrival_bonus=100"
  [ours_shared_dagger_floor]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 ppo.min_std=0.05"
  [ours_shared_anchor]="experiment=ours_imitation chain.mode=simultaneous_shared chain.anchor_lr=1e-3"
  [ours_shared_gru_anchor]="experiment=ours_imitation chain.mode=simultaneous_shared ppo.rnn_hidden_dim=64 chain.anchor_lr=1e-3"
  [ours_shared_anchor_early]="experiment=ours_imitation chain.mode=simultaneous_shared chain.anchor_lr=1e-3 chain.anchor_until=0.25"
  [ours_shared_imitation_frozen_norm]="experiment=ours_imitation chain.mode=simultaneous_shared ppo.freeze_normalizer=true"
  [ours_shared_imitation_floor]="experiment=ours_imitation chain.mode=simultaneous_shared ppo.min_std=0.05"
  [ours_shared_imitation_beta_0_01]="experiment=ours_imitation chain.mode=simultaneous_shared reward.beta=0.01"
  [ours_shared_imitation_beta_0]="experiment=ours_imitation chain.mode=simultaneous_shared reward.beta=0"
  [ours_shared_imitation_gamma_0_995]="experiment=ours_imitation chain.mode=simultaneous_shared ppo.gamma=0.995"
  [ours_shared_imitation_obstacle_0_02]="experiment=ours_imitation chain.mode=simultaneous_shared reward.obstacle_scale=0.02"
  [ours_residual]="experiment=ours_residual"
  [ours_shared_residual]="experiment=ours_residual chain.mode=simultaneous_shared"
  [ours_shared_gru_residual]="experiment=ours_residual chain.mode=simultaneous_shared ppo.rnn_hidden_dim=64"
  [ours_shared_residual_bonus]="experiment=ours_residual chain.mode=simultaneous_shared reward.arrival_bonus=100"
  [ours_shared_residual_bonus300]="experiment=ours_residual chain.mode=simultaneous_shared reward.arrival_bonus=300"
  [ours_shared_residual_observe]="experiment=ours_residual chain.mode=simultaneous_shared ppo.observe_base=true"
  [ours_residual_observe]="experiment=ours_residual ppo.observe_base=true"
  [ours_shared_residual_slow]="experiment=ours_residual chain.mode=simultaneous_shared ppo.schedule=fixed ppo.learning_rate=1e-4"
  [ours_shared_residual_state_std]="experiment=ours_residual chain.mode=simultaneous_shared ppo.std=state"
  [ours_shared_residual_hard]="experiment=ours_residual chain.mode=simultaneous_shared chain.hard_fraction=0.5"
  [ours_shared_residual_late]="experiment=ours_residual chain.mode=simultaneous_shared ppo.residual_from_step=300"
  [ours_shared_residual_correlated]="experiment=ours_residual chain.mode=simultaneous_shared ppo.noise_correlation=0.95"
  [ours_shared_dagger_route_select]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 apf@expert=geodesic ppo.observe_route=true chain.select_every=50"
  [ours_shared_dagger_route]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 apf@expert=geodesic ppo.observe_route=true"
  [ours_shared_dagger_route_gentle]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 apf@expert=geodesic ppo.observe_route=true ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4 reward.collision_penalty=-1000"
  [ours_shared_dagger_route_no_ppo]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 apf@expert=geodesic ppo.observe_route=true chain.steps_per_stage=0"
  [ours_shared_dagger_sensed_route_no_ppo]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 apf@expert=sensed ppo.observe_route=true chain.steps_per_stage=0"
  [ours_shared_dagger_own_route_no_ppo]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 apf@expert=own ppo.observe_route=true chain.steps_per_stage=0"
  [ours_shared_dagger_own_gru_no_ppo]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=4 apf@expert=own ppo.rnn_hidden_dim=64 chain.steps_per_stage=0"
  [ours_shared_dagger_own_gru_rounds6_no_ppo]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=6 apf@expert=own ppo.rnn_hidden_dim=64 chain.steps_per_stage=0"
  [ours_shared_dagger_own_gru128_rounds6_no_ppo]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=6 apf@expert=own ppo.rnn_hidden_dim=128 chain.steps_per_stage=0"
  [ours_shared_dagger_own_gru256_rounds6_no_ppo]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=6 apf@expert=own ppo.rnn_hidden_dim=256 chain.steps_per_stage=0"
  [ours_shared_dagger_own_gru512_rounds6_no_ppo]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=6 apf@expert=own ppo.rnn_hidden_dim=512 chain.steps_per_stage=0"
  [ours_shared_dagger_own_gru256_rounds10_no_ppo]="experiment=ours_imitation chain.mode=simultaneous_shared chain.imitation_rounds=10 apf@expert=own ppo.rnn_hidden_dim=256 chain.steps_per_stage=0"
  [ours_shared_residual_select]="experiment=ours_residual chain.mode=simultaneous_shared chain.select_every=10 chain.stage_eval_episodes=200"
  [ours_shared_residual_escape_select]="experiment=ours_residual chain.mode=simultaneous_shared ppo.observe_escape=true chain.select_every=10 chain.stage_eval_episodes=200"
  # chain.init_run=@ARM: the policies of ARM's job of the same training seed (its committed copy under $OUT)
  [ours_shared_dagger_own_gru_rounds6_gentle]="experiment=ours chain.mode=simultaneous_shared ppo.rnn_hidden_dim=64 chain.init_run=@ours_shared_dagger_own_gru_rounds6_no_ppo chain.critic_warmup=10 ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4 reward.collision_penalty=-1000"
  [ours_shared_dagger_own_gru_rounds6_gentle_select]="experiment=ours chain.mode=simultaneous_shared ppo.rnn_hidden_dim=64 chain.init_run=@ours_shared_dagger_own_gru_rounds6_no_ppo chain.critic_warmup=10 ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4 reward.collision_penalty=-1000 chain.select_every=50"
  [ours_shared_dagger_own_gru_rounds6_gentle_select_fresh200]="experiment=ours chain.mode=simultaneous_shared ppo.rnn_hidden_dim=64 chain.init_run=@ours_shared_dagger_own_gru_rounds6_no_ppo chain.critic_warmup=10 ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4 reward.collision_penalty=-1000 chain.select_every=50 chain.stage_eval_episodes=200 chain.stage_eval_fresh=true"
  [ours_shared_dagger_own_gru_rounds6_gentle_select_fresh200_margin]="experiment=ours chain.mode=simultaneous_shared ppo.rnn_hidden_dim=64 chain.init_run=@ours_shared_dagger_own_gru_rounds6_no_ppo chain.critic_warmup=10 ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4 reward.collision_penalty=-1000 chain.select_every=50 chain.stage_eval_episodes=200 chain.stage_eval_fresh=true chain.select_margin=0.025"
  [ours_shared_dagger_own_gru_gentle_select_fresh200_margin]="experiment=ours chain.mode=simultaneous_shared ppo.rnn_hidden_dim=64 chain.init_run=@ours_shared_dagger_own_gru_no_ppo chain.critic_warmup=10 ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4 reward.collision_penalty=-1000 chain.select_every=50 chain.stage_eval_episodes=200 chain.stage_eval_fresh=true chain.select_margin=0.025"
  [ours_shared_dagger_own_gru128_rounds6_gentle_select_fresh200_margin]="experiment=ours chain.mode=simultaneous_shared ppo.rnn_hidden_dim=128 chain.init_run=@ours_shared_dagger_own_gru128_rounds6_no_ppo chain.critic_warmup=10 ppo.freeze_normalizer=true heuristic=off ppo.init_std=0.05 ppo.learning_rate=1e-4 reward.collision_penalty=-1000 chain.select_every=50 chain.stage_eval_episodes=200 chain.stage_eval_fresh=true chain.select_margin=0.025"
  [ours_shared_residual_late_hard]="experiment=ours_residual chain.mode=simultaneous_shared ppo.residual_from_step=300 chain.hard_fraction=0.5"
)
ORDER="chain_paper chain_best no_heuristic best_no_heuristic simultaneous_shared ours_shared chain_ours
       simultaneous_independent ours_independent chain_select ours_shared_gru ours_residual ours_shared_residual
       ours_shared_gru_residual ours_shared_residual_bonus
       ours_shared_residual_bonus300 ours_shared_residual_observe ours_residual_observe
       ours_shared_residual_slow ours_shared_residual_state_std
       ours_shared_residual_hard ours_shared_residual_late ours_shared_residual_late_hard
       ours_shared_residual_correlated ours_shared_imitation ours_shared_imitation_2x
       ours_shared_imitation_no_heuristic ours_shared_gru_imitation ours_shared_dagger ours_shared_anchor
       ours_shared_gru_anchor ours_shared_dagger_floor ours_shared_anchor_early
       ours_shared_imitation_floor ours_shared_imitation_beta_0_01 ours_shared_imitation_beta_0
       ours_shared_imitation_gamma_0_995 ours_shared_imitation_obstacle_0_02
       ours_shared_dagger_escape ours_shared_dagger_escape_select
       ours_shared_dagger_escape_no_formation ours_shared_dagger_escape_select_anchor
       ours_shared_dagger_escape_select_kl ours_shared_residual_select ours_shared_residual_escape_select
       ours_shared_dagger_escape_frozen_norm ours_shared_dagger_escape_select_frozen_norm
       ours_shared_imitation_frozen_norm ours_shared_dagger_escape_frozen_norm_bonus300
       ours_shared_dagger_escape_select_bonus300 ours_shared_dagger_escape_frozen_norm_rscale
       ours_shared_dagger_escape_frozen_norm_rscale_vfree ours_shared_dagger_escape_frozen_norm_64
       ours_shared_dagger_escape_frozen_norm_continue ours_shared_dagger_escape_frozen_norm_continue_1024
       ours_shared_dagger_escape_frozen_norm_gentle ours_shared_dagger_escape_frozen_norm_gentle_continue_1024
       ours_shared_dagger_escape_frozen_norm_gentle_lr ours_shared_dagger_escape_frozen_norm_lr
       ours_shared_dagger_escape_frozen_norm_gentle_lr_no_formation ours_shared_dagger_escape_frozen_norm_gentle_lr_continue_1024
       ours_shared_dagger_escape_frozen_norm_gentle_lr_cutoff ours_shared_dagger_escape_frozen_norm_gentle_lr_crash1000
       ours_shared_dagger_escape_frozen_norm_gentle_lr_sparse ours_shared_dagger_route_select ours_shared_dagger_route
       ours_shared_dagger_route_gentle ours_shared_dagger_route_no_ppo ours_shared_dagger_sensed_route_no_ppo
       ours_shared_dagger_own_route_no_ppo ours_shared_dagger_own_gru_no_ppo
       ours_shared_dagger_own_gru_rounds6_no_ppo ours_shared_dagger_own_gru128_rounds6_no_ppo ours_shared_dagger_own_gru256_rounds6_no_ppo
       ours_shared_dagger_own_gru512_rounds6_no_ppo ours_shared_dagger_own_gru256_rounds10_no_ppo
       ours_shared_dagger_own_gru_rounds6_gentle
       ours_shared_dagger_own_gru_rounds6_gentle_select ours_shared_dagger_own_gru_rounds6_gentle_select_fresh200
       ours_shared_dagger_own_gru_rounds6_gentle_select_fresh200_margin ours_shared_dagger_own_gru_gentle_select_fresh200_margin
       ours_shared_dagger_own_gru128_rounds6_gentle_select_fresh200_margin"
ARMS=${ARMS:-$ORDER}
mkdir -p "$OUT"
[[ -f "$OUT/timings.tsv" ]] || printf "arm\tseed\tseconds\tcommand\n" > "$OUT/timings.tsv"

copy_small() {  # the files a reader needs, without checkpoints or recordings
  local src=$1 dst=$2
  mkdir -p "$dst/policies" "$dst/eval/ppo" "$dst/eval/apf"
  cp "$src"/{config.yaml,run.json,state.json} "$dst/"
  if [[ -f "$src/train.jsonl" ]]; then cp "$src/train.jsonl" "$dst/"; fi   # none without PPO (steps_per_stage=0)
  cp "$src"/policies/*.pt "$dst/policies/"
  if [[ -f "$src/hard_episodes.json" ]]; then cp "$src/hard_episodes.json" "$dst/"; fi   # chain.hard_fraction's
  for c in ppo apf; do cp "$src"/eval/$c/{metrics.json,episodes.jsonl} "$dst/eval/$c/"; done
  local f stage
  for f in "$src"/stages/*/eval.json "$src"/stages/*/selection.json; do   # each stage's quick evaluation and scores
    [[ -f "$f" ]] || continue
    stage=$(basename "$(dirname "$f")")
    mkdir -p "$dst/stages/$stage" && cp "$f" "$dst/stages/$stage/"
  done
}

for arm in $ARMS; do
  [[ -n "${ARM[$arm]+x}" ]] || { echo "error: unknown arm $arm (known: $ORDER)" >&2; exit 2; }
  for seed in $SEEDS; do
    dir="$RUNS/$arm/seed$seed"
    dst="$OUT/$arm"; [[ "$seed" == 0 ]] || dst="$OUT/$arm/seed$seed"
    overrides=${ARM[$arm]}
    if [[ "$overrides" =~ chain.init_run=@([a-z0-9_]+) ]]; then   # the start's job of this seed must be done
      from="$OUT/${BASH_REMATCH[1]}"; [[ "$seed" == 0 ]] || from="$from/seed$seed"
      [[ -d "$from/policies" ]] || { echo "error: $arm seed $seed starts from $from, which has no policies/:" \
                                          "run ${BASH_REMATCH[1]} seed $seed first" >&2; exit 2; }
      overrides=${overrides/@${BASH_REMATCH[1]}/$from}
    fi
    # shellcheck disable=SC2206
    args=($overrides seed="$seed" eval.seed="$EVAL_SEED" eval.episodes="$EPISODES" "${EXTRA[@]}")
    [[ -n "${SMOKE:-}" && "${ARM[$arm]}" == *imitation* ]] && args+=(chain.imitation_steps=640)
    [[ -n "${SMOKE:-}" && "${ARM[$arm]}" == *select_every* ]] && args+=(chain.stage_eval_episodes=4)  # selection scores
    [[ -n "${SMOKE:-}" && "${ARM[$arm]}" == *steps_per_stage=0* ]] && args+=(chain.steps_per_stage=0)  # no PPO
    if [[ -f "$dir/eval/ppo/metrics.json" ]]; then
      echo "== $arm seed $seed: done, kept"
    else
      resume=(); [[ -f "$dir/state.json" ]] && resume=(resume=true)
      echo "== $arm seed $seed: $PY runners/run.py ${args[*]} ${resume[*]}"
      start=$(date +%s)
      $PY runners/run.py "${args[@]}" "${resume[@]}" hydra.run.dir="$dir"
      printf "%s\t%s\t%s\t%s\n" "$arm" "$seed" "$(( $(date +%s) - start ))" "runners/run.py ${args[*]}" >> "$OUT/timings.tsv"
    fi
    copy_small "$dir" "$dst"
  done
done

# the planners, references beside the APF: apf=geodesic knows the forest, apf=sensed the trees sensed so far, apf=own
# the trees each UAV has sensed itself; their metrics and episodes only (no config.yaml, so the report does not take
# them for arms)
reference() {  # name, apf config
  local ref="$RUNS/reference/$1" start
  # a reference already under $OUT (committed) for these episodes is kept: it would give the same figures
  if [[ ! -f "$ref/metrics.json" && -f "$OUT/reference/$1/metrics.json" ]] && $PY -c "import json, sys
m = json.load(open(sys.argv[1])); sys.exit((m['seed'], m['episodes']) != (int(sys.argv[2]), int(sys.argv[3])))" \
      "$OUT/reference/$1/metrics.json" "$EVAL_SEED" "$EPISODES"; then
    return
  fi
  if [[ ! -f "$ref/metrics.json" ]]; then
    start=$(date +%s)
    $PY runners/evaluate.py controller=apf apf="$2" eval.seed="$EVAL_SEED" eval.episodes="$EPISODES" \
      eval.rollouts=false eval.progress=false ${ARGS:-} overwrite=true hydra.run.dir="$ref"
    printf "%s\t%s\t%s\t%s\n" "reference/$1" - "$(( $(date +%s) - start ))" \
      "runners/evaluate.py controller=apf apf=$2" >> "$OUT/timings.tsv"
  fi
  mkdir -p "$OUT/reference/$1" && cp "$ref"/{metrics.json,episodes.jsonl} "$OUT/reference/$1/"
}
if [[ " $ARMS " == *" ours_shared_dagger_route"* || -n "${REFERENCE:-}" ]]; then reference planner geodesic; fi
if [[ " $ARMS " == *"_sensed_"* || -n "${REFERENCE:-}" ]]; then reference planner_sensed sensed; fi
if [[ " $ARMS " == *"_own_"* || -n "${REFERENCE:-}" ]]; then reference planner_own own; fi

[[ "${REPORT:-1}" == 0 ]] && exit 0    # REPORT=0: leave the report to the last of several side-by-side calls
echo "== report"
$PY -m analysis.report "$OUT" --out "$OUT/report" --no-stills
