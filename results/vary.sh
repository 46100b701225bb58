#!/usr/bin/env bash
# Fly committed arms' final policies, and the APF beside them, at several values of one task key (an env.* key the
# policies were not trained at: the number of trees, the formation pattern, ...; or eval.shield) on eval split
# episodes no choice was made on (seed 3 by default), then the curve of success against the key (python -m
# analysis.curve; with BASELINE=value also each series against itself at that value).
#
#   KEY=env.pattern VALUES="grid3x3_yz grid3x3_xy v line" bash results/vary.sh    # into results/pattern/eval_seed3/
#   KEY=env.num_trees VALUES="20 60" PREFIX=trees ARMS="ours_shared_dagger_own_gru256_rounds6_no_ppo" SEEDS=0 \
#     bash results/vary.sh
#   ARGS="sim.threads=1" KEY=... VALUES=... bash results/vary.sh &    # beside a training job on 2 cores
#   KEY=eval.shield VALUES="none filter filter_apf" BASELINE=none OUT=results/shield/eval_seed3 PREFIX=shield_ \
#     RUNS=outputs/shield/eval_seed3 bash results/vary.sh      # the safety filter; each series against itself unfiltered
#
# Each value is one results/confirm.sh run with KEY=value (copies of the arms' small files, into
# OUT/<PREFIX><value>/; OUT defaults to results/<key less env.>/eval_seed<S>, PREFIX to the key less env. and "_");
# resumable like it. The curve: OUT/report/. results/density.sh is this script for env.num_trees.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
WANT="to fly (e.g. VALUES=\"v line\")"
KEY_SHIELD=1
# shellcheck source=results/task_values.sh
source results/task_values.sh
ARMS=${ARMS:-"ours_shared_dagger_own_gru256_rounds6_no_ppo ours_shared_dagger_own_gru128_rounds6_no_ppo
  ours_shared_dagger_own_gru_rounds6_no_ppo"}
for value in $VALUES; do
  echo "== $KEY=$value"
  OUT="$OUT/$PREFIX$value" RUNS="$RUNS/$PREFIX$value" ARMS="$ARMS" EVAL_SEED="$EVAL_SEED" REPORT=0 \
    ARGS="$KEY=$value ${ARGS:-}" bash results/confirm.sh
done
[[ "${REPORT:-1}" == 0 ]] && exit 0
echo "== report"
$PY -m analysis.curve "$OUT" --key "$KEY" --out "$OUT/report" ${BASELINE:+--baseline "$BASELINE"}
