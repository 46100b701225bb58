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
import copy
import io
import json
import logging
import math
import os
import re
import time
from collections import deque
from collections.abc import Callable, Generator
from dataclasses import asdict, dataclass
from pathlib import Path
from types import MethodType

import torch
from rsl_rl.env import VecEnv
from rsl_rl.runners import OnPolicyRunner
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict
from tqdm import tqdm

from formation import host, rng
from formation.apf import APF
from formation.config import ChainConfig, Config, PPOConfig, TrainConfig
from formation.controllers import Pilots
from formation.evaluate import run_episodes
from formation.geodesic import Route, route_grid
from formation.imitation import Anchor, apf_sequences, imitate
from formation.learner_env import LearnerVecEnv
from formation.onednn import plain_layers, use_onednn
from formation.patterns import centre_uav, formation_offsets
from formation.policies import (
    EnsemblePolicies,
    FrozenPolicies,
    PolicyError,
    check_policy_fits,
    load_actor_from_policy,
    load_policy,
    policy_from_actor,
    policy_obs_dim,
    save_atomic,
    save_policy,
    stacking_problem,
)
from formation.rollouts import TrainingRecorder, World, run_metadata
from formation.shield import Shield
from formation.sim import ForestSim

STATE_FILE = "state.json"
HARD_FILE = "hard_episodes.json"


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
    """The stages of a run: (1 + rounds) passes over the order; one stage per UAV slot in every mode. Without PPO
    (``chain.steps_per_stage=0``) only the stages that imitate: the first pass of a chain, the shared policy's first
    stage (the others would copy their policy unchanged)."""
    order = chain_order(cfg.chain, cfg.env.num_uavs, cfg.env.pattern, cfg.env.spacing)
    if cfg.chain.steps_per_stage == 0:
        return [Stage(i, uav if cfg.chain.mode == "chain" else -1, 0)
                for i, uav in enumerate(order if cfg.chain.mode == "chain" else order[:1])]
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
    if ppo.rnn_hidden_dim > 0:
        model |= {"class_name": "RNNModel", "rnn_type": "gru", "rnn_hidden_dim": ppo.rnn_hidden_dim,
                  "rnn_num_layers": 1}
    return {
        "algorithm": {"class_name": "PPO", "learning_rate": ppo.learning_rate, "gamma": ppo.gamma, "lam": ppo.lam,
                      "clip_param": ppo.clip_param,
                      "use_clipped_value_loss": ppo.clip_value_loss, "num_learning_epochs": ppo.num_learning_epochs,
                      "num_mini_batches": ppo.num_mini_batches, "entropy_coef": ppo.entropy_coef,
                      "value_loss_coef": ppo.value_loss_coef, "max_grad_norm": ppo.max_grad_norm,
                      "schedule": ppo.schedule, "desired_kl": ppo.desired_kl,
                      "use_mixed_precision": ppo.mixed_precision},
        "actor": {**model, "distribution_cfg": distribution_cfg(ppo)},
        "critic": dict(model),
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "num_steps_per_env": ppo.num_steps_per_env,
        "save_interval": ppo.save_interval,
        "reward_scale": ppo.reward_scale,
        "onednn": ppo.onednn and not ppo.mixed_precision,
        "logger": "tensorboard",
        "check_for_nan": True,
    }


def distribution_cfg(ppo: PPOConfig) -> dict:
    """rsl-rl's action distribution for ``ppo.std``: one learned std per axis (rsl-rl's Gaussian, its
    log-probability and entropy computed per axis: :class:`formation.noise.AxisGaussianDistribution`), or a log std
    output per state (its std head starts at zero weights and ``log(init_std)`` bias: ``init_std`` in every state);
    with ``ppo.noise_correlation`` the per-axis Gaussian whose rollout noise is correlated in time. ``ppo.min_std``
    > 0 sets the lower end of rsl-rl's ``std_range``, which each of them clamps its std to."""
    floor = {"std_range": [ppo.min_std, 1e6]} if ppo.min_std > 0 else {}
    if ppo.std == "state":
        return {"class_name": "HeteroscedasticGaussianDistribution", "init_std": ppo.init_std, "std_type": "log",
                **floor}
    if ppo.noise_correlation > 0:
        return {"class_name": "formation.noise:CorrelatedGaussianDistribution", "init_std": ppo.init_std,
                "correlation": ppo.noise_correlation, **floor}
    return {"class_name": "formation.noise:AxisGaussianDistribution", "init_std": ppo.init_std, **floor}


