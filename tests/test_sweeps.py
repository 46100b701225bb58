"""Sweeps through Hydra launchers: joblib (parallel on one machine) and Ray (a local Ray cluster, when the
``ray`` extra is installed); the project's launcher configs compose."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
TINY = ["env.num_uavs=3", "chain.order=[1]", "chain.rounds=0", "chain.steps_per_stage=128", "ppo.num_envs=16",
        "ppo.num_steps_per_env=8", "chain.stage_eval_episodes=2", "eval.episodes=2", "eval.batch_size=2",
        "env.max_steps=30", "eval.progress=false", "sim.compile=off", "sim.threads=1"]
"""One stage of one PPO iteration, 2 evaluation episodes of 30 steps: a few seconds per job."""


def sweep(out: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = os.environ | {"RAY_USAGE_STATS_ENABLED": "0", "RAY_DEDUP_LOGS": "0"}
    proc = subprocess.run([sys.executable, str(ROOT / "runners" / "run.py"), "-m", *args, *TINY,
                           f"hydra.sweep.dir={out}"], cwd=out.parent, capture_output=True, text=True,
                          timeout=timeout, env=env)
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-3000:])
    return proc


def check_jobs(out: Path, seeds: list[int]) -> None:
    """Every job is a finished, self-describing run: config, overrides, seed, git commit, both evaluations."""
    jobs = sorted(p for p in out.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert len(jobs) == len(seeds)
    found = []
    for job in jobs:
        meta = json.loads((job / "run.json").read_text())
        overrides = yaml.safe_load((job / ".hydra" / "overrides.yaml").read_text())
        assert f"seed={meta['seed']}" in overrides and meta["git_commit"]
        assert (job / "config.yaml").exists() and (job / "eval" / "ppo" / "metrics.json").exists()
        assert json.loads((job / "state.json").read_text())["finished"] == [0]
        found.append(meta["seed"])
    assert sorted(found) == seeds


def launcher_target(out: Path) -> str:
    return yaml.safe_load((out / "multirun.yaml").read_text())["hydra"]["launcher"]["_target_"]


def test_joblib_runs_the_jobs_of_a_sweep_in_parallel(tmp_path):
    out = tmp_path / "joblib"
    sweep(out, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "seed=0,1")
    check_jobs(out, [0, 1])
    assert "joblib" in launcher_target(out).lower()


@pytest.mark.skipif(importlib.util.find_spec("hydra_plugins.hydra_ray_launcher") is None
                    or importlib.util.find_spec("ray") is None,
                    reason="the ray extra is not installed (pip install -e '.[ray]')")
def test_ray_runs_the_jobs_of_a_sweep_on_a_local_ray_cluster(tmp_path):
    out = tmp_path / "ray"
    # Ray's start-up and its worker processes take minutes on a loaded 2-core machine (300 s timed out beside
    # two training jobs); the generous limit only guards against a hang
    sweep(out, "hydra/launcher=ray_local", "seed=0,1", timeout=900)
    check_jobs(out, [0, 1])
    assert "ray" in launcher_target(out).lower()


@pytest.mark.parametrize("launcher, key, value", [("ray_cluster", "ray.init.address", "auto"),
                                                  ("ray_local", "ray.init.num_cpus", 2),
                                                  ("slurm", "cpus_per_task", 2)])
def test_project_launcher_configs_compose(launcher, key, value):
    plugin = {"slurm": "hydra_plugins.hydra_submitit_launcher"}.get(launcher, "hydra_plugins.hydra_ray_launcher")
    if importlib.util.find_spec(plugin) is None:
        pytest.skip(f"{plugin} is not installed")
    proc = subprocess.run([sys.executable, str(ROOT / "runners" / "run.py"), f"hydra/launcher={launcher}", "--cfg",
                           "hydra", "-p", "hydra.launcher"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    node = yaml.safe_load(proc.stdout)
    for part in key.split("."):
        node = node[part]
    assert node == value
