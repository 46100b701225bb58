"""Chained PPO training with rsl-rl (SPEC 8) and the simultaneous baselines (SPEC 9).

A run is a list of stages. In the chain, a stage is one UAV learning with rsl-rl's OnPolicyRunner while
every other UAV flies its frozen policy (mean action, no heuristic) or, before it has one, the APF. The
simultaneous baselines cut the same total learner-sample budget into as many stages: one policy shared by
all UAVs (rsl-rl sees num_envs x num_uavs envs), or one PPO per UAV, all learning at once.

Everything a stage produces is written atomically under the run dir, and ``state.json`` lists the
finished stages, so a killed run resumes from the last finished stage (or the last checkpoint inside the
unfinished one) and loses nothing.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import re
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from rsl_rl.runners import OnPolicyRunner
from tqdm import tqdm

from formation.apf import APF
from formation.config import ChainConfig, Config, PPOConfig, TrainConfig
from formation.controllers import Pilots
from formation.learner_env import LearnerVecEnv
from formation.patterns import centre_uav, formation_offsets
from formation.policies import FrozenPolicies, load_policy, policy_from_actor, save_policy
from formation.sim import ForestSim

STATE_FILE = "state.json"


class RunError(RuntimeError):
    """A run dir that cannot be started or resumed as asked."""


@dataclass
class Stage:
    """One unit of training: ``uav`` learns (-1: every UAV) in ``round`` (0 = the first pass)."""

    index: int
    uav: int
    round: int

    @property
    def name(self) -> str:
        who = "all" if self.uav < 0 else f"uav{self.uav}"
        return f"stage{self.index:02d}_r{self.round}_{who}"


def chain_order(chain: ChainConfig, num_uavs: int, pattern: str, spacing: float) -> list[int]:
    """``chain.order``, or the formation centre first, then the others by index."""
    if chain.order is not None:
        return list(chain.order)
    first = centre_uav(formation_offsets(pattern, num_uavs, spacing))
    return [first] + [u for u in range(num_uavs) if u != first]


def plan_stages(cfg: TrainConfig) -> list[Stage]:
    """The stages of a run: (1 + rounds) passes over the order; one stage per UAV slot in every mode."""
    order = chain_order(cfg.chain, cfg.env.num_uavs, cfg.env.pattern, cfg.env.spacing)
    stages = []
    for rnd in range(cfg.chain.rounds + 1):
        for uav in order:
            who = uav if cfg.chain.mode == "chain" else -1
            stages.append(Stage(len(stages), who, rnd))
    return stages


def train_cfg_dict(ppo: PPOConfig) -> dict:
    """The plain dict rsl-rl's OnPolicyRunner takes (a fresh one per runner: rsl-rl writes into it)."""
    model = {"class_name": "MLPModel", "hidden_dims": list(ppo.hidden_dims), "activation": ppo.activation,
             "obs_normalization": ppo.obs_normalization}
    return {
        "algorithm": {"class_name": "PPO", "learning_rate": ppo.learning_rate, "gamma": ppo.gamma, "lam": ppo.lam,
                      "clip_param": ppo.clip_param, "num_learning_epochs": ppo.num_learning_epochs,
                      "num_mini_batches": ppo.num_mini_batches, "entropy_coef": ppo.entropy_coef,
                      "value_loss_coef": ppo.value_loss_coef, "max_grad_norm": ppo.max_grad_norm,
                      "schedule": ppo.schedule, "desired_kl": ppo.desired_kl},
        "actor": {**model, "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": ppo.init_std}},
        "critic": dict(model),
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "num_steps_per_env": ppo.num_steps_per_env,
        "save_interval": ppo.save_interval,
        "logger": "tensorboard",
        "check_for_nan": True,
    }


class StageRunner(OnPolicyRunner):
    """rsl-rl's OnPolicyRunner with atomic, code-free checkpoints and a per-iteration hook."""

    def __init__(self, env, train_cfg: dict, log_dir: str | None, device: str,
                 on_iteration: Callable[[int, dict], None] | None = None):
        with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the model summaries
            super().__init__(env, train_cfg, log_dir, device)
        self.on_iteration = on_iteration
        original = self.logger.log

        def log(**kwargs):
            with contextlib.redirect_stdout(io.StringIO()):  # its console block; we show a progress bar
                original(**kwargs)
            if self.on_iteration is not None:
                self.on_iteration(kwargs["it"], kwargs)

        self.logger.log = log

    def save(self, path: str, infos: dict | None = None) -> None:
        saved = self.alg.save()
        saved["iter"] = self.current_learning_iteration
        saved["infos"] = infos
        tmp = f"{path}.tmp"
        torch.save(saved, tmp)
        os.replace(tmp, path)

    def load(self, path: str, load_cfg: dict | None = None, strict: bool = True, map_location: str | None = None
             ) -> dict:
        loaded = torch.load(path, weights_only=True, map_location=map_location)
        if self.alg.load(loaded, load_cfg, strict):
            self.current_learning_iteration = loaded["iter"]
        return loaded["infos"]


