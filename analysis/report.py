"""One-command report of a run or a sweep: ``report.md``, a self-contained ``report.html``, PNG figures.

    python -m analysis.report multirun/run/2026-12-12_10-00-00 [--out DIR] [--reference paper]

Sections: the config keys that differ between arms; the paper's Table 2 layout (success, path cost,
stability, steps; every group with 95% intervals across episodes and across seeds, the paper's figures
beside them); every job's own metrics.json; the ablation comparison against the reference group (the
difference and its interval); collision causes; training curves per stage and per reward term; the
stability score per episode, and from the rollout recordings (where present) over time per UAV, against
the trees near and which slot loses formation first; a 3D still per group from its recording.
With ``--against OTHER`` (the same jobs evaluated on other episodes, e.g. ``results/confirm/eval_seed3`` against
``results``): each evaluation's success on both, per job and over seeds, and a figure of one against the other.
``report.json`` holds the same tables for scripts. Exit code 2 with one line on a dir that holds no run or
on a truncated file.
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no screen
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from . import figures, stats  # noqa: E402
from .load import LoadError, Study, default_reference, load, resolve_group  # noqa: E402

PAPER = {
    "columns": ("paper: PPO", "paper: APF", "paper: no heuristic"),
    "success": ("96%", "86%", "88%"),
    "path_cost": ("52.25", "51.84", "-"),
    "stability": ("0.89", "0.72", "-"),
    "steps": ("52", "48", "-"),
}
"""The paper's Table 2 (50 test episodes; no intervals given) and its no-heuristic ablation (success only)."""
ROWS = (("success", "success rate", "%"), ("path_cost", "path cost, m (all UAVs; successes)", "m"),
        ("stability", "stability score (successes)", ""), ("steps", "steps to success", ""))
EXIT_BAD_INPUT = 2


def answer(build: Callable[[], str], out: Path | None) -> int:
    """A command's exit code: print the Markdown ``build`` makes and, with ``out``, also write it there (its folder
    made as needed), 0; or where its input is bad (:class:`LoadError`), one line on stderr and ``EXIT_BAD_INPUT``."""
    try:
        text = build()
    except LoadError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(text, end="")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
    return 0


