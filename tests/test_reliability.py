"""Reliability: a tiny chain killed with SIGKILL anywhere resumes and loses nothing; the same seed gives the same
result; every bad input is one line on stderr and exit code 2; run dirs load without executing code.

The chains are real runner processes (``runners/run.py``) with the tiny sizes of ``tests/test_training.py``
(3 UAVs, 2 learners, 2 passes: 4 stages of 4 PPO iterations), one thread each, killed with SIGKILL when their
files show they reached the point, and resumed with ``resume=true``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from formation.chain import make_frozen_pilots
from formation.config import TrainConfig
from formation.evaluate import run_episodes
from formation.policies import PolicyError, load_policy, save_policy
from runners import common
from runners.evaluate import precheck_run
from runners.run import check_init_run

ROOT = Path(__file__).resolve().parent.parent
GRU_RUN = ROOT / "results" / "ours_shared_dagger_own_gru_rounds6_no_ppo"
"""A committed run (one shared GRU policy): what ``chain.init_run`` starts from."""
TINY = ["env.num_uavs=3", "chain.order=[1,0]", "chain.rounds=1", "chain.steps_per_stage=1024", "ppo.num_envs=32",
        "ppo.num_steps_per_env=8", "ppo.save_interval=1", "chain.stage_eval_episodes=4", "eval.episodes=6",
        "eval.batch_size=6", "env.max_steps=60", "eval.progress=false", "sim.compile=off", "sim.threads=1"]
STAGES = 4
LONG_STAGES = ["chain.steps_per_stage=2048"]  # 8 iterations a stage: room to kill inside one
LONG_EVAL = ["eval.episodes=600", "eval.batch_size=200"]  # a final evaluation that lasts a few seconds
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
common.register_configs()


# ---------------------------------------------------------------------------------------------- helpers
def start(script: str, args: list[str], log_dir: Path) -> subprocess.Popen:
    """A runner in its own process group, stdout and stderr to files (a full pipe would stall it)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    n = len(list(log_dir.glob("*.out")))
    out, err = open(log_dir / f"{n}.out", "w"), open(log_dir / f"{n}.err", "w")  # noqa: SIM115 - closed by wait
    proc = subprocess.Popen([sys.executable, str(ROOT / "runners" / script), *args], cwd=log_dir, stdout=out,
                            stderr=err, text=True, start_new_session=True, env=ENV)
    proc.logs = (out, err)  # type: ignore[attr-defined]
    return proc


def finish(proc: subprocess.Popen, timeout: float = 300) -> tuple[int, str, str]:
    """Wait for a runner; its exit code, stdout and stderr."""
    try:
        proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    out, err = proc.logs  # type: ignore[attr-defined]
    out.close()
    err.close()
    return proc.returncode, Path(out.name).read_text(), Path(err.name).read_text()


def kill_when(proc: subprocess.Popen, reached: Callable[[], bool], what: str, timeout: float = 240) -> None:
    """SIGKILL the runner's process group as soon as ``reached()``; fail if it ends or stalls first."""
    deadline = time.time() + timeout
    while not reached():
        if proc.poll() is not None:
            _, _, err = finish(proc)
            pytest.fail(f"the run ended before {what}: {err[-1500:]}")
        if time.time() > deadline:
            finish(proc, timeout=0)
            pytest.fail(f"the run never reached {what}")
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    finish(proc)


def train(run_dir: Path, *extra: str, log_dir: Path | None = None) -> subprocess.Popen:
    return start("run.py", [*TINY, *extra, f"hydra.run.dir={run_dir}"], log_dir or run_dir.parent / "logs")


def finished(run_dir: Path) -> list[int]:
    path = run_dir / "state.json"
    return json.loads(path.read_text())["finished"] if path.exists() else []


def policies(run_dir: Path) -> dict[str, list[torch.Tensor]]:
    """Every tensor of every final policy (weights_only loading)."""
    out = {}
    for path in sorted((run_dir / "policies").glob("uav*.pt")):
        p = torch.load(path, weights_only=True)
        out[path.name] = [*p["weights"], *p["biases"], p["obs_mean"], p["obs_std"]]
    return out


def assert_same_policies(a: Path, b: Path) -> None:
    pa, pb = policies(a), policies(b)
    assert pa.keys() == pb.keys() and pa
    for name in pa:
        assert all(torch.equal(x, y) for x, y in zip(pa[name], pb[name], strict=True)), name


