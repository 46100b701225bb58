"""Success against a task parameter: the same policies and the APF flown at several values of one config key.

    python -m analysis.curve results/density/eval_seed3 --key env.num_trees [--out DIR] [--baseline VALUE]

DIR holds one folder per value (``results/density.sh`` makes ``trees20/``, ``trees30/``, ...), each in
``results/confirm.sh``'s layout: a copy of a training job per arm and seed with ``eval/ppo`` and ``eval/apf``, whose
``config.yaml`` is the task as flown (where the key's value is read); one *series* per arm folder. A multirun dir
that sweeps the key (``runners/run.py -m env.num_trees=30,40,50``) works too: a training run's evaluations flew its
own task, and its series is its group less the key. And one series for the APF (identical APF evaluations counted
once), and one for each APF evaluated on its own in a value's folder (an evaluation dir such as ``apf_retuned/``:
the APF with gains tuned at that value). Per series and value: the success rate as the mean over training seeds with
a Student t interval (Wilson's across episodes where there is one seed), the failures by cause, and the difference
against the APF that flew the same episodes: per seed Newcombe's paired interval, over seeds Student t on the
per-seed differences. Writes ``curve.md``, ``curve.html``, ``curve.json`` and PNG figures. Exit code 2 with one line
when DIR holds no such evaluations, or an evaluation does not record the key. With ``--baseline VALUE``, also each
series' paired difference against itself at that value of the key (a policy shielded against the same policy
unshielded: ``--key eval.shield --baseline none``)."""

from __future__ import annotations

import argparse
import json
import math
import numbers
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no screen
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from formation.metrics import wilson  # noqa: E402

from .load import LoadError, Study, flatten, load, read_yaml  # noqa: E402
from .report import EXIT_BAD_INPUT, Document, _records, _save, fmt, fmt_ci  # noqa: E402
from .stats import newcombe_pairs, pair_episodes, t_interval  # noqa: E402

APF = "APF"
"""The series of the APF's evaluations."""


def task_value(eval_dir: str | Path, key: str, job_dir: str | Path | None = None):
    """The value of ``key`` (dotted) in the config an evaluation flew: its own ``config.yaml``, else its job's (a
    training run's final evaluation flies the run's own task)."""
    path = Path(eval_dir) / "config.yaml"
    if not path.is_file() and job_dir is not None:
        path = Path(job_dir) / "config.yaml"
    if not path.is_file():
        raise LoadError(f"{path}: missing, so the task this evaluation flew is not recorded")
    flat = flatten(read_yaml(path) or {})
    if key not in flat:
        raise LoadError(f"{path}: has no key {key}")
    return flat[key]


def _series(job: str, group: str, controller: str, key: str, kind: str = "train") -> str:
    """APF (a training job's own APF evaluation); or the job's folder below the value's (``<value folder>/<arm>
    [/seed<S>]``: a trained policy's arm, an APF evaluated on its own such as ``apf_retuned``), else its group less
    the key."""
    if controller == "apf" and kind == "train":
        return APF
    parts = job.split("/")
    if len(parts) > 1:
        return f"{APF} ({parts[1]})" if controller == "apf" else parts[1]
    return " ".join(t for t in group.split(" ") if not t.startswith(f"{key}=")) or group


def evaluations(study: Study, key: str) -> pd.DataFrame:
    """One row per evaluation: job, seed, controller, series, value, success (and Wilson lo/hi), tree and time-out
    rates, and for a trained policy its paired difference against the APF of its own job (``diff``, ``diff_lo``,
    ``diff_hi``; Newcombe). APF evaluations identical at one value are one row."""
    metrics = study.metrics.copy()
    paths = {job.name: job.path for job in study.jobs}
    metrics["value"] = [task_value(d, key, paths.get(j)) for d, j in zip(metrics["eval_dir"], metrics["job"],
                                                                         strict=True)]
    kinds = {job.name: job.kind for job in study.jobs}
    metrics["series"] = [_series(j, g, c, key, kinds.get(j, "train"))
                         for j, g, c in zip(metrics["job"], metrics["group"], metrics["controller"], strict=True)]
    apf = metrics["series"] == APF
    metrics = metrics[~(apf & metrics.duplicated(subset=["series", "value", "digest"]))].copy()
    several = metrics[metrics["series"] == APF].groupby("value")["digest"].nunique()
    for value in several[several > 1].index:  # the APF flew different tasks at one value: one series per arm
        rows = (metrics["series"] == APF) & (metrics["value"] == value)
        metrics.loc[rows, "series"] = [f"{APF} ({_series(j, j, 'ppo', key)})" for j in metrics.loc[rows, "job"]]
    episodes = study.episodes
    rows = []
    for m in metrics.to_dict("records"):
        row = {k: m[k] for k in ("job", "seed", "controller", "series", "value", "eval_seed", "episodes")}
        row |= {"success": m["success_rate"], "success_lo": m["success_lo"], "success_hi": m["success_hi"],
                "tree": m.get("collision_tree", math.nan), "timeout": m["timeout_rate"]}
        row["diff"] = row["diff_lo"] = row["diff_hi"] = math.nan
        if m["controller"] != "apf":
            mine = episodes[(episodes["job"] == m["job"]) & (episodes["controller"] == m["controller"])]
            theirs = episodes[(episodes["job"] == m["job"]) & (episodes["controller"] == "apf")]
            row["diff"], row["diff_lo"], row["diff_hi"] = paired_difference(mine, theirs)
        rows.append(row)
    return pd.DataFrame(rows).sort_values(["series", "value", "seed"], kind="stable", ignore_index=True)