def fmt(value, kind: str = "") -> str:
    """A number for a table: rates as percent (kind "%"), else 3 significant decimals; "n/a" for nan/None."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if kind == "%":
        return f"{100 * value:.1f}%"
    if kind == "m":
        return f"{value:.2f}"
    return f"{value:.3f}" if abs(value) < 10 else f"{value:.1f}"


def fmt_ci(value, lo, hi, kind: str = "") -> str:
    """``value [lo, hi]``; the interval is left out when it is not defined."""
    text = fmt(value, kind)
    if text == "n/a" or lo is None or hi is None or (lo != lo) or (hi != hi):
        return text
    strip = (lambda s: s.rstrip("%")) if kind == "%" else (lambda s: s)
    return f"{text} [{strip(fmt(lo, kind))}, {strip(fmt(hi, kind))}]"


# ---------------------------------------------------------------------------------------------- document


@dataclass
class Document:
    """Blocks written out as Markdown and as HTML: ("h", level, text), ("p", text), ("table", header, rows),
    ("img", file name, caption)."""

    title: str
    blocks: list[tuple] = field(default_factory=list)

    def h(self, text: str, level: int = 2) -> None:
        self.blocks.append(("h", level, text))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def table(self, header: list[str], rows: list[list[str]]) -> None:
        self.blocks.append(("table", header, rows))

    def img(self, name: str, caption: str) -> None:
        self.blocks.append(("img", name, caption))

    def markdown(self) -> str:
        out = [f"# {self.title}", ""]
        for block in self.blocks:
            if block[0] == "h":
                out += ["#" * block[1] + " " + block[2], ""]
            elif block[0] == "p":
                out += [block[1], ""]
            elif block[0] == "table":
                out.append("| " + " | ".join(block[1]) + " |")
                out.append("|" + "|".join("---" for _ in block[1]) + "|")
                out += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in block[2]]
                out.append("")
            else:
                out += [f"![{block[2]}](figures/{block[1]})", "", f"*{block[2]}*", ""]
        return "\n".join(out)

    def html(self, figure_dir: Path) -> str:
        e = html.escape
        out = [f"<!doctype html><html><head><meta charset='utf-8'><title>{e(self.title)}</title><style>",
               "body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}",
               "table{border-collapse:collapse;margin:1em 0;font-size:0.9em}",
               "td,th{border:1px solid #bbb;padding:3px 8px;text-align:left}th{background:#eee}",
               "img{max-width:100%}figcaption{font-style:italic;font-size:0.9em}code{background:#f3f3f3}",
               "</style></head><body>", f"<h1>{e(self.title)}</h1>"]
        for block in self.blocks:
            if block[0] == "h":
                out.append(f"<h{block[1] + 0}>{e(block[2])}</h{block[1]}>")
            elif block[0] == "p":
                out.append(f"<p>{_inline(block[1])}</p>")
            elif block[0] == "table":
                out.append("<table><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in block[1]) + "</tr>")
                out += ["<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in row) + "</tr>" for row in block[2]]
                out.append("</table>")
            else:
                data = base64.b64encode((figure_dir / block[1]).read_bytes()).decode()
                out.append(f"<figure><img src='data:image/png;base64,{data}' alt='{e(block[2])}'>"
                           f"<figcaption>{e(block[2])}</figcaption></figure>")
        out.append("</body></html>")
        return "\n".join(out)


def _inline(text: str) -> str:
    """Markdown `code` and **bold** to HTML, the rest escaped."""
    parts = html.escape(text).split("`")
    text = "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))
    parts = text.split("**")
    return "".join(f"<b>{p}</b>" if i % 2 else p for i, p in enumerate(parts))


# ---------------------------------------------------------------------------------------------- sections


def table2(summary: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    """The paper's Table 2 layout: rows are metrics (across episodes, then across seeds where there are
    several), columns are our groups then the paper's."""
    header = ["metric", *summary["group"], *PAPER["columns"]]
    multi = (summary["seeds"] > 1).any()
    rows = []
    for key, label, kind in ROWS:
        rows.append([f"{label}, 95% {'Wilson' if key == 'success' else 't'} over episodes",
                     *(fmt_ci(r[key], r[f"{key}_lo"], r[f"{key}_hi"], kind) for _, r in summary.iterrows()),
                     *PAPER[key]])
        if multi:
            rows.append([f"{label}, mean over seeds, 95% t",
                         *(fmt_ci(r[f"{key}_seeds"], r[f"{key}_seeds_lo"], r[f"{key}_seeds_hi"], kind)
                           for _, r in summary.iterrows()), "", "", ""])
    rows.append(["seconds to success (steps x dt)", *(_seconds(r) for _, r in summary.iterrows()), "", "", ""])
    rows.append(["evaluations (seeds) x episodes", *(f"{r['seeds']} ({r['episodes']} episodes)"
                                                    for _, r in summary.iterrows()), "50", "50", "50"])
    return header, rows


def _seconds(row) -> str:
    return "n/a" if row["steps"] != row["steps"] else f"{row['steps'] * row.get('dt', 0.1):.1f} s"


def job_rows(study: Study) -> tuple[list[str], list[list[str]]]:
    """Every evaluation's own metrics.json, as written by the job."""
    header = ["job", "arm", "seed", "controller", "eval seed", "episodes", "success [Wilson]", "path cost, m",
              "stability", "steps", "time-outs"]
    rows = []
    for _, m in study.metrics.iterrows():
        rows.append([f"`{m['job']}`", m["arm"], str(m["seed"]), m["controller"] + (" (same as above)" if
                     m["duplicate"] else ""), str(m["eval_seed"]), str(int(m["episodes"])),
                     fmt_ci(m["success_rate"], m["success_lo"], m["success_hi"], "%"),
                     fmt_ci(m["path_cost_mean"], m["path_cost_lo"], m["path_cost_hi"], "m"),
                     fmt_ci(m["stability_mean"], m["stability_lo"], m["stability_hi"]),
                     fmt_ci(m["steps_mean"], m["steps_lo"], m["steps_hi"]), fmt(m["timeout_rate"], "%")])
    return header, rows