def write_json(path: Path, data) -> None:
    """Write JSON atomically."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def latest_checkpoint(stage_dir: Path) -> Path | None:
    found = [(int(m.group(1)), p) for p in stage_dir.glob("model_*.pt") if (m := re.fullmatch(r"model_(\d+)\.pt",
                                                                                              p.name))]
    return max(found)[1] if found else None


class ChainTrainer:
    """Runs (or resumes) the stages of one training run in ``run_dir``."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, progress: bool = True,
                 stage_eval: Callable[[dict[int, dict], int], dict] | None = None):
        self.cfg, self.run_dir, self.progress = cfg, Path(run_dir), progress
        self.stages = plan_stages(cfg)
        self.stage_eval = stage_eval
        self.device = torch.device(cfg.sim.device)
        self.policy_dir = self.run_dir / "policies"
        self.obs_dim = 3 + 6 + 3 * cfg.env.obs_trees + 6
        samples_per_step = cfg.ppo.num_envs * (cfg.env.num_uavs if cfg.chain.mode == "simultaneous_shared" else 1)
        self.iterations = max(1, math.ceil(cfg.chain.steps_per_stage / (samples_per_step * cfg.ppo.num_steps_per_env)))
        self.samples_per_iteration = samples_per_step * cfg.ppo.num_steps_per_env

    # ------------------------------------------------------------------ state
    def state(self) -> dict:
        path = self.run_dir / STATE_FILE
        return json.loads(path.read_text()) if path.exists() else {"finished": [], "stages": len(self.stages)}

    def policies(self) -> dict[int, dict]:
        """The latest policy of every UAV that has one."""
        out = {}
        for u in range(self.cfg.env.num_uavs):
            path = self.policy_dir / f"uav{u}.pt"
            if path.exists():
                out[u] = load_policy(path, self.obs_dim)
        return out

    # ------------------------------------------------------------------ running
    def run(self) -> None:
        self.policy_dir.mkdir(parents=True, exist_ok=True)
        state = self.state()
        if state.get("stages") != len(self.stages):
            raise RunError(f"{self.run_dir} holds a run of {state.get('stages')} stages, this config plans "
                           f"{len(self.stages)}: resume it with its own config")
        for stage in self.stages:
            if stage.index in state["finished"]:
                continue
            self._run_stage(stage)
            state["finished"].append(stage.index)
            write_json(self.run_dir / STATE_FILE, state)

    def _pilots(self, sim_envs: int, learners: list[int]) -> Pilots:
        cfg = self.cfg
        n = cfg.env.num_uavs
        pilots = Pilots(n, APF(cfg.apf, cfg.env, sim_envs, n, self.device))
        frozen = {u: p for u, p in self.policies().items() if u not in learners}
        if frozen and cfg.chain.mode == "chain":
            pilots.assign(sorted(frozen), FrozenPolicies(frozen, self.device))
        pilots.assign(learners, None)
        return pilots

    def _run_stage(self, stage: Stage) -> None:
        cfg = self.cfg
        stage_dir = self.run_dir / "stages" / stage.name
        stage_dir.mkdir(parents=True, exist_ok=True)
        learners = list(range(cfg.env.num_uavs)) if stage.uav < 0 else [stage.uav]
        torch.manual_seed(cfg.seed * 100_003 + stage.index)
        pilots = self._pilots(cfg.ppo.num_envs, learners)
        venv = LearnerVecEnv(cfg.env, cfg.reward, cfg.heuristic, pilots, cfg.ppo.num_envs, device=self.device,
                             seed=cfg.seed * 100_003 + stage.index, compile=cfg.sim.compile)
        bar = tqdm(total=self.iterations, desc=f"{stage.name} [{stage.index + 1}/{len(self.stages)}]", unit="it",
                   disable=not self.progress, leave=True)
        started = time.time()
        done_before = 0

        def on_iteration(it: int, info: dict) -> None:
            nonlocal done_before
            done = it + 1
            venv.progress = done / self.iterations
            row = self._train_row(stage, done, runner, venv, info, started)
            with open(self.run_dir / "train.jsonl", "a") as f:
                f.write(json.dumps(row) + "\n")
            bar.update(done - done_before)
            done_before = done
            bar.set_postfix(reward=f"{row['mean_reward']:.1f}" if row["mean_reward"] is not None else "-",
                            success=f"{row['success_rate']:.2f}" if row["success_rate"] is not None else "-",
                            sps=f"{row['samples_per_s']:.0f}")

        runner = StageRunner(venv, train_cfg_dict(cfg.ppo), str(stage_dir), str(self.device), on_iteration)
        checkpoint = latest_checkpoint(stage_dir)
        previous = self._previous_checkpoint(stage)
        if checkpoint is not None:
            runner.load(str(checkpoint))
            done_before = runner.current_learning_iteration + 1
            bar.update(done_before)
        elif previous is not None:
            runner.load(str(previous), load_cfg={"actor": True, "critic": True, "optimizer": True})
        remaining = self.iterations - done_before
        if remaining > 0:
            runner.current_learning_iteration = done_before
            with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl announces where it stores the git diff
                runner.learn(remaining)
        bar.close()
        runner.save(str(stage_dir / "final.pt"))
        for old in stage_dir.glob("model_*.pt"):
            old.unlink()
        policy = policy_from_actor(runner.alg.get_policy(), cfg.ppo.activation)
        for u in learners:
            save_policy(policy, self.policy_dir / f"uav{u}.pt")
        if self._last_stage_of(stage):
            self._export(runner, learners)
        if self.stage_eval is not None and cfg.chain.stage_eval_episodes > 0:
            metrics = self.stage_eval(self.policies(), stage.index)
            write_json(stage_dir / "eval.json", metrics)
            tqdm.write(f"{stage.name}: quick evaluation {metrics['success_rate']:.1%} success "
                       f"on {metrics['episodes']} episodes") if self.progress else None
        write_json(stage_dir / "timing.json", {"seconds": time.time() - started, **venv.timing})

    def _last_stage_of(self, stage: Stage) -> bool:
        return all(later.uav != stage.uav for later in self.stages[stage.index + 1:])

    def _previous_checkpoint(self, stage: Stage) -> Path | None:
        """The final checkpoint of this UAV's previous stage (refinement continues from its own weights)."""
        for earlier in reversed(self.stages[: stage.index]):
            if earlier.uav == stage.uav:
                path = self.run_dir / "stages" / earlier.name / "final.pt"
                return path if path.exists() else None
        return None

    def _export(self, runner: StageRunner, learners: list[int]) -> None:
        """TorchScript and ONNX files of the final policies (rsl-rl's exporters), for use outside the project."""
        export = self.run_dir / "export"
        for name in ("torch.onnx", "onnx_ir", "onnxscript"):
            logging.getLogger(name).setLevel(logging.ERROR)
        for u in learners:
            runner.export_policy_to_jit(str(export), f"uav{u}.pt")
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                runner.export_policy_to_onnx(str(export), f"uav{u}.onnx")

    def _train_row(self, stage: Stage, done: int, runner: StageRunner, venv: LearnerVecEnv, info: dict,
                   started: float) -> dict:
        rewards = runner.logger.rewbuffer
        stats = venv.stats.take()
        elapsed = time.time() - started
        iteration_time = info["collect_time"] + info["learn_time"]
        return {
            "stage": stage.index, "uav": stage.uav, "round": stage.round, "iteration": done,
            "learner_steps": done * self.samples_per_iteration,
            "total_learner_steps": (stage.index * self.iterations + done) * self.samples_per_iteration,
            "mean_reward": sum(rewards) / len(rewards) if rewards else None,
            **stats,
            "samples_per_s": self.samples_per_iteration / max(iteration_time, 1e-9),
            "collect_s": info["collect_time"], "learn_s": info["learn_time"], "wall_s": elapsed,
            "action_std": float(info["action_std"].detach().mean()),
        }


def make_frozen_pilots(cfg: Config, policies: dict[int, dict]) -> Callable[[ForestSim], Pilots]:
    """Evaluation pilots: every UAV with a policy flies it, the rest fly the APF."""

    def build(sim: ForestSim) -> Pilots:
        pilots = Pilots(sim.num_uavs, APF(cfg.apf, cfg.env, sim.num_envs, sim.num_uavs, sim.device))
        if policies:
            pilots.assign(sorted(policies), FrozenPolicies(policies, sim.device))
        return pilots

    return build


def describe(cfg: TrainConfig) -> dict:
    """A JSON-able summary of the plan (for run.json)."""
    return {"stages": [asdict(s) for s in plan_stages(cfg)], "mode": cfg.chain.mode}
