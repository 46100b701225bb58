"""Load a run dir or a multirun dir into tidy pandas tables.

A *job* is one Hydra job dir: a training run (``run.json``, ``config.yaml``, ``train.jsonl``,
``eval/{ppo,apf}/``) or an evaluation run (``metrics.json``, ``episodes.jsonl``, ``config.yaml``).
A multirun dir holds jobs in numbered subdirs; any dir that holds jobs somewhere below it will do.

An *arm* is what the jobs' overrides say differs between them, less the seed (``seed=`` for training,
``eval.seed=`` for evaluations): ``python runners/run.py -m experiment=paper,no_heuristic seed=0,1`` has the
arms ``experiment=paper`` and ``experiment=no_heuristic``, two seeds each. A *group* is one controller
of one arm (``PPO experiment=paper``); a controller whose evaluations are identical in every arm (the APF
of a training sweep that only changes training keys) is one group, ``APF``, and identical evaluations are
counted once (``duplicate`` is true on the others), so they do not pose as independent seeds. A start taken from
another run of the same seed (``chain.init_run=results/ARM/seed2``) names the arm without its ``/seed<S>`` part.

    study = load("multirun/run/2026-12-12_10-00-00")
    study.metrics      # one row per evaluation (job x controller): the job's metrics.json
    study.episodes     # one row per evaluation episode: the job's episodes.jsonl
    study.train        # one row per PPO iteration: the job's train.jsonl
    study.stage_evals  # one row per stage: its quick evaluation (stages/<stage>/eval.json)
    study.selection    # one row per ``chain.select_every`` score (stages/<stage>/selection.json)
    study.rollouts()   # one row per (evaluation, episode, step, UAV), from rollouts.mcap where present
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import yaml
from tqdm.auto import tqdm

SEED_KEY = {"train": "seed", "evaluate": "eval.seed"}
"""The override that names a replicate, by job kind; every other differing override makes an arm."""
NOT_AN_ARM = ("resume", "overwrite", "eval.progress", "run", "sim.threads")
"""Override keys that never define an arm (bookkeeping, the run dir an evaluation reads, the threads it ran on)."""
SENSING_RADIUS = 1.5
"""Horizontal distance within which a tree counts as near a UAV, m (the observation's sensing radius)."""
JOB_PARTS = ("eval", "stages", "policies", "export")
"""Subdirs that are parts of a training job, not jobs of their own."""
REFERENCE_NAMES = ("paper", "chain")
"""Arm names taken as the reference of the ablation comparison when none is given."""
STAGE_DIR = re.compile(r"stage(\d+)_r(\d+)_(?:uav(\d+)|all)$")
"""A stage dir's name (``formation.chain.plan_stages``): index, round, and the learning UAV or ``all``."""
STAGE_COLUMNS = ["job", "arm", "seed", "stage", "round", "uav", "stage_name"]


class LoadError(Exception):
    """A dir that holds no runs, or a file that is missing, truncated or not what it should be."""


@dataclass
class Job:
    """One Hydra job dir."""

    name: str
    """Path relative to the loaded root ("." when the root is the job)."""
    path: Path
    kind: str
    """"train" (runners/run.py) or "evaluate" (runners/evaluate.py)."""
    config: dict
    """The resolved config (config.yaml), nested."""
    overrides: list[str]
    """The command-line overrides of this job (.hydra/overrides.yaml, else run.json)."""
    seed: int | None
    """Training seed (``seed``) of a training job; evaluation seed (``eval.seed``) of an evaluation job."""
    git_commit: str | None
    evals: dict[str, Path] = field(default_factory=dict)
    """Controller name -> the dir holding its metrics.json and episodes.jsonl."""
    arm: str = ""


# ---------------------------------------------------------------------------------------------- files


def read_json(path: Path) -> dict:
    """A JSON file; LoadError naming the file when it is missing, truncated or invalid."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError as err:
        raise LoadError(f"{path}: missing") from err
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise LoadError(f"{path}: truncated or invalid JSON ({err})") from err


def read_jsonl(path: Path) -> list[dict]:
    """A JSON-lines file, one dict per line; LoadError naming the file and line on a bad line."""
    rows = []
    try:
        text = Path(path).read_text()
    except FileNotFoundError as err:
        raise LoadError(f"{path}: missing") from err
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as err:
            raise LoadError(f"{path}: line {i} is truncated or invalid JSON") from err
    return rows


def read_yaml(path: Path):
    """A YAML file; LoadError naming the file when it is missing or invalid."""
    try:
        return yaml.safe_load(Path(path).read_text())
    except FileNotFoundError as err:
        raise LoadError(f"{path}: missing") from err
    except yaml.YAMLError as err:
        raise LoadError(f"{path}: truncated or invalid YAML") from err


def flatten(tree, prefix: str = "") -> dict[str, object]:
    """``{"env": {"dt": 0.1}}`` -> ``{"env.dt": 0.1}``; lists become JSON text so values compare and hash."""
    if isinstance(tree, dict):
        out: dict[str, object] = {}
        for key, value in tree.items():
            out.update(flatten(value, f"{prefix}{key}."))
        return out
    return {prefix.rstrip("."): json.dumps(tree) if isinstance(tree, list) else tree}


# ---------------------------------------------------------------------------------------------- jobs


def _is_job(path: Path) -> str | None:
    if (path / "run.json").exists():
        return "train"
    if (path / "metrics.json").exists() and (path / "config.yaml").exists():
        return "evaluate"
    return None


def _natural(path: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(path))]


def find_job_dirs(root: Path) -> list[Path]:
    """Every job dir at or below ``root``, in natural order (multirun subdirs 0, 1, ..., 10)."""
    root = Path(root)
    if not root.is_dir():
        raise LoadError(f"{root}: not a directory")
    found = []
    for dirpath, dirnames, _ in os.walk(root):
        path = Path(dirpath)
        if _is_job(path):
            found.append(path)
            # a job's own subdirs (eval/, stages/, ...) are parts of it; others may hold more jobs (results/<arm>/seed1)
            dirnames[:] = [d for d in dirnames if d not in JOB_PARTS and not d.startswith(".")]
        else:
            dirnames[:] = [d for d in dirnames if not d.startswith(".")]
    return sorted(found, key=_natural)


def _overrides(path: Path, run_meta: dict | None) -> list[str]:
    hydra_file = path / ".hydra" / "overrides.yaml"
    if hydra_file.exists():
        return [str(o) for o in (read_yaml(hydra_file) or [])]
    return [str(o) for o in (run_meta or {}).get("overrides", [])]


def load_job(path: Path, root: Path) -> Job:
    """Read one job dir's description (not its tables)."""
    kind = _is_job(path)
    if kind is None:
        raise LoadError(f"{path}: not a run dir (no run.json, nor metrics.json with config.yaml)")
    config = read_yaml(path / "config.yaml") if (path / "config.yaml").exists() else {}
    if not isinstance(config, dict):
        raise LoadError(f"{path / 'config.yaml'}: not a config")
    name = "." if path == root else str(path.relative_to(root))
    if kind == "train":
        meta = read_json(path / "run.json")
        evals = {d.name: d for d in sorted((path / "eval").glob("*")) if (d / "metrics.json").exists()}
        return Job(name, path, kind, config, _overrides(path, meta), meta.get("seed", config.get("seed")),
                   meta.get("git_commit"), evals)
    metrics = read_json(path / "metrics.json")
    controller = metrics.get("controller") or config.get("controller", "unknown")
    return Job(name, path, kind, config, _overrides(path, None), config.get("eval", {}).get("seed"),
               metrics.get("git_commit"), {controller: path})


def _key(override: str) -> str:
    return override.lstrip("+~").split("=", 1)[0]


def _arm_override(override: str) -> str:
    """An override as it names an arm: ``chain.init_run`` without a last ``/seed<S>`` (each seed's job starts from the
    same seed's run of the arm it names, so the seeds are one arm)."""
    if _key(override) == "chain.init_run":
        return re.sub(r"/seed\d+/?$", "", override.rstrip("/"))
    return override


def assign_arms(jobs: list[Job]) -> list[str]:
    """Set ``job.arm`` from the overrides that differ between jobs (less seeds and bookkeeping); arm order."""
    kept = []
    for job in jobs:
        seed_key = SEED_KEY[job.kind]
        kept.append([_arm_override(o) for o in job.overrides
                     if _key(o) != seed_key and _key(o) not in NOT_AN_ARM and not _key(o).startswith("hydra")])
    common = set.intersection(*(set(k) for k in kept)) if kept else set()
    for job, overrides in zip(jobs, kept, strict=True):
        job.arm = " ".join(o for o in overrides if o not in common) or "run"
    return list(dict.fromkeys(job.arm for job in jobs))


def differing_keys(jobs: list[Job]) -> dict[str, dict[str, object]]:
    """Resolved config keys whose value differs between arms: key -> {arm: value} (seeds excluded)."""
    per_arm: dict[str, dict[str, object]] = {}
    for job in jobs:
        flat = flatten(job.config)
        flat.pop(SEED_KEY[job.kind], None)
        per_arm.setdefault(job.arm, flat)
    keys = sorted(set().union(*(f.keys() for f in per_arm.values()))) if per_arm else []
    out = {}
    for key in keys:
        values = {arm: flat.get(key) for arm, flat in per_arm.items()}
        if len({json.dumps(v, sort_keys=True, default=str) for v in values.values()}) > 1:
            out[key] = values
    return out


# ---------------------------------------------------------------------------------------------- study


METRIC_COLUMNS = ("success_rate", "path_cost_mean", "stability_mean", "steps_mean", "stability_all_mean",
                  "min_clearance_mean", "timeout_rate", "seconds_mean", "episodes")


def stage_tables(path: Path) -> tuple[list[dict], list[dict]]:
    """The quick evaluations and selection scores of one training job's stages, in stage order: one row per
    stage (``success_rate``, ``episodes``, ``first_episode``, ``kept_iteration``: the iteration of the policy
    selection kept, 0 its start, None without selection) and one per score (``iteration``, ``success_rate``,
    ``kept``: the score of the policy the stage kept). ``uav`` is None where every UAV learns."""
    evals, scores = [], []
    dirs = [(m, d) for d in (path / "stages").glob("stage*") if (m := STAGE_DIR.match(d.name)) and d.is_dir()]
    for m, d in sorted(dirs, key=lambda x: int(x[0].group(1))):
        stage = {"stage": int(m.group(1)), "round": int(m.group(2)),
                 "uav": int(m.group(3)) if m.group(3) is not None else None, "stage_name": d.name}
        best = None
        if (d / "selection.json").exists():
            record = read_json(d / "selection.json")
            best = (record.get("best") or {}).get("iteration")
            scores += [stage | {"iteration": r["iteration"], "success_rate": r["success_rate"],
                                "kept": r["iteration"] == best} for r in record.get("scores", [])]
        if (d / "eval.json").exists():
            quick = read_json(d / "eval.json")
            evals.append(stage | {"success_rate": quick.get("success_rate"), "episodes": quick.get("episodes"),
                                  "first_episode": quick.get("first_episode", 0), "kept_iteration": best})
    return evals, scores


def metrics_row(metrics: dict) -> dict:
    """A metrics.json flattened into one table row: ``x_ci95`` -> ``x_lo``, ``x_hi``; collision_rate -> per cause."""
    row: dict[str, object] = {"eval_seed": metrics.get("seed"), "split": metrics.get("split")}
    for key, value in metrics.items():
        if key.endswith("_ci95"):
            base = key.removesuffix("_ci95").removesuffix("_mean")
            lo, hi = value if value else (None, None)
            row[f"{base}_lo"], row[f"{base}_hi"] = _num(lo), _num(hi)
        elif key == "collision_rate":
            row.update({f"collision_{cause}": rate for cause, rate in value.items()})
        elif key not in ("seed", "split", "controller", "git_commit"):
            row[key] = _num(value) if isinstance(value, int | float | None) else value
    return row


def _num(value) -> float:
    return float("nan") if value is None else value


def _digest(rows: list[dict]) -> str:
    return hashlib.sha1(json.dumps(rows, sort_keys=True).encode()).hexdigest()[:12]


@dataclass
class Study:
    """The tables of one run or sweep. Every table carries ``job``, ``arm`` and ``seed``; evaluation tables
    also ``controller`` and ``group``."""

    root: Path
    jobs: list[Job]
    arms: list[str]
    job_table: pd.DataFrame
    """One row per job: job, kind, arm, seed, git_commit, overrides, path."""
    metrics: pd.DataFrame
    """One row per evaluation (job x controller): metrics.json, with ``x_lo``, ``x_hi`` for each interval."""
    episodes: pd.DataFrame
    """One row per evaluation episode (episodes.jsonl); ``seed`` is the job's, ``eval_seed`` the episodes'."""
    train: pd.DataFrame
    """One row per PPO iteration (train.jsonl): stage, uav, round, learner steps, reward and its terms, rates."""
    stage_evals: pd.DataFrame
    """One row per stage with a quick evaluation (stages/<stage>/eval.json): stage, round, uav, stage_name,
    success_rate, episodes, first_episode, kept_iteration (selection's kept iteration; None without selection)."""
    selection: pd.DataFrame
    """One row per selection score (stages/<stage>/selection.json): stage, round, uav, stage_name, iteration,
    success_rate, kept."""
    differing: dict[str, dict[str, object]]
    """Config keys that differ between arms: key -> {arm: value}."""
    groups: list[str]
    """Group labels (controller and arm) in report order."""

    def evaluations(self) -> pd.DataFrame:
        """metrics without the duplicate evaluations (an APF evaluated identically by every job counts once)."""
        return self.metrics[~self.metrics["duplicate"]]

    def unique_episodes(self) -> pd.DataFrame:
        return self.episodes[~self.episodes["duplicate"]]

    def rollout_files(self) -> pd.DataFrame:
        """One row per evaluation with a recording: job, controller, group, arm, seed, mcap, rrd (paths or None)."""
        rows = []
        for _, m in self.evaluations().iterrows():
            d = Path(m["eval_dir"])
            mcap, rrd = d / "rollouts.mcap", d / "rollouts.rrd"
            if mcap.exists() or rrd.exists():
                rows.append({k: m[k] for k in ("job", "controller", "group", "arm", "seed")}
                            | {"dir": str(d), "mcap": str(mcap) if mcap.exists() else None,
                               "rrd": str(rrd) if rrd.exists() else None})
        return pd.DataFrame(rows, columns=["job", "controller", "group", "arm", "seed", "dir", "mcap", "rrd"])

    def rollouts(self, max_episodes: int | None = None, progress: bool = False) -> pd.DataFrame:
        """Per-step rollouts of every evaluation with a rollouts.mcap: one row per (evaluation, episode, step,
        UAV), with the job's labels (see :func:`load_rollouts` for the columns). Empty when none is recorded."""
        files = self.rollout_files().dropna(subset=["mcap"])
        frames = []
        for _, f in tqdm(list(files.iterrows()), desc="rollouts", disable=None if progress else True):
            steps = load_rollouts(f["mcap"], max_episodes=max_episodes).steps
            for key in ("job", "controller", "group", "arm", "seed"):
                steps.insert(0, key, f[key])
            frames.append(steps)
        labels = ["seed", "arm", "group", "controller", "job"][::-1]
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=[*labels, *ROLLOUT_COLUMNS])


