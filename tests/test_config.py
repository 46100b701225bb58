"""Config composition, validation and the runners' one-line errors (exit code 2)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from formation.config import Config, ConfigError, EnvConfig, TrainConfig, validate, validate_env
from runners import common

ROOT = Path(__file__).resolve().parent.parent
common.register_configs()


def run_evaluate(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "runners" / "evaluate.py"), *args], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


@pytest.mark.parametrize("group", sorted(p.name for p in (ROOT / "conf").iterdir() if p.is_dir() and p.name != "hydra"))
def test_every_option_of_every_group_composes_and_validates(group):
    options = sorted((ROOT / "conf" / group).glob("*.yaml"))
    assert options
    for option in options:
        cfg = common.compose("run", [f"{group}={option.stem}"] + (["sim.device=cpu"] if group == "sim" else []))
        common.check_config(cfg)


def test_default_config_equals_the_dataclass_defaults():
    """The YAML files restate the dataclass defaults (with their comments); they must not drift apart."""
    evaluate, run = common.check_config(common.compose("evaluate", [])), common.check_config(common.compose("run", []))
    defaults = TrainConfig()
    assert run.sim.compile == "auto"  # the one value run.yaml sets on purpose: training compiles its step
    for group in ("env", "reward", "heuristic", "apf", "eval", "sim", "chain", "ppo"):
        composed = run if group in ("chain", "ppo") else evaluate
        got, want = vars(getattr(composed, group)), vars(getattr(defaults, group))
        assert {k: list(v) if isinstance(v, tuple) else v for k, v in want.items()} == got, group


BAD_VALUES = [
    ("env.num_uavs=0", "env.num_uavs"),
    ("env.dt=-1", "env.dt"),
    ("env.tree_radius=-0.2", "env.tree_radius"),
    ("env.uav_radius=0", "env.uav_radius"),
    ("env.reach_radius=0", "env.reach_radius"),
    ("env.pattern=star", "env.pattern"),
    ("env.max_steps=0", "env.max_steps"),
    ("env.forest_x=[3,1]", "env.forest_x"),
    ("env.spacing=0.1", "env.spacing"),
    ("reward.near_band=0.1", "reward.near_band"),
    ("apf.tree_influence=3.0", "apf.tree_influence"),
    ("eval.episodes=0", "eval.episodes"),
    ("eval.split=test", "eval.split"),
    ("eval.shield_gamma=0", "eval.shield_gamma"),
    ("eval.shield_margin=-0.01", "eval.shield_margin"),
    ("eval.shield_sweeps=0", "eval.shield_sweeps"),
    ("eval.shield=true", "eval.shield"),
    ("eval.shield_fallback=0", "eval.shield_fallback"),
    ("heuristic.schedule=sometimes", "heuristic.schedule"),
    ("sim.compile=maybe", "sim.compile"),
    ("controller=magic", "controller"),
]


@pytest.mark.parametrize(("override", "key"), BAD_VALUES)
def test_impossible_values_stop_before_any_work(override, key, capsys):
    with pytest.raises(SystemExit) as exit_info:
        common.precheck("evaluate", [override])
    assert exit_info.value.code == common.EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and key in err


def test_too_many_trees_for_the_rejection_rules():
    env = EnvConfig(num_trees=200, min_tree_gap=1.0)
    with pytest.raises(ConfigError, match="env.num_trees"):
        validate_env(env)
    # the packing bound passes, but the start and target exclusion zones cover the whole box
    boxed = EnvConfig(forest_x=(-0.3, 0.3), forest_y=(-0.3, 0.3), num_trees=1)
    with pytest.raises(ConfigError, match="env.num_trees"):
        validate_env(boxed)


@pytest.mark.parametrize(("override", "key"), [
    ("chain.order=[0,9]", "chain.order"),
    ("chain.order=[1,1]", "chain.order"),
    ("chain.mode=together", "chain.mode"),
    ("chain.rounds=-1", "chain.rounds"),
    ("chain.select_margin=1.5", "chain.select_margin"),
    ("ppo.num_envs=0", "ppo.num_envs"),
    ("ppo.gamma=1.5", "ppo.gamma"),
    ("ppo.hidden_dims=[]", "ppo.hidden_dims"),
    ("experiment=nonsense", "available: no_heuristic, ours, ours_imitation, ours_residual, ours_warm, paper"),
])
def test_training_values_are_checked_too(override, key, capsys):
    with pytest.raises(SystemExit):
        common.precheck("run", [override])
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and key in err, err


def test_validate_accepts_the_defaults():
    validate(Config())


@pytest.mark.parametrize(("args", "needle"), [
    (["env.num_uav=3"], "env.num_uav: no such key (did you mean env.num_uavs?)"),
    (["env.num_uavs=abc"], "env.num_uavs"),
    (["env=forest9"], "env=forest9: no such option"),
    (["env.num_uavs=0"], "env.num_uavs=0: must be at least 1"),
    (["-m", "env.num_uavs=3,0"], "env.num_uavs=0"),
    (["env.num_trees=200", "env.min_tree_gap=1.0"], "env.num_trees"),
])
def test_command_line_errors_are_one_line_with_exit_code_2(args, needle, tmp_path):
    proc = run_evaluate(*args, "eval.episodes=2", f"hydra.run.dir={tmp_path}/run", f"hydra.sweep.dir={tmp_path}/m",
                        cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "run").exists() and not (tmp_path / "m").exists()


_FAULTS = """
import resource, sys
import numpy as np
from formation.host import retain_freed_memory
if sys.argv[1] == "retain":
    assert retain_freed_memory()