def metrics(run_dir: Path, name: str) -> dict:
    m = json.loads((run_dir / "eval" / name / "metrics.json").read_text())
    m.pop("git_commit")  # the tree may be committed between two runs
    return m


def assert_nothing_half_written(run_dir: Path) -> None:
    """Every file under its final name is complete: JSON parses, every JSONL line parses, checkpoints and
    policies load with weights_only=True, TorchScript exports load. Temporaries (*.tmp) may be left by a kill;
    rsl-rl's TensorBoard event streams, its git diff and Hydra's log are append-only logs, not checked."""
    for path in run_dir.rglob("*"):
        if path.is_dir() or path.suffix == ".tmp" or ".tmp" in path.parts or "git" in path.parts:
            continue
        if path.name.startswith("events.out.tfevents") or path.suffix in (".log", ".data"):
            continue
        rel = path.relative_to(run_dir)
        if path.suffix == ".json":
            json.loads(path.read_text())
        elif path.suffix == ".jsonl":
            for line in path.read_text().splitlines():
                json.loads(line)
        elif path.suffix == ".yaml":
            assert OmegaConf.load(path) is not None, rel
        elif path.suffix == ".pt" and rel.parts[0] == "export":
            torch.jit.load(str(path))
        elif path.suffix == ".pt":
            torch.load(path, weights_only=True)
        elif path.suffix == ".onnx":
            assert path.stat().st_size > 0, rel


def assert_complete(run_dir: Path) -> None:
    """A finished run: every stage, every train.jsonl row once, both evaluations, the exports."""
    assert finished(run_dir) == list(range(STAGES))
    rows = [json.loads(line) for line in (run_dir / "train.jsonl").read_text().splitlines()]
    keys = [(r["stage"], r["iteration"]) for r in rows]
    assert len(keys) == len(set(keys)), "a resumed stage logged an iteration twice"
    per_stage = {s: sorted(i for t, i in keys if t == s) for s in range(STAGES)}
    assert all(v == list(range(1, len(v) + 1)) and v for v in per_stage.values()), per_stage
    for name in ("ppo", "apf"):
        assert (run_dir / "eval" / name / "episodes.jsonl").exists() and metrics(run_dir, name)["episodes"] > 0
    assert {p.name for p in (run_dir / "export").iterdir() if p.is_file()} >= {"uav0.pt", "uav1.pt", "uav0.onnx"}
    assert_nothing_half_written(run_dir)


def one_line_exit_2(code: int, err: str, needle: str) -> None:
    """Exit code 2, one line on stderr naming the problem (besides the progress bars of a run that had begun)."""
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    lines = [ln[ln.index("error: "):] if "error: " in ln else ln for ln in lines
             if "error: " in ln or "it/s]" not in ln]
    assert code == 2, err[-2000:]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], err[-2000:]
    assert "Traceback" not in err


