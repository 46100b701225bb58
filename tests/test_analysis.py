"""analysis/: loaders, intervals, the report and the notebooks, on a tiny multirun made here (2 arms x 2 seeds)."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats
import yaml

from analysis import curve, report, stats
from analysis.load import LoadError, load, load_rollouts

ROOT = Path(__file__).resolve().parent.parent
TINY = ["env.num_uavs=3", "chain.order=[1,0]", "chain.rounds=0", "chain.steps_per_stage=384", "ppo.num_envs=16",
        "ppo.num_steps_per_env=8", "chain.stage_eval_episodes=2", "eval.episodes=8", "eval.batch_size=8",
        "env.max_steps=300", "eval.progress=false", "sim.compile=off", "sim.threads=1", "chain.select_every=2"]
"""A chain of 2 stages x 3 PPO iterations on 3 UAVs, 8 evaluation episodes: the APF succeeds in most, in 300
steps; each stage scores its learner at iterations 0, 2 and 3 and keeps the best; a job takes about 10 s on one
core."""


# ---------------------------------------------------------------------------------------------- fixtures


def write_mcap(path: Path, episodes: list[dict], num_uavs: int, seed: int = 0) -> None:
    """A rollouts.mcap after the contract (/episode/start, /uav/state each step from 0, /episode/end), with
    made-up straight flights plus noise: enough to exercise the loaders where runners do not record yet."""
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import Writer

    rng = np.random.default_rng(seed)
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("json", SchemaEncoding.JSONSchema, b"{}")
        channels = {t: writer.register_channel(t, MessageEncoding.JSON, schema)
                    for t in ("/episode/start", "/uav/state", "/episode/end")}
        t_ns = 0

        def put(topic: str, data: dict) -> None:
            nonlocal t_ns
            t_ns += 1_000_000
            writer.add_message(channels[topic], log_time=t_ns, publish_time=t_ns, data=json.dumps(data).encode())

        for e in episodes:
            starts = np.stack([np.zeros(num_uavs), np.arange(num_uavs) - 1.0, np.full(num_uavs, 1.5)], -1)
            targets = starts + [5.5, 0.0, 0.0]
            trees = rng.uniform([0.5, -2], [5, 2], size=(40, 2))
            put("/episode/start", {"episode": e["episode"], "seed": e["seed"], "dt": 0.1, "trees": trees.tolist(),
                                   "starts": starts.tolist(), "targets": targets.tolist(),
                                   "offsets": (starts - starts.mean(0)).tolist(),
                                   "leader_start": starts.mean(0).tolist(), "leader_target": targets.mean(0).tolist()})
            steps = int(e["steps"])
            for k in range(steps + 1):
                desired = starts + (targets - starts) * k / steps
                position = desired + rng.normal(0, 0.05 + 0.3 * k / steps, desired.shape)
                put("/uav/state", {"episode": e["episode"], "step": k, "time": 0.1 * k, "position": position.tolist(),
                                   "velocity": np.zeros_like(position).tolist(), "desired": desired.tolist(),
                                   "reward": None if k == 0 else rng.normal(size=num_uavs).tolist(),
                                   "collided": [False] * num_uavs})
            put("/episode/end", {k: e[k] for k in ("episode", "steps", "success", "collision", "path_cost",
                                                   "stability", "reached")})
        writer.finish()


def run_sweep(out: Path, *args: str, timeout: float = 400) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(ROOT / "runners" / "run.py"), "-m", *args, f"hydra.sweep.dir={out}"],
                          cwd=out.parent, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="session")
def sweep(tmp_path_factory) -> Path:
    """``runners/run.py -m experiment=paper,no_heuristic seed=0,1`` at tiny sizes (basic launcher), with a
    rollouts.mcap in every evaluation dir (ours where the runners write none)."""
    out = tmp_path_factory.mktemp("analysis") / "sweep"
    run_sweep(out, "experiment=paper,no_heuristic", "seed=0,1", *TINY)
    for metrics in sorted(out.glob("*/eval/*/metrics.json")):
        if not (metrics.parent / "rollouts.mcap").exists():
            rows = [json.loads(line) for line in (metrics.parent / "episodes.jsonl").read_text().splitlines()]
            write_mcap(metrics.parent / "rollouts.mcap", rows[:4], num_uavs=3)
    return out


@pytest.fixture(scope="session")
def sweep_report(sweep, tmp_path_factory) -> Path:
    """``python -m analysis.report SWEEP --out OUT`` run as a user would."""
    out = tmp_path_factory.mktemp("report")
    proc = subprocess.run([sys.executable, "-m", "analysis.report", str(sweep), "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def job_metrics(sweep: Path) -> dict[tuple[str, str], dict]:
    return {(p.parent.parent.parent.name, p.parent.name): json.loads(p.read_text())
            for p in sweep.glob("*/eval/*/metrics.json")}


def same(a, b) -> bool:
    if a is None or b is None or (isinstance(a, float) and math.isnan(a)):
        return (a is None or math.isnan(a)) and (b is None or (isinstance(b, float) and math.isnan(b)))
    return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)


# ---------------------------------------------------------------------------------------------- the sweep


def test_every_job_of_the_sweep_describes_itself(sweep):
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert len(jobs) == 4
    for job in jobs:
        meta = json.loads((job / "run.json").read_text())
        overrides = (job / ".hydra" / "overrides.yaml").read_text()
        assert meta["git_commit"] and f"seed={meta['seed']}" in overrides and "experiment=" in overrides
        assert (job / "config.yaml").exists()


def test_loader_finds_arms_seeds_groups_and_the_keys_that_differ(sweep):
    study = load(sweep)
    assert study.arms == ["experiment=paper", "experiment=no_heuristic"]
    assert study.groups == ["PPO experiment=paper", "PPO experiment=no_heuristic", "APF"]
    assert sorted(study.job_table["seed"]) == [0, 0, 1, 1]
    assert study.differing["heuristic.schedule"] == {"experiment=paper": "constant", "experiment=no_heuristic": "off"}
    assert "seed" not in study.differing
    # the APF flies the same 8 episodes in every job: one evaluation, counted once
    assert study.evaluations()["group"].value_counts()["APF"] == 1
    assert len(study.episodes) == 8 * 8 and len(study.unique_episodes()) == 8 * 5
    assert set(study.train["stage"]) == {0, 1} and {"R_obs", "R_pc", "R_fc", "R_vs"} <= set(study.train.columns)

    # per stage: the quick evaluation (eval.json) and the selection scores (selection.json), read back as written
    assert len(study.stage_evals) == 4 * 2 and set(study.stage_evals["uav"]) == {0, 1}
    assert len(study.selection) == 4 * 2 * 3 and set(study.selection["iteration"]) == {0, 2, 3}
    for _, job in study.job_table.iterrows():
        for name in ("stage00_r0_uav1", "stage01_r0_uav0"):
            record = json.loads((Path(job["path"]) / "stages" / name / "selection.json").read_text())
            rows = study.selection[(study.selection["job"] == job["job"]) & (study.selection["stage_name"] == name)]
            assert rows["success_rate"].tolist() == [r["success_rate"] for r in record["scores"]]
            assert rows.loc[rows["kept"], "iteration"].tolist() == [record["best"]["iteration"]]
            quick = json.loads((Path(job["path"]) / "stages" / name / "eval.json").read_text())
            evals = study.stage_evals
            row = evals[(evals["job"] == job["job"]) & (evals["stage_name"] == name)]
            assert row["success_rate"].tolist() == [quick["success_rate"]] and row["episodes"].tolist() == [2]
            assert row["kept_iteration"].tolist() == [record["best"]["iteration"]]


def test_report_numbers_equal_the_jobs_metrics_json(sweep, sweep_report):
    data = json.loads((sweep_report / "report.json").read_text())
    expected = job_metrics(sweep)
    assert len(data["jobs"]) == len(expected) == 8
    for row in data["jobs"]:
        m = expected[(row["job"], row["controller"])]
        for key in ("success_rate", "path_cost_mean", "stability_mean", "steps_mean", "timeout_rate"):
            assert same(row[key], m[key]), key
        assert same(row["success_lo"], m["success_ci95"][0]) and same(row["success_hi"], m["success_ci95"][1])
    md = (sweep_report / "report.md").read_text()
    for m in expected.values():
        lo, hi = m["success_ci95"]
        assert f"{100 * m['success_rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]" in md
    summary = {r["group"]: r for r in data["summary"]}
    apf = expected[("0", "apf")]  # one evaluation: the group's figures are that job's
    for key in ("path_cost", "stability", "steps"):
        assert same(summary["APF"][key], apf[f"{key}_mean"])
        assert same(summary["APF"][f"{key}_lo"], apf[f"{key}_ci95"][0])
    assert same(summary["APF"]["success"], apf["success_rate"])
    for arm, jobs in (("experiment=paper", ("0", "1")), ("experiment=no_heuristic", ("2", "3"))):
        rates = [expected[(j, "ppo")]["success_rate"] for j in jobs]
        assert same(summary[f"PPO {arm}"]["success_seeds"], float(np.mean(rates)))
        assert summary[f"PPO {arm}"]["seeds"] == 2 and summary[f"PPO {arm}"]["episodes"] == 16
    assert data["reference"] == "PPO experiment=paper"
    for text in ("Table 2 layout", "96%", "86%", "88%", "52.25", "0.89", "heuristic.schedule", "Newcombe",
                 "Ablation", "collision"):
        assert text in md
    html = (sweep_report / "report.html").read_text()
    assert "data:image/png;base64," in html and "src='figures/" not in html
    for name in ("training_0.png", "reward_terms_1.png", "collision_causes.png", "stability_trees.png",
                 "first_to_lose.png", "stability_time.png", "stage_quick_evals.png"):
        assert (sweep_report / "figures" / name).stat().st_size > 1000
    study = load(sweep)  # the per-job selection table: later policies kept, of the stages that selected
    for _, job in study.job_table.iterrows():
        scores = study.selection[study.selection["job"] == job["job"]]
        later = scores[scores["kept"] & (scores["iteration"] > 0)]["stage"].nunique()
        head, tail = f"| {job['arm']} | {job['seed']} | 2 | ", f"| {later} of 2 | the same |"
        assert any(line.startswith(head) and line.endswith(tail) for line in md.splitlines())


def test_report_on_a_single_run_and_another_reference(sweep, tmp_path):
    assert report.main([str(sweep / "2"), "--out", str(tmp_path), "--reference", "apf", "--no-stills"]) == 0
    data = json.loads((tmp_path / "report.json").read_text())
    assert data["groups"] == ["PPO", "APF"] and data["reference"] == "APF"
    m = json.loads((sweep / "2" / "eval" / "ppo" / "metrics.json").read_text())
    ppo = next(r for r in data["summary"] if r["group"] == "PPO")
    assert same(ppo["success"], m["success_rate"]) and same(ppo["success_hi"], m["success_ci95"][1])
    success = next(r for r in data["comparison"] if r["metric"] == "success")
    assert success["method"].startswith("Newcombe paired")


def test_report_on_an_evaluation_run_with_its_recording(tmp_path):
    run_dir = tmp_path / "apf"
    proc = subprocess.run([sys.executable, str(ROOT / "runners" / "evaluate.py"), "controller=apf", "eval.episodes=4",
                           "eval.batch_size=4", "env.num_uavs=3", "env.max_steps=300", "eval.progress=false",
                           f"hydra.run.dir={run_dir}"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    if not (run_dir / "rollouts.mcap").exists():
        rows = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines()]
        write_mcap(run_dir / "rollouts.mcap", rows, num_uavs=3)
    assert report.main([str(run_dir), "--out", str(tmp_path / "report"), "--no-stills"]) == 0
    data = json.loads((tmp_path / "report" / "report.json").read_text())
    m = json.loads((run_dir / "metrics.json").read_text())
    assert data["groups"] == ["APF"] and same(data["summary"][0]["stability"], m["stability_mean"])
    steps = load(run_dir).rollouts()
    assert steps["episode"].nunique() == 4 and set(steps["uav"]) == {0, 1, 2}
    assert (tmp_path / "report" / "figures" / "stability_trees.png").exists()


@pytest.mark.parametrize("name", ["stability", "training"])
def test_notebooks_execute_on_the_sweep(sweep, name, tmp_path):
    from analysis.notebooks import execute

    notebook = execute(name, sweep, tmp_path / f"{name}.ipynb", timeout=240)
    outputs = [o for c in notebook.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert sum("image/png" in o.get("data", {}) for o in outputs) >= 3


# ---------------------------------------------------------------------------------------------- bad input


def test_no_runs_or_a_truncated_file_is_one_line_and_exit_2(sweep, tmp_path, capsys):
    assert report.main([str(tmp_path)]) == 2
    assert "holds no runs" in capsys.readouterr().err
    cut = tmp_path / "cut"
    subprocess.run(["cp", "-r", str(sweep / "0"), str(cut)], check=True)
    text = (cut / "eval" / "ppo" / "metrics.json").read_text()
    (cut / "eval" / "ppo" / "metrics.json").write_text(text[: len(text) // 2])
    assert report.main([str(cut)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "metrics.json: truncated" in err
    (cut / "eval" / "ppo" / "metrics.json").write_text(text)
    rows = (cut / "eval" / "apf" / "episodes.jsonl").read_text()
    (cut / "eval" / "apf" / "episodes.jsonl").write_text(rows[:-40])
    assert report.main([str(cut)]) == 2
    assert "episodes.jsonl: line 8 is truncated" in capsys.readouterr().err
    with pytest.raises(LoadError, match="truncated or unreadable MCAP"):
        (tmp_path / "bad.mcap").write_bytes((cut / "eval" / "apf" / "rollouts.mcap").read_bytes()[:500])
        load_rollouts(tmp_path / "bad.mcap")


def test_the_apf_on_a_runs_task_is_the_apf_its_own_evaluation_flew(sweep, tmp_path):
    """``controller=apf run=DIR`` flies the run's env (3 UAVs here, not the default 9) and APF: on the run's own
    episodes it gives the run's APF evaluation, episode for episode, and its config.yaml says so."""
    proc = subprocess.run([sys.executable, str(ROOT / "runners" / "evaluate.py"), "controller=apf",
                           f"run={sweep / '0'}", "eval.episodes=8", "eval.batch_size=8", "eval.progress=false",
                           "sim.compile=off", "sim.threads=1", f"hydra.run.dir={tmp_path / 'apf'}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert ((tmp_path / "apf" / "episodes.jsonl").read_text()
            == (sweep / "0" / "eval" / "apf" / "episodes.jsonl").read_text())
    flown = yaml.safe_load((tmp_path / "apf" / "config.yaml").read_text())  # the config records the env that flew
    assert flown["env"] == yaml.safe_load((sweep / "0" / "config.yaml").read_text())["env"]


def test_confirm_flies_the_committed_arms_on_fresh_episodes_for_the_report(sweep, tmp_path):
    """``results/confirm.sh`` on a results/-like folder (arm/, arm/seed1/) made from the sweep: every job's PPO and
    APF fly eval seed 3, the APF once for the one task, and the report reads the folder as two arms beside one
    APF. An arm it does not hold stops with one line and exit code 2."""
    src, out = tmp_path / "results", tmp_path / "confirm"
    for job in sorted(p for p in sweep.iterdir() if (p / "run.json").exists()):
        meta = json.loads((job / "run.json").read_text())
        arm = "chain_" + next(o.split("=", 1)[1] for o in meta["overrides"] if o.startswith("experiment="))
        dst = src / arm if meta["seed"] == 0 else src / arm / f"seed{meta['seed']}"
        shutil.copytree(job, dst, dirs_exist_ok=True)
    env = {**os.environ, "PY": sys.executable, "SRC": str(src), "OUT": str(out), "RUNS": str(tmp_path / "runs"),
           "ARMS": "chain_paper chain_no_heuristic", "SEEDS": "0 1", "EPISODES": "4",
           "ARGS": "eval.batch_size=4 sim.compile=off sim.threads=1"}
    proc = subprocess.run(["bash", str(ROOT / "results" / "confirm.sh")], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = sorted(out.glob("**/run.json"))
    assert len(jobs) == 4 and len(list((tmp_path / "runs").glob("apf_*"))) == 1
    for job in jobs:
        for controller in ("ppo", "apf"):
            m = json.loads((job.parent / "eval" / controller / "metrics.json").read_text())
            assert (m["seed"], m["episodes"], m["split"], m["controller"]) == (3, 4, "eval", controller)
    data = json.loads((out / "report" / "report.json").read_text())
    assert data["groups"] == ["PPO experiment=no_heuristic", "PPO experiment=paper", "APF"]  # folders in path order
    assert data["reference"] == "PPO experiment=paper"  # the first arm, named by its folder
    apf = next(r for r in data["summary"] if r["group"] == "APF")
    assert apf["episodes"] == 4 and apf["seeds"] == 1
    rows = data["against"]["replication"]  # each evaluation beside the same job's on the sweep's episodes
    assert len(rows) == 5 and {r["controller"] for r in rows} == {"ppo", "apf"}
    for r in rows:
        job = r["job"] if r["controller"] == "ppo" else next(x["job"] for x in rows if x["controller"] == "apf")
        new = json.loads((out / job / "eval" / r["controller"] / "metrics.json").read_text())
        old = json.loads((src / job / "eval" / r["controller"] / "metrics.json").read_text())
        assert (r["eval_seed"], r["other_eval_seed"]) == (3, old["seed"]) and old["seed"] != 3
        assert same(r["success"], new["success_rate"]) and same(r["other_success"], old["success_rate"])
        assert same(r["change"], new["success_rate"] - old["success_rate"])
    bad = subprocess.run(["bash", str(ROOT / "results" / "confirm.sh")], cwd=ROOT, env={**env, "ARMS": "nothing"},
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and bad.stderr.strip().splitlines() == [f"error: unknown arm nothing (no {src}/nothing)"]
    again = [str(out), "--out", str(tmp_path / "r2"), "--no-stills", "--reference", "chain_no_heuristic"]
    assert report.main(again) == 0
    assert json.loads((tmp_path / "r2" / "report.json").read_text())["reference"] == "PPO experiment=no_heuristic"


def test_density_flies_the_arms_at_each_number_of_trees_for_the_curve(sweep, tmp_path):
    """``results/density.sh`` (``results/vary.sh`` for env.num_trees) on a results/-like folder: each job's PPO and
    APF fly each number of trees (recorded in the copied config.yaml), and ``analysis.curve`` reads the folder: every
    evaluation's figures are its metrics.json's, and the difference against the APF is Newcombe's paired one on the
    episodes both flew. A number that is not one, a key that is not env.*, a value that cannot name a folder: exit
    code 2 with one line."""
    src, out = tmp_path / "results", tmp_path / "density"
    for job in sorted(p for p in sweep.iterdir() if (p / "run.json").exists()):
        meta = json.loads((job / "run.json").read_text())
        if "experiment=paper" in meta["overrides"]:
            shutil.copytree(job, src / "chain_paper" / ("" if meta["seed"] == 0 else f"seed{meta['seed']}"))
    env = {**os.environ, "PY": sys.executable, "SRC": str(src), "OUT": str(out), "RUNS": str(tmp_path / "runs"),
           "ARMS": "chain_paper", "SEEDS": "0", "EPISODES": "6", "TREES": "10 30",
           "ARGS": "eval.batch_size=6 sim.compile=off sim.threads=1"}
    proc = subprocess.run(["bash", str(ROOT / "results" / "density.sh")], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads((out / "report" / "curve.json").read_text())
    assert data["key"] == "env.num_trees" and (out / "report" / "figures" / "success.png").exists()
    evals = data["evaluations"]
    assert sorted((r["series"], r["value"]) for r in evals) == [("APF", 10), ("APF", 30), ("chain_paper", 10),
                                                                 ("chain_paper", 30)]
    for r in evals:
        d = out / f"trees{r['value']}" / r["job"].split("/", 1)[1] / "eval" / r["controller"]
        m = json.loads((d / "metrics.json").read_text())
        assert yaml.safe_load((d / "config.yaml").read_text())["env"]["num_trees"] == r["value"]
        assert (m["seed"], m["episodes"]) == (3, 6) and same(r["success"], m["success_rate"])
        if r["controller"] == "ppo":
            a, b = (np.array([json.loads(line)["success"] for line in (d.parent / c / "episodes.jsonl").read_text()
                              .splitlines()]) for c in ("ppo", "apf"))
            counts = [int(x.sum()) for x in (a & b, a & ~b, ~a & b, ~a & ~b)]
            assert np.allclose([r["diff"], r["diff_lo"], r["diff_hi"]], stats.newcombe_paired(*counts))
    for row in data["curve"]:  # one seed: its own figures (the means over seeds: the unit test below)
        mine = [r for r in evals if (r["series"], r["value"]) == (row["series"], row["value"])]
        assert row["seeds"] == len(mine) == 1 and row["interval"] == "Wilson"
        assert same(row["success"], mine[0]["success"]) and same(row["success_lo"], mine[0]["success_lo"])
    bad = subprocess.run(["bash", str(ROOT / "results" / "density.sh")], cwd=ROOT, env={**env, "TREES": "ten"},
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.strip() == "error: TREES: ten is not a number of trees"
    for more, line in (({"KEY": "pattern"}, "error: KEY: 'pattern' is not an env.* key (e.g. KEY=env.pattern) or "
                                            "eval.shield"),
                       ({"KEY": "env.pattern", "VALUES": "v ../x"}, "error: VALUES: '../x' cannot name a folder")):
        bad = subprocess.run(["bash", str(ROOT / "results" / "vary.sh")], cwd=ROOT, env={**env, **more},
                             capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and bad.stderr.strip() == line


def test_apf_tuning_names_its_best_gains_as_overrides_and_retune_checks_its_input(tmp_path):
    """``benchmarks/tune_apf.sh best DIR...`` prints the best-scoring job's gains as apf.* overrides (what
    ``results/retune_apf.sh`` flies); a sweep dir with no finished job, a bad key or value: one line, exit 1 or 2."""
    gains = {"k_slot": 1.2, "k_target": 0.15, "k_tree": 0.05, "tree_influence": 0.1, "escape_gap": 0.05,
             "escape_softness": 0.02, "goal_taper": 0.0}
    for stage, job, rate, k_slot in (("s1", 0, 0.5, 0.4), ("s1", 1, 0.7, 0.8), ("s2", 0, 0.6, 1.6)):
        d = tmp_path / stage / str(job)
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps({"success_rate": rate, "success_ci95": [rate - 0.1, rate + 0.1]}))
        (d / "config.yaml").write_text(yaml.safe_dump({"apf": gains | {"k_slot": k_slot}}))
    env = {**os.environ, "PY": sys.executable}
    best = subprocess.run(["bash", str(ROOT / "benchmarks" / "tune_apf.sh"), "best", str(tmp_path / "s1"),
                           str(tmp_path / "s2")], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert best.returncode == 0, best.stderr
    assert best.stdout.split() == [f"apf.{k}={gains[k] if k != 'k_slot' else 0.8}" for k in gains]
    none = subprocess.run(["bash", str(ROOT / "benchmarks" / "tune_apf.sh"), "best", str(tmp_path / "nothing")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert none.returncode == 1 and none.stderr.strip().startswith("error: no finished sweep job")
    for more, line in (({"KEY": "env.pattern", "VALUES": ""}, "error: VALUES: give the values of env.pattern to tune "
                                                               "the APF at"),
                       ({"KEY": "pattern", "VALUES": "v"}, "error: KEY: 'pattern' is not an env.* key (e.g. "
                                                           "KEY=env.pattern)"),
                       ({"KEY": "eval.shield", "VALUES": "filter"}, "error: KEY: 'eval.shield' is not an env.* key "
                                                                    "(e.g. KEY=env.pattern)")):
        bad = subprocess.run(["bash", str(ROOT / "results" / "retune_apf.sh")], cwd=ROOT, env={**env, **more},
                             capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and bad.stderr.strip() == line


def test_curve_on_a_key_no_evaluation_recorded_is_one_line_and_exit_2(sweep, tmp_path, capsys):
    assert curve.main([str(sweep), "--key", "env.no_such_key", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("config.yaml: has no key env.no_such_key")


# ---------------------------------------------------------------------------------------------- units


def test_curve_means_seeds_with_t_keeps_one_seeds_wilson_and_plots_categories(tmp_path):
    """Two seeds: the mean with Student t (scipy's, by hand); one seed: its own interval and difference; the APF
    first, values in order; a key whose values are names (env.pattern) plots them as categories."""
    def row(series, value, seed, success, diff=math.nan):
        return {"job": f"{value}/{series}", "seed": seed, "controller": "apf" if series == "APF" else "ppo",
                "series": series, "value": value, "eval_seed": 3, "episodes": 100, "success": success,
                "success_lo": success - 0.05, "success_hi": success + 0.01, "tree": 0.1, "timeout": 1 - success - 0.1,
                "diff": diff, "diff_lo": diff - 0.03, "diff_hi": diff + 0.03}
    evals = pd.DataFrame([row("arm", 50, 0, 0.80, 0.05), row("arm", 50, 1, 0.86, 0.11), row("arm", 20, 0, 0.97, 0.0),
                          row("APF", 50, 0, 0.75), row("APF", 20, 0, 0.97)])
    table = curve.curve(evals)
    order = list(zip(table["series"], table["value"], strict=True))
    assert order == [("APF", 20), ("APF", 50), ("arm", 20), ("arm", 50)]
    two = table.iloc[3]
    half = scipy.stats.t.ppf(0.975, 1) * np.std([0.80, 0.86], ddof=1) / math.sqrt(2)
    assert two["interval"] == "t over seeds" and two["seeds"] == 2 and two["per_seed"] == [0.80, 0.86]
    assert np.allclose([two["success"], two["success_lo"], two["success_hi"]], [0.83, 0.83 - half, 0.83 + half])
    assert np.isclose(two["diff"], 0.08) and np.isclose(two["diff_hi"] - two["diff"], half)
    one = table.iloc[2]
    assert one["interval"] == "Wilson"
    assert np.allclose([one["success_lo"], one["success_hi"], one["diff_lo"]], [0.92, 0.98, -0.03])
    cats = evals.assign(value=evals["value"].map({50: "v", 20: "line"}))
    fig = curve.success_figure(curve.curve(cats), cats, "env.pattern")
    assert [t.get_text() for t in fig.axes[0].get_xticklabels()] == ["line", "v"]


def test_rollout_loader_computes_stability_and_trees_near(tmp_path):
    rows = [{"episode": 3, "seed": 7, "steps": 5, "success": True, "collision": "none", "path_cost": 1.0,
             "stability": 0.9, "reached": 2}]
    write_mcap(tmp_path / "r.mcap", rows, num_uavs=2)
    rollout = load_rollouts(tmp_path / "r.mcap")
    steps = rollout.steps
    assert len(steps) == 6 * 2 and list(steps["step"].unique()) == list(range(6))
    err = np.linalg.norm(steps[["x", "y", "z"]].to_numpy() - steps[["x_des", "y_des", "z_des"]].to_numpy(), axis=1)
    np.testing.assert_allclose(steps["stability"], 1 / (1 + err))
    trees = rollout.trees[3]
    for _, r in steps.sample(5, random_state=0).iterrows():
        assert r["trees_near"] == int((np.hypot(trees[:, 0] - r["x"], trees[:, 1] - r["y"]) <= 1.5).sum())
    assert np.isnan(steps.loc[steps["step"] == 0, "reward"]).all()
    assert rollout.episodes.loc[0, "success"] and rollout.episodes.loc[0, "trees"] == 40


def test_first_to_lose_formation_picks_the_earliest_uav():
    import pandas as pd

    steps = pd.DataFrame({"group": "g", "job": "0", "episode": 0, "step": [0, 0, 1, 1, 2, 2], "uav": [0, 1] * 3,
                          "error": [0.1, 0.2, 0.3, 0.6, 0.9, 0.7]})
    first = stats.first_to_lose_formation(steps, threshold=0.5)
    assert first[["uav", "step"]].values.tolist() == [[1, 1]]


def test_steps_to_threshold_uses_the_running_mean_and_says_never():
    import pandas as pd

    fast = {"arm": "a", "seed": 0, "stage": 0, "learner_steps": [100, 200, 300, 400],
            "success_rate": [None, 0.6, 1.0, 1.0]}
    slow = {"arm": "b", "seed": 0, "stage": 0, "learner_steps": [100, 200, 300, 400],
            "success_rate": [0.0, 0.2, 0.2, 0.3]}
    train = pd.concat([pd.DataFrame(fast), pd.DataFrame(slow)])
    out = stats.steps_to_threshold(train, 0.5, window=2).set_index("arm")
    # running means of a: 0 (None counts as 0), 0.3, 0.8, 1.0 -> first at 300; b never reaches 0.5
    assert out.loc["a", "steps"] == 300 and math.isnan(out.loc["b", "steps"])
    assert out.loc["a", "final"] == 1.0 and out.loc["b", "final"] == pytest.approx(0.25)
    with pytest.raises(ValueError):
        stats.steps_to_threshold(train, 1.5)


def test_first_to_collide_names_the_uavs_of_the_first_collision_step():
    import pandas as pd

    steps = pd.DataFrame({"episode": [0] * 6 + [1] * 2, "step": [0, 0, 1, 1, 2, 2, 0, 1], "uav": [0, 1] * 4,
                          "collided": [False, False, False, True, True, True, False, False]})
    first = stats.first_to_collide(steps)
    assert first.values.tolist() == [[0, 1, 1]]  # UAV 1 at step 1; episode 1 has no collision


def test_on_common_successes_compares_only_the_episodes_both_succeeded_in():
    import pandas as pd

    base = {"split": "eval", "eval_seed": 1, "episode": [0, 1, 2, 3]}
    a = pd.DataFrame({**base, "success": [True, True, True, False], "path_cost": [10.0, 12.0, 99.0, 1.0],
                      "stability": [0.8, 0.9, 0.1, 0.0], "steps": [100, 110, 400, 5]})
    b = pd.DataFrame({**base, "success": [True, True, False, True], "path_cost": [11.0, 12.0, 1.0, 50.0],
                      "stability": [0.7, 0.7, 0.0, 0.5], "steps": [150, 150, 5, 300]})
    out = stats.on_common_successes(a, b).set_index("metric")
    assert (out["episodes"] == 2).all()  # episodes 0 and 1
    assert out.loc["path_cost", "difference"] == pytest.approx(-0.5)
    assert out.loc["steps", "a"] == 105 and out.loc["steps", "b"] == 150
    with pytest.raises(ValueError):
        stats.on_common_successes(a, b.iloc[:3])


def test_newcombe_intervals():
    # independent pairs (phi = 0) give the independent interval
    diff, lo, hi = stats.newcombe_paired(25, 25, 25, 25)
    assert diff == 0 and lo < 0 < hi
    d2, lo2, hi2 = stats.newcombe_independent(50, 100, 50, 100)
    assert math.isclose(lo, lo2) and math.isclose(hi, hi2)
    # strongly correlated pairs: a narrower interval than if independent
    diff, lo, hi = stats.newcombe_paired(80, 8, 2, 10)
    _, ilo, ihi = stats.newcombe_independent(88, 100, 82, 100)
    assert math.isclose(diff, 0.06) and lo < 0.06 < hi and hi - lo < ihi - ilo
    assert -1 <= stats.newcombe_paired(0, 0, 10, 0)[1] and stats.newcombe_paired(10, 0, 0, 0)[0] == 0
    d, lo, hi = stats.welch([1.0, 2.0, 3.0], [2.0, 3.0, 4.0])
    assert d == -1 and lo < -1 < hi


def test_trade_counts_kept_and_rescued_episodes_after_a_step():
    import pandas as pd

    def table(success, steps):
        return pd.DataFrame({"split": "eval", "eval_seed": 2, "episode": range(len(steps)), "success": success,
                             "steps": steps, "collision": ["none"] * len(steps)})

    base = table([True, True, True, False, False, False], [100, 350, 400, 500, 500, 120])
    late = table([True, False, True, True, False, False], [100, 500, 380, 450, 500, 120])
    assert stats.trade(late, base) == {"episodes": 6, "base_successes": 3, "kept": 2, "base_failures": 3,
                                       "rescued": 1, "same_before": True}
    out = stats.trade(late, base, after_step=300)  # the failure that ended at step 120 is not counted
    assert out["episodes"] == 4 and out["kept"] == 1 and out["rescued"] == 1 and out["base_failures"] == 2
    assert out["same_before"]
    early_change = table([True, False, True, True, False, True], [100, 500, 380, 450, 500, 200])
    assert not stats.trade(early_change, base, after_step=300)["same_before"]  # it rescued an early failure
    with pytest.raises(ValueError, match="same episodes"):
        stats.trade(late.iloc[:3], base)


def test_slots_near_trees_finds_the_slot_inside_the_tree_hit():
    import pandas as pd

    # one tree at the origin (radius 0.1, UAV radius 0.1: collision under 0.2 m from the axis). UAV 0 flies toward
    # it 0.15 m behind its slot, which lies on the tree's axis at the hit (step 2); UAV 1 stays on its slot, far away.
    rows = []
    for step, x in enumerate([1.0, 0.6, 0.15]):
        rows.append({"episode": 0, "step": step, "uav": 0, "x": x, "y": 0.0, "x_des": x - 0.15, "y_des": 0.0,
                     "error": 0.15, "collided": step == 2})
        rows.append({"episode": 0, "step": step, "uav": 1, "x": 5.0, "y": 5.0, "x_des": 5.0, "y_des": 5.0,
                     "error": 0.0, "collided": False})
    steps = pd.DataFrame(rows)
    out = stats.slots_near_trees(steps, {0: np.zeros((1, 2))}, 0.1, 0.1, near=0.5)
    assert out["tree_hits"] == 1 and out["slot_inside"] == 1.0
    assert out["slot_clearance"] == pytest.approx(-0.2)  # the slot on the axis at the hit
    assert out["error_before"] == 0.15 and out["error"] == pytest.approx(0.075)
    # near a tree (clearance under 0.5 m): UAV 0 at steps 1 and 2 only
    assert out["error_near_trees"] == 0.15 and out["near_share"] == pytest.approx(2 / 6)
    steps.loc[steps["uav"] == 0, ["x_des"]] += 3.0  # the slot far from the tree: not inside
    assert stats.slots_near_trees(steps, {0: np.zeros((1, 2))}, 0.1, 0.1)["slot_inside"] == 0.0


def test_a_target_walled_in_by_trees_is_unreachable_and_a_gap_opens_it():
    from analysis.feasibility import reachable

    target = np.array([3.0, 0.0])
    angles = np.arange(12) * 2 * np.pi / 12
    ring = target + 0.6 * np.stack([np.cos(angles), np.sin(angles)], -1)  # neighbours 0.31 m apart: no way in
    starts = np.array([[0.0, 0.0], [0.0, 1.0]])
    targets = np.array([target, [3.0, 2.0]])
    assert reachable(ring, starts, targets, radius=0.3).tolist() == [False, True]
    # two trees out: a gap of 0.85 m between axes, 0.24 m wider than a UAV needs
    assert reachable(ring[2:], starts, targets, radius=0.3).tolist() == [True, True]
    # one tree out: 0.6 m between axes, under the 0.61 m a UAV needs with the 5 mm margin
    assert reachable(ring[1:], starts, targets, radius=0.3).tolist() == [False, True]
    assert reachable(ring[2:], starts, targets, radius=0.3, margin=0.1).tolist() == [True, True]  # needs 0.8 m
    assert reachable(ring[2:], starts, targets, radius=0.3, margin=0.15).tolist() == [False, True]  # 0.9 m
    assert reachable(np.empty((0, 2)), starts, targets, radius=0.3).all()


def test_a_start_from_the_same_seeds_run_of_another_arm_is_one_arm():
    """``chain.init_run=results/A`` (seed 0) and ``.../A/seed2`` (seed 2) are two seeds of one arm; another start
    is another arm."""
    from analysis.load import Job, assign_arms

    def job(seed: int, init: str) -> Job:
        return Job(f"j{seed}{init}", Path("."), "train", {}, ["experiment=ours", f"chain.init_run={init}",
                                                               f"seed={seed}"], seed, None)

    jobs = [job(0, "results/A"), job(2, "results/A/seed2"), job(1, "results/A/seed1/"), job(0, "results/B")]
    assert assign_arms(jobs) == ["chain.init_run=results/A", "chain.init_run=results/B"]
    assert [j.arm for j in jobs][:3] == ["chain.init_run=results/A"] * 3
    threads = [Job(f"t{s}", Path("."), "train", {}, ["experiment=ours", f"seed={s}", *extra], s, None)
               for s, extra in ((0, ["sim.threads=1"]), (2, []))]  # the threads a job ran on make no arm
    assert assign_arms(threads) == ["run"] and threads[0].arm == threads[1].arm  # one arm: nothing else differs


def test_stage_tables_read_each_stage_dir_in_stage_order_and_mark_the_kept_score(tmp_path):
    from analysis.load import stage_tables

    def stage(name: str, quick: dict | None, scores: list[tuple[int, float]], best: int | None) -> None:
        d = tmp_path / "stages" / name
        d.mkdir(parents=True)
        if quick is not None:
            (d / "eval.json").write_text(json.dumps(quick))
        if scores:
            record = {"scores": [{"iteration": i, "success_rate": r} for i, r in scores],
                      "best": None if best is None else {"iteration": best, "success_rate": dict(scores)[best]}}
            (d / "selection.json").write_text(json.dumps(record))

    stage("stage10_r1_all", {"success_rate": 0.8, "episodes": 200, "first_episode": 2000}, [(0, 0.7), (19, 0.8)], 19)
    stage("stage2_r0_uav4", {"success_rate": 0.5, "episodes": 100}, [(0, 0.5), (19, 0.5)], 0)
    stage("stage3_r0_uav1", None, [], None)  # a stage killed before its quick evaluation
    (tmp_path / "stages" / "stage00_r0_uav1.tmp").mkdir()  # not a stage dir
    evals, scores = stage_tables(tmp_path)
    expected = [(2, 0, 4, 0, 0), (10, 1, None, 2000, 19)]
    assert [(e["stage"], e["round"], e["uav"], e["first_episode"], e["kept_iteration"]) for e in evals] == expected
    assert [(s["stage"], s["iteration"], s["kept"]) for s in scores] == [(2, 0, True), (2, 19, False), (10, 0, False),
                                                                         (10, 19, True)]


def test_paired_compares_evaluations_of_the_same_episodes_and_refuses_others(tmp_path, capsys):
    """``python -m analysis.paired REF A``: A's success with Wilson's interval and its difference against REF with
    Newcombe's paired interval from the episodes each alone flew to success; other episodes: one line, exit 2."""
    from analysis import paired
    from formation.metrics import wilson

    def write(name: str, successes: list[bool], seed: int = 3) -> Path:
        d = tmp_path / name
        d.mkdir()
        rows = [{"episode": i, "seed": seed, "split": "eval", "success": s, "collision": "none" if s else "tree",
                 "timeout": False} for i, s in enumerate(successes)]
        (d / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        return d

    rng = np.random.default_rng(0)
    ref_ok, a_ok = rng.random(200) < 0.8, rng.random(200) < 0.9
    ref, a = write("ref", ref_ok.tolist()), write("a", a_ok.tolist())
    rows = paired.table({"ref": paired.episodes(ref), "a": paired.episodes(a)})
    both, wins, losses = int((a_ok & ref_ok).sum()), int((a_ok & ~ref_ok).sum()), int((~a_ok & ref_ok).sum())
    assert tuple(rows.loc[1, ["diff", "diff_lo", "diff_hi"]]) == stats.newcombe_paired(
        both, wins, losses, 200 - both - wins - losses)
    assert (rows.loc[1, "wins"], rows.loc[1, "losses"]) == (wins, losses) and rows.loc[0, "diff"] == 0.0
    assert tuple(rows.loc[1, ["success_lo", "success_hi"]]) == tuple(wilson(int(a_ok.sum()), 200))
    assert paired.main([str(ref), str(a), "--names", "APF", "policy", "--out", str(tmp_path / "t.md")]) == 0
    assert "| policy |" in capsys.readouterr().out and "| policy |" in (tmp_path / "t.md").read_text()
    other = write("other", a_ok.tolist(), seed=4)
    for argv, message in (([str(ref), str(other)], "flew other episodes"), ([str(ref), str(tmp_path)], "no episodes"),
                          ([str(ref), str(a), "--names", "x"], "--names")):
        proc = subprocess.run([sys.executable, "-m", "analysis.paired", *argv], capture_output=True, text=True,
                              cwd=ROOT, timeout=120)
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and message in proc.stderr, \
            proc.stderr


def test_ensemble_flies_an_arms_seeds_as_one_policy_and_pairs_it_with_each_seed_and_the_apf(sweep, tmp_path):
    """``results/ensemble.sh`` on a results/-like folder of two training seeds: one evaluation of the ensemble on the
    episodes the seeds flew, and ``paired.md`` with the APF, each seed and the ensemble, whose differences are
    Newcombe's on the episodes; one seed, or an eval seed without the seeds' evaluations: one line, exit 2."""
    src, out = tmp_path / "results", tmp_path / "ensemble"
    for job in sorted(p for p in sweep.iterdir() if (p / "run.json").exists()):
        meta = json.loads((job / "run.json").read_text())
        if "experiment=paper" in meta["overrides"]:
            shutil.copytree(job, src / "chain_paper" / ("" if meta["seed"] == 0 else f"seed{meta['seed']}"))
    seed = json.loads((src / "chain_paper" / "eval" / "ppo" / "metrics.json").read_text())["seed"]
    env = {**os.environ, "PY": sys.executable, "SRC": str(src), "OUT": str(out), "RUNS": str(tmp_path / "runs"),
           "ARMS": "chain_paper", "SEEDS": "0 1", "EVAL_SEEDS": str(seed), "TRAIN_EVAL_SEED": str(seed),
           "EPISODES": "8", "ARGS": "eval.batch_size=8 sim.compile=off sim.threads=1"}
    script = str(ROOT / "results" / "ensemble.sh")
    proc = subprocess.run(["bash", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    dst = out / f"eval_seed{seed}" / "chain_paper"
    m = json.loads((dst / "metrics.json").read_text())
    assert (m["seed"], m["episodes"], m["controller"]) == (seed, 8, "ppo")
    assert yaml.safe_load((dst / "config.yaml").read_text())["ensemble"] == [str(src / "chain_paper" / "seed1")]
    lines = [r for r in (dst / "paired.md").read_text().splitlines() if r.startswith("| ") and "---" not in r][1:]
    assert [r.split(" | ")[0] for r in lines] == ["| APF", "| seed 0", "| seed 1", "| ensemble"]
    a, b = (np.array([json.loads(line)["success"] for line in p.read_text().splitlines()])
            for p in (dst / "episodes.jsonl", src / "chain_paper" / "eval" / "apf" / "episodes.jsonl"))
    diff, lo, hi = stats.newcombe_paired(*[int(x.sum()) for x in (a & b, a & ~b, ~a & b, ~a & ~b)])
    assert f"{100 * diff:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]" in lines[-1]
    for more, line in (({"SEEDS": "0"}, "error: SEEDS: an ensemble needs two training seeds or more, got '0'"),
                       ({"EVAL_SEEDS": "7"}, f"error: {src}/confirm/eval_seed7/chain_paper/eval: no evaluation of "
                                             "eval seed 7 (EVAL_SEED=7 ARMS=chain_paper bash results/confirm.sh "
                                             "first)")):
        bad = subprocess.run(["bash", script], cwd=ROOT, env={**env, **more}, capture_output=True, text=True,
                             timeout=60)
        assert bad.returncode == 2 and bad.stderr.strip() == line, bad.stderr


def test_curve_against_a_baseline_value_pairs_each_series_with_itself():
    """--baseline: each evaluation against the same series and training seed at the baseline value, on the same
    episodes (Newcombe, by the counts), the mean over seeds with t; an absent baseline is a LoadError."""
    succ = {("none", 0): [1, 1, 0, 0, 1], ("filter", 0): [1, 1, 1, 0, 1], ("none", 1): [1, 0, 0, 1, 1],
            ("filter", 1): [1, 1, 1, 1, 1], ("none", "apf"): [1, 0, 1, 0, 1], ("filter", "apf"): [1, 0, 1, 0, 0]}
    evals, episodes = [], []
    for (value, seed), flags in succ.items():
        apf = seed == "apf"
        job = f"shield_{value}/{'x' if apf else 'arm'}/seed{0 if apf else seed}"
        controller = "apf" if apf else "ppo"
        evals.append({"job": job, "seed": 0 if apf else seed, "controller": controller,
                      "series": "APF" if apf else "arm", "value": value, "eval_seed": 3, "episodes": 5,
                      "success": np.mean(flags), "success_lo": 0.0, "success_hi": 1.0, "tree": 0.0, "timeout": 0.0,
                      "diff": 0.0, "diff_lo": 0.0, "diff_hi": 0.0})
        episodes += [{"job": job, "controller": controller, "split": "eval", "eval_seed": 3, "episode": k,
                      "success": bool(f)} for k, f in enumerate(flags)]
    evals, episodes = pd.DataFrame(evals), pd.DataFrame(episodes)
    based = curve.against_baseline(evals, episodes, "none")
    got = based.set_index(["series", "value", "seed"])
    assert math.isnan(got.loc[("arm", "none", 0), "base"])
    # seed 0: both 3, only filter 1, neither 1; seed 1: both 3, only filter 2
    assert np.allclose(got.loc[("arm", "filter", 0), ["base", "base_lo", "base_hi"]].astype(float),
                       stats.newcombe_paired(3, 1, 0, 1))
    assert np.isclose(got.loc[("arm", "filter", 1), "base"], 0.4)
    assert np.isclose(got.loc[("APF", "filter", 0), "base"], -0.2)
    row = curve.curve(based).set_index(["series", "value"]).loc[("arm", "filter")]
    half = scipy.stats.t.ppf(0.975, 1) * np.std([0.2, 0.4], ddof=1) / math.sqrt(2)
    assert np.allclose([row["base"], row["base_hi"]], [0.3, 0.3 + half])
    with pytest.raises(LoadError, match="--baseline off"):
        curve.against_baseline(evals, episodes, "off")


def test_speed_groups_a_runs_iterations_by_the_cpu_time_stolen(tmp_path, capsys):
    """analysis.speed on a hand-made train.jsonl: the bands' counts, seconds and medians, the time-weighted steal,
    the stages' seconds; a dir without train.jsonl and bad band edges are one line and exit code 2."""
    from analysis import speed

    def row(steal, samples, collect, learn):
        out = {"stage": 0, "iteration": 1, "samples_per_s": samples, "collect_s": collect, "learn_s": learn}
        return out if steal == "absent" else {**out, "steal": steal}

    rows = [row(0.0, 100.0, 1.0, 1.0), row(0.02, 80.0, 1.0, 2.0), row(0.05, 60.0, 2.0, 2.0),
            row(0.5, 20.0, 4.0, 6.0), row(None, 50.0, 1.0, 1.0), row("absent", 70.0, 0.4, 0.6)]
    (tmp_path / "train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"note": "no timings"}\n')
    for name, seconds in (("stage00", 10.0), ("stage01", 5.25)):
        (tmp_path / "stages" / name).mkdir(parents=True)
        (tmp_path / "stages" / name / "timing.json").write_text(json.dumps({"seconds": seconds}))
    got = {b["band"]: b for b in speed.bands(speed.load(tmp_path), (0.02, 0.1))}
    assert list(got) == ["steal <= 2%", "2% < steal <= 10%", "10% < steal", "not recorded"]
    assert got["steal <= 2%"]["iterations"] == 2 and got["steal <= 2%"]["seconds"] == 5.0
    assert got["steal <= 2%"]["samples_per_s"] == 90.0 and got["steal <= 2%"]["update_s"] == 1.5
    assert got["2% < steal <= 10%"]["iterations"] == 1 and got["10% < steal"]["samples_per_s"] == 20.0
    assert got["not recorded"]["iterations"] == 2
    assert speed.main([str(tmp_path), "--bands", "0.02", "0.1", "--out", str(tmp_path / "speed.md")]) == 0
    text = capsys.readouterr().out
    assert "6 PPO iterations: 22 s (9 s collecting, 13 s updating); median 65 learner samples/s" in text
    assert "the stages took 15 s in all" in text  # 15.25 s
    # weighted by seconds: (0 * 2 + 0.02 * 3 + 0.05 * 4 + 0.5 * 10) / 19
    assert f"{100 * (0.02 * 3 + 0.05 * 4 + 0.5 * 10) / 19:.1f}% (time-weighted mean over 4 iterations)" in text
    assert (tmp_path / "speed.md").read_text() == text
    assert speed.main([str(tmp_path / "stages")]) == report.EXIT_BAD_INPUT
    assert speed.main([str(tmp_path), "--bands", "0.1", "0.05"]) == report.EXIT_BAD_INPUT
    assert "error: --bands" in capsys.readouterr().err
