#!/usr/bin/env bash
# Fly committed arms' final policies again on episodes no choice was made on (eval split, seed 3), beside the
# APF, then the report of those evaluations. Every arm of results/ was chosen after seeing earlier arms' figures on
# eval seed 2, so seed 2 has steered the search; seed 3 had not been flown by any arm before this script.
#
#   bash results/confirm.sh                          # the default arms (below), their committed seeds
#   ARMS="chain_best" SEEDS="0" bash results/confirm.sh
#   EVAL_SEED=4 bash results/confirm.sh              # another fresh seed, into results/confirm/eval_seed4/
#
# Each job is a copy of the arm's small files (config.yaml, run.json, state.json) with eval/ppo and eval/apf from
# the new episodes (metrics.json, episodes.jsonl, and the evaluation's config.yaml: the task as flown), so
# `python -m analysis.report` reads the folder as it reads results/. Resumable: a finished evaluation is kept.
# Evaluations without recordings (eval.rollouts=false); run dirs under outputs/confirm/.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
EVAL_SEED=${EVAL_SEED:-3}
EPISODES=${EPISODES:-1000}
SRC=${SRC:-results}
OUT=${OUT:-results/confirm/eval_seed$EVAL_SEED}
RUNS=${RUNS:-outputs/confirm/eval_seed$EVAL_SEED}
# the arms above 80% on eval seed 2 on the paper's 33-dim observation, and the PPO arms from their starts
ARMS=${ARMS:-"ours_shared_dagger_own_gru_rounds6_no_ppo ours_shared_dagger_own_gru_rounds6_gentle
  ours_shared_dagger_own_gru_rounds6_gentle_select ours_shared_dagger_own_gru_rounds6_gentle_select_fresh200
  ours_shared_dagger_own_gru_rounds6_gentle_select_fresh200_margin ours_shared_dagger_own_gru_no_ppo
  ours_shared_dagger_own_gru_gentle_select_fresh200_margin ours_shared_dagger_escape_select ours_residual
  ours_shared_dagger_own_gru128_rounds6_no_ppo ours_shared_dagger_own_gru128_rounds6_gentle_select_fresh200_margin
  ours_shared_dagger_own_gru256_rounds6_no_ppo"}
SEEDS=${SEEDS:-0 1 2}
# shellcheck disable=SC2086
first=$(set -- $ARMS; echo "$1")
REFERENCE=${REFERENCE:-$first}      # the report's comparisons are against this arm (default: the first, a start)

done_for() {  # metrics.json holds these episodes
  [[ -f "$1" ]] && $PY -c "import json, sys
m = json.load(open(sys.argv[1])); sys.exit((m['seed'], m['episodes']) != (int(sys.argv[2]), int(sys.argv[3])))" \
    "$1" "$EVAL_SEED" "$EPISODES"
}

evaluate() {  # run dir, controller, more overrides...
  local dir=$1 controller=$2; shift 2
  if ! done_for "$dir/metrics.json"; then
    echo "== $dir: runners/evaluate.py controller=$controller $*"
    $PY runners/evaluate.py controller="$controller" "$@" eval.seed="$EVAL_SEED" eval.episodes="$EPISODES" \
      eval.rollouts=false eval.progress=false ${ARGS:-} overwrite=true hydra.run.dir="$dir" > /dev/null
  fi
}

task_key() {  # the env and apf groups of a run: jobs with the same key fly the same APF episodes
  $PY -c "import hashlib, json, sys, yaml
c = yaml.safe_load(open(sys.argv[1]))
print(hashlib.sha1(json.dumps([c['env'], c['apf']], sort_keys=True).encode()).hexdigest()[:12])" "$1/config.yaml"
}

jobs=0
for arm in $ARMS; do
  [[ -d "$SRC/$arm" ]] || { echo "error: unknown arm $arm (no $SRC/$arm)" >&2; exit 2; }
  for seed in $SEEDS; do
    src="$SRC/$arm"; [[ "$seed" == 0 ]] || src="$SRC/$arm/seed$seed"
    [[ -f "$src/run.json" ]] || continue          # this seed was not run
    dst="$OUT/$arm"; [[ "$seed" == 0 ]] || dst="$OUT/$arm/seed$seed"
    evaluate "$RUNS/$arm/seed$seed" ppo run="$src"
    apf="$RUNS/apf_$(task_key "$src")"           # the APF on this run's task, once per task
    evaluate "$apf" apf run="$src"
    mkdir -p "$dst/eval/ppo" "$dst/eval/apf"
    cp "$src"/{config.yaml,run.json,state.json} "$dst/"
    cp "$RUNS/$arm/seed$seed"/{metrics.json,episodes.jsonl,config.yaml} "$dst/eval/ppo/"   # config: the task flown
    cp "$apf"/{metrics.json,episodes.jsonl,config.yaml} "$dst/eval/apf/"
    jobs=$((jobs + 1))
  done
done
[[ $jobs -gt 0 ]] || { echo "error: no committed seed of $ARMS among seeds $SEEDS" >&2; exit 2; }
[[ "${REPORT:-1}" == 0 ]] && exit 0
echo "== report"
$PY -m analysis.report "$OUT" --out "$OUT/report" --no-stills --reference "$REFERENCE" --against "$SRC"