def gather_once_mini_batches(storage: RolloutStorage, num_mini_batches: int, num_epochs: int = 8
                             ) -> Generator[RolloutStorage.Batch, None, None]:
    """rsl-rl's feed-forward ``mini_batch_generator``, each mini-batch gathered once for all epochs.

    rsl-rl draws one permutation per update and cuts it into the same mini-batches in every epoch, gathering
    each field again each epoch with advanced indexing. This yields the same batches in the same order from the
    same random draw (tested), gathered once with ``index_select``; fresh ``Batch`` objects each epoch, so
    rsl-rl's per-batch reassignments do not carry over. In a profile of the update at 4096 envs the gathering
    went from 13% of its time to under 1%.
    """
    if storage.training_type != "rl":
        raise ValueError("This function is only available for reinforcement learning training.")
    batch_size = storage.num_envs * storage.num_transitions_per_env
    if not 1 <= num_mini_batches <= batch_size:
        raise ValueError("num_mini_batches must be between 1 and the rollout batch size.")
    indices = torch.randperm(batch_size, requires_grad=False, device=storage.device)
    fields = {"observations": storage.observations.flatten(0, 1), "actions": storage.actions.flatten(0, 1),
              "values": storage.values.flatten(0, 1), "advantages": storage.advantages.flatten(0, 1),
              "returns": storage.returns.flatten(0, 1), "old_actions_log_prob": storage.actions_log_prob.flatten(0, 1)}
    params = tuple(p.flatten(0, 1) for p in storage.distribution_params)
    batches = []
    for i in range(num_mini_batches):
        idx = indices[i * batch_size // num_mini_batches:(i + 1) * batch_size // num_mini_batches]
        batch = {k: (v.apply(lambda t, idx=idx: t.index_select(0, idx), batch_size=[len(idx)])
                     if isinstance(v, TensorDict) else v.index_select(0, idx)) for k, v in fields.items()}
        batch["old_distribution_params"] = tuple(p.index_select(0, idx) for p in params)
        batches.append(batch)
    for _ in range(num_epochs):
        for batch in batches:
            yield RolloutStorage.Batch(**batch)


def networks_on_onednn(alg) -> None:
    """The actor's and critic's linear layers of rsl-rl's PPO ``alg`` on oneDNN (``ppo.onednn``)."""
    use_onednn(alg.actor)
    use_onednn(alg.critic)


def foreach_optimizer(optimizer: torch.optim.Optimizer) -> None:
    """Have ``optimizer`` (rsl-rl's Adam) step all its parameters with torch's multi-tensor kernels.

    On CPU torch defaults to small kernels per operation and parameter (13 parameters, 20 steps per PPO update with
    the default network and mini-batches); the multi-tensor path gives the same parameters bit for bit (tested).
    """
    for group in optimizer.param_groups:
        group["foreach"] = True


class StageRunner(OnPolicyRunner):
    """rsl-rl's OnPolicyRunner with atomic, code-free checkpoints, a per-iteration hook, its PPO update's
    mini-batches gathered once per update instead of once per epoch (same batches: ``gather_once_mini_batches``),
    its Adam on torch's multi-tensor kernels (same steps: ``foreach_optimizer``), the rewards PPO stores
    scaled by ``train_cfg["reward_scale"]`` (its logger sees them unscaled), and with ``train_cfg["onednn"]`` its
    actor's and critic's linear layers on oneDNN (:func:`formation.onednn.use_onednn`)."""

    def __init__(self, env, train_cfg: dict, log_dir: str | None, device: str,
                 on_iteration: Callable[[int, dict], None] | None = None):
        reward_scale = train_cfg.pop("reward_scale", 1.0)
        onednn = train_cfg.pop("onednn", False)
        with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the model summaries
            super().__init__(env, train_cfg, log_dir, device)
        if reward_scale != 1.0:
            store = self.alg.process_env_step
            self.alg.process_env_step = lambda obs, rewards, dones, extras: store(obs, rewards * reward_scale, dones,
                                                                                   extras)
        if onednn:
            networks_on_onednn(self.alg)
        self.alg.storage.mini_batch_generator = MethodType(gather_once_mini_batches, self.alg.storage)
        foreach_optimizer(self.alg.optimizer)
        load_alg = self.alg.load

        def load_and_keep_foreach(*args, **kwargs):  # loading an optimizer state replaces its groups' options
            out = load_alg(*args, **kwargs)
            foreach_optimizer(self.alg.optimizer)
            return out

        self.alg.load = load_and_keep_foreach
        self.on_iteration = on_iteration
        self.anchor: Anchor | None = None
        """``chain.anchor_lr``: the imitation step after every PPO update, or None."""
        update = self.alg.update

        def update_and_anchor() -> dict[str, float]:
            losses = update()
            if self.anchor is not None:  # rsl-rl's update leaves the rollout in its storage (clear() resets a cursor)
                losses |= self.anchor.step(self.alg.storage)
            return losses

        self.alg.update = update_and_anchor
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
        save_atomic(saved, path)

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


def _load_checkpoint(runner: StageRunner, path: Path, load_cfg: dict | None = None) -> None:
    """Load an rsl-rl checkpoint; a truncated or foreign one is a RunError naming the file."""
    try:
        runner.load(str(path), load_cfg=load_cfg)
    except Exception as err:  # noqa: BLE001 - truncated or foreign files raise many types
        raise RunError(f"checkpoint {path} is unreadable or does not fit this run ({type(err).__name__}): "
                       "delete it to redo its stage from the one before") from err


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
        # every mode spends the same learner samples: in the simultaneous ones each env step teaches N UAVs
        samples_per_step = cfg.ppo.num_envs * (1 if cfg.chain.mode == "chain" else cfg.env.num_uavs)
        # chain.steps_per_stage=0: no PPO at all, every stage keeps its imitated actor (validated to have one)
        self.iterations = (max(1, math.ceil(cfg.chain.steps_per_stage / (samples_per_step * cfg.ppo.num_steps_per_env)))
                           if cfg.chain.steps_per_stage > 0 else 0)
        self.samples_per_iteration = samples_per_step * cfg.ppo.num_steps_per_env
        self._demonstrations: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self._ticks: tuple[int, int] | None = None
        """CPU time readings (:func:`host.cpu_ticks`) at the last ``train.jsonl`` row or stage start."""
        self.residual = cfg.ppo.residual == "apf"
        """Policies learn a correction to the APF's action (``ppo.residual=apf``)."""
        self.observe_base = cfg.ppo.observe_base
        """Residual policies also observe the APF's action (``ppo.observe_base``)."""
        self.observe_escape = cfg.ppo.observe_escape
        """Policies also observe the escape state of an APF stepped along their flight (``ppo.observe_escape``)."""
        self.base_from_step = cfg.ppo.residual_from_step
        """Residual corrections count from this step of an episode on (``ppo.residual_from_step``)."""
        self.policy_extras = policy_extras(cfg)
        """What every policy file of this run records besides its weights."""
        self._in_flight: tuple[ForestSim, Pilots] | None = None
        """``chain.continue_episodes``: the last stage's simulator and pilots, their episodes in flight."""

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
                out[u] = load_policy(path, self.obs_dim, num_uavs=self.cfg.env.num_uavs)
        return out

    # ------------------------------------------------------------------ running
    def run(self) -> None:
        self.init_policies()  # a bad chain.init_run stops here, before any work
        self.policy_dir.mkdir(parents=True, exist_ok=True)
        state = self.state()
        if not (self.run_dir / STATE_FILE).exists():  # from the first moment on, the dir holds a (resumable) run
            write_json(self.run_dir / STATE_FILE, state)
        if state.get("stages") != len(self.stages):
            raise RunError(f"{self.run_dir} holds a run of {state.get('stages')} stages, this config plans "
                           f"{len(self.stages)}: resume it with its own config")
        for stage in self.stages:
            if stage.index in state["finished"]:
                continue
            if self.cfg.chain.mode == "simultaneous_independent":
                self._run_independent_stage(stage)
            else:
                self._run_stage(stage)
            state["finished"].append(stage.index)
            write_json(self.run_dir / STATE_FILE, state)

    def _route(self, num_envs: int) -> Route | None:
        """The route the policies observe (``ppo.observe_route``), or None."""
        cfg = self.cfg
        if not cfg.ppo.observe_route:
            return None
        return Route(cfg.env, num_envs, cfg.env.num_uavs, self.device, route_grid(cfg.teacher))

    def _pilots(self, sim_envs: int, learners: list[int]) -> Pilots:
        cfg = self.cfg
        n = cfg.env.num_uavs
        apf = APF(cfg.apf, cfg.env, sim_envs, n, self.device, compile=cfg.sim.compile)
        base = apf if self.residual else None
        pilots = Pilots(n, apf, base=base, observe_base=self.observe_base, base_from_step=self.base_from_step,
                        monitor=escape_monitor(cfg, self.observe_escape, sim_envs, self.device, cfg.sim.compile, base),
                        route=self._route(sim_envs))
        frozen = {u: p for u, p in self.policies().items() if u not in learners}
        if frozen and cfg.chain.mode == "chain":
            pilots.assign(sorted(frozen), FrozenPolicies(frozen, self.device, observe=pilots.observations))
        pilots.assign(learners, None)
        return pilots

    def _run_stage(self, stage: Stage) -> None:
        cfg = self.cfg
        stage_dir = self.run_dir / "stages" / stage.name
        stage_dir.mkdir(parents=True, exist_ok=True)
        learners = list(range(cfg.env.num_uavs)) if stage.uav < 0 else [stage.uav]
        torch.manual_seed(cfg.seed * 100_003 + stage.index)
        sim, pilots = self._in_flight or (None, self._pilots(cfg.ppo.num_envs, learners))
        teacher = (APF(cfg.teacher, cfg.env, cfg.ppo.num_envs, cfg.env.num_uavs, self.device, compile=cfg.sim.compile)
                   if self.anchor_rate(stage, 0) > 0 else None)  # none where the anchor has ended
        venv = LearnerVecEnv(cfg.env, cfg.reward, cfg.heuristic, pilots, cfg.ppo.num_envs, device=self.device,
                             seed=cfg.seed * 100_003 + stage.index, compile=cfg.sim.compile, sim=sim,
                             episode_pool=None if sim is not None else self._hard_pool(), teacher=teacher)
        bar = tqdm(total=self.iterations, desc=f"{stage.name} [{stage.index + 1}/{len(self.stages)}]", unit="it",
                   disable=not self.progress, leave=True)
        started, self._ticks = time.time(), host.cpu_ticks()
        done_before = 0

        recorder = self._recorder(venv, stage)

        def on_iteration(it: int, info: dict) -> None:
            nonlocal done_before
            done = it + 1
            if recorder is not None and done % cfg.chain.rollout_every == 0:
                recorder.arm()  # iteration ``done`` (0-based) is a sampled one
            if done == warmup_until:
                self._end_critic_warmup(runner)
            if selection is not None and (done % cfg.chain.select_every == 0 or done == self.iterations):
                selection.score(runner, done)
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
            _load_checkpoint(runner, checkpoint)
            done_before = runner.current_learning_iteration + 1
            bar.update(done_before)
        elif previous is not None:
            _load_checkpoint(runner, previous, load_cfg={"actor": True, "critic": True, "optimizer": True})
        if checkpoint is None and previous is None and self.residual:
            zero_last_layer(runner.alg.actor)
        warmup_until = 0
        if previous is None and (self.cfg.chain.imitation_steps > 0 or self.cfg.chain.init_run):
            if checkpoint is None:  # a UAV's first stage, or the shared policy's
                if self.cfg.chain.init_run:
                    self._start_from_run(runner, learners[0])
                else:
                    self._imitate(runner, stage)
            warmup_until = self.cfg.chain.critic_warmup
            if done_before < warmup_until and self.iterations > 0:
                self._start_critic_warmup(runner)
        if cfg.ppo.freeze_normalizer:
            freeze_normalizer(runner.alg.actor)
        if teacher is not None:
            runner.anchor = Anchor(runner.alg.actor, venv, cfg.ppo.num_mini_batches, cfg.chain.anchor_epochs,
                                   lambda it: self.anchor_rate(stage, it), seed=cfg.seed * 100_003 + stage.index,
                                   start_iteration=done_before)
        self._trim_log(stage, done_before)
        venv.progress = done_before / max(1, self.iterations)  # a resumed stage's heuristic goes on where it stopped
        remaining = self.iterations - done_before
        if recorder is not None and done_before % cfg.chain.rollout_every == 0:
            recorder.arm()
        selection = None
        if cfg.chain.select_every > 0 and self.stage_eval is not None:
            selection = _Selection(stage_dir, learners, self.policies(), self.stage_eval, stage.index,
                                   cfg.ppo.activation, self.policy_extras, cfg.chain.select_margin)
            if done_before == 0:
                selection.score(runner, 0)  # the stage's start: the imitated actor or the previous round's policy
        if remaining > 0:
            runner.current_learning_iteration = done_before
            # rsl-rl stores the git diff of the checkout; a git that may not write the index (GIT_OPTIONAL_LOCKS=0)
            # cannot leave .git/index.lock behind when a run is killed while it asks
            os.environ.setdefault("GIT_OPTIONAL_LOCKS", "0")
            with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl announces where it stores the git diff
                runner.learn(remaining)
        bar.close()
        if selection is not None:
            selection.restore_best(runner)
        if recorder is not None:
            recorder.write(stage_dir, self._rollout_metadata())
        runner.save(str(stage_dir / "final.pt"))
        for old in stage_dir.glob("model_*.pt"):
            old.unlink()
        policy = policy_from_actor(runner.alg.get_policy(), cfg.ppo.activation) | self.policy_extras
        for u in learners:
            save_policy(policy, self.policy_dir / f"uav{u}.pt")
        if self._last_stage_of(stage):
            self._export(runner, learners)
        self._stage_eval(stage, stage_dir)
        write_json(stage_dir / "timing.json", {"seconds": time.time() - started, **venv.timing})
        if cfg.chain.continue_episodes:
            self._in_flight = (venv.sim, pilots)

    def anchor_rate(self, stage: Stage, iteration: int) -> float:
        """``chain.anchor_lr`` at a stage's iteration (0-based): falling linearly with the run's iterations done, 0
        from ``chain.anchor_until`` of them on."""
        chain = self.cfg.chain
        if chain.anchor_lr <= 0 or self.iterations == 0:
            return 0.0
        done = (stage.index * self.iterations + iteration) / (len(self.stages) * self.iterations)
        return chain.anchor_lr * max(0.0, 1.0 - done / chain.anchor_until)

    def _recorder(self, venv: LearnerVecEnv, stage: Stage) -> TrainingRecorder | None:
        """With ``chain.rollout_every`` > 0, a recorder of env 0's episodes attached to ``venv``; else None."""
        if self.cfg.chain.rollout_every <= 0:
            return None
        sim = venv.sim
        venv.recorder = TrainingRecorder(World.from_env(self.cfg.env), sim.offsets.detach().cpu().numpy(),
                                         venv.pilots.names(), self.cfg.seed * 100_003 + stage.index)
        return venv.recorder

    def _rollout_metadata(self) -> dict[str, str]:
        """The MCAP ``run`` metadata of a stage's rollouts: the run's config.yaml and run.json's git commit."""
        config = self.run_dir / "config.yaml"
        meta = self.run_dir / "run.json"
        commit = json.loads(meta.read_text()).get("git_commit", "unknown") if meta.exists() else "unknown"
        return run_metadata(config.read_text() if config.exists() else "", commit)

    def _hard_pool(self) -> tuple[torch.Tensor, float] | None:
        """(episode keys, ``chain.hard_fraction``) of the training episodes the APF fails, or None (off).

        The APF flies ``chain.hard_screen`` episodes of a training stream no stage trains on, once per run; the
        failures' indices are kept in ``hard_episodes.json``, so a resumed run mixes in the same ones."""
        chain = self.cfg.chain
        if chain.hard_fraction <= 0:
            return None
        path = self.run_dir / HARD_FILE
        seed = self.cfg.seed * 100_003 + 90_000
        if path.exists():
            found = json.loads(path.read_text())
        else:
            screen = copy.deepcopy(self.cfg)
            screen.eval.split, screen.eval.seed, screen.eval.episodes = "train", seed, chain.hard_screen
            screen.eval.shield = "none"  # the episodes hard for the APF the teammates fly
            screen.eval.progress = self.progress
            started = time.time()
            rows = run_episodes(screen, make_frozen_pilots(screen, {}))  # no policies: every UAV flies the APF
            failed = [r["episode"] for r in rows if not r["success"]]
            if not failed:
                raise RunError(f"the APF succeeds in all {len(rows)} screened training episodes: no hard episodes "
                               "to mix in (raise chain.hard_screen or set chain.hard_fraction=0)")
            found = {"split": "train", "seed": seed, "screened": len(rows), "episodes": failed,
                     "timeouts": sum(r["timeout"] for r in rows), "seconds": time.time() - started}
            write_json(path, found)
            if self.progress:
                tqdm.write(f"hard episodes: the APF fails {len(failed)} of {len(rows)} training episodes "
                           f"({found['timeouts']} time-outs); {chain.hard_fraction:.0%} of training episodes "
                           "come from them")
        keys = rng.episode_keys(found["split"], found["seed"], torch.tensor(found["episodes"], dtype=torch.int64))
        return keys.to(self.device), chain.hard_fraction

    def _imitate(self, runner: StageRunner, stage: Stage) -> None:
        """Fit the fresh actor to APF demonstrations (``chain.imitation_steps``), the same ones for every UAV (and
        for the one shared policy of ``simultaneous_shared``: the demonstrations hold every UAV's samples), then
        ``chain.imitation_rounds`` DAgger rounds in which the fitted actor flies every UAV (:func:`imitate`)."""
        chain = self.cfg.chain

        def demonstrations() -> tuple:  # made once, on the first stage that fits from them (none that resumes)
            if self._demonstrations is None:
                steps = max(1, math.ceil(chain.imitation_steps / self.cfg.ppo.num_envs))
                self._demonstrations = apf_sequences(self.cfg, self.cfg.ppo.num_envs, steps,
                                                     seed=self.cfg.seed * 100_003 + 50_000)
            return self._demonstrations

        seed = self.cfg.seed * 100_003 + stage.index
        def note(k: int, mse: float) -> None:
            if self.progress and chain.imitation_rounds:
                tqdm.write(f"{stage.name}: imitation fit {k}/{chain.imitation_rounds} (0: the APF's demonstrations, "
                           f"then DAgger rounds), mse {mse:.5f} (m/s)^2")

        def resumed(k: int) -> None:
            if self.progress:
                tqdm.write(f"{stage.name}: imitation resumed after fit {k}/{chain.imitation_rounds} (its checkpoint)")

        fitted = imitate(self.cfg, runner.alg.actor, runner.alg.critic, demonstrations, seed, on_fit=note,
                         checkpoint_dir=self.run_dir / "stages" / stage.name / "imitation", on_resume=resumed)
        write_json(self.run_dir / "stages" / stage.name / "imitation.json", fitted)
        if self.progress:
            tqdm.write(f"{stage.name}: fitted to {fitted['samples']:,} samples (APF demonstrations, "
                       f"{chain.imitation_rounds} DAgger rounds), mse {fitted['mse']:.5f} (m/s)^2")

    def init_policies(self) -> dict[int, dict]:
        """``chain.init_run``'s policy for every UAV that starts from it (none where it is off), read and checked
        against this run's task and options: :class:`PolicyError` names what does not fit."""
        init = self.cfg.chain.init_run
        if not init:
            return {}
        policy_dir = Path(init) / "policies"
        if not policy_dir.is_dir():
            raise RunError(f"chain.init_run: {init} is not a run dir with policies/ (a finished run of runners/run.py)")
        uavs = sorted({s.uav for s in self.stages if s.uav >= 0}) if self.cfg.chain.mode == "chain" else [0]
        out = {}
        for u in uavs:
            path = policy_dir / f"uav{u}.pt"
            policy = load_policy(path, self.obs_dim, num_uavs=self.cfg.env.num_uavs)
            for key in ("base", "observe_base", "observe_escape", "observe_route", "residual_from_step"):
                if policy.get(key) != self.policy_extras.get(key):
                    raise PolicyError(f"chain.init_run: {path} records {key}={policy.get(key)!r}, this run "
                                      f"{self.policy_extras.get(key)!r}: set the ppo options of the run that made it")
            ppo = self.cfg.ppo
            sizes = [ppo.rnn_hidden_dim or policy_obs_dim(policy), *ppo.hidden_dims, 3]
            check_policy_fits(policy, [(o, i) for i, o in zip(sizes[:-1], sizes[1:], strict=True)],
                              ppo.rnn_hidden_dim, f"chain.init_run: {path}")
            out[u] = policy
        return out

    def _start_from_run(self, runner: StageRunner, uav: int) -> None:
        """Start the fresh actor from ``chain.init_run``'s policy for ``uav`` (:func:`load_actor_from_policy`)."""
        source = f"chain.init_run: {Path(self.cfg.chain.init_run) / 'policies' / f'uav{uav}.pt'}"
        load_actor_from_policy(runner.alg.actor, self.init_policies()[uav], source)
        if self.progress:
            tqdm.write(f"{source}: the actor starts from it")

    @staticmethod
    def _start_critic_warmup(runner: StageRunner) -> None:
        """Freeze the actor so that the first PPO iterations train only the critic."""
        runner.alg.actor.requires_grad_(False)
        runner._warmup_lr = runner.alg.learning_rate

    @staticmethod
    def _end_critic_warmup(runner: StageRunner) -> None:
        """Release the actor; the adaptive schedule raised the learning rate while the KL was zero, undo that."""
        runner.alg.actor.requires_grad_(True)
        lr = getattr(runner, "_warmup_lr", runner.alg.learning_rate)
        runner.alg.learning_rate = lr
        for group in runner.alg.optimizer.param_groups:
            group["lr"] = lr

    def _run_independent_stage(self, stage: Stage) -> None:
        """Every UAV learns at once, each with its own rsl-rl PPO, on one shared simulator."""
        cfg = self.cfg
        n = cfg.env.num_uavs
        stage_dir = self.run_dir / "stages" / stage.name
        stage_dir.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(cfg.seed * 100_003 + stage.index)
        base = (APF(cfg.apf, cfg.env, cfg.ppo.num_envs, n, self.device, compile=cfg.sim.compile) if self.residual
                else None)
        pilots = Pilots(n, None, base=base, observe_base=self.observe_base, base_from_step=self.base_from_step,
                        monitor=escape_monitor(cfg, self.observe_escape, cfg.ppo.num_envs, self.device,
                                               cfg.sim.compile, base), route=self._route(cfg.ppo.num_envs))
        venv = LearnerVecEnv(cfg.env, cfg.reward, cfg.heuristic, pilots, cfg.ppo.num_envs, device=self.device,
                             seed=cfg.seed * 100_003 + stage.index, compile=cfg.sim.compile,
                             episode_pool=self._hard_pool())
        group = IndependentLearners(venv, cfg.ppo, self.device)
        try:
            done_before = group.load_latest(stage_dir, self._previous_dir(stage))
        except Exception as err:  # noqa: BLE001 - truncated or foreign checkpoints raise many types
            raise RunError(f"a checkpoint of {stage_dir} or the stage before it is unreadable or does not fit "
                           f"this run ({type(err).__name__})") from err
        if done_before == 0 and self._previous_dir(stage) is None and self.residual:
            for runner in group.runners:
                zero_last_layer(runner.alg.actor)
        self._trim_log(stage, done_before)
        bar = tqdm(total=self.iterations, initial=done_before, unit="it", disable=not self.progress,
                   desc=f"{stage.name} [{stage.index + 1}/{len(self.stages)}]")
        started, self._ticks = time.time(), host.cpu_ticks()
        recorder = self._recorder(venv, stage)
        for done in range(done_before + 1, self.iterations + 1):
            venv.progress = (done - 1) / self.iterations  # of the stage before this iteration, as in _run_stage
            if recorder is not None and (done - 1) % cfg.chain.rollout_every == 0:
                recorder.arm()
            info = group.iteration()
            row = self._train_row(stage, done, group, venv, info, started)
            with open(self.run_dir / "train.jsonl", "a") as f:
                f.write(json.dumps(row) + "\n")
            bar.update(1)
            bar.set_postfix(success=f"{row['success_rate']:.2f}" if row["success_rate"] is not None else "-",
                            sps=f"{row['samples_per_s']:.0f}")
            if done % cfg.ppo.save_interval == 0:
                group.save(stage_dir, f"model_{done - 1}.pt")
        bar.close()
        if recorder is not None:
            recorder.write(stage_dir, self._rollout_metadata())
        group.save(stage_dir, "final.pt")
        for old in stage_dir.glob("uav*/model_*.pt"):
            old.unlink()
        for u, runner in enumerate(group.runners):
            policy = policy_from_actor(runner.alg.get_policy(), cfg.ppo.activation) | self.policy_extras
            save_policy(policy, self.policy_dir / f"uav{u}.pt")
            if self._last_stage_of(stage):
                self._export(runner, [u])
        self._stage_eval(stage, stage_dir)
        write_json(stage_dir / "timing.json", {"seconds": time.time() - started, **venv.timing})

    def _trim_log(self, stage: Stage, done_before: int) -> None:
        """Drop the rows of ``train.jsonl`` that a (re)started stage will write again: rows of this stage past
        its checkpoint, of later stages, and a line cut short by a kill; rewritten atomically."""
        path = self.run_dir / "train.jsonl"
        if not path.exists():
            return
        lines = path.read_text().splitlines()
        kept = []
        for line in lines:
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if row["stage"] < stage.index or (row["stage"] == stage.index and row["iteration"] <= done_before):
                kept.append(line)
        if len(kept) != len(lines):
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text("".join(line + "\n" for line in kept))
            os.replace(tmp, path)

    def _previous_dir(self, stage: Stage) -> Path | None:
        return None if stage.index == 0 else self.run_dir / "stages" / self.stages[stage.index - 1].name

    def _stage_eval(self, stage: Stage, stage_dir: Path) -> None:
        if self.stage_eval is not None and self.cfg.chain.stage_eval_episodes > 0:
            metrics = self.stage_eval(self.policies(), stage.index)
            write_json(stage_dir / "eval.json", metrics)
            if self.progress:
                tqdm.write(f"{stage.name}: quick evaluation {metrics['success_rate']:.1%} success "
                           f"on {metrics['episodes']} episodes")

    def _last_stage_of(self, stage: Stage) -> bool:
        return all(later.uav != stage.uav for later in self.stages[stage.index + 1:])

    def _previous_checkpoint(self, stage: Stage) -> Path | None:
        """The final checkpoint of this UAV's previous stage (refinement continues from its own weights);
        with ``chain.warm_start`` a UAV's first stage starts from the stage just before it."""
        for earlier in reversed(self.stages[: stage.index]):
            if earlier.uav == stage.uav:
                path = self.run_dir / "stages" / earlier.name / "final.pt"
                return path if path.exists() else None
        if self.cfg.chain.warm_start and stage.index > 0:
            path = self.run_dir / "stages" / self.stages[stage.index - 1].name / "final.pt"
            return path if path.exists() else None
        return None

    def _export(self, runner: StageRunner, learners: list[int]) -> None:
        """TorchScript and ONNX files of the final policies (rsl-rl's exporters), for use outside the project."""
        export = self.run_dir / "export"
        staging = export / ".tmp"  # exported there, then renamed: no half-written file under a final name
        for name in ("torch.onnx", "onnx_ir", "onnxscript"):
            logging.getLogger(name).setLevel(logging.ERROR)
        for u in learners:
            with plain_layers(runner.alg.actor):  # TorchScript and ONNX take plain nn.Linear layers
                runner.export_policy_to_jit(str(staging), f"uav{u}.pt")
                with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                    runner.export_policy_to_onnx(str(staging), f"uav{u}.onnx")
            # the ONNX graph names its external data file: move the data first, the graph last
            for path in sorted(staging.glob(f"uav{u}.*"), key=lambda p: p.suffix == ".onnx"):
                os.replace(path, export / path.name)

    def _train_row(self, stage: Stage, done: int, runner: StageRunner | IndependentLearners, venv: LearnerVecEnv,
                   info: dict, started: float) -> dict:
        rewards = runner.logger.rewbuffer
        stats = venv.stats.take()
        elapsed = time.time() - started
        iteration_time = info["collect_time"] + info["learn_time"]
        ticks = host.cpu_ticks()  # the hypervisor's share of the CPU since the last row (a stage's start)
        steal, self._ticks = host.steal_share(self._ticks, ticks), ticks
        return {
            "stage": stage.index, "uav": stage.uav, "round": stage.round, "iteration": done,
            "learner_steps": done * self.samples_per_iteration,
            "total_learner_steps": (stage.index * self.iterations + done) * self.samples_per_iteration,
            "mean_reward": sum(rewards) / len(rewards) if rewards else None,
            **stats,
            "samples_per_s": self.samples_per_iteration / max(iteration_time, 1e-9),
            "collect_s": info["collect_time"], "learn_s": info["learn_time"], "wall_s": elapsed, "steal": steal,
            "action_std": float(info["action_std"].detach().mean()),
            **(runner.anchor.last if getattr(runner, "anchor", None) is not None else {}),
        }


class _Selection:
    """``chain.select_every``: scores a stage's learner on the quick evaluation and restores the best actor.

    Each score flies the learner's mean action (in the slots of ``learners``) with the other UAVs' current
    policies (or the APF) on the quick evaluation's training-split episodes; a later score replaces the best only
    when it beats it by more than ``margin`` (success rate), so the first of equal scores wins.
    The best actor's weights and every score are kept in the stage dir (``best_actor.pt``, ``selection.json``),
    so a resumed stage still knows them.
    """

    def __init__(self, stage_dir: Path, learners: list[int], others: dict[int, dict],
                 evaluate: Callable[[dict[int, dict], int], dict], stage: int, activation: str, extras: dict,
                 margin: float = 0.0):
        self.dir, self.learners, self.evaluate, self.stage, self.margin = stage_dir, learners, evaluate, stage, margin
        self.activation, self.extras = activation, extras
        self.others = {u: p for u, p in others.items() if u not in learners}
        path = stage_dir / "selection.json"
        self.record = json.loads(path.read_text()) if path.exists() else {"scores": [], "best": None}

    def score(self, runner: StageRunner, iteration: int) -> None:
        if any(row["iteration"] == iteration for row in self.record["scores"]):
            return
        policy = policy_from_actor(runner.alg.get_policy(), self.activation) | self.extras
        metrics = self.evaluate(self.others | {u: policy for u in self.learners}, self.stage)
        success = metrics["success_rate"]
        self.record["scores"].append({"iteration": iteration, "success_rate": success})
        best = self.record["best"]
        if best is None or success - best["success_rate"] > self.margin + 1e-9:  # k/E rates: no float ties
            save_atomic(runner.alg.actor.state_dict(), self.dir / "best_actor.pt")
            self.record["best"] = {"iteration": iteration, "success_rate": success}
        write_json(self.dir / "selection.json", self.record)

    def restore_best(self, runner: StageRunner) -> None:
        """Load the best-scoring actor into ``runner`` (its critic and optimizer stay those of the last iteration)."""
        best = self.record["best"]
        last = max(row["iteration"] for row in self.record["scores"])
        if best is not None and best["iteration"] != last:
            state = torch.load(self.dir / "best_actor.pt", map_location=runner.device, weights_only=True)
            runner.alg.actor.load_state_dict(state)


class _UAVView(VecEnv):
    """One UAV's columns of a LearnerVecEnv in which every UAV learns: what its own PPO is built on."""

    def __init__(self, venv: LearnerVecEnv, uav: int):
        self.venv, self.uav = venv, uav
        self.num_envs, self.num_actions = venv.sim.num_envs, 3
        self.max_episode_length, self.device, self.cfg = venv.max_episode_length, venv.device, venv.cfg
        self.episode_length_buf = venv.sim.state.step

    def get_observations(self) -> TensorDict:
        obs = self.venv.pilots.observations(self.venv.sim)[:, self.uav]
        return TensorDict({"policy": obs}, batch_size=[self.num_envs], device=self.device)

    def step(self, actions):
        raise RuntimeError("stepped through IndependentLearners, not per UAV")


class IndependentLearners:
    """``simultaneous_independent``: one rsl-rl PPO per UAV, all collecting from the same batched envs.

    The rollout mirrors rsl-rl's OnPolicyRunner.learn (act, env step, process_env_step, compute_returns,
    update) for each UAV's algorithm; the loop over the UAVs' networks is the only loop over UAVs.
    """

    def __init__(self, venv: LearnerVecEnv, ppo: PPOConfig, device: torch.device):
        self.venv, self.ppo = venv, ppo
        self.views = [_UAVView(venv, u) for u in range(venv.sim.num_uavs)]
        with contextlib.redirect_stdout(io.StringIO()):
            self.runners = [OnPolicyRunner(v, train_cfg_dict(ppo), None, str(device)) for v in self.views]
        if train_cfg_dict(ppo)["onednn"]:
            for runner in self.runners:
                networks_on_onednn(runner.alg)
        self.logger = _RewardBuffer()

    def iteration(self) -> dict:
        start = time.time()
        algs = [r.alg for r in self.runners]
        for alg in algs:
            alg.train_mode()
        n, e = len(algs), self.venv.sim.num_envs
        with torch.inference_mode():
            for _ in range(self.ppo.num_steps_per_env):
                obs = [v.get_observations() for v in self.views]
                actions = torch.stack([alg.act(o) for alg, o in zip(algs, obs, strict=True)], dim=1)
                _, rewards, dones, extras = self.venv.step(actions.view(e * n, 3))
                rewards, dones = rewards.view(e, n), dones.view(e, n)
                time_outs = extras["time_outs"].view(e, n)
                for u, alg in enumerate(algs):
                    alg.process_env_step(self.views[u].get_observations(), rewards[:, u], dones[:, u],
                                         {"time_outs": time_outs[:, u]})
                self.logger.add(rewards.mean(1), dones[:, 0])
            for u, alg in enumerate(algs):
                alg.compute_returns(self.views[u].get_observations())
        collect = time.time() - start
        for alg in algs:
            alg.update()
        std = torch.stack([alg.get_policy().output_std.detach().mean() for alg in algs])
        return {"collect_time": collect, "learn_time": time.time() - start - collect, "action_std": std}

    def save(self, stage_dir: Path, name: str) -> None:
        for u, runner in enumerate(self.runners):
            (stage_dir / f"uav{u}").mkdir(exist_ok=True)
            saved = runner.alg.save()
            saved["iter"], saved["infos"] = int(name.split("_")[-1].split(".")[0]) if "_" in name else -1, None
            save_atomic(saved, stage_dir / f"uav{u}" / name)

    def load_latest(self, stage_dir: Path, previous: Path | None) -> int:
        """Load this stage's last checkpoint (iterations done) or the previous stage's final weights (0)."""
        found = [latest_checkpoint(stage_dir / f"uav{u}") for u in range(len(self.runners))]
        if all(found):
            iters = {int(re.fullmatch(r"model_(\d+)\.pt", p.name).group(1)) for p in found}
            if len(iters) == 1:
                for runner, path in zip(self.runners, found, strict=True):
                    runner.alg.load(torch.load(path, weights_only=True), None, True)
                return iters.pop() + 1
        if previous is not None:
            for u, runner in enumerate(self.runners):
                loaded = torch.load(previous / f"uav{u}" / "final.pt", weights_only=True)
                runner.alg.load(loaded, {"actor": True, "critic": True, "optimizer": True}, True)
        return 0


class _RewardBuffer:
    """Mean per-episode reward over the last 100 episodes (the UAVs' mean), like rsl-rl's logger."""

    def __init__(self):
        self.rewbuffer: deque = deque(maxlen=100)
        self._sum = None

    def add(self, rewards: torch.Tensor, dones: torch.Tensor) -> None:
        self._sum = rewards.clone() if self._sum is None else self._sum + rewards
        ended = dones.nonzero().squeeze(-1)
        self.rewbuffer.extend(self._sum[ended].tolist())
        self._sum[ended] = 0.0


def freeze_normalizer(actor: torch.nn.Module) -> None:
    """Stop the updates of an rsl-rl actor's observation normaliser at the samples it has seen
    (``ppo.freeze_normalizer``); the limit is not part of a checkpoint, so every stage, resumed or not, sets it."""
    normalizer = actor.obs_normalizer
    normalizer.until = int(normalizer.count)


def zero_last_layer(actor: torch.nn.Module) -> None:
    """Zero the mean rows of an rsl-rl actor's output layer, so its mean action is 0: a residual policy starts as
    its base. The rows of a per-state std (``ppo.std=state``, after the mean's) keep their initial values."""
    last = [m for m in actor.mlp.modules() if isinstance(m, torch.nn.Linear)][-1]
    mean_rows = actor.distribution.output_dim if actor.distribution is not None else last.out_features
    with torch.no_grad():
        last.weight[:mean_rows].zero_()
        last.bias[:mean_rows].zero_()


def policy_extras(cfg: TrainConfig) -> dict:
    """What a policy file of a run with ``cfg`` records besides its weights: the formation's size and what the
    policy flies on and observes (:func:`make_frozen_pilots` rebuilds its pilots from them)."""
    ppo = cfg.ppo
    return ({"num_uavs": cfg.env.num_uavs} | ({"base": "apf"} if ppo.residual == "apf" else {})
            | ({"observe_base": True} if ppo.observe_base else {})
            | ({"observe_escape": True} if ppo.observe_escape else {})
            | ({"observe_route": route_grid(cfg.teacher)} if ppo.observe_route else {})
            | ({"residual_from_step": ppo.residual_from_step} if ppo.residual_from_step else {}))


def escape_monitor(cfg: Config, observe: bool, num_envs: int, device: torch.device | str, compile: str,
                   base: APF | None = None) -> APF | None:
    """The APF whose escape state policies observe (``ppo.observe_escape``, or a policy file's ``observe_escape``),
    for :class:`formation.controllers.Pilots`: a residual policy's base, else one of its own that flies nothing (the
    APF flying teammates already acts once per step); None where ``observe`` is off."""
    if not observe:
        return None
    return base or APF(cfg.apf, cfg.env, num_envs, cfg.env.num_uavs, device, compile=compile)


def make_shield(cfg: Config, apf: APF) -> Shield | None:
    """The safety filter of ``eval.shield`` (None for ``none``), handing the UAVs it blocks to ``apf`` for
    ``eval.shield_fallback`` steps with ``filter_apf``."""
    ev = cfg.eval
    if ev.shield == "none":
        return None
    handing = ev.shield == "filter_apf"
    return Shield(cfg.env, ev.shield_margin, ev.shield_gamma, ev.shield_sweeps, fallback=apf if handing else None,
                  fallback_steps=ev.shield_fallback, cut=ev.shield_cut)


def make_frozen_pilots(cfg: Config, policies: dict[int, dict], ensemble: list[dict[int, dict]] | None = None
                       ) -> Callable[[ForestSim], Pilots]:
    """Evaluation pilots: every UAV with a policy flies it, the rest fly the APF. Residual policies (their
    files record ``base: apf``) fly on top of the APF, those that record ``observe_base`` also see its action, those
    that record ``observe_escape`` see the escape state of an APF stepped along their flight, and those that record
    ``residual_from_step`` add their correction from that step on; a run's policies must agree on all four.
    ``ensemble``: more policies for the same UAVs (other runs'); each UAV then flies the mean of its policies' mean
    actions (:class:`formation.policies.EnsemblePolicies`), and all of them must agree."""
    members = [policies, *(ensemble or [])]
    problem = stacking_problem(members) if len(members) > 1 else None
    if problem:
        raise PolicyError(problem)  # here, before any simulator is built
    every = [p for m in members for p in m.values()]

    def agreed(key: str, mix: str):
        values = {p.get(key) for p in every}
        if len(values) > 1:
            raise PolicyError(f"{mix}: they come from different runs")
        return values.pop() if values else None

    residual = agreed("base", "the policies mix residual (base apf) and plain ones") == "apf"
    observe = bool(agreed("observe_base", "some policies observe their base's action and some do not"))
    escape = bool(agreed("observe_escape", "some policies observe the APF's escape state and some do not"))
    from_step = int(agreed("residual_from_step", "the policies start their corrections at different steps") or 0)
    grids = {json.dumps(p.get("observe_route"), sort_keys=True) for p in every}
    if len(grids) > 1:
        raise PolicyError("some policies observe the route, or a route of another grid, and some do not: they come "
                          "from different runs")
    grid = json.loads(grids.pop()) if grids else None

    def build(sim: ForestSim) -> Pilots:
        apf = APF(cfg.apf, cfg.env, sim.num_envs, sim.num_uavs, sim.device, compile=sim.compile)
        base = apf if residual else None
        pilots = Pilots(sim.num_uavs, apf, base=base, observe_base=observe, base_from_step=from_step,
                        monitor=escape_monitor(cfg, escape, sim.num_envs, sim.device, sim.compile, base),
                        route=Route(cfg.env, sim.num_envs, sim.num_uavs, sim.device, grid) if grid else None,
                        shield=make_shield(cfg, apf))
        if policies and len(members) > 1:
            pilots.assign(sorted(policies), EnsemblePolicies(members, sim.device, observe=pilots.observations))
        elif policies:
            pilots.assign(sorted(policies), FrozenPolicies(policies, sim.device, observe=pilots.observations))
        return pilots

    return build


def describe(cfg: TrainConfig) -> dict:
    """A JSON-able summary of the plan (for run.json)."""
    return {"stages": [asdict(s) for s in plan_stages(cfg)], "mode": cfg.chain.mode}