# ---------------------------------------------------------------------------------------------- runs
@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Three uninterrupted runs at once: seed 0 twice, seed 1 once."""
    base = tmp_path_factory.mktemp("runs")
    dirs = {"a": base / "a", "b": base / "b", "seed1": base / "seed1"}
    procs = {k: train(d, *(["seed=1"] if k == "seed1" else []), log_dir=base / f"logs_{k}") for k, d in dirs.items()}
    for k, proc in procs.items():
        code, _, err = finish(proc)
        assert code == 0, f"{k}: {err[-3000:]}"
    return dirs


@pytest.fixture
def trained(runs, tmp_path) -> Path:
    """A private copy of a finished run, to damage."""
    return Path(shutil.copytree(runs["a"], tmp_path / "trained"))


# ---------------------------------------------------------------------------------------------- determinism
def test_same_seed_gives_bitwise_equal_policies_and_metrics(runs):
    assert_same_policies(runs["a"], runs["b"])
    for name in ("ppo", "apf"):
        assert metrics(runs["a"], name) == metrics(runs["b"], name)
    for stage in sorted((runs["a"] / "stages").iterdir()):
        assert (stage / "eval.json").read_text() == (runs["b"] / "stages" / stage.name / "eval.json").read_text()
    assert_complete(runs["a"])


def test_a_different_seed_gives_different_forests_and_results(runs):
    from formation.config import EnvConfig, RewardConfig
    from formation.sim import ForestSim

    trees = [ForestSim(EnvConfig(), RewardConfig(), 4, split="train", seed=s).state.trees for s in (0, 1)]
    assert not torch.equal(*trees)
    a, c = policies(runs["a"]), policies(runs["seed1"])
    assert any(not torch.equal(x, y) for name in a for x, y in zip(a[name], c[name], strict=True))
    rows = [json.loads(line) for line in (runs["a"] / "train.jsonl").read_text().splitlines()]
    rows1 = [json.loads(line) for line in (runs["seed1"] / "train.jsonl").read_text().splitlines()]
    assert [r["mean_reward"] for r in rows] != [r["mean_reward"] for r in rows1]


# ---------------------------------------------------------------------------------------------- crash and resume
def test_killed_between_stages_twice_resumes_to_the_uninterrupted_policies(runs, tmp_path):
    run_dir = tmp_path / "run"

    def stage_done(index: int) -> Callable[[], bool]:
        # timing.json is a stage's last file, written just before state.json records the stage: the kill falls
        # before or after that record, or as the next stage sets up, never far into it
        return lambda: any((d / "timing.json").exists() for d in (run_dir / "stages").glob(f"stage{index:02d}_*"))

    for index in (0, 2):
        proc = train(run_dir, *(["resume=true"] if index else []))
        kill_when(proc, stage_done(index), f"the end of stage {index}")
        assert_nothing_half_written(run_dir)
        assert index <= len(finished(run_dir)) <= index + 1
        inside = [d.name for d in (run_dir / "stages").iterdir() if list(d.glob("model_*.pt"))]
        assert not inside, f"the kill fell inside {inside}, not between stages"
    code, _, err = finish(train(run_dir, "resume=true"))
    assert code == 0, err[-3000:]
    assert_complete(run_dir)
    assert_same_policies(run_dir, runs["a"])
    for name in ("ppo", "apf"):
        assert metrics(run_dir, name) == metrics(runs["a"], name)


def test_killed_inside_stages_resumes_from_checkpoints_and_completes(tmp_path):
    """Inside the first stage (before any stage has finished) and inside a refinement stage. The heuristic's
    linear decay goes on where the kill stopped it: each iteration's scale, as the learner's env applied it, is
    1 - (iteration - 1) / 8 in the resumed stages too."""
    run_dir = tmp_path / "run"
    decay = [*LONG_STAGES, "heuristic=linear_decay"]

    def inside(stage: int) -> Callable[[], bool]:
        def reached() -> bool:
            dirs = sorted((run_dir / "stages").glob(f"stage{stage:02d}_*"))
            return bool(dirs) and any(int(p.stem.split("_")[1]) >= 1 for p in dirs[0].glob("model_*.pt")) \
                and not (dirs[0] / "final.pt").exists()
        return reached

    for i, stage in enumerate((0, 2)):
        proc = train(run_dir, *decay, *(["resume=true"] if i else []))
        kill_when(proc, inside(stage), f"inside stage {stage}")
        assert_nothing_half_written(run_dir)
        assert finished(run_dir) == list(range(stage))  # a resumable run from the first moment on
        if stage == 0:  # without resume=true: refused, nothing touched
            code, _, err = finish(train(run_dir, *decay))
            one_line_exit_2(code, err, "already holds a run")
    code, _, err = finish(train(run_dir, *decay, "resume=true"))
    assert code == 0, err[-3000:]
    assert_complete(run_dir)
    rows = [json.loads(line) for line in (run_dir / "train.jsonl").read_text().splitlines()]
    scales = [(r["stage"], r["iteration"], r["heuristic_scale"]) for r in rows]
    assert all(abs(scale - (1 - (it - 1) / 8)) < 1e-9 for _, it, scale in scales), scales


def test_killed_during_the_final_evaluation_resumes_it(runs, tmp_path):
    run_dir = tmp_path / "run"
    proc = train(run_dir, *LONG_EVAL)
    kill_when(proc, lambda: len(finished(run_dir)) == STAGES and (run_dir / "stages").exists(), "the evaluation")
    assert_nothing_half_written(run_dir)
    assert not (run_dir / "eval" / "apf" / "metrics.json").exists(), "the kill came after the evaluation"
    code, out, err = finish(train(run_dir, *LONG_EVAL, "resume=true"))
    assert code == 0, err[-3000:]
    assert_complete(run_dir)
    assert_same_policies(run_dir, runs["a"])  # the evaluation size does not touch training
    assert metrics(run_dir, "ppo")["episodes"] == 600


# ---------------------------------------------------------------------------------------------- safe loading
def test_every_checkpoint_and_policy_of_a_run_loads_with_weights_only(runs):
    files = [*(runs["a"] / "policies").glob("*.pt"), *(runs["a"] / "stages").rglob("*.pt")]
    assert len(files) >= 2 + STAGES
    for path in files:
        torch.load(path, weights_only=True)


class _Payload:
    """A pickle that runs code when loaded without weights_only."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_policy_file_that_would_run_code_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "pwned"
    torch.save({"format": 1, "weights": [_Payload(marker)]}, tmp_path / "uav0.pt")
    with pytest.raises(PolicyError, match="unreadable"):
        load_policy(tmp_path / "uav0.pt", obs_dim=33)
    assert not marker.exists()


