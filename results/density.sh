#!/usr/bin/env bash
# Fly committed arms' final policies, and the APF beside them, in forests sparser and denser than the 40 trees they
# were trained in (eval split, seed 3 by default: episodes no choice was made on), then the curve of success
# against the number of trees (python -m analysis.curve).
#
#   bash results/density.sh                          # the default arms and trees (below), their committed seeds
#   TREES="20 60" ARMS="ours_shared_dagger_own_gru256_rounds6_no_ppo" SEEDS="0" bash results/density.sh
#   ARGS="sim.threads=1" bash results/density.sh &    # beside a training job on 2 cores
#
# Each number of trees is one results/confirm.sh run with env.num_trees=N (the same copies of the arms' small files,
# into results/density/eval_seed<S>/trees<N>/); resumable like it. The report: results/density/eval_seed<S>/report/.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
EVAL_SEED=${EVAL_SEED:-3}
TREES=${TREES:-20 30 40 50 60}
ARMS=${ARMS:-"ours_shared_dagger_own_gru256_rounds6_no_ppo ours_shared_dagger_own_gru128_rounds6_no_ppo"}
OUT=${OUT:-results/density/eval_seed$EVAL_SEED}
RUNS=${RUNS:-outputs/density/eval_seed$EVAL_SEED}
for n in $TREES; do
  [[ "$n" =~ ^[0-9]+$ ]] || { echo "error: TREES: $n is not a number of trees" >&2; exit 2; }
  echo "== $n trees"
  OUT="$OUT/trees$n" RUNS="$RUNS/trees$n" ARMS="$ARMS" EVAL_SEED="$EVAL_SEED" REPORT=0 \
    ARGS="env.num_trees=$n ${ARGS:-}" bash results/confirm.sh
done
[[ "${REPORT:-1}" == 0 ]] && exit 0
echo "== report"
$PY -m analysis.curve "$OUT" --key env.num_trees --out "$OUT/report"