def churn():  # what a PPO update does: blocks of several MiB allocated and freed again and again
    blocks = [np.ones(6 << 18, np.float32) for _ in range(10)]
    del blocks
churn()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    churn()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")
def test_retained_memory_is_not_faulted_in_again():
    """``sim.retain_memory`` (on by default): freed blocks of several MiB are reused without new page faults;
    glibc's defaults give them back to the kernel and fault them in again. (numpy's huge pages are off here: with
    them, a host that grants huge pages would fault far fewer, larger pages in either mode.)"""
    env = {**os.environ, "NUMPY_MADVISE_HUGEPAGE": "0"}
    faults = {mode: int(subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True,
                                       check=True, cwd=Path(__file__).resolve().parents[1], env=env).stdout)
              for mode in ("default", "retain")}
    assert faults["default"] > 5000 and faults["retain"] < faults["default"] / 10, faults
    assert Config().sim.retain_memory


def test_steal_share_reads_the_hypervisors_ticks(monkeypatch, tmp_path):
    """The share of CPU time stolen between two /proc/stat readings: steal over all eight counters; None where a
    reading is missing or no tick passed."""
    from formation import host

    assert host.steal_share((10, 1000), (40, 1200)) == pytest.approx(30 / 200)
    assert host.steal_share((10, 1000), (10, 1000)) is None
    assert host.steal_share(None, (10, 1000)) is None
    assert host.steal_text(0.123) == "12.3%" and host.steal_text(None) == "-"
    stat = tmp_path / "stat"
    stat.write_text("cpu  100 5 20 800 3 0 2 70 9 0\ncpu0 50 2 10 400 1 0 1 35 0 0\n")
    real_open = open
    monkeypatch.setattr("builtins.open", lambda path, *a, **k: real_open(stat if path == "/proc/stat" else path,
                                                                           *a, **k))
    assert host.cpu_ticks() == (70, 100 + 5 + 20 + 800 + 3 + 0 + 2 + 70)  # guest time (9) is already in user
    stat.write_text("intr 1 2 3\n")
    assert host.cpu_ticks() is None
    monkeypatch.undo()
    if Path("/proc/stat").exists():
        stolen, total = host.cpu_ticks()
        assert 0 <= stolen <= total