def comparison_rows(table: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    header = ["group", "metric", "value", "reference", "difference [95%] across episodes", "method",
              "difference of seed means [95% t]", "seeds"]
    rows = []
    for _, r in table.iterrows():
        kind = {"success": "%", "path_cost": "m"}.get(r["metric"], "")
        rows.append([r["group"], r["metric"], fmt(r["value"], kind), fmt(r["reference_value"], kind),
                     fmt_ci(r["diff"], r["lo"], r["hi"], kind), r["method"],
                     fmt_ci(r["seeds_diff"], r["seeds_lo"], r["seeds_hi"], kind), r["seeds"]])
    return header, rows


def build(study: Study, out: Path, reference: str | None = None, max_episodes: int = 50,
          stills: bool = True, against: Study | None = None) -> Document:
    """Compute every table and figure of the report into ``out/figures``; return the document."""
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    ref = resolve_group(study, reference) if reference else default_reference(study)
    summary = stats.group_summary(study)
    dt = {j.arm: j.config.get("env", {}).get("dt", 0.1) for j in study.jobs}
    summary["dt"] = [dt.get(a, 0.1) for a in summary["arm"]]
    comparison = stats.compare(study, ref)
    commits = sorted({j.git_commit or "unknown" for j in study.jobs})
    doc = Document(f"Report: {study.root.name or study.root}")
    doc.p(f"Source `{study.root}`: {len(study.jobs)} job(s), {len(study.arms)} arm(s), groups "
          f"{', '.join(f'**{g}**' for g in study.groups)}. Git commit(s): {', '.join(f'`{c}`' for c in commits)}. "
          f"Generated {datetime.now(UTC):%Y-%m-%d %H:%M} UTC by `python -m analysis.report`.")

    doc.h("What differs between arms")
    if study.differing:
        doc.table(["config key", *study.arms],
                  [[f"`{k}`", *(f"`{json.dumps(v.get(a), default=str)}`" for a in study.arms)]
                   for k, v in study.differing.items()])
    else:
        doc.p("One arm: no config key differs (seeds aside).")
    doc.p("Arms are named by the overrides that differ between jobs (seeds aside); a group is one controller of "
          "one arm. A controller whose evaluations are identical in every arm (the APF, which training does not "
          "change) is one group, and identical evaluations count once.")

    doc.h("Table 2 layout: ours beside the paper's")
    doc.table(*table2(summary))
    doc.p("Success: no collision and every UAV within 0.2 m of its target by step 500 (SPEC 10). Path cost, "
          "stability and steps are means over the successful episodes. The paper's figures are from 50 test "
          "episodes without intervals (its Table 2 and, for the no-heuristic ablation, its text: success only); "
          "at dt = 0.1 s and 0.4 m/s its 48-52 steps cannot cover the 5-6 m to the targets (SPEC 11).")

    doc.h("Every job's metrics.json")
    doc.table(*job_rows(study))

    doc.h(f"Ablation: each group against the reference, **{ref}**")
    if comparison.empty:
        doc.p("Only one group: nothing to compare.")
    else:
        doc.table(*comparison_rows(comparison))
        doc.p("Difference = group - reference. Success: Newcombe's interval for paired proportions (method 10) "
              "when both groups flew the same episodes (same split, evaluation seed and episode index), else his "
              "interval for independent proportions. Means: Welch t over successful episodes. Across seeds: Welch "
              "t over the per-seed values (one-sample t where one side has one seed). Choose the reference with "
              "`--reference`.")

    doc.h("Outcomes and collision causes")
    _save(figures.collision_causes(summary), fig_dir / "collision_causes.png")
    doc.img("collision_causes.png", "share of evaluation episodes per outcome, per group")
    causes = [c for c in summary.columns if c.startswith("collision_")]
    doc.table(["group", "success", *(c.removeprefix("collision_") for c in causes), "time-out"],
              [[r["group"], fmt(r["success"], "%"), *(fmt(r[c], "%") for c in causes), fmt(r["timeout"], "%")]
               for _, r in summary.iterrows()])

    replication = _against_section(doc, study, against, fig_dir) if against is not None else None
    _training_section(doc, study, fig_dir)
    _stability_section(doc, study, fig_dir, max_episodes)
    _stills_section(doc, study, fig_dir, stills)

    report = {"source": str(study.root), "reference": ref, "arms": study.arms, "groups": study.groups,
              "differing": study.differing, "summary": _records(summary), "comparison": _records(comparison),
              "jobs": _records(study.metrics.drop(columns=["digest"]))}
    if replication is not None:
        report["against"] = {"source": str(against.root), "replication": _records(replication)}
    (out / "report.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
    return doc


def _against_section(doc: Document, study: Study, against: Study, fig_dir: Path) -> pd.DataFrame:
    """Each evaluation beside the same job's evaluation under ``--against`` (other episodes): per job, and per group
    the mean over seeds on both with its t interval."""
    table = stats.replication(study, against)
    doc.h(f"The same jobs on other episodes: against `{against.root}`")
    if table.empty:
        doc.p(f"No evaluation here has a counterpart under `{against.root}` (jobs are matched by their path).")
        return table
    _save(figures.replication(table), fig_dir / "replication.png")
    doc.img("replication.png", "each evaluation's success on the other episodes (x) and on these (y), 95% Wilson")
    doc.table(["job", "controller", "seed", "other episodes", "these episodes", "change"],
              [[r["job"] if r["controller"] == "ppo" else r["group"], r["controller"], str(r["seed"]),
                fmt_ci(r["other_success"], r["other_success_lo"], r["other_success_hi"], "%"),
                fmt_ci(r["success"], r["success_lo"], r["success_hi"], "%"), f"{100 * r['change']:+.1f}"]
               for _, r in table.iterrows()])
    rows = []
    for _, frame in table.groupby("group", sort=False):
        if len(frame) < 2:
            continue
        old, new = stats.t_interval(frame["other_success"]), stats.t_interval(frame["success"])
        rows.append([frame["name"].iloc[0], str(len(frame)), fmt_ci(*old, "%"), fmt_ci(*new, "%"),
                     f"{100 * (new[0] - old[0]):+.1f}"])
    if rows:
        doc.table(["arm (folder)", "seeds", "other episodes: mean over seeds", "these episodes: mean over seeds",
                   "change"], rows)
    doc.p(f"Other episodes: eval seed {figures.distinct(table['other_eval_seed'])} under `{against.root}`; jobs "
          "matched by their path below each root. "
          f"Largest change of one evaluation: {100 * table['change'].abs().max():.1f} points. Intervals: Wilson per "
          "evaluation, Student t over training seeds.")
    return table


def _training_section(doc: Document, study: Study, fig_dir: Path) -> None:
    doc.h("Training")
    train = study.train
    if train.empty:
        doc.p("No training runs here (evaluations only).")
        return
    for i, arm in enumerate(a for a in study.arms if (train["arm"] == a).any()):
        _save(figures.training_curves(train, arm), fig_dir / f"training_{i}.png")
        doc.img(f"training_{i}.png", f"{arm}: reward, success rate and episode length per stage over learner steps "
                                     "(finished training episodes; one line per stage and seed)")
        _save(figures.reward_terms(train, arm), fig_dir / f"reward_terms_{i}.png")
        doc.img(f"reward_terms_{i}.png", f"{arm}: each reward term, sum per finished training episode")
    _save(figures.chain_stages(train), fig_dir / "chain_stages.png")
    doc.img("chain_stages.png", "the chain's stages side by side: mean reward over each stage's learner steps, "
                                "per arm (mean over seeds)")
    _stage_eval_section(doc, study, fig_dir)
    last = train.sort_values("iteration").groupby(["arm", "stage"], sort=False).last().reset_index()
    doc.table(["arm", "stage", "learner steps", "mean reward", "success", "episode length"],
              [[r["arm"], r["stage_label"], str(int(r["learner_steps"])), fmt(r["mean_reward"]),
                fmt(r["success_rate"], "%"), fmt(r["episode_length"])] for _, r in last.iterrows()])


def _stage_eval_section(doc: Document, study: Study, fig_dir: Path) -> None:
    """The quick evaluations after each stage and, where the runs selected, how often a stage kept a later policy."""
    evals = study.stage_evals
    if evals.empty:
        return
    _save(figures.stage_quick_evals(evals), fig_dir / "stage_quick_evals.png")
    doc.img("stage_quick_evals.png", "quick evaluation after each stage (training split), one line per job; filled "
                                     "markers: the stage kept a later policy than its start (`chain.select_every`)")
    rows = []
    for (_, arm, seed), frame in evals.groupby(["job", "arm", "seed"], sort=False, dropna=False):
        kept = frame["kept_iteration"].dropna()
        rows.append([arm, str(seed), str(len(frame)), fmt(frame["success_rate"].iloc[0], "%"),
                     fmt(frame["success_rate"].iloc[-1], "%"),
                     f"{int((kept > 0).sum())} of {len(kept)}" if len(kept) else "-",
                     "own" if frame["first_episode"].nunique() > 1 else "the same"])
    doc.table(["arm", "seed", "stages", "quick eval, first stage", "last stage", "stages that kept a later policy",
               "episodes per stage"], rows)


def _stability_section(doc: Document, study: Study, fig_dir: Path, max_episodes: int) -> None:
    doc.h("Formation stability")
    _save(figures.stability_distribution(study.unique_episodes()), fig_dir / "stability_episodes.png")
    doc.img("stability_episodes.png", "stability score per episode (mean of 1 / (1 + |p - p_des|) over UAVs "
                                      "and steps), per group")
    files = study.rollout_files()
    if files["mcap"].notna().sum() == 0:
        doc.p("No rollout recordings (rollouts.mcap) in these runs: the per-step stability figures are left out.")
        return
    steps = study.rollouts(max_episodes=max_episodes, progress=True)
    doc.p(f"From the rollout recordings: {steps.groupby(['job', 'controller', 'episode']).ngroups} episodes "
          f"(at most {max_episodes} per evaluation, `--max-episodes`).")
    for name, fn, caption in (
            ("stability_time.png", figures.stability_over_time,
             "stability per UAV over the steps, mean over the episodes still running at that step"),
            ("stability_trees.png", figures.stability_vs_trees,
             "stability against the number of trees within 1.5 m, mean and 95% t interval across episodes"),
            ("first_to_lose.png", figures.first_to_lose,
             "which UAV slot is first to be more than 0.5 m from its formation slot, per episode")):
        _save(fn(steps), fig_dir / name)
        doc.img(name, caption)


def _stills_section(doc: Document, study: Study, fig_dir: Path, stills: bool) -> None:
    doc.h("One episode per group in 3D")
    files = study.rollout_files().dropna(subset=["rrd"])
    if not stills:
        doc.p("Left out (`--no-stills`).")
        return
    if files.empty:
        doc.p("No .rrd recordings in these runs: no 3D stills.")
        return
    notes = []
    for i, group in enumerate(g for g in study.groups if (files["group"] == g).any()):
        frame = files[files["group"] == group]
        name = f"still_{i}.png"
        why = figures.screenshot(Path(frame["dir"].iloc[0]), fig_dir / name)
        if why is None:
            doc.img(name, f"{group}: first episode of `{frame['dir'].iloc[0]}`")
        else:
            notes.append(f"{group}: skipped ({why})")
    if notes:
        doc.p("3D stills: " + "; ".join(notes) + ". Open a recording with `rerun DIR/rollouts.rrd`.")


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _records(frame: pd.DataFrame) -> list[dict]:
    """Rows as dicts of plain Python values at full precision (nan as None)."""
    rows = frame.astype(object).where(frame.notna(), None).to_dict(orient="records")
    return [{k: v.item() if hasattr(v, "item") else v for k, v in row.items()} for row in rows]


def write(study: Study, out: Path, **kwargs) -> Path:
    """Write report.md, report.html, report.json and figures/ into ``out``; returns report.md's path."""
    out.mkdir(parents=True, exist_ok=True)
    doc = build(study, out, **kwargs)
    (out / "report.md").write_text(doc.markdown() + "\n")
    (out / "report.html").write_text(doc.html(out / "figures") + "\n")
    return out / "report.md"


def _load_matching(study: Study, root: Path) -> Study:
    """The jobs under ``root`` in the top folders of ``study``'s jobs (results/ holds far more than a confirmation)."""
    tops = sorted({job.name.split("/")[0] for job in study.jobs})
    return load(root, only=None if "." in tops else tops)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m analysis.report", description=__doc__.splitlines()[0])
    parser.add_argument("dir", type=Path, help="a run dir, an evaluation dir or a multirun dir")
    parser.add_argument("--out", type=Path, default=None, help="output dir (default: DIR/report)")
    parser.add_argument("--reference", default=None,
                        help="the reference arm of the ablation comparison (default: one named paper or chain, "
                             "else the first)")
    parser.add_argument("--max-episodes", type=int, default=50, help="recorded episodes read per evaluation")
    parser.add_argument("--no-stills", action="store_true", help="skip the 3D stills")
    parser.add_argument("--against", type=Path, default=None,
                        help="the same jobs evaluated on other episodes (e.g. results/ for results/confirm/eval_seed3):"
                             " a section with each evaluation's success on both")
    args = parser.parse_args(argv)
    try:
        study = load(args.dir, progress=True)
        against = _load_matching(study, args.against) if args.against else None
        path = write(study, args.out or args.dir / "report", reference=args.reference,
                     max_episodes=args.max_episodes, stills=not args.no_stills, against=against)
    except LoadError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"report: {path} and {path.with_suffix('.html')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