def paired_difference(mine: pd.DataFrame, theirs: pd.DataFrame) -> tuple[float, float, float]:
    """Success of ``mine`` minus ``theirs`` on the same episodes with Newcombe's paired interval (diff, lo, hi); NaNs
    when they did not fly the same episodes."""
    pairs = pair_episodes(mine, theirs) if len(theirs) else None
    return (math.nan, math.nan, math.nan) if pairs is None else newcombe_pairs(pairs)


def against_baseline(evals: pd.DataFrame, episodes: pd.DataFrame, baseline: str) -> pd.DataFrame:
    """``evals`` with each evaluation's difference against the same series at the key's value ``baseline`` (the
    same training seed; the APF's series by value alone), paired on the same episodes (``base``, ``base_lo``,
    ``base_hi``; Newcombe); NaN at the baseline itself. Exit code 2 (LoadError) when no value is ``baseline``."""
    evals = evals.copy()
    at_base = evals["value"].map(str) == baseline
    if not at_base.any():
        raise LoadError(f"--baseline {baseline}: no evaluation flew that value (values: "
                        f"{', '.join(sorted(map(str, evals['value'].unique())))})")
    for column in ("base", "base_lo", "base_hi"):
        evals[column] = math.nan

    def flown(row) -> pd.DataFrame:
        return episodes[(episodes["job"] == row["job"]) & (episodes["controller"] == row["controller"])]

    for i, row in evals[~at_base].iterrows():
        same = at_base & (evals["series"] == row["series"])
        if not row["series"].startswith(APF):
            same &= evals["seed"] == row["seed"]
        if same.any():
            evals.loc[i, ["base", "base_lo", "base_hi"]] = paired_difference(flown(row), flown(evals[same].iloc[0]))
    return evals


def curve(evals: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """One row per (series, value): seeds, per-seed successes, the success (mean over seeds) with its interval and
    how it was made (``interval``: ``t over seeds`` or ``Wilson``), the mean tree and time-out rates, and the
    difference against the APF (mean over seeds; t over seeds, or the one seed's Newcombe interval)."""
    rows = []
    for (series, value), ev in evals.groupby(["series", "value"], sort=False):
        row = {"series": series, "value": value, "seeds": len(ev), "per_seed": list(ev["success"]),
               "tree": float(ev["tree"].mean()), "timeout": float(ev["timeout"].mean())}
        based = "base" in ev.columns
        if len(ev) > 1:
            row["success"], row["success_lo"], row["success_hi"] = t_interval(ev["success"], confidence)
            row["diff"], row["diff_lo"], row["diff_hi"] = t_interval(ev["diff"], confidence)
            if based:
                row["base"], row["base_lo"], row["base_hi"] = t_interval(ev["base"], confidence)
            row["interval"] = "t over seeds"
        else:
            one = ev.iloc[0]
            for k in ("success", "success_lo", "success_hi", "diff", "diff_lo", "diff_hi") + (
                    ("base", "base_lo", "base_hi") if based else ()):
                row[k] = float(one[k])
            if confidence != 0.95:  # metrics.json holds 95% intervals
                row["success_lo"], row["success_hi"] = wilson(round(one["success"] * one["episodes"]),
                                                              int(one["episodes"]), confidence)
            row["interval"] = "Wilson"
        rows.append(row)
    names = evals["series"].unique()
    order = [APF, *sorted(s for s in names if s.startswith(f"{APF} ")), *sorted(s for s in names
                                                                            if not s.startswith(APF))]
    table = pd.DataFrame(rows)
    table["rank"] = [order.index(s) if s in order else len(order) for s in table["series"]]
    return table.sort_values(["rank", "value"], ignore_index=True).drop(columns="rank")


# ---------------------------------------------------------------------------------------------- figures


def _numeric(values) -> bool:
    return all(isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_) for v in values)