# ---------------------------------------------------------------------------------------------- bad input
def precheck_fails(config: str, args: list[str], needle: str, capsys) -> None:
    """The runners' pre-flight check (what they run before Hydra starts): exit 2, one line naming the problem."""
    with pytest.raises(SystemExit) as info:
        common.precheck(config, args, precheck_run if config == "evaluate" else check_init_run)
    one_line_exit_2(info.value.code, capsys.readouterr().err, needle)


@pytest.mark.parametrize(("args", "needle"), [
    (["env.num_uavs=3", "chain.order=[0,3]"], "chain.order=[0,3]: names UAV 3, which does not exist"),
    (["env.num_uavs=3", "chain.order=[2,0,2]"], "names UAV 2 twice"),
    (["chain.order=[]"], "chain.order"),
    (["chain.step_per_stage=10"], "chain.step_per_stage: no such key (did you mean chain.steps_per_stage?)"),
    (["seeds=1"], "seeds: no such key (did you mean seed?)"),
    (["seed=-1"], "seed=-1: must be in [0, 2**32)"),
    (["eval.seed=4294967296"], "eval.seed"),
    (["ppo.learning_rate=0"], "ppo.learning_rate=0: must be a positive number"),
    (["ppo.learning_rate=nan"], "ppo.learning_rate"),
    (["ppo.save_interval=0"], "ppo.save_interval"),
    (["chain.steps_per_stage=0"], "chain.steps_per_stage=0: 0 (no PPO) needs an imitated start"),
    (["chain.steps_per_stage=-1"], "chain.steps_per_stage=-1: must be zero or positive"),
    (["ppo.clip_param=-0.1"], "ppo.clip_param"),
    (["sim.threads=-2"], "sim.threads"),
    (["env.num_trees=-1"], "env.num_trees"),
    (["resume=maybe"], "resume"),
    (["chain.order=[1,"], "chain.order=[1,"),
    (["ppo.rnn_hidden_dim=-4"], "ppo.rnn_hidden_dim=-4: must be zero (no memory) or positive"),
    (["ppo.residual=pid"], "ppo.residual=pid: unknown value 'pid'; choose one of none, apf"),
    (["apf.goal=straight"], "apf.goal=straight: unknown value 'straight'; choose one of target, geodesic"),
    (["apf.geodesic_map=all"], "apf.geodesic_map=all: unknown value 'all'; choose one of forest, sensed, own"),
    (["chain.init_run=/nonexistent"], "chain.init_run=/nonexistent: /nonexistent is not a run dir with policies/"),
    (["experiment=ours_imitation", "chain.init_run=/nonexistent"],
     "chain.init_run=/nonexistent: starts the actors from a finished run's policies, which replaces the imitation"),
    (["experiment=ours", f"chain.init_run={GRU_RUN}"],
     f"chain.init_run={GRU_RUN}: a policy file keeps its observation statistics but not how many samples made them"),
    (["experiment=ours", "ppo.freeze_normalizer=true", f"chain.init_run={GRU_RUN}"],
     f"chain.init_run={GRU_RUN}: {GRU_RUN}/policies/uav0.pt has GRU memory, this run's actor has none"),
    (["eval.mcap_compression=max"], "eval.mcap_compression=max: unknown value 'max'; choose one of fast, small"),
    (["apf@expert=geodesic", "expert.geodesic_cell=0.5"], "expert.geodesic_cell=0.5: must be in (0, 0.25] m"),
    (["ppo.observe_base=true"], "observes the base a residual policy flies on: it needs ppo.residual=apf"),
    (["ppo.observe_escape=true", "apf=no_escape"], "ppo.observe_escape=true: observes the APF's escape state, which "
                                                   "apf.escape=false turns off"),
    (["ppo.residual_from_step=100"], "ppo.residual_from_step=100: delays the correction a residual policy adds to its "
                                     "base: it needs ppo.residual=apf"),
    (["experiment=ours_residual", "ppo.residual_from_step=500"],
     "ppo.residual_from_step=500: must be below env.max_steps"),
    (["experiment=ours_residual", "ppo.residual_from_step=-1"], "ppo.residual_from_step=-1: must be zero"),
    (["ppo.noise_correlation=1.0"], "ppo.noise_correlation=1.0: must be in [0, 1)"),
    (["ppo.min_std=-0.1"], "ppo.min_std=-0.1: must be in [0, ppo.init_std = 1.0]"),
    (["experiment=ours", "ppo.min_std=0.5"], "ppo.min_std=0.5: must be in [0, ppo.init_std = 0.3]"),
    (["ppo.std=state", "ppo.noise_correlation=0.9"], "ppo.noise_correlation=0.9: correlates the noise of one std"),
    (["ppo.std=wide"], "ppo.std=wide: unknown value 'wide'; choose one of axis, state"),
    (["experiment=ours_imitation", "ppo.residual=apf"], "chain.imitation_steps: fits an actor to the APF"),
    (["chain.imitation_rounds=2"], "chain.imitation_rounds=2: continues the APF imitation fit"),
    (["experiment=ours", "ppo.freeze_normalizer=true"],
     "ppo.freeze_normalizer=true: keeps the observation statistics of the APF imitation fit"),
    (["experiment=ours_imitation", "ppo.freeze_normalizer=true", "ppo.obs_normalization=false"],
     "ppo.freeze_normalizer=true: keeps the observation statistics"),
    (["experiment=ours_imitation", "chain.imitation_rounds=-1"], "chain.imitation_rounds=-1: must be zero"),
    (["experiment=ours_imitation", "chain.mode=simultaneous_independent"],
     "chain.imitation_steps: is not supported with chain.mode=simultaneous_independent"),
    (["chain.anchor_lr=-1e-3"], "chain.anchor_lr=-1e-3: must be zero or positive"),
    (["chain.continue_episodes=true"], "chain.continue_episodes=true: keeps one simulator and its pilots from stage "
                                       "to stage: needs chain.mode=simultaneous_shared, got chain"),
    (["ppo.reward_scale=0"], "ppo.reward_scale=0: must be a positive number"),
    (["reward.teammate_crash=ignore"], "reward.teammate_crash=ignore: unknown value 'ignore'; choose one of "
                                        "terminal, cutoff"),
    (["chain.anchor_lr=1e-3", "chain.anchor_until=0"], "chain.anchor_until=0: must be in (0, 1]"),
    (["chain.anchor_lr=1e-3", "chain.anchor_epochs=0"], "chain.anchor_epochs=0: must be at least 1"),
    (["experiment=ours_residual", "chain.anchor_lr=1e-3"], "chain.anchor_lr=1e-3: pulls the actor toward the APF"),
    (["chain.anchor_lr=1e-3", "chain.mode=simultaneous_independent"],
     "chain.anchor_lr=1e-3: is not supported with chain.mode=simultaneous_independent"),
])
def test_impossible_training_values_and_misspelt_keys(args, needle, capsys):
    precheck_fails("run", args, needle, capsys)


