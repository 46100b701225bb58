"""Metrics with intervals, and the evaluation command end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from formation.config import Config
from formation.controllers import Hover, Pilots
from formation.evaluate import run_episodes
from formation.metrics import mean_ci, summarize, wilson

ROOT = Path(__file__).resolve().parent.parent

METRIC_KEYS = {"success_rate", "success_ci95", "path_cost_mean", "path_cost_ci95", "stability_mean", "stability_ci95",
               "steps_mean", "steps_ci95", "collision_rate", "timeout_rate", "min_clearance_mean", "episodes", "seed"}


def test_wilson_interval_known_values():
    lo, hi = wilson(43, 50)  # the paper's APF: 86% of 50
    assert lo == pytest.approx(0.7381, abs=1e-3) and hi == pytest.approx(0.9305, abs=1e-3)
    assert wilson(0, 10)[0] == 0.0


def test_mean_interval_is_student_t():
    mean, (lo, hi) = mean_ci([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5 and lo == pytest.approx(2.5 - 3.182446 * 0.645497, abs=1e-4)


def test_summary_uses_successful_episodes_for_path_steps_and_stability():
    rows = [dict(success=True, collision="none", timeout=False, path_cost=50.0, stability=0.8, steps=200,
                 min_clearance=0.2),
            dict(success=False, collision="tree", timeout=False, path_cost=10.0, stability=0.4, steps=40,
                 min_clearance=0.05),
            dict(success=False, collision="none", timeout=True, path_cost=70.0, stability=0.6, steps=500,
                 min_clearance=0.3)]
    m = summarize(rows, seed=5, dt=0.1)
    assert m["success_rate"] == pytest.approx(1 / 3) and m["path_cost_mean"] == 50.0 and m["steps_mean"] == 200
    assert m["stability_all_mean"] == pytest.approx(0.6) and m["seconds_mean"] == pytest.approx(20.0)
    assert m["collision_rate"]["tree"] == pytest.approx(1 / 3) and m["timeout_rate"] == pytest.approx(1 / 3)
    assert METRIC_KEYS <= set(m)


def test_paired_episodes_do_not_depend_on_the_batch_size():
    cfg = Config()
    cfg.env.max_steps = 30
    cfg.eval.episodes, cfg.eval.progress = 6, False
    from formation.apf import APF

    def apf(sim):
        return Pilots(sim.num_uavs, APF(cfg.apf, cfg.env, sim.num_envs, sim.num_uavs, sim.device))

    cfg.eval.batch_size = 6
    whole = run_episodes(cfg, apf)
    cfg.eval.batch_size = 4
    split = run_episodes(cfg, apf)
    assert [r["episode"] for r in whole] == list(range(6))
    for a, b in zip(whole, split, strict=True):
        assert a["path_cost"] == pytest.approx(b["path_cost"], rel=1e-5) and a["collision"] == b["collision"]
    hover = run_episodes(cfg, lambda sim: Pilots(sim.num_uavs, Hover()))
    assert all(r["timeout"] and r["path_cost"] == 0 for r in hover)
    cfg.eval.episodes = 3  # a later window of the same stream: the same episodes as in the whole run
    later = run_episodes(cfg, apf, first_episode=3)
    assert [r["episode"] for r in later] == [3, 4, 5]
    for a, b in zip(whole[3:], later, strict=True):
        assert a["path_cost"] == pytest.approx(b["path_cost"], rel=1e-5) and a["collision"] == b["collision"]


@pytest.mark.parametrize("fresh", [False, True])
def test_quick_evaluation_flies_each_stage_its_own_episodes_when_fresh(fresh):
    """``chain.stage_eval_fresh``: stage k's quick evaluation flies episodes k E .. (k + 1) E - 1 of its stream;
    without it every stage flies episodes 0 .. E - 1."""
    from formation.chain import make_frozen_pilots
    from formation.config import TrainConfig
    from runners.run import stage_evaluator

    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.env.max_steps, cfg.seed = 3, 30, 4
    cfg.chain.stage_eval_episodes, cfg.chain.stage_eval_fresh = 3, fresh
    evaluate = stage_evaluator(cfg)
    stages = [evaluate({}, k) for k in (0, 2)]
    assert [m["first_episode"] for m in stages] == ([0, 6] if fresh else [0, 0])
    quick = TrainConfig(env=cfg.env)
    quick.eval.episodes, quick.eval.split, quick.eval.seed, quick.eval.progress = 9, "train", 10_004, False
    rows = run_episodes(quick, make_frozen_pilots(quick, {}))
    for metrics, first in zip(stages, [0, 6 if fresh else 0], strict=True):
        expected = summarize(rows[first:first + 3], quick.eval.seed, cfg.env.dt)
        assert metrics["min_clearance_mean"] == pytest.approx(expected["min_clearance_mean"], rel=1e-5)
        assert metrics["episodes"] == 3 and metrics["seed"] == 10_004
    assert (stages[0]["min_clearance_mean"] != stages[1]["min_clearance_mean"]) == fresh


def test_evaluate_command_writes_metrics_and_episodes(tmp_path):
    run_dir = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(ROOT / "runners" / "evaluate.py"), "controller=apf",
                           "eval.episodes=5", "eval.batch_size=5", "eval.seed=3", "env.max_steps=40",
                           f"hydra.run.dir={run_dir}"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "success rate" in proc.stdout
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert METRIC_KEYS <= set(metrics) and metrics["episodes"] == 5 and metrics["seed"] == 3
    rows = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines()]
    assert len(rows) == 5 and {"seed", "success", "collision", "path_cost", "stability", "steps"} <= set(rows[0])
    assert metrics["success_rate"] == sum(r["success"] for r in rows) / 5
