#!/usr/bin/env bash
# The APF with its gains tuned at each value of one task key, beside results/vary.sh's evaluations of that key: at
# each value, benchmarks/tune_apf.sh's sweep on the training split (seed 0, as the default gains were tuned at 40
# trees and the 3x3 wall), then the best gains flown on the evaluation episodes, into
# <vary.sh's OUT>/<PREFIX><value>/apf_retuned/ (an evaluation dir: metrics.json, episodes.jsonl, config.yaml and
# best.txt, the gains), which python -m analysis.curve draws as the series "APF (apf_retuned)".
#
#   KEY=env.pattern VALUES="grid3x3_xy v line" bash results/retune_apf.sh     # then: bash results/vary.sh (its curve)
#
# The candidates: the sweep's 38 configs and the default gains (conf/apf/tuned.yaml), all on the same 300 training
# episodes (eval=tune); the best of them flies. Resumable: a finished sweep (sweep.done) is not run again, and an
# evaluation of the same best gains (best.txt beside it) is kept.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
WANT="to tune the APF at"
# shellcheck source=results/task_values.sh
source results/task_values.sh
EPISODES=${EPISODES:-1000}
for value in $VALUES; do
  tune="$RUNS/$PREFIX$value/tune_apf" dir="$RUNS/$PREFIX$value/apf_retuned" dst="$OUT/$PREFIX$value/apf_retuned"
  mkdir -p "$tune"
  if [[ ! -f "$tune/sweep.done" ]]; then
    echo "== $KEY=$value: the APF gain sweep (benchmarks/tune_apf.sh, training split) into $tune"
    ARGS="$KEY=$value ${ARGS:-}" OUT="$tune" PY="$PY" bash benchmarks/tune_apf.sh > "$tune/sweep.log"
    touch "$tune/sweep.done"
  fi
  if [[ ! -f "$tune/default/0/metrics.json" ]]; then   # the gains tuned on the default task are a candidate too
    echo "== $KEY=$value: the default gains on the same training episodes"
    # shellcheck disable=SC2086
    $PY runners/evaluate.py controller=apf eval=tune "$KEY=$value" ${ARGS:-} overwrite=true \
      hydra.run.dir="$tune/default/0" > /dev/null
  fi
  PY="$PY" bash benchmarks/tune_apf.sh best "$tune"/stage1 "$tune"/stage2 "$tune"/stage3 "$tune"/default \
    > "$tune/best.txt"
  best=$(cat "$tune/best.txt")
  if [[ -f "$dst/metrics.json" ]] && cmp -s "$tune/best.txt" "$dst/best.txt"; then continue; fi
  echo "== $KEY=$value: the APF with $best on eval seed $EVAL_SEED"
  # shellcheck disable=SC2086
  $PY runners/evaluate.py controller=apf $best "$KEY=$value" eval.seed="$EVAL_SEED" eval.episodes="$EPISODES" \
    eval.rollouts=false eval.progress=false ${ARGS:-} overwrite=true hydra.run.dir="$dir" > /dev/null
  mkdir -p "$dst"
  cp "$dir"/{metrics.json,episodes.jsonl,config.yaml} "$tune/best.txt" "$dst/"
done
