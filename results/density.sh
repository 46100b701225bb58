#!/usr/bin/env bash
# Fly committed arms' final policies, and the APF beside them, in forests sparser and denser than the 40 trees they
# were trained in (eval split, seed 3 by default: episodes no choice was made on), then the curve of success
# against the number of trees (python -m analysis.curve): results/vary.sh for env.num_trees.
#
#   bash results/density.sh                          # the default arms (results/vary.sh's) and trees, committed seeds
#   TREES="20 60" ARMS="ours_shared_dagger_own_gru256_rounds6_no_ppo" SEEDS="0" bash results/density.sh
#   ARGS="sim.threads=1" bash results/density.sh &    # beside a training job on 2 cores
#
# Into results/density/eval_seed<S>/trees<N>/ (the same copies of the arms' small files as results/confirm.sh's);
# resumable like it. The curve: results/density/eval_seed<S>/report/.
set -euo pipefail
cd "$(dirname "$0")/.."
EVAL_SEED=${EVAL_SEED:-3}
TREES=${TREES:-20 30 35 40 45 50 60}
for n in $TREES; do
  [[ "$n" =~ ^[0-9]+$ ]] || { echo "error: TREES: $n is not a number of trees" >&2; exit 2; }
done
KEY=env.num_trees VALUES="$TREES" PREFIX=trees EVAL_SEED="$EVAL_SEED" OUT="${OUT:-results/density/eval_seed$EVAL_SEED}" \
  RUNS="${RUNS:-outputs/density/eval_seed$EVAL_SEED}" exec bash results/vary.sh
