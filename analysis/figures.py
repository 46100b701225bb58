"""Matplotlib figures of a :class:`analysis.load.Study`; each function returns a pyplot Figure (shown by a
notebook's inline backend; the report saves and closes it under the Agg backend).

Training figures take ``Study.train``; evaluation figures ``Study.unique_episodes()``; stability figures
the per-step table of ``Study.rollouts()``.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd
from matplotlib.figure import Figure

from . import stats

ROOT = Path(__file__).resolve().parent.parent
TRAIN_CURVES = (("mean_reward", "mean reward per episode"), ("success_rate", "success rate"),
                ("episode_length", "episode length, steps"))
CAUSES = ("tree", "uav", "ground", "invalid_action")


def _stage_lines(ax, train: pd.DataFrame, column: str) -> None:
    """One line per (seed, stage) over total learner steps, coloured by stage."""
    cmap = plt.get_cmap("viridis")
    stages = sorted(train["stage"].unique())
    for (seed, stage), frame in train.groupby(["seed", "stage"]):
        frame = frame.dropna(subset=[column])
        if frame.empty:
            continue
        color = cmap(stages.index(stage) / max(1, len(stages) - 1))
        label = frame["stage_label"].iloc[0] if seed == train["seed"].iloc[0] else None
        ax.plot(frame["total_learner_steps"], frame[column], marker=".", color=color, label=label, alpha=0.8)


def training_curves(train: pd.DataFrame, arm: str) -> Figure:
    """Reward, success rate and episode length per stage over the chain's learner steps, one arm (seeds as
    separate lines of the same colour)."""
    frame = train[train["arm"] == arm]
    fig, axes = plt.subplots(1, len(TRAIN_CURVES), figsize=(13, 3.4), layout="constrained")
    for ax, (column, title) in zip(axes, TRAIN_CURVES, strict=True):
        if column in frame:
            _stage_lines(ax, frame, column)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("learner steps (whole chain)")
    _legend(fig, axes[0])
    fig.suptitle(f"training: {arm}", fontsize=11)
    return fig


def reward_terms(train: pd.DataFrame, arm: str) -> Figure:
    """Each reward term (R_obs, R_pc, R_fc, R_vs: sum per finished episode) per stage over learner steps."""
    frame = train[train["arm"] == arm]
    terms = [c for c in frame.columns if c.startswith("R_")] or ["mean_reward"]
    fig, axes = plt.subplots(1, len(terms), figsize=(3.3 * len(terms), 3.2), layout="constrained", squeeze=False)
    for ax, term in zip(axes[0], terms, strict=True):
        _stage_lines(ax, frame, term)
        ax.set_title(term, fontsize=10)
        ax.set_xlabel("learner steps")
    _legend(fig, axes[0][0])
    fig.suptitle(f"reward terms per episode: {arm}", fontsize=11)
    return fig


def chain_stages(train: pd.DataFrame, column: str = "mean_reward") -> Figure:
    """The chain's stages side by side: one panel per stage, ``column`` over the stage's own learner steps,
    one line per arm (mean over seeds)."""
    stages = sorted(train["stage"].unique())
    fig, axes = plt.subplots(1, len(stages), figsize=(max(4, 2.6 * len(stages)), 3), layout="constrained",
                             squeeze=False, sharey=True)
    for ax, stage in zip(axes[0], stages, strict=True):
        frame = train[train["stage"] == stage]
        for arm, rows in frame.groupby("arm", sort=False):
            mean = rows.groupby("learner_steps")[column].mean().dropna()
            ax.plot(mean.index, mean.to_numpy(), marker=".", label=arm)
        ax.set_title(frame["stage_label"].iloc[0], fontsize=9)
        ax.set_xlabel("learner steps (stage)")
    axes[0][0].set_ylabel(column)
    _legend(fig, axes[0][0])
    return fig


def stage_quick_evals(stage_evals: pd.DataFrame) -> Figure:
    """The quick evaluation after each stage (``Study.stage_evals``), one line per job (colour: arm, line style:
    seed); a filled marker where ``chain.select_every`` kept a later policy than the stage's start, an open one
    where the stage kept its start or did not select."""
    fig, ax = plt.subplots(figsize=(9, 3.6), layout="constrained")
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ("-", "--", ":", "-.")
    arms = list(dict.fromkeys(stage_evals["arm"]))
    for i, ((_, arm, seed), rows) in enumerate(stage_evals.groupby(["job", "arm", "seed"], sort=False,
                                                                   dropna=False)):
        rows = rows.sort_values("stage")
        color, style = colors[arms.index(arm) % len(colors)], styles[i % len(styles)]
        ax.plot(rows["stage"], rows["success_rate"], linestyle=style, color=color, label=f"{arm} (seed {seed})")
        later = rows["kept_iteration"].fillna(0) > 0
        ax.scatter(rows["stage"], rows["success_rate"], color=color, s=18,
                   facecolors=[color if f else "none" for f in later])
    ax.set_xlabel("stage")
    ax.set_ylabel("quick evaluation success")
    ax.set_ylim(0, 1.02)
    _legend(fig, ax)
    return fig


def replication(table: pd.DataFrame) -> Figure:
    """Each evaluation's success on the other episodes (x) and on these (y), 95% Wilson bars on both, one colour
    per ``name`` (an arm's folder, or the APF); on the diagonal where the figure held (``stats.replication``)."""
    fig, ax = plt.subplots(figsize=(10, 5.6), layout="constrained")
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, rows) in enumerate(table.groupby("name", sort=False)):
        color = "black" if rows["controller"].iloc[0] != "ppo" else colors[i % len(colors)]
        x, y = rows["other_success"], rows["success"]
        ax.errorbar(x, y, xerr=[x - rows["other_success_lo"], rows["other_success_hi"] - x],
                    yerr=[y - rows["success_lo"], rows["success_hi"] - y],
                    fmt="o" if color != "black" else "s", color=color, ms=4, lw=0.8, capsize=2, label=name)
    lo = min(table["other_success_lo"].min(), table["success_lo"].min(), 1.0)
    ax.plot([lo, 1], [lo, 1], color="grey", lw=0.8, ls="--")
    ax.set_aspect("equal")
    ax.set_xlabel(f"success, eval seed {distinct(table['other_eval_seed'])}")
    ax.set_ylabel(f"success, eval seed {distinct(table['eval_seed'])}")
    _legend(fig, ax)
    return fig


