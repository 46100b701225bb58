"""Evaluations of the same episodes side by side: each one's success, and its paired difference against the first.

    python -m analysis.paired REF DIR [DIR ...] [--names NAME ...] [--out table.md]

Each argument is an evaluation dir (``runners/evaluate.py``'s run dir, or a training run's ``eval/ppo``), or its
``episodes.jsonl``. Every evaluation must have flown the episodes REF flew (same split, evaluation seed and episode
indices: ``eval.seed`` and ``eval.episodes`` equal). Per evaluation: the success rate with Wilson's interval, tree
collisions and time-outs, and the difference against REF on the same episodes with Newcombe's paired interval, with
the episodes only one of the two flew to success. Prints a Markdown table (and writes it to ``--out``). Exit code 2
with one line when an evaluation is missing or flew other episodes."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

from formation.metrics import wilson

from .load import LoadError, read_jsonl
from .report import answer
from .stats import newcombe_paired

KEY = ["split", "seed", "episode"]
"""What names an episode in ``episodes.jsonl`` (``seed`` is the evaluation seed)."""


def episodes(path: str | Path) -> pd.DataFrame:
    """The episodes of one evaluation (its dir or its ``episodes.jsonl``), one row each."""
    path = Path(path)
    file = path / "episodes.jsonl" if path.is_dir() else path
    if not file.is_file():
        raise LoadError(f"{path}: no episodes.jsonl (not an evaluation dir)")
    rows = pd.DataFrame(read_jsonl(file))
    missing = [c for c in (*KEY, "success", "collision", "timeout") if c not in rows.columns]
    if rows.empty or missing:
        raise LoadError(f"{file}: {'no episodes' if rows.empty else 'no ' + missing[0] + ' column'}")
    return rows


def table(evaluations: dict[str, pd.DataFrame], confidence: float = 0.95) -> pd.DataFrame:
    """One row per evaluation (the first is the reference): success and its Wilson interval, tree collision and
    time-out rates, and against the reference the paired difference (Newcombe), and the episodes only it (``wins``)
    or only the reference (``losses``) flew to success."""
    (ref_name, ref), rows = next(iter(evaluations.items())), []
    keys = ref.set_index(KEY).index
    for name, ev in evaluations.items():
        indexed = ev.set_index(KEY)
        if len(ev) != len(ref) or not indexed.index.sort_values().equals(keys.sort_values()):
            raise LoadError(f"{name}: flew other episodes than {ref_name} (split, eval seed and episode must match)")
        a = indexed["success"].astype(bool).reindex(keys).to_numpy()
        b = ref["success"].astype(bool).to_numpy()
        both, wins, losses = int((a & b).sum()), int((a & ~b).sum()), int((~a & b).sum())
        diff, lo, hi = newcombe_paired(both, wins, losses, len(a) - both - wins - losses, confidence)
        success_lo, success_hi = wilson(int(a.sum()), len(a), confidence)
        rows.append({"evaluation": name, "episodes": len(a), "success": a.mean(), "success_lo": success_lo,
                     "success_hi": success_hi, "tree": float((ev["collision"] == "tree").mean()),
                     "timeout": float(ev["timeout"].astype(bool).mean()), "diff": diff, "diff_lo": lo,
                     "diff_hi": hi, "wins": wins, "losses": losses})
    return pd.DataFrame(rows)


def markdown(rows: pd.DataFrame) -> str:
    ref = rows["evaluation"].iloc[0]
    lines = [f"| evaluation | success [95% Wilson] | trees | time-outs | against {ref} [95% Newcombe, paired] "
             "| only it / only the reference |", "|---|---|---:|---:|---|---:|"]
    for r in rows.itertuples():
        against = "(reference)" if r.Index == 0 else \
            f"{100 * r.diff:+.1f} [{100 * r.diff_lo:+.1f}, {100 * r.diff_hi:+.1f}]"
        lines.append(f"| {r.evaluation} | {100 * r.success:.1f}% [{100 * r.success_lo:.1f}, {100 * r.success_hi:.1f}] "
                     f"| {100 * r.tree:.1f}% | {100 * r.timeout:.1f}% | {against} | {r.wins} / {r.losses} |")
    return "\n".join(lines) + f"\n\n{rows['episodes'].iloc[0]} episodes each.\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m analysis.paired", description=__doc__.splitlines()[0])
    parser.add_argument("evaluations", type=Path, nargs="+", help="evaluation dirs (or episodes.jsonl); the first is "
                                                                  "the reference")
    parser.add_argument("--names", nargs="+", default=None, help="a name per evaluation (default: its path)")
    parser.add_argument("--out", type=Path, default=None, help="also write the table to this Markdown file")
    args = parser.parse_args(argv)
    names = args.names or [str(p) for p in args.evaluations]

    def build() -> str:
        if len(names) != len(args.evaluations):
            raise LoadError(f"--names: {len(names)} names for {len(args.evaluations)} evaluations")
        if len(set(names)) != len(names):
            raise LoadError("two evaluations have the same name: give --names")
        return markdown(table({n: episodes(p) for n, p in zip(names, args.evaluations, strict=True)}))

    return answer(build, args.out)


if __name__ == "__main__":
    sys.exit(main())
