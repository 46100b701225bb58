#!/usr/bin/env bash
# Fly the training seeds of a committed arm together, as one policy: every UAV flies the mean of the seeds' mean
# actions, each seed's GRU keeping its own memory (runners/evaluate.py controller=ppo run=SEED0 ensemble=[SEED1,..]),
# on eval split episodes the seeds were evaluated on, and compare it on those episodes with the APF and each seed
# alone (python -m analysis.paired). Nothing is tuned: the ensemble is the seeds as trained.
#
#   bash results/ensemble.sh                       # the default arms, seeds 0 1 2, eval seeds 2 and 3
#   ARMS=ours_shared_dagger_own_gru256_rounds6_no_ppo EVAL_SEEDS=3 bash results/ensemble.sh
#   ARGS="sim.threads=1" bash results/ensemble.sh &   # beside a training job on 2 cores
#
# Into OUT/eval_seed<S>/<arm>/ (OUT defaults to results/ensemble): the ensemble's metrics.json, episodes.jsonl and
# config.yaml, and paired.md (the table). The seeds' and the APF's evaluations of eval seed TRAIN_EVAL_SEED (2) are
# the arm's own (SRC/<arm>[/seed<K>]/eval/); of any other seed, results/confirm.sh's (SRC/confirm/eval_seed<S>/).
# Resumable: a finished evaluation is kept. Run dirs under RUNS (outputs/ensemble/).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
ARMS=${ARMS:-"ours_shared_dagger_own_gru256_rounds6_no_ppo ours_shared_dagger_own_gru128_rounds6_no_ppo
  ours_shared_dagger_own_gru_rounds6_no_ppo"}
SEEDS=${SEEDS:-0 1 2}
EVAL_SEEDS=${EVAL_SEEDS:-2 3}
TRAIN_EVAL_SEED=${TRAIN_EVAL_SEED:-2}   # the eval seed of every training job's own final evaluation (reproduce.sh)
EPISODES=${EPISODES:-1000}
SRC=${SRC:-results}
OUT=${OUT:-results/ensemble}
RUNS=${RUNS:-outputs/ensemble}
read -r -a seeds <<< "$SEEDS"
(( ${#seeds[@]} >= 2 )) || { echo "error: SEEDS: an ensemble needs two training seeds or more, got '$SEEDS'" >&2; exit 2; }
for S in $EVAL_SEEDS; do
  [[ "$S" =~ ^[0-9]+$ ]] || { echo "error: EVAL_SEEDS: '$S' is not a seed" >&2; exit 2; }
done

job() {  # a training seed's folder of an arm below $1 (SRC or the confirmation dir)
  if [[ "$3" == 0 ]]; then echo "$1/$2"; else echo "$1/$2/seed$3"; fi
}

for S in $EVAL_SEEDS; do
  for arm in $ARMS; do
    if [[ "$S" == "$TRAIN_EVAL_SEED" ]]; then evals=$SRC; else evals=$SRC/confirm/eval_seed$S; fi
    runs=() refs=() names=()
    for seed in "${seeds[@]}"; do
      d=$(job "$SRC" "$arm" "$seed") e=$(job "$evals" "$arm" "$seed")/eval
      [[ -f "$d/state.json" ]] || { echo "error: $d: no training run of $arm seed $seed (ARMS, SEEDS)" >&2; exit 2; }
      [[ -f "$e/ppo/episodes.jsonl" ]] || {
        echo "error: $e: no evaluation of eval seed $S (EVAL_SEED=$S ARMS=$arm bash results/confirm.sh first)" >&2
        exit 2; }
      runs+=("$d") refs+=("$e/ppo") names+=("seed $seed")
    done
    run=$RUNS/eval_seed$S/$arm dst=$OUT/eval_seed$S/$arm
    echo "== $arm, seeds ${seeds[*]}, eval seed $S"
    if [[ ! -f "$run/metrics.json" ]]; then
      members=$(IFS=,; echo "${runs[*]:1}")
      # shellcheck disable=SC2086
      $PY runners/evaluate.py controller=ppo "run=${runs[0]}" "ensemble=[$members]" "eval.seed=$S" \
        "eval.episodes=$EPISODES" eval.rollouts=false ${ARGS:-} "hydra.run.dir=$run"
    fi
    mkdir -p "$dst"
    cp "$run"/{metrics.json,episodes.jsonl,config.yaml} "$dst/"
    $PY -m analysis.paired "$(job "$evals" "$arm" "${seeds[0]}")/eval/apf" "${refs[@]}" "$dst" \
      --names APF "${names[@]}" ensemble --out "$dst/paired.md"
  done
done