def collision_causes(summary: pd.DataFrame) -> Figure:
    """Share of episodes per outcome (success, each collision cause, time-out) per group, stacked bars."""
    fig, ax = plt.subplots(figsize=(8, 0.55 * len(summary) + 1.4), layout="constrained")
    left = pd.Series(0.0, index=summary.index)
    parts = [("success", "success")] + [(f"collision_{c}", f"collision: {c}") for c in CAUSES] + \
        [("timeout", "time-out")]
    for column, label in parts:
        values = summary[column] if column in summary else pd.Series(0.0, index=summary.index)
        ax.barh(summary["group"], values, left=left, label=label)
        left = left + values.fillna(0)
    ax.set_xlim(0, 1)
    ax.set_xlabel("share of evaluation episodes")
    ax.invert_yaxis()
    ax.legend(ncol=3, fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0))
    return fig


def stability_distribution(episodes: pd.DataFrame) -> Figure:
    """Per-episode formation stability score per group (all episodes, and the successful ones), box plots."""
    groups = list(dict.fromkeys(episodes["group"]))
    fig, ax = plt.subplots(figsize=(max(5, 1.9 * len(groups)), 3.4), layout="constrained")
    data = [episodes.loc[episodes["group"] == g, "stability"].dropna() for g in groups]
    ok = [episodes.loc[(episodes["group"] == g) & episodes["success"].astype(bool), "stability"].dropna()
          for g in groups]
    pos = range(len(groups))
    ax.boxplot(data, positions=[p - 0.18 for p in pos], widths=0.3, patch_artist=True,
               boxprops={"facecolor": "#9ecae1"})
    if any(len(o) for o in ok):
        ax.boxplot([o if len(o) else [float("nan")] for o in ok], positions=[p + 0.18 for p in pos], widths=0.3,
                   patch_artist=True, boxprops={"facecolor": "#fdae6b"})
    ax.set_xticks(list(pos), groups, fontsize=8, rotation=10)
    ax.set_ylabel("stability score per episode")
    ax.set_title("blue: all episodes, orange: successful episodes", fontsize=9)
    return fig


