"""How many episodes the APF's outcome flips under small changes of its gains, paired on the same episodes.

    python benchmarks/apf_sensitivity.py                                  # eval seed 2, 1000 episodes
    python benchmarks/apf_sensitivity.py --changes k_slot=0.999 k_slot=1.001 --episodes 200 --eval-seed 0

Each change multiplies one gain of the tuned APF (``conf/apf/tuned.yaml``) by a factor; every variant flies all nine
UAVs on the same evaluation episodes as the tuned APF. Prints, per variant, its success and the episodes it completes
where the tuned APF fails (rescued) and the other way round (broken). A learned controller that differs from the APF
by a small correction flips episodes too: this is the yardstick for how many flips mean nothing. Takes about 15 s
per variant at 1000 episodes on 2 threads.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation.chain import make_frozen_pilots  # noqa: E402
from formation.config import ConfigError  # noqa: E402
from formation.evaluate import run_episodes  # noqa: E402
from formation.metrics import wilson  # noqa: E402
from runners import common  # noqa: E402

CHANGES = ("k_slot=0.999", "k_slot=1.001", "k_slot=0.99", "k_slot=1.01", "k_slot=0.95", "k_slot=1.05",
           "k_target=1.01", "k_tree=1.01")


def _parse(change: str) -> tuple[str, float]:
    name, _, factor = change.partition("=")
    try:
        return name, float(factor)
    except ValueError:
        raise SystemExit(f"error: a change is GAIN=FACTOR (e.g. k_slot=1.01), got {change!r}") from None


def successes(overrides: list[str]) -> tuple[dict[int, bool], float]:
    """Success per episode of the APF under ``overrides`` (Hydra), and the seconds it took."""
    try:
        cfg = common.check_config(common.compose("evaluate", ["controller=apf", *overrides]))
    except ConfigError as err:
        raise SystemExit(f"error: {err}") from None
    start = time.perf_counter()
    rows = run_episodes(cfg, make_frozen_pilots(cfg, {}))
    return {r["episode"]: bool(r["success"]) for r in rows}, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--changes", nargs="+", default=list(CHANGES), help="GAIN=FACTOR, one variant each")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--eval-seed", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    common.register_configs()
    changes = [_parse(c) for c in args.changes]
    base = [f"eval.episodes={args.episodes}", f"eval.seed={args.eval_seed}", "eval.progress=false"]
    tuned_cfg = common.check_config(common.compose("evaluate", ["controller=apf", *base]))
    tuned, seconds = successes(base)
    wins = sum(tuned.values())
    lo, hi = wilson(wins, len(tuned))
    print(f"# APF sensitivity: eval split seed {args.eval_seed}, {len(tuned)} episodes, {args.threads} threads")
    print("| APF change | gain | success | 95% Wilson | rescued | broken | seconds |")
    print("|---|---:|---:|---|---:|---:|---:|")
    print(f"| none (tuned) | - | {wins / len(tuned):.1%} | [{lo:.1%}, {hi:.1%}] | - | - | {seconds:.0f} |", flush=True)
    for name, factor in changes:
        if not hasattr(tuned_cfg.apf, name) or isinstance(getattr(tuned_cfg.apf, name), bool):
            raise SystemExit(f"error: apf.{name} is not a gain of the APF config")
        gain = f"{getattr(tuned_cfg.apf, name) * factor:.6g}"  # as typed on a command line: 1.2 x 0.999 is 1.1988
        other, seconds = successes([*base, f"apf.{name}={gain}"])
        rescued = sum(other[k] and not tuned[k] for k in tuned)
        broken = sum(tuned[k] and not other[k] for k in tuned)
        won = sum(other.values())
        lo, hi = wilson(won, len(other))
        print(f"| `{name}` x {factor:g} | {gain} | {won / len(other):.1%} | [{lo:.1%}, {hi:.1%}] | {rescued} "
              f"| {broken} | {seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
