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

import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from analysis.stats import trade  # noqa: E402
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


def episodes(overrides: list[str]) -> tuple[pd.DataFrame, float]:
    """The APF's episodes under ``overrides`` (Hydra), as ``analysis.stats`` pairs them, and the seconds they took."""
    try:
        cfg = common.check_config(common.compose("evaluate", ["controller=apf", *overrides]))
    except ConfigError as err:
        raise SystemExit(f"error: {err}") from None
    start = time.perf_counter()
    rows = run_episodes(cfg, make_frozen_pilots(cfg, {}))
    return pd.DataFrame(rows).rename(columns={"seed": "eval_seed"}), time.perf_counter() - start


def _row(label: str, gain: str, frame: pd.DataFrame, seconds: float, rescued: object, broken: object) -> str:
    wins, n = int(frame["success"].sum()), len(frame)
    lo, hi = wilson(wins, n)
    return (f"| {label} | {gain} | {wins / n:.1%} | [{lo:.1%}, {hi:.1%}] | {rescued} | {broken} | "
            f"{seconds:.0f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--changes", nargs="+", default=list(CHANGES), help="GAIN=FACTOR, one variant each")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--eval-seed", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    common.register_configs()
    base = [f"eval.episodes={args.episodes}", f"eval.seed={args.eval_seed}", "eval.progress=false"]
    apf = common.check_config(common.compose("evaluate", ["controller=apf", *base])).apf
    gains = []
    for name, factor in map(_parse, args.changes):
        if not hasattr(apf, name) or isinstance(getattr(apf, name), bool):
            raise SystemExit(f"error: apf.{name} is not a gain of the APF config")
        gains.append((name, factor, f"{getattr(apf, name) * factor:.6g}"))  # as typed: 1.2 x 0.999 is 1.1988
    tuned, seconds = episodes(base)
    print(f"# APF sensitivity: eval split seed {args.eval_seed}, {len(tuned)} episodes, {args.threads} threads")
    print("| APF change | gain | success | 95% Wilson | rescued | broken | seconds |")
    print("|---|---:|---:|---|---:|---:|---:|")
    print(_row("none (tuned)", "-", tuned, seconds, "-", "-"), flush=True)
    for name, factor, gain in gains:
        other, seconds = episodes([*base, f"apf.{name}={gain}"])
        t = trade(other, tuned)
        print(_row(f"`{name}` x {factor:g}", gain, other, seconds, t["rescued"], t["base_successes"] - t["kept"]),
              flush=True)


if __name__ == "__main__":
    main()