def _group_labels(metrics: pd.DataFrame, arms: list[str]) -> pd.DataFrame:
    """Add ``group`` and ``duplicate`` to the evaluations table (see the module docstring)."""
    metrics = metrics.copy()
    metrics["duplicate"] = metrics.duplicated(subset=["arm", "controller", "digest"])
    metrics["group"] = ""
    for controller in dict.fromkeys(metrics["controller"]):
        rows = metrics["controller"] == controller
        digests = {arm: frozenset(metrics.loc[rows & (metrics["arm"] == arm), "digest"]) for arm in arms}
        digests = {a: d for a, d in digests.items() if d}
        name = controller.upper()
        # a trained policy always belongs to its arm, even where two arms happen to fly alike
        if len(arms) == 1 or (controller != "ppo" and len(set(digests.values())) == 1):
            metrics.loc[rows, "group"] = name
            metrics.loc[rows, "duplicate"] = metrics.loc[rows].duplicated(subset=["digest"])
        else:
            for arm in digests:
                label = " ".join(o for o in arm.split(" ") if _key(o) != "controller") or arm
                metrics.loc[rows & (metrics["arm"] == arm), "group"] = f"{name} {label}"
    return metrics


def load(root: str | Path, progress: bool = False, only: list[str] | None = None) -> Study:
    """Load every job at or below ``root`` (with ``only``, below those of its folders that exist: jobs keep their
    names relative to ``root``); LoadError when there is none or a file is truncated."""
    root = Path(root)
    if only is None:
        dirs = find_job_dirs(root)
    else:
        dirs = sorted({d for top in only if (root / top).is_dir() for d in find_job_dirs(root / top)}, key=_natural)
    if not dirs:
        raise LoadError(f"{root}: holds no runs (no run.json, nor metrics.json with config.yaml, at or below it)")
    jobs = [load_job(d, root) for d in dirs]
    arms = assign_arms(jobs)
    job_rows, metric_rows, episode_frames, train_frames, stage_rows, selection_rows = [], [], [], [], [], []
    for job in tqdm(jobs, desc="jobs", disable=None if progress else True):
        labels = {"job": job.name, "arm": job.arm, "seed": job.seed}
        job_rows.append(labels | {"kind": job.kind, "git_commit": job.git_commit,
                                  "overrides": " ".join(job.overrides), "path": str(job.path)})
        for controller, d in job.evals.items():
            metrics = read_json(d / "metrics.json")
            rows = read_jsonl(d / "episodes.jsonl")
            if len(rows) != metrics.get("episodes", len(rows)):
                raise LoadError(f"{d / 'episodes.jsonl'}: {len(rows)} episodes, metrics.json says "
                                f"{metrics.get('episodes')} (truncated?)")
            metric_rows.append(labels | {"controller": controller, "eval_dir": str(d), "digest": _digest(rows)}
                               | metrics_row(metrics))
            frame = pd.DataFrame(rows).rename(columns={"seed": "eval_seed"})
            frame.insert(0, "controller", controller)
            for key, value in reversed(labels.items()):
                frame.insert(0, key, value)
            episode_frames.append(frame)
        if job.kind == "train":
            evals, scores = stage_tables(job.path)
            stage_rows += [labels | row for row in evals]
            selection_rows += [labels | row for row in scores]
        if job.kind == "train" and (job.path / "train.jsonl").exists():
            frame = pd.DataFrame(read_jsonl(job.path / "train.jsonl"))
            for key, value in reversed(labels.items()):
                frame.insert(0, key, value)
            train_frames.append(frame)
    metrics = pd.DataFrame(metric_rows)
    if metrics.empty:
        raise LoadError(f"{root}: its runs hold no evaluation (no metrics.json under eval/)")
    metrics = _group_labels(metrics, arms)
    episodes = pd.concat(episode_frames, ignore_index=True)
    key = ["job", "controller"]
    episodes = episodes.merge(metrics[[*key, "group", "duplicate"]], on=key, how="left")
    groups = _order_groups(metrics, arms)
    train = pd.concat(train_frames, ignore_index=True) if train_frames else pd.DataFrame()
    if not train.empty:
        train["stage_label"] = [f"stage {s}: UAV {u}, round {r}"
                                for s, u, r in zip(train["stage"], train["uav"], train["round"], strict=True)]
    stage_evals = pd.DataFrame(stage_rows, columns=[*STAGE_COLUMNS, "success_rate", "episodes", "first_episode",
                                                    "kept_iteration"])
    selection = pd.DataFrame(selection_rows, columns=[*STAGE_COLUMNS, "iteration", "success_rate", "kept"])
    return Study(root, jobs, arms, pd.DataFrame(job_rows), metrics, episodes, train, stage_evals, selection,
                 differing_keys(jobs), groups)