def _positions(values: pd.Series, order: list) -> pd.Series:
    """x of each value: the value itself where every value is a number, else its place in ``order`` (a category)."""
    return values.astype(float) if _numeric(order) else values.map({v: i for i, v in enumerate(order)}).astype(float)


def _axis(ax, order: list, key: str) -> None:
    ax.set_xlabel(key)
    if not _numeric(order):
        ax.set_xticks(range(len(order)), [str(v) for v in order])


def _lines(ax, table: pd.DataFrame, column: str, evals: pd.DataFrame | None = None) -> None:
    """One line per series through its mean over seeds; with ``evals``, each seed's value as a dot with its 95%
    interval across episodes (``column_lo``/``_hi``), offset a little along x so that seeds do not hide each other."""
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    names = list(dict.fromkeys(table["series"]))
    order = list(dict.fromkeys(table["value"]))
    xs = sorted(_positions(pd.Series(order), order).unique())
    step = float(pd.Series(xs).diff().min()) if len(xs) > 1 else 1.0
    trained = [n for n in names if not n.startswith(APF)]  # the same colour for a series in every figure
    for i, series in enumerate(names):
        rows = table[table["series"] == series]
        apf = series.startswith(APF)
        color = ("black" if series == APF else "grey") if apf else colors[trained.index(series) % len(colors)]
        line = ("--" if apf else "-") if _numeric(order) else "none"  # no line between categories
        ax.plot(_positions(rows["value"], order), rows[column].astype(float), ls=line,
                marker="s" if apf else "o", ms=4, color=color, label=series)
        if evals is None:
            continue
        mine = evals[evals["series"] == series].dropna(subset=[column])
        shift = (i - (len(names) - 1) / 2) * 0.04 * step
        y = mine[column].astype(float)
        ax.errorbar(_positions(mine["value"], order) + shift, y, fmt=".", ms=3, lw=0.7, alpha=0.5, color=color,
                    yerr=[y - mine[f"{column}_lo"].astype(float), mine[f"{column}_hi"].astype(float) - y])


def success_figure(table: pd.DataFrame, evals: pd.DataFrame, key: str) -> Figure:
    """Success against the key's value: per series the mean over training seeds (line), each seed with its 95%
    Wilson interval (dots)."""
    fig, ax = plt.subplots(figsize=(9, 5), layout="constrained")
    _lines(ax, table, "success", evals)
    _axis(ax, list(dict.fromkeys(table["value"])), key)
    ax.set_ylabel("success rate")
    ax.set_ylim(top=1.005)
    ax.yaxis.set_major_formatter(matplotlib.ticker.PercentFormatter(1.0))
    ax.grid(alpha=0.3)
    fig.legend(loc="outside right upper", fontsize=7)
    return fig


def difference_figure(table: pd.DataFrame, evals: pd.DataFrame, key: str) -> Figure:
    """Each trained series' success minus the APF's on the same episodes against the key's value: the mean over
    seeds (line), each seed with its paired 95% interval (dots)."""
    fig, ax = plt.subplots(figsize=(9, 5), layout="constrained")
    trained = ~table["series"].str.startswith(APF)
    _lines(ax, table[trained], "diff", evals[evals["controller"] != "apf"])
    ax.axhline(0, color="black", lw=0.8)
    _axis(ax, list(dict.fromkeys(table["value"])), key)
    ax.set_ylabel("success minus the APF's (paired)")
    ax.yaxis.set_major_formatter(matplotlib.ticker.PercentFormatter(1.0))
    ax.grid(alpha=0.3)
    fig.legend(loc="outside right upper", fontsize=7)
    return fig


