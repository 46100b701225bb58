#!/usr/bin/env bash
# APF gain sweep on the TRAINING split only (eval=tune: split=train, 300 episodes, seed 0), SPEC 9.
# Stage 1 (18 configs): repulsion reach and the escape's followed boundary.
# Stage 2 (12 configs): attraction gains and the near-goal taper, at stage 1's best.
# Stage 3 (8 configs): stage 1's best sat on the edge of its grid (smallest influence and gap), so extend
# the grid below it, with the slot gain (stage 2's best sat on its edge too), at stage 2's best.
# Each job writes OUT/<stage>/<job>/metrics.json (OUT=multirun/tune_apf); the summaries rank them by success.
#   bash benchmarks/tune_apf.sh                  # all stages (38 configs)
#   bash benchmarks/tune_apf.sh summary DIR...   # rank finished sweeps
#   bash benchmarks/tune_apf.sh best DIR...      # the best config of finished sweeps, as overrides (apf.k_slot=...)
#   ARGS="env.pattern=v" OUT=multirun/tune_apf_v bash benchmarks/tune_apf.sh   # the same sweep on another task
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-multirun/tune_apf}
# shellcheck disable=SC2206
EXTRA=(${ARGS:-})    # more overrides for every job (another task: env.pattern=v, env.num_trees=60)

summary() {
  $PY - "$@" <<'PY'
import json, pathlib, sys
import yaml
KEYS = ["k_slot", "k_target", "k_tree", "tree_influence", "escape_gap", "escape_softness", "goal_taper"]
as_overrides = sys.argv[1] == "--overrides"
rows = []
for d in sys.argv[1 + as_overrides:]:
    for m in sorted(pathlib.Path(d).glob("*/metrics.json")):
        metrics = json.loads(m.read_text())
        cfg = yaml.safe_load((m.parent / "config.yaml").read_text())["apf"]
        rows.append((metrics["success_rate"], metrics["success_ci95"], " ".join(f"{k}={cfg[k]}" for k in KEYS)))
if not rows:
    sys.exit(f"error: no finished sweep job (*/metrics.json) in {' '.join(sys.argv[1 + as_overrides:])}")
rows.sort(key=lambda r: -r[0])
if as_overrides:
    print(" ".join(f"apf.{kv}" for kv in rows[0][2].split()))
    sys.exit(0)
for rate, ci, cfg in rows:
    print(f"{100 * rate:5.1f}% [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]  {cfg}")
PY
}

if [[ "${1:-}" == "summary" ]]; then
  shift
  summary "$@"
  exit 0
fi
if [[ "${1:-}" == "best" ]]; then
  shift
  summary --overrides "$@"
  exit 0
fi

stage() {  # one Hydra multirun into $1 with the remaining overrides
  local dir=$1; shift
  rm -rf "$dir"
  $PY runners/evaluate.py -m eval=tune "hydra.sweep.dir=$dir" "${EXTRA[@]}" "$@" >/dev/null
}
best() {  # value of key $2 in the best config of sweep dir $1
  summary "$1" | sed -n 1p | tr ' ' '\n' | sed -n "s/^$2=//p"
}

S1=$OUT/stage1
stage "$S1" apf.tree_influence=0.2,0.3,0.45 apf.escape_gap=0.1,0.15,0.25 apf.escape_softness=0.02,0.1
echo "stage 1 (best 5):"; summary "$S1" | sed -n 1,5p

S2=$OUT/stage2
stage "$S2" apf.tree_influence="$(best "$S1" tree_influence)" apf.escape_gap="$(best "$S1" escape_gap)" \
  apf.escape_softness="$(best "$S1" escape_softness)" apf.k_slot=0.4,0.8,1.2 apf.k_target=0.15,0.3 apf.goal_taper=0,0.5
echo "stages 1-2 (best 5):"; summary "$S1" "$S2" | sed -n 1,5p

S3=$OUT/stage3
stage "$S3" apf.k_target="$(best "$S2" k_target)" apf.goal_taper="$(best "$S2" goal_taper)" \
  apf.escape_softness="$(best "$S1" escape_softness)" apf.tree_influence=0.1,0.2 apf.escape_gap=0.05,0.1 \
  apf.k_slot=1.2,1.6
echo "all stages (best 5):"; summary "$S1" "$S2" "$S3" | sed -n 1,5p