def _order_groups(metrics: pd.DataFrame, arms: list[str]) -> list[str]:
    order = {"ppo": 0}
    rank = {g: (order.get(c, 1), c, arms.index(a)) for g, c, a in
            zip(metrics["group"], metrics["controller"], metrics["arm"], strict=True)}
    return sorted(dict.fromkeys(metrics["group"]), key=lambda g: rank[g])


def default_reference(study: Study) -> str:
    """The reference group of the ablation comparison: the first PPO group whose arm is named paper or chain
    (``experiment=paper``, ``chain``), else the first group."""
    for group in study.groups:
        arm = study.metrics.loc[study.metrics["group"] == group, "arm"].iloc[0]
        names = {arm, *(o.split("=", 1)[-1] for o in arm.split(" "))}
        if names & set(REFERENCE_NAMES):
            return group
    return study.groups[0]


def resolve_group(study: Study, name: str) -> str:
    """A group label from a user's ``--reference``: a group label (``APF``, ``PPO experiment=paper``), an arm
    label (``experiment=paper``), an arm's value (``paper``) or, for a trained policy, the top folder of its jobs
    (``chain_best`` in results/); case does not matter."""
    wanted = name.strip().lower()
    for group in study.groups:
        rows = study.metrics[study.metrics["group"] == group]
        arm = rows["arm"].iloc[0]
        names = {group, arm, *(o.split("=", 1)[-1] for o in arm.split(" "))}
        if (rows["controller"] == "ppo").all():
            names |= {job.split("/")[0] for job in rows["job"]} - {"."}
        if wanted in {n.lower() for n in names}:
            return group
    raise LoadError(f"--reference {name!r}: no such arm; groups: {', '.join(study.groups)}")


