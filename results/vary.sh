#!/usr/bin/env bash
# Fly committed arms' final policies, and the APF beside them, at several values of one task key (an env.* key the
# policies were not trained at: the number of trees, the formation pattern, ...) on eval split episodes no choice
# was made on (seed 3 by default), then the curve of success against the key (python -m analysis.curve).
#
#   KEY=env.pattern VALUES="grid3x3_yz grid3x3_xy v line" bash results/vary.sh    # into results/pattern/eval_seed3/
#   KEY=env.num_trees VALUES="20 60" PREFIX=trees ARMS="ours_shared_dagger_own_gru256_rounds6_no_ppo" SEEDS=0 \
#     bash results/vary.sh
#   ARGS="sim.threads=1" KEY=... VALUES=... bash results/vary.sh &    # beside a training job on 2 cores
#
# Each value is one results/confirm.sh run with KEY=value (copies of the arms' small files, into
# OUT/<PREFIX><value>/; OUT defaults to results/<key less env.>/eval_seed<S>, PREFIX to the key less env. and "_");
# resumable like it. The curve: OUT/report/. results/density.sh is this script for env.num_trees.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
KEY=${KEY:-}
VALUES=${VALUES:-}
[[ "$KEY" =~ ^env\.[a-z_]+$ ]] || { echo "error: KEY: '$KEY' is not an env.* key (e.g. KEY=env.pattern)" >&2; exit 2; }
[[ -n "$VALUES" ]] || { echo "error: VALUES: give the values of $KEY to fly (e.g. VALUES=\"v line\")" >&2; exit 2; }
EVAL_SEED=${EVAL_SEED:-3}
PREFIX=${PREFIX:-${KEY#env.}_}      # the folder of a value: <PREFIX><value> (pattern_v, trees20)
ARMS=${ARMS:-"ours_shared_dagger_own_gru256_rounds6_no_ppo ours_shared_dagger_own_gru128_rounds6_no_ppo
  ours_shared_dagger_own_gru_rounds6_no_ppo"}
OUT=${OUT:-results/${KEY#env.}/eval_seed$EVAL_SEED}
RUNS=${RUNS:-outputs/${KEY#env.}/eval_seed$EVAL_SEED}
for value in $VALUES; do
  [[ "$value" =~ ^[A-Za-z0-9_.+-]+$ ]] || { echo "error: VALUES: '$value' cannot name a folder" >&2; exit 2; }
done
for value in $VALUES; do
  echo "== $KEY=$value"
  OUT="$OUT/$PREFIX$value" RUNS="$RUNS/$PREFIX$value" ARMS="$ARMS" EVAL_SEED="$EVAL_SEED" REPORT=0 \
    ARGS="$KEY=$value ${ARGS:-}" bash results/confirm.sh
done
[[ "${REPORT:-1}" == 0 ]] && exit 0
echo "== report"
$PY -m analysis.curve "$OUT" --key "$KEY" --out "$OUT/report"