def test_run_command_stops_on_bad_input_before_any_work(tmp_path):
    code, _, err = finish(start("run.py", ["env.num_uavs=3", "chain.order=[1,1]", f"hydra.run.dir={tmp_path / 'r'}"],
                                tmp_path))
    one_line_exit_2(code, err, "chain.order=[1,1]: names UAV 1 twice")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(("damage", "needle"), [
    ("no_run", "has no config.yaml"),
    ("no_policies", "holds no policies"),
    ("unfinished", "is not finished (3 of 4 stages)"),
    ("missing_policy", "lacks the policy of UAV 0"),
    ("truncated_policy", "uav1.pt is unreadable"),
    ("not_a_policy", "is not a policy of this project"),
    ("no_run_arg", "controller=ppo needs run="),
])
def test_evaluation_pointed_at_a_bad_run_dir(damage, needle, trained, tmp_path, capsys):
    run = trained
    if damage == "no_run":
        run = tmp_path / "empty"
        run.mkdir()
    elif damage == "no_policies":
        shutil.rmtree(trained / "policies")
    elif damage == "unfinished":
        (trained / "state.json").write_text(json.dumps({"finished": [0, 1, 2], "stages": 4}))
    elif damage == "missing_policy":
        (trained / "policies" / "uav0.pt").unlink()
    elif damage == "truncated_policy":
        path = trained / "policies" / "uav1.pt"
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "not_a_policy":
        torch.save({"weights": "nope"}, trained / "policies" / "uav1.pt")
    args = ["controller=ppo"] + ([] if damage == "no_run_arg" else [f"run={run}"])
    precheck_fails("evaluate", args, needle, capsys)