# ---------------------------------------------------------------------------------------------- rollouts


ROLLOUT_COLUMNS = ["episode", "step", "time", "uav", "x", "y", "z", "x_des", "y_des", "z_des", "error", "stability",
                   "reward", "collided", "trees_near"]


@dataclass
class Rollout:
    """The episodes of one rollouts.mcap."""

    episodes: pd.DataFrame
    """One row per episode: /episode/start (seed, dt, number of trees) joined with /episode/end (steps, success,
    collision, path_cost, stability, reached)."""
    steps: pd.DataFrame
    """One row per (episode, step, UAV): position x, y, z and formation slot x_des, y_des, z_des (m), error =
    |p - p_des| (m), stability = 1 / (1 + error), reward (null when not recorded), collided, trees_near = trees
    within :data:`SENSING_RADIUS` horizontally."""
    trees: dict[int, np.ndarray]
    """Episode -> tree centres, shape (K, 2), m."""


def load_rollouts(path: str | Path, max_episodes: int | None = None) -> Rollout:
    """Read one rollouts.mcap (channels /episode/start, /uav/state, /episode/end; JSON messages)."""
    from mcap.reader import make_reader

    path = Path(path)
    starts, ends, states = {}, {}, {}
    try:
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(
                    topics=["/episode/start", "/uav/state", "/episode/end"], log_time_order=True):
                data = json.loads(message.data)
                episode = int(data["episode"])
                if max_episodes is not None and episode not in starts and len(starts) >= max_episodes:
                    continue
                if channel.topic == "/episode/start":
                    starts[episode] = data
                elif channel.topic == "/episode/end":
                    ends[episode] = data
                else:
                    states.setdefault(episode, []).append(data)
    except FileNotFoundError as err:
        raise LoadError(f"{path}: missing") from err
    except Exception as err:  # noqa: BLE001 - the mcap reader raises many types on a cut file
        raise LoadError(f"{path}: truncated or unreadable MCAP ({type(err).__name__}: {err})") from err
    trees = {e: np.asarray(s.get("trees", []), dtype=float).reshape(-1, 2) for e, s in starts.items()}
    frames = [_episode_steps(e, states[e], trees.get(e, np.zeros((0, 2)))) for e in sorted(states)]
    steps = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=ROLLOUT_COLUMNS)
    rows = []
    for e in sorted(set(starts) | set(ends)):
        s, end = starts.get(e, {}), ends.get(e, {})
        rows.append({"episode": e, "seed": s.get("seed"), "dt": s.get("dt"), "trees": len(trees.get(e, []))}
                    | {k: v for k, v in end.items() if k != "episode"})
    return Rollout(pd.DataFrame(rows), steps, trees)


