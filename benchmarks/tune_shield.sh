#!/usr/bin/env bash
# The safety filter's settings (eval.shield) chosen on the TRAINING split only (eval=tune: split=train, 300
# episodes), with a committed policy flying (default: the 256-unit GRU, results/ours_shared_dagger_own_gru256_...).
# Stage 1 (9 configs): eval.shield=filter, margin x gamma, training seed 0's policy, tuning seed 0 (and the policy
# unfiltered, eval.shield=none, on the same episodes).
# Stage 2 (3 configs each): eval.shield=filter_apf, the fallback's steps at stage 1's best, on training seeds 0 and 1's
# policies with tuning seeds 0 and 1 (seed 1: other episodes, with the policy unfiltered and filtered alone on them).
# eval.shield_cut stays 0.5 (not swept).
# `edges` (stage 3, after them): beyond the edges where stages 1 and 2 found their best (margin 0.003 m, fallback
# 150 steps), and the cut: filter_apf, margin 0.001 / 0.003 m x fallback 150 / 300 / 600 x cut 0.3 / 0.5, on 1000
# training-split episodes (EPISODES) per config, training seed 0 with tuning seed 0 and training seed 1 with tuning
# seed 1, each beside the unfiltered policy on the same episodes (26 jobs; JOBS=2 runs two at a time through Hydra's
# joblib launcher, each on one thread).
# Each job writes OUT/<stage>/<job>/metrics.json (OUT=multirun/tune_shield); the summary ranks them by success.
#   bash benchmarks/tune_shield.sh                  # both stages (18 jobs, about 20 minutes on one thread)
#   bash benchmarks/tune_shield.sh edges            # stage 3 (26 jobs of 1000 episodes)
#   bash benchmarks/tune_shield.sh summary DIR...   # rank finished sweeps
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-multirun/tune_shield}
ARM=${ARM:-results/ours_shared_dagger_own_gru256_rounds6_no_ppo}
# shellcheck disable=SC2206
EXTRA=(${ARGS:-})    # more overrides for every job (sim.threads=1)

summary() {
  $PY - "$@" <<'PY'
import json, pathlib, sys
import yaml
KEYS = ["shield", "shield_margin", "shield_gamma", "shield_fallback", "shield_cut", "seed"]
for d in sys.argv[1:]:
    rows = []
    for m in sorted(pathlib.Path(d).glob("*/metrics.json")):
        metrics = json.loads(m.read_text())
        cfg = yaml.safe_load((m.parent / "config.yaml").read_text())
        rows.append((metrics["success_rate"], metrics["success_ci95"], metrics["timeout_rate"],
                     metrics["collision_rate"]["tree"], cfg["run"], " ".join(f"{k}={cfg['eval'][k]}" for k in KEYS)))
    print(f"== {d}")
    for s, ci, to, tree, run, keys in sorted(rows, key=lambda r: -r[0]):
        print(f"{100 * s:5.1f}% [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]  time-outs {100 * to:4.1f}%  tree {100 * tree:4.1f}%"
              f"  {keys}  {run}")
PY
}

if [[ "${1:-}" == summary ]]; then
  shift
  summary "$@"
  exit 0
fi
[[ -f "$ARM/state.json" ]] || { echo "error: ARM: $ARM holds no training run" >&2; exit 2; }
sweep() {  # stage name, then overrides
  local stage=$1; shift
  $PY runners/evaluate.py -m controller=ppo eval=tune eval.rollouts=false "$@" "${EXTRA[@]}" \
    hydra.sweep.dir="$OUT/$stage" > "$OUT/$stage.log" 2>&1
}
mkdir -p "$OUT"
if [[ "${1:-}" == edges ]]; then
  EPISODES=${EPISODES:-1000}
  JOBS=${JOBS:-1}
  [[ "$EPISODES" =~ ^[1-9][0-9]*$ && "$JOBS" =~ ^[1-9][0-9]*$ ]] \
    || { echo "error: EPISODES and JOBS must be positive integers" >&2; exit 2; }
  launch=(eval.episodes="$EPISODES" eval.batch_size="$EPISODES" sim.threads=1)
  [[ "$JOBS" == 1 ]] || launch+=(hydra/launcher=joblib hydra.launcher.n_jobs="$JOBS")
  grid=(eval.shield=filter_apf eval.shield_margin=0.001,0.003 eval.shield_gamma=1.0 eval.shield_fallback=150,300,600
        eval.shield_cut=0.3,0.5)
  sweep edges_seed0 "run=$ARM" eval.seed=0 "${launch[@]}" eval.shield=none
  sweep edges_seed0_grid "run=$ARM" eval.seed=0 "${launch[@]}" "${grid[@]}"
  sweep edges_seed1 "run=$ARM/seed1" eval.seed=1 "${launch[@]}" eval.shield=none
  sweep edges_seed1_grid "run=$ARM/seed1" eval.seed=1 "${launch[@]}" "${grid[@]}"
  summary "$OUT"/edges_seed0 "$OUT"/edges_seed0_grid "$OUT"/edges_seed1 "$OUT"/edges_seed1_grid
  exit 0
fi
sweep seed0 "run=$ARM" eval.seed=0 eval.shield=none
sweep filter "run=$ARM" eval.seed=0 eval.shield=filter eval.shield_margin=0.003,0.01,0.03 eval.shield_gamma=0.2,0.5,1.0
sweep filter_apf_seed0 "run=$ARM" eval.seed=0 eval.shield=filter_apf eval.shield_margin=0.003 eval.shield_gamma=1.0 \
  eval.shield_fallback=20,60,150
sweep seed1 "run=$ARM/seed1" eval.seed=1 eval.shield=none,filter eval.shield_margin=0.003 eval.shield_gamma=1.0
sweep filter_apf_seed1 "run=$ARM/seed1" eval.seed=1 eval.shield=filter_apf eval.shield_margin=0.003 \
  eval.shield_gamma=1.0 eval.shield_fallback=20,60,150
summary "$OUT"/seed0 "$OUT"/filter "$OUT"/filter_apf_seed0 "$OUT"/seed1 "$OUT"/filter_apf_seed1