@pytest.mark.parametrize(("override", "needle"), [
    ("env.obs_trees=4", "expects 33-dim observations, the task gives 27"),
    ("env.num_uavs=4", "trained one policy per UAV of 3: only a run of one shared policy"),
])
def test_evaluation_with_policies_for_another_task(override, needle, trained, tmp_path):
    code, _, err = finish(start("evaluate.py", ["controller=ppo", f"run={trained}", override, "eval.episodes=2",
                                                f"hydra.run.dir={tmp_path / 'ev'}"], tmp_path))
    one_line_exit_2(code, err, needle)
    assert not (tmp_path / "ev" / "metrics.json").exists()


def test_evaluation_never_overwrites_results_without_overwrite(runs, tmp_path):
    out = Path(shutil.copytree(runs["a"] / "eval" / "apf", tmp_path / "ev"))
    before = (out / "metrics.json").read_bytes()
    args = ["controller=apf", "eval.episodes=2", "env.max_steps=20", f"hydra.run.dir={out}"]
    code, _, err = finish(start("evaluate.py", args, tmp_path))
    one_line_exit_2(code, err, "already holds results (metrics.json): pass overwrite=true")
    assert (out / "metrics.json").read_bytes() == before
    code, _, err = finish(start("evaluate.py", [*args, "overwrite=true"], tmp_path))
    assert code == 0, err[-2000:]
    assert json.loads((out / "metrics.json").read_text())["episodes"] == 2


@pytest.mark.parametrize("damage", ["truncated_checkpoint", "foreign_policy", "changed_config"])
def test_resume_of_a_damaged_or_different_run(damage, trained):
    """A killed run (its last stage undone) whose files were damaged, or resumed with another config."""
    (trained / "state.json").write_text(json.dumps({"finished": [0, 1, 2], "stages": 4}))
    extra = []
    if damage == "truncated_checkpoint":
        final = sorted((trained / "stages").glob("stage01_*"))[0] / "final.pt"  # stage 3 refines UAV 0 from it
        final.write_bytes(final.read_bytes()[:1000])
        needle = f"checkpoint {final} is unreadable"
    elif damage == "foreign_policy":
        policy = torch.load(trained / "policies" / "uav1.pt", weights_only=True)
        save_policy(policy | {"num_uavs": 9}, trained / "policies" / "uav1.pt")
        needle = "uav1.pt was trained with 9 UAVs, the task has 3"
    else:
        extra = ["env.obs_trees=4"]
        needle = "differs from the run's in env.obs_trees"
    before = (trained / "train.jsonl").read_text()
    code, _, err = finish(train(trained, *extra, "resume=true"))
    one_line_exit_2(code, err, needle)
    assert (trained / "train.jsonl").read_text() == before


def test_a_run_saved_before_an_option_existed_resumes_with_its_default(trained, tmp_path):
    from runners.run import _differences, saved_config

    old = OmegaConf.load(trained / "config.yaml")
    del old.ppo["residual"]  # as written before ppo.residual existed
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(old))
    assert saved_config(tmp_path)["ppo"]["residual"] == "none"
    assert _differences(saved_config(tmp_path), saved_config(trained)) == []
    old.env.obs_trees = 4
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(old))
    assert _differences(saved_config(tmp_path), saved_config(trained)) == ["env.obs_trees"]


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_policy_that_outputs_nan_or_inf_fails_its_episodes_without_crashing(bad, trained):
    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.env.max_steps = 3, 40
    cfg.eval.episodes, cfg.eval.batch_size, cfg.eval.progress = 5, 5, False
    good = load_policy(trained / "policies" / "uav0.pt", 33)
    broken = {**good, "biases": [*good["biases"][:-1], torch.full((3,), bad)]}
    rows = run_episodes(cfg, make_frozen_pilots(cfg, {0: good, 1: broken}))
    assert len(rows) == 5
    assert all(r["collision"] == "invalid_action" and not r["success"] and r["steps"] == 1 for r in rows)
    assert all(r["path_cost"] == r["path_cost"] for r in rows)  # finite: the bad action flew zero velocity


