"""Where a training run's time went, beside the CPU time the machine's hypervisor took from it.

    python -m analysis.speed RUN_DIR [--bands 0.02 0.1 0.25] [--out speed.md]

Reads the run's ``train.jsonl`` (one row per PPO iteration). Prints the iterations' time (collection and update)
against the stages' own seconds (their ``timing.json``: set-up, iterations, quick evaluation), the median learner
samples/s, and the iterations grouped by the share of CPU time stolen while they ran (``steal``: the hypervisor ran
other guests; rows from before that field was recorded have none): per band the iterations, their seconds, the
median samples/s and the median update seconds. A run whose quiet iterations are fast and whose stolen ones slow
was held back by the machine it ran on, not by its code. Exit code 2 with one line when the run dir holds no
``train.jsonl`` or its rows have no timings.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from .load import LoadError, read_jsonl
from .report import answer

BANDS = (0.02, 0.10, 0.25)
"""Upper edges of the steal bands (shares of CPU time), the last band open above the last edge."""


def load(run_dir: Path) -> list[dict]:
    """The rows of a run's ``train.jsonl`` that carry timings."""
    file = run_dir / "train.jsonl"
    if not file.is_file():
        raise LoadError(f"{run_dir}: no train.jsonl (not a training run dir)")
    rows = [r for r in read_jsonl(file) if "collect_s" in r and "learn_s" in r]
    if not rows:
        raise LoadError(f"{file}: no row with collect_s and learn_s")
    return rows


def bands(rows: list[dict], edges: tuple[float, ...] = BANDS) -> list[dict]:
    """Per steal band (and one for rows without steal): iterations, seconds, median samples/s and update seconds."""
    if any(b <= a for a, b in zip(edges, edges[1:], strict=False)) or any(not 0 < e < 1 for e in edges):
        raise LoadError(f"--bands: edges must rise strictly inside (0, 1), got {list(edges)}")
    limits = [-math.inf, *edges, math.inf]  # each band lo < steal <= hi
    groups = [(_band_label(lo, hi), [r for r in rows if r.get("steal") is not None and lo < r["steal"] <= hi])
              for lo, hi in zip(limits[:-1], limits[1:], strict=True)]
    groups.append(("not recorded", [r for r in rows if r.get("steal") is None]))
    out = []
    for label, group in groups:
        if not group:
            continue
        seconds = [r["collect_s"] + r["learn_s"] for r in group]
        out.append({"band": label, "iterations": len(group), "seconds": float(sum(seconds)),
                    "samples_per_s": float(np.median([r["samples_per_s"] for r in group])),
                    "update_s": float(np.median([r["learn_s"] for r in group]))})
    return out


def _band_label(lo: float, hi: float) -> str:
    """``steal <= 2%``, ``2% < steal <= 10%``, ``25% < steal``."""
    return " ".join(([f"{100 * lo:g}% <"] if lo > -math.inf else []) + ["steal"]
                    + ([f"<= {100 * hi:g}%"] if hi < math.inf else []))


def summary(run_dir: Path, edges: tuple[float, ...] = BANDS) -> str:
    rows = load(run_dir)
    seconds = sum(r["collect_s"] + r["learn_s"] for r in rows)
    collect = sum(r["collect_s"] for r in rows)
    weighted = [(r["steal"], r["collect_s"] + r["learn_s"]) for r in rows if r.get("steal") is not None]
    lines = [f"# {run_dir}", "",
             f"{len(rows)} PPO iterations: {seconds:.0f} s ({collect:.0f} s collecting, {seconds - collect:.0f} s "
             f"updating); median {np.median([r['samples_per_s'] for r in rows]):,.0f} learner samples/s"]
    stages = stage_seconds(run_dir)
    if stages is not None:
        lines[-1] += f"; the stages took {stages:.0f} s in all (their timing.json)"
    if weighted:
        share = sum(s * t for s, t in weighted) / sum(t for _, t in weighted)
        lines.append(f"CPU time stolen by the hypervisor during them: {100 * share:.1f}% (time-weighted mean over "
                     f"{len(weighted)} iterations)")
    lines += ["", "| steal while the iteration ran | iterations | seconds | median learner samples/s "
              "| median PPO update, s |", "|---|---:|---:|---:|---:|"]
    for b in bands(rows, edges):
        lines.append(f"| {b['band']} | {b['iterations']} | {b['seconds']:.0f} | {b['samples_per_s']:,.0f} "
                     f"| {b['update_s']:.3f} |")
    return "\n".join(lines) + "\n"


def stage_seconds(run_dir: Path) -> float | None:
    """The stages' seconds, summed over their ``timing.json`` (set-up, iterations, the quick evaluation)."""
    total, found = 0.0, False
    for path in sorted((run_dir / "stages").glob("*/timing.json")):
        try:
            seconds = json.loads(path.read_text()).get("seconds")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(seconds, int | float):
            total, found = total + seconds, True
    return total if found else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m analysis.speed", description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a training run dir (runners/run.py's)")
    parser.add_argument("--bands", type=float, nargs="+", default=list(BANDS),
                        help="upper edges of the steal bands, shares of CPU time (default: 0.02 0.1 0.25)")
    parser.add_argument("--out", type=Path, default=None, help="also write the summary to this Markdown file")
    args = parser.parse_args(argv)
    return answer(lambda: summary(args.run_dir, tuple(args.bands)), args.out)


if __name__ == "__main__":
    sys.exit(main())