def _episode_steps(episode: int, states: list[dict], trees: np.ndarray) -> pd.DataFrame:
    states = sorted(states, key=lambda s: s["step"])
    pos = np.asarray([s["position"] for s in states], dtype=float)  # (T, N, 3)
    des = np.asarray([s["desired"] for s in states], dtype=float)  # (T, N, 3)
    steps_n, uavs = pos.shape[:2]
    error = np.linalg.norm(pos - des, axis=-1)
    near = (np.linalg.norm(pos[:, :, None, :2] - trees[None, None], axis=-1) <= SENSING_RADIUS).sum(-1) \
        if len(trees) else np.zeros((steps_n, uavs), dtype=int)
    reward = np.asarray([_per_uav(s.get("reward"), uavs, np.nan) for s in states], dtype=float)
    collided = np.asarray([_per_uav(s.get("collided"), uavs, False) for s in states], dtype=object)
    step = np.repeat([s["step"] for s in states], uavs)
    time = np.repeat([s.get("time", np.nan) for s in states], uavs)
    return pd.DataFrame({
        "episode": episode, "step": step, "time": time, "uav": np.tile(np.arange(uavs), steps_n),
        "x": pos[..., 0].ravel(), "y": pos[..., 1].ravel(), "z": pos[..., 2].ravel(),
        "x_des": des[..., 0].ravel(), "y_des": des[..., 1].ravel(), "z_des": des[..., 2].ravel(),
        "error": error.ravel(), "stability": (1.0 / (1.0 + error)).ravel(), "reward": reward.ravel(),
        "collided": collided.ravel(), "trees_near": near.ravel()})


def _per_uav(value, uavs: int, missing) -> list:
    if value is None:
        return [missing] * uavs
    if isinstance(value, list):
        return [missing if v is None else v for v in value]
    return [value] * uavs