def test_evaluate_command_with_a_nan_policy_reports_invalid_action(trained, tmp_path):
    policy = torch.load(trained / "policies" / "uav1.pt", weights_only=True)
    policy["weights"][0] = torch.full_like(policy["weights"][0], float("nan"))
    save_policy(policy, trained / "policies" / "uav1.pt")
    code, _, err = finish(start("evaluate.py", ["controller=ppo", f"run={trained}", "eval.episodes=4",
                                                "eval.progress=false", f"hydra.run.dir={tmp_path / 'ev'}"], tmp_path))
    assert code == 0, err[-2000:]
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert m["collision_rate"]["invalid_action"] == 1.0 and m["success_rate"] == 0.0


# ---------------------------------------------------------------------------------------------- rollout files
def test_an_evaluation_killed_while_writing_rollouts_leaves_no_file_under_its_final_name(tmp_path):
    out = tmp_path / "ev"
    proc = start("evaluate.py", ["controller=apf", "eval.episodes=400", "eval.batch_size=100", "eval.rollouts=true",
                                 "eval.progress=false", f"hydra.run.dir={out}"], tmp_path)
    kill_when(proc, lambda: any(out.glob("rollouts.*.part")), "the rollout files")
    assert not (out / "rollouts.mcap").exists() and not (out / "rollouts.rrd").exists()
    assert not (out / "metrics.json").exists()
    code, _, err = finish(start("replay.py", [str(out)], tmp_path))
    one_line_exit_2(code, err, "rollouts.rrd")  # "was never finished", or "no such file" before its .part began


@pytest.fixture(scope="module")
def rollouts(tmp_path_factory) -> Path:
    """A small finished evaluation with its rollout files."""
    out = tmp_path_factory.mktemp("rollouts") / "ev"
    code, _, err = finish(start("evaluate.py", ["controller=apf", "eval.episodes=3", "env.max_steps=20",
                                                "eval.rollouts=true", f"hydra.run.dir={out}"], out.parent))
    assert code == 0, err[-2000:]
    return out


@pytest.mark.parametrize(("name", "args"), [("rollouts.mcap", ["--from-mcap"]), ("rollouts.rrd", [])])
def test_replay_of_a_truncated_rollout_file(name, args, rollouts, tmp_path):
    copy = Path(shutil.copytree(rollouts, tmp_path / "ev"))
    path = copy / name
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    code, _, err = finish(start("replay.py", [str(copy), *args, "--out", str(tmp_path / "x.rrd")]
                                if args else [str(copy)], tmp_path))
    one_line_exit_2(code, err, name)


def test_recording_the_git_commit_never_writes_the_index_and_survives_a_git_that_hangs(tmp_path, monkeypatch):
    """Every run records HEAD (and -dirty); its ``git status`` must not take the index lock, which a run killed while
    it asks (or a timeout) would leave behind, stopping the user's next commit."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(tmp_path), *args], capture_output=True, text=True, check=True).stdout

    git("init", "-q")
    (tmp_path / "a.txt").write_text("a\n")
    git("add", "a.txt")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "a")
    head = git("rev-parse", "HEAD").strip()
    index = tmp_path / ".git" / "index"
    os.utime(tmp_path / "a.txt", (time.time() + 5, time.time() + 5))  # stale stat info: a plain status rewrites it
    before = (index.read_bytes(), index.stat().st_mtime_ns)
    assert common.git_commit(tmp_path) == head
    assert (index.read_bytes(), index.stat().st_mtime_ns) == before and not (tmp_path / ".git" / "index.lock").exists()
    (tmp_path / "a.txt").write_text("b\n")
    assert common.git_commit(tmp_path) == f"{head}-dirty"

    def hangs(*args, **kwargs):
        raise subprocess.TimeoutExpired(args[0], kwargs.get("timeout", 0))

    monkeypatch.setattr(common.subprocess, "run", hangs)
    assert common.git_commit(tmp_path) == "unknown"