def stability_over_time(steps: pd.DataFrame) -> Figure:
    """Formation stability 1 / (1 + |p - p_des|) per UAV over the steps of an episode (mean over episodes),
    one panel per group."""
    table = stats.stability_over_time(steps)
    groups = list(dict.fromkeys(steps["group"]))
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 3.2), layout="constrained",
                             squeeze=False, sharey=True)
    for ax, group in zip(axes[0], groups, strict=True):
        for uav, frame in table[table["group"] == group].groupby("uav"):
            ax.plot(frame["step"], frame["stability"], label=f"UAV {uav}", lw=1)
        ax.set_title(group, fontsize=10)
        ax.set_xlabel("step")
    axes[0][0].set_ylabel("stability (mean over episodes)")
    _legend(fig, axes[0][0])
    return fig


def stability_vs_trees(steps: pd.DataFrame) -> Figure:
    """Stability against the number of trees within 1.5 m of the UAV, mean and 95% t interval across episodes."""
    table = stats.stability_by_trees(steps)
    fig, ax = plt.subplots(figsize=(6, 3.4), layout="constrained")
    for group, frame in table.groupby("group", sort=False):
        err = [(frame["stability"] - frame["lo"]).fillna(0), (frame["hi"] - frame["stability"]).fillna(0)]
        ax.errorbar(frame["trees_near"], frame["stability"], yerr=err, marker="o", capsize=3, label=group)
    ax.set_xlabel("trees within 1.5 m")
    ax.set_ylabel("stability per UAV-step")
    ax.legend(fontsize=8)
    return fig


def first_to_lose(steps: pd.DataFrame, threshold: float = 0.5) -> Figure:
    """How often each UAV slot is the first whose formation error exceeds ``threshold`` (m) in an episode."""
    table = stats.first_to_lose_formation(steps, threshold)
    uavs = sorted(steps["uav"].unique())
    groups = list(dict.fromkeys(steps["group"]))
    fig, ax = plt.subplots(figsize=(6, 3.2), layout="constrained")
    width = 0.8 / max(1, len(groups))
    for i, group in enumerate(groups):
        counts = table[table["group"] == group]["uav"].value_counts().reindex(uavs, fill_value=0)
        ax.bar([u + (i - (len(groups) - 1) / 2) * width for u in uavs], counts.to_numpy(), width, label=group)
    ax.set_xticks(uavs)
    ax.set_xlabel("UAV slot")
    ax.set_ylabel(f"episodes in which it is first over {threshold} m")
    ax.legend(fontsize=8)
    return fig


def screenshot(rrd_dir: Path, out: Path, timeout: float = 90) -> str | None:
    """A 3D still of a recording by ``runners/replay.py <dir> --screenshot out.png``; None when it worked,
    else a one-line reason (no replay script, no renderer, an error)."""
    script = ROOT / "runners" / "replay.py"
    if not script.exists():
        return "no renderer: runners/replay.py is not in this build"
    try:
        proc = subprocess.run([sys.executable, str(script), str(rrd_dir), "--screenshot", str(out)],
                              capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return f"the renderer took more than {timeout:.0f} s"
    if proc.returncode != 0 or not Path(out).exists():
        lines = [ln for ln in (proc.stderr or proc.stdout).strip().splitlines() if ln.strip()]
        return f"the renderer failed: {lines[-1] if lines else f'exit code {proc.returncode}'}"
    return None


def distinct(column: pd.Series) -> str:
    """The distinct values of a column in order of appearance, comma-separated."""
    return ", ".join(str(v) for v in dict.fromkeys(column))


def _legend(fig: Figure, ax) -> None:
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right upper", fontsize=7)
