"""PettingZoo view of the task: every UAV of one forest is an agent (``formation.pettingzoo.parallel_env``).

    from formation.pettingzoo import parallel_env
    env = parallel_env(env={"num_uavs": 9}, reward="ours")
    obs, infos = env.reset(seed=0)
    while env.agents:
        obs, rewards, terminations, truncations, infos = env.step(
            {a: env.action_space(a).sample() for a in env.agents})

This follows PettingZoo's convention (``parallel_env(**options)`` for the Parallel API, ``env(**options)``
for the AEC API through PettingZoo's converter), so multi-agent libraries that read PettingZoo (TorchRL /
BenchMARL, RLlib, ...) can train on the same task as the chain. The physics is the batched
:class:`formation.sim.ForestSim` with one env (no separate implementation).

This module is named like the ``pettingzoo`` package it builds on; its imports are absolute, so inside it
``pettingzoo`` is always the package. ``formation/__init__.py`` does not import it.
"""

from __future__ import annotations

from dataclasses import asdict

import gymnasium
import numpy as np
import torch
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from formation.config import EnvConfig, HeuristicConfig, RewardConfig, validate_env, validate_reward
from formation.heuristic import guided
from formation.kernels import CAUSES
from formation.rewards import TERMS, shaping
from formation.sim import ForestSim

_REWARD_PRESETS = ("paper", "ours")


def _as(cls, value):
    if value is None:
        return cls()
    return value if isinstance(value, cls) else cls(**value)


def reward_preset(name: str) -> RewardConfig:
    """The reward of ``conf/reward/<name>.yaml`` (``paper`` or ``ours``) without Hydra."""
    if name == "paper":
        return RewardConfig()
    if name == "ours":  # conf/reward/ours.yaml (tests/test_ecosystem.py checks they agree)
        return RewardConfig(obstacle_scale=0.005, collision_penalty=-100.0, progress_weight=25.0,
                            collision_ends_episode=True)
    raise ValueError(f"reward preset must be one of {', '.join(_REWARD_PRESETS)}, got {name!r}")