def failures_figure(table: pd.DataFrame, key: str) -> Figure:
    """Tree collisions and time-outs (mean over seeds) against the key's value, one panel each."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), layout="constrained", sharey=True)
    for ax, (column, title) in zip(axes, (("tree", "tree collisions"), ("timeout", "time-outs")), strict=True):
        _lines(ax, table, column)
        ax.set_title(title)
        _axis(ax, list(dict.fromkeys(table["value"])), key)
        ax.yaxis.set_major_formatter(matplotlib.ticker.PercentFormatter(1.0))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("share of episodes")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=7)
    return fig


# ---------------------------------------------------------------------------------------------- report


def build(study: Study, key: str, out: Path, baseline: str | None = None
          ) -> tuple[Document, pd.DataFrame, pd.DataFrame]:
    """The document, the curve table and the per-evaluation table; figures into ``out/figures``. With
    ``baseline`` (a value of the key), a table of each series' paired difference against itself at that value."""
    evals = evaluations(study, key)
    if baseline is not None:
        evals = against_baseline(evals, study.episodes, baseline)
    table = curve(evals)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    doc = Document(f"Success against {key}: {study.root}")
    seeds = ", ".join(str(s) for s in sorted(evals["eval_seed"].dropna().unique()))
    doc.p(f"Evaluation seed {seeds}; {len(evals)} evaluations ({evals['episodes'].sum():.0f} episodes). Success: the "
          "mean over training seeds with a 95% Student t interval (one seed: Wilson across its episodes). Against "
          "the APF: on the same episodes, per seed Newcombe's paired interval, over seeds t on the differences.")
    doc.h("Success")
    header = [key, *dict.fromkeys(table["series"])]
    cells = {(r["series"], r["value"]): r for r in table.to_dict("records")}
    rows = []
    for value in sorted(table["value"].unique()):
        row = [str(value)]
        for series in header[1:]:
            r = cells.get((series, value))
            row.append("" if r is None else fmt_ci(r["success"], r["success_lo"], r["success_hi"], "%")
                       + ("" if series.startswith(APF) else
                          f"; {_signed(r['diff'], r['diff_lo'], r['diff_hi'])} vs APF") + f" ({r['seeds']})")
        rows.append(row)
    doc.table(header, rows)
    doc.p("Each cell: success [95%]; for a trained policy, its difference against the APF in points [95%]; in "
          "brackets at the end, the number of training seeds.")
    if baseline is not None:
        doc.h(f"Against {key}={baseline}")
        based = table[table["value"].map(str) != baseline]
        doc.table(["series", key, "seeds", "success", f"minus the same at {baseline} (paired)"],
                  [[r["series"], str(r["value"]), str(r["seeds"]), fmt_ci(r["success"], r["success_lo"],
                                                                          r["success_hi"], "%"),
                    _signed(r["base"], r["base_lo"], r["base_hi"])] for r in based.to_dict("records")])
        doc.p(f"Each series against itself at {key}={baseline} on the same episodes (the same training seed): per "
              "seed Newcombe's paired interval, over seeds t on the per-seed differences, in points.")
    _save(success_figure(table, evals, key), fig_dir / "success.png")
    doc.img("success.png", f"Success against {key}: the mean over training seeds, and each seed with its 95% "
                           "Wilson interval")
    _save(difference_figure(table, evals, key), fig_dir / "difference.png")
    doc.img("difference.png", "Success minus the APF's on the same episodes: the mean over training seeds, and each "
                              "seed with its paired 95% interval (Newcombe)")
    doc.h("Failures")
    doc.table(["series", key, "seeds", "tree collisions", "time-outs"],
              [[r["series"], str(r["value"]), str(r["seeds"]), fmt(r["tree"], "%"), fmt(r["timeout"], "%")]
               for r in table.to_dict("records")])
    _save(failures_figure(table, key), fig_dir / "failures.png")
    doc.img("failures.png", f"Tree collisions and time-outs against {key} (mean over training seeds)")
    doc.h("Every evaluation")
    doc.table(["job", "controller", key, "success [95% Wilson]", "vs APF (paired)", "tree", "time-out"],
              [[r["job"], r["controller"], str(r["value"]), fmt_ci(r["success"], r["success_lo"], r["success_hi"], "%"),
                _signed(r["diff"], r["diff_lo"], r["diff_hi"]), fmt(r["tree"], "%"), fmt(r["timeout"], "%")]
               for r in evals.to_dict("records")])
    return doc, table, evals


def _signed(d, lo, hi) -> str:
    if d != d:
        return ""
    bounds = "" if lo != lo else f" [{100 * lo:+.1f}, {100 * hi:+.1f}]"
    return f"{100 * d:+.1f}{bounds}"


def write(study: Study, key: str, out: Path, baseline: str | None = None) -> Path:
    """Write curve.md, curve.html, curve.json and figures/ into ``out``; returns curve.md's path."""
    out.mkdir(parents=True, exist_ok=True)
    doc, table, evals = build(study, key, out, baseline)
    (out / "curve.md").write_text(doc.markdown() + "\n")
    (out / "curve.html").write_text(doc.html(out / "figures") + "\n")
    (out / "curve.json").write_text(json.dumps({"key": key, "curve": _records(table),
                                                "evaluations": _records(evals)}, indent=1) + "\n")
    return out / "curve.md"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m analysis.curve", description=__doc__.splitlines()[0])
    parser.add_argument("dir", type=Path, help="one folder per value, each in results/confirm.sh's layout")
    parser.add_argument("--key", default="env.num_trees",
                        help="the dotted config key that varies (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=None, help="output dir (default: DIR/report)")
    parser.add_argument("--baseline", default=None,
                        help="a value of the key: also each series' paired difference against itself at that value")
    args = parser.parse_args(argv)
    try:
        study = load(args.dir, progress=True)
        path = write(study, args.key, args.out or args.dir / "report", args.baseline)
    except LoadError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"curve: {path} and {path.with_suffix('.html')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