class ForestParallelEnv(ParallelEnv):
    """All UAVs of one forest as PettingZoo agents ``uav_0`` ... ``uav_{N-1}``, acting at once.

    ## Spaces (per agent)
    Observation ``Box(-inf, inf, (33,), float32)``: the UAV's local observation of SPEC 3 (same layout as
    ``formation/Forest-v0``: target direction, two nearest UAVs, six nearest trees, velocity, formation slot,
    all m or m/s). Action ``Box(-max_speed, max_speed, (3,), float32)``: requested velocity, m/s, clipped
    per axis (``action_limit=box``) or on its norm (``ball``) by the simulator.
    ``state()`` is the concatenation of all agents' observations, shape (N * 33,) float32.

    ## Rewards
    Each UAV gets its own ``R_obs + R_pc + R_fc + R_vs`` (SPEC 5; the simulator computes the four terms for
    every UAV) plus the shaping options of ours in :class:`RewardConfig` (zero in the paper preset), computed
    for that UAV. ``infos[agent]["terms"]`` has its four terms, ``infos[agent]["cause"]`` its collision
    cause this step (``none``, ``tree``, ``uav``, ``ground``, ``invalid_action``).

    ## Episode end (SPEC 7)
    The episode ends for every agent at once: terminated when all UAVs are within ``reach_radius`` of their
    targets (``infos[agent]["success"]``) or, with ``reward.collision_ends_episode`` (default), when any UAV
    collides; truncated at ``env.max_steps`` (500). After that ``agents`` is empty until :meth:`reset`.

    ## Starting state
    The formation around (0, 0, 2.5), a forest of 40 trees and targets 5-6 m ahead, drawn from
    (split, seed, episode) like every episode of the project: ``reset(seed=s)`` restarts the stream at
    episode 0 of seed s, a later ``reset()`` takes the next episode, ``reset(options={"episode": k})`` flies
    episode k of the current seed (so evaluations here and in the batched simulator are paired).

    Args:
        env: :class:`EnvConfig` or a dict of its fields (e.g. ``{"num_uavs": 9}``).
        reward: :class:`RewardConfig`, a dict of its fields, or a preset name (``paper``, ``ours``).
        heuristic: ``None`` (default: no guidance) or a :class:`HeuristicConfig` / dict: the heuristic
            velocity of SPEC 6 is added to every agent's action before clipping (training only).
        split: ``train`` or ``eval`` (the reported evaluation episodes; never used for training).
        device: torch device of the simulator.
    """

    metadata = {"name": "formation_forest_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, env: EnvConfig | dict | None = None, reward: RewardConfig | dict | str | None = None,
                 heuristic: HeuristicConfig | dict | None = None, split: str = "train", device: str = "cpu",
                 render_mode: str | None = None):
        if render_mode is not None:
            raise ValueError("formation_forest_v0 does not render (use runners/evaluate.py eval.log=... for rerun)")
        self.env_cfg = _as(EnvConfig, env)
        self.reward_cfg = reward_preset(reward) if isinstance(reward, str) else _as(RewardConfig, reward)
        self.heuristic_cfg = None if heuristic is None else _as(HeuristicConfig, heuristic)
        validate_env(self.env_cfg)
        validate_reward(self.reward_cfg)
        if split not in ("train", "eval"):
            raise ValueError(f"split must be 'train' or 'eval', got {split!r}")
        self.render_mode = None
        n = self.env_cfg.num_uavs
        watched = torch.full((n,), bool(self.reward_cfg.collision_ends_episode), dtype=torch.bool)
        self.sim = ForestSim(self.env_cfg, self.reward_cfg, 1, device=device, split=split, watched=watched,
                             auto_reset=False)
        self.possible_agents = [f"uav_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        limit = np.float32(self.env_cfg.max_speed)
        dim = self.sim.obs_dim
        self.observation_spaces = {a: gymnasium.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
                                   for a in self.possible_agents}
        self.action_spaces = {a: gymnasium.spaces.Box(-limit, limit, (3,), np.float32) for a in self.possible_agents}
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (n * dim,), np.float32)
        self._seed, self._episode = 0, 0

    # PettingZoo requires the same space object on every call: these return the stored ones
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.action_spaces[agent]

    def _observations(self) -> dict[str, np.ndarray]:
        obs = self.sim.obs[0].cpu().numpy().astype(np.float32)
        return {a: obs[self._index[a]] for a in self.agents}

    def state(self) -> np.ndarray:
        """Every agent's observation, concatenated in agent order: (N * 33,) float32."""
        return self.sim.obs[0].reshape(-1).cpu().numpy().astype(np.float32)

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed, self._episode = int(seed), 0
        if options and "episode" in options:
            self._episode = int(options["episode"])
        self.sim.set_episode_stream(self._seed)
        self.sim.reset(episodes=torch.tensor([self._episode], device=self.sim.device))
        info = {"episode": self._episode, "seed": self._seed, "split": self.sim.split}
        self._episode += 1
        self.agents = list(self.possible_agents)
        return self._observations(), {a: dict(info) for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]):
        if not self.agents:
            raise RuntimeError("the episode has ended: call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for {', '.join(missing)}: every live agent acts each step")
        sim = self.sim
        request = np.stack([np.asarray(actions[a], dtype=np.float32).reshape(3) for a in self.possible_agents])
        request = torch.as_tensor(request, device=sim.device).view(1, -1, 3)
        request = guided(request, sim.state.pos, sim.state.targets, self.heuristic_cfg, slice(None))
        before = (sim.state.targets[0].contiguous() - sim.state.pos[0].contiguous()).norm(dim=-1)
        result = sim.step(request)
        # no auto-reset: the state is the step's end
        after = (sim.state.targets[0].contiguous() - sim.state.pos[0].contiguous()).norm(dim=-1)
        r = self.reward_cfg
        extra = shaping(result.cause[0], result.success[0], before, after, r.collision_penalty, r.progress_weight,
                        r.arrival_bonus)
        terms = result.terms[0].contiguous()  # a strided view of the outcome: sum a contiguous copy
        rewards = (terms.sum(-1) + extra).tolist()
        terms, causes = terms.tolist(), result.cause[0].tolist()
        terminated, truncated = bool(result.terminated[0]), bool(result.timeout[0])
        success = bool(result.success[0])
        obs = self._observations()
        agents = self.agents
        out_rewards = {a: float(rewards[self._index[a]]) for a in agents}
        infos = {a: {"terms": dict(zip(TERMS, terms[self._index[a]], strict=True)),
                     "cause": CAUSES[causes[self._index[a]]], "success": success} for a in agents}
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        if terminated or truncated:
            self.agents = []
        return obs, out_rewards, terminations, truncations, infos

    def render(self) -> None:
        return None

    def close(self) -> None:
        pass

    def config(self) -> dict:
        """The env and reward settings in force (plain dicts)."""
        return {"env": asdict(self.env_cfg), "reward": asdict(self.reward_cfg)}


def parallel_env(**options) -> ForestParallelEnv:
    """The Parallel API env (PettingZoo's convention); ``options`` are :class:`ForestParallelEnv`'s arguments."""
    return ForestParallelEnv(**options)


def raw_env(**options) -> ForestParallelEnv:
    """Same as :func:`parallel_env` (PettingZoo's name for the unwrapped env)."""
    return ForestParallelEnv(**options)


def env(**options):
    """The AEC API view (agents act in turn), through PettingZoo's ``parallel_to_aec`` converter."""
    return parallel_to_aec(ForestParallelEnv(**options))
