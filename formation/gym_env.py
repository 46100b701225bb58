"""Gymnasium view of the task: one UAV learns, the others are flown by a controller (``formation/Forest-v0``)."""

from __future__ import annotations

from dataclasses import asdict

import gymnasium as gym
import numpy as np
import torch

from formation.apf import APF
from formation.config import APFConfig, EnvConfig, HeuristicConfig, RewardConfig, validate_env
from formation.controllers import Hover, Pilots
from formation.heuristic import guided
from formation.kernels import CAUSES
from formation.learner_env import learner_shaping
from formation.patterns import centre_uav, formation_offsets
from formation.rewards import TERMS, shaping
from formation.sim import ForestSim


def _as(cls, value):
    if value is None:
        return cls()
    return value if isinstance(value, cls) else cls(**value)


def _task(view, env, reward, apf, heuristic, learner: int | None, teammates: str) -> torch.Tensor:
    """Set a view's task (``env_cfg``, ``reward_cfg``, ``apf_cfg``, ``heuristic_cfg``, ``learner``, ``teammates``)
    from its arguments, checked; returns the UAVs whose collision ends an episode (the learner's, if it does)."""
    view.env_cfg, view.reward_cfg = _as(EnvConfig, env), _as(RewardConfig, reward)
    view.apf_cfg = _as(APFConfig, apf)
    view.heuristic_cfg = None if heuristic is None else _as(HeuristicConfig, heuristic)
    validate_env(view.env_cfg)
    offsets = formation_offsets(view.env_cfg.pattern, view.env_cfg.num_uavs, view.env_cfg.spacing)
    view.learner = centre_uav(offsets) if learner is None else int(learner)
    if not 0 <= view.learner < view.env_cfg.num_uavs:
        raise ValueError(f"learner {view.learner} does not exist (num_uavs = {view.env_cfg.num_uavs})")
    if teammates not in ("apf", "hover"):
        raise ValueError(f"teammates must be 'apf' or 'hover', got {teammates!r}")
    view.teammates = teammates
    watched = torch.zeros(view.env_cfg.num_uavs, dtype=torch.bool)
    watched[view.learner] = view.reward_cfg.collision_ends_episode
    return watched


def _pilots(sim: ForestSim, apf: APFConfig, teammates: str, learner: int) -> Pilots:
    """The learner external, every other UAV flown by the APF (compiled as the simulator's step is) or hovering."""
    mate = (APF(apf, sim.env_cfg, sim.num_envs, sim.num_uavs, sim.device, compile=sim.compile)
            if teammates == "apf" else Hover())
    return Pilots(sim.num_uavs, mate).assign(learner, None)


class ForestEnv(gym.Env):
    """One UAV's view of one forest; the other UAVs are flown by ``teammates``.

    ## Action Space
    ``Box(-max_speed, max_speed, (3,), float32)``: the requested velocity ``[vx, vy, vz]`` in m/s, clipped
    per axis (``action_limit=box``) or on its norm (``ball``); with a ``heuristic`` the guidance velocity
    is added before clipping.

    ## Observation Space
    ``Box(-inf, inf, (33,), float32)`` (SPEC 3):

    | index | content |
    |---|---|
    | 0-2 | target minus position, m |
    | 3-8 | relative positions of the two nearest other UAVs, nearest first (zeros when absent), m (1) |
    | 9-26 | vectors to the axes of up to 6 trees within 1.5 m, nearest first (zeros when absent), m (2) |
    | 27-29 | current velocity (last executed action), m/s |
    | 30-32 | formation slot p_des minus position, m |

    (1) scaled by ``env.observed_spacing / env.spacing`` where that is set, and absent ones at the UAV's slot plus
    and minus ``env.absent_neighbour`` where that is set (ours).
    (2) each lengthened by ``env.observed_tree_radius - env.tree_radius`` where that is set (ours).

    ## Rewards
    ``R_obs + R_pc + R_fc + R_vs`` of the learning UAV (SPEC 5), plus the shaping options of
    :class:`RewardConfig` that are ours (zero by default). ``info["terms"]`` has each term.

    ## Starting State
    The formation in its pattern around (0, 0, 2.5); a fresh forest of 40 trees and targets 5-6 m ahead,
    drawn from (split, seed, episode): ``reset(seed=s)`` restarts the stream at episode 0 of seed s, a later
    ``reset()`` takes the next episode, ``reset(options={"episode": k})`` flies episode k of the current seed.

    ## Episode End
    Terminated on the learner's collision (if ``reward.collision_ends_episode``) or when every UAV is within
    ``reach_radius`` of its target; truncated at ``max_steps`` (500).

    ## Arguments
    ``learner`` (UAV index, default the formation centre), ``env``, ``reward``, ``apf``, ``heuristic``
    (dataclasses or dicts; ``heuristic=None`` adds no guidance), ``teammates`` (``apf`` or ``hover``),
    ``split`` (``train`` or ``eval``), ``device``, ``compile`` (the simulator's step and the APF's: ``off``,
    ``auto``, ``on``; compiling costs once, then a step of this one env is faster: README, "Ecosystem").
    """

    metadata = {"render_modes": []}

    def __init__(self, learner: int | None = None, env: EnvConfig | dict | None = None,
                 reward: RewardConfig | dict | None = None, apf: APFConfig | dict | None = None,
                 heuristic: HeuristicConfig | dict | None = None, teammates: str = "apf", split: str = "train",
                 device: str = "cpu", compile: str = "off"):
        watched = _task(self, env, reward, apf, heuristic, learner, teammates)
        self.sim = ForestSim(self.env_cfg, self.reward_cfg, 1, device=device, split=split, watched=watched,
                             auto_reset=False, compile=compile)
        limit = np.float32(self.env_cfg.max_speed)
        self.action_space = gym.spaces.Box(-limit, limit, (3,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.sim.obs_dim,), np.float32)
        self._seed, self._episode = 0, 0
        self.pilots = self._pilots()

    def _pilots(self) -> Pilots:
        return _pilots(self.sim, self.apf_cfg, self.teammates, self.learner)

    def _obs(self) -> np.ndarray:
        return self.sim.obs[0, self.learner].cpu().numpy().astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._seed, self._episode = int(seed), 0
        if options and "episode" in options:
            self._episode = int(options["episode"])
        self.sim.set_episode_stream(self._seed)
        self.sim.reset(episodes=torch.tensor([self._episode]))
        self._episode += 1
        self.pilots = self._pilots()
        return self._obs(), {"episode": self._episode - 1, "config": asdict(self.env_cfg)}

    def step(self, action):
        sim, i = self.sim, self.learner
        request = torch.as_tensor(np.asarray(action, dtype=np.float32), device=sim.device).view(1, 1, 3)
        request = guided(request, sim.state.pos, sim.state.targets, self.heuristic_cfg, slice(i, i + 1))
        before = (sim.state.targets[0, i].contiguous() - sim.state.pos[0, i].contiguous()).norm()
        result = sim.step(self.pilots.actions(sim, request))
        after = (sim.state.targets[0, i].contiguous() - sim.state.pos[0, i].contiguous()).norm()
        r = self.reward_cfg
        extra = shaping(result.cause[0, i], result.success[0], before, after, r.collision_penalty,
                        r.progress_weight, r.arrival_bonus)
        terms = result.terms[0, i].contiguous()  # a strided view of the outcome: sum a contiguous copy
        reward = float(terms.sum() + extra)
        info = {"terms": dict(zip(TERMS, terms.tolist(), strict=True)),
                "cause": CAUSES[int(result.cause[0, i])], "success": bool(result.success[0])}
        return self._obs(), reward, bool(result.terminated[0]), bool(result.timeout[0]), info


class ForestVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` forests of :class:`ForestEnv` stepped as one batch by the simulator (no loop over envs):
    what ``gymnasium.make_vec("formation/Forest-v0", num_envs)`` returns (its ``vector_entry_point``).

    The same task, spaces and arguments as :class:`ForestEnv` (spaces batched on a first axis of ``num_envs``);
    observations, rewards and flags are numpy arrays. Episodes: ``reset(seed=s)`` starts env i on episode i of
    seed s (``options={"episode": k}``: episode k + i); an env whose episode ended takes the next unused episode
    of the stream, the i-th such env of a step (in env order) the next index plus i, as in training.

    Autoreset (``autoreset_mode``): ``next_step`` (Gymnasium's default): the step in which an env's episode ends
    returns that episode's last observation and ``terminated`` or ``truncated``; the env's next step ignores its
    action and returns the first observation of its next episode, reward 0, neither flag set. ``same_step``: the
    step in which an episode ends returns the next episode's first observation with the flags, and the ended
    episode's last observation in ``infos["final_obs"]`` (an object array, None for the envs that go on) and its
    ``infos`` in ``infos["final_info"]`` (it costs a second observation per step).

    ``infos`` (arrays over the envs): ``terms`` (num_envs, 4): R_obs, R_pc, R_fc, R_vs of the learner;
    ``cause``: its collision cause (``none``, ``tree``, ``uav``, ``ground``, ...); ``success``: the episode ended
    with every UAV at its target; ``episode_index``: the episode the step was in. Each key ``k`` has Gymnasium's
    mask ``_k``.
    """

    metadata = {"render_modes": [], "autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, learner: int | None = None, env: EnvConfig | dict | None = None,
                 reward: RewardConfig | dict | None = None, apf: APFConfig | dict | None = None,
                 heuristic: HeuristicConfig | dict | None = None, teammates: str = "apf", split: str = "train",
                 device: str = "cpu", compile: str = "off", autoreset_mode: str = "next_step"):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        modes = {"next_step": gym.vector.AutoresetMode.NEXT_STEP, "same_step": gym.vector.AutoresetMode.SAME_STEP}
        mode = getattr(autoreset_mode, "name", autoreset_mode).lower()
        if mode not in modes:
            raise ValueError(f"autoreset_mode must be 'next_step' or 'same_step', got {autoreset_mode!r}")
        self.same_step = mode == "same_step"
        self.metadata = {**self.metadata, "autoreset_mode": modes[mode]}
        self.num_envs = int(num_envs)
        watched = _task(self, env, reward, apf, heuristic, learner, teammates)
        self.sim = ForestSim(self.env_cfg, self.reward_cfg, self.num_envs, device=device, split=split,
                             watched=watched, auto_reset=True if self.same_step else "next_step", compile=compile,
                             final_obs=self.same_step)
        limit = np.float32(self.env_cfg.max_speed)
        self.single_action_space = gym.spaces.Box(-limit, limit, (3,), np.float32)
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (self.sim.obs_dim,), np.float32)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.pilots = _pilots(self.sim, self.apf_cfg, self.teammates, self.learner)
        self._seed = 0
        self._all = torch.arange(self.num_envs, device=self.sim.device)

    def _obs(self) -> np.ndarray:
        return self.sim.obs[:, self.learner].cpu().numpy().astype(np.float32)

    def _infos(self, terms: torch.Tensor, cause: torch.Tensor, success: torch.Tensor, episode: torch.Tensor) -> dict:
        infos = {"terms": terms.cpu().numpy().astype(np.float32),
                 "cause": np.array(CAUSES, dtype=object)[cause.cpu().numpy()], "success": success.cpu().numpy(),
                 "episode_index": episode.cpu().numpy().copy()}  # a copy: the state changes in place
        every = np.ones(self.num_envs, dtype=bool)
        return infos | {f"_{k}": every for k in list(infos)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._seed = int(seed)
        first = int(options["episode"]) if options and "episode" in options else None
        if seed is not None or first is not None:
            self.sim.set_episode_stream(self._seed, next_episode=first or 0)
        self.sim.reset()  # the next num_envs episodes of the stream
        self.pilots.reset(self._all)
        e = self.num_envs
        zeros = torch.zeros(e, dtype=torch.long)
        return self._obs(), self._infos(torch.zeros(e, len(TERMS)), zeros, zeros.bool(), self.sim.state.episode)

    def step(self, actions):
        sim, i, st = self.sim, self.learner, self.sim.state
        request = torch.as_tensor(np.asarray(actions, dtype=np.float32), device=sim.device).view(self.num_envs, 1, 3)
        request = guided(request, st.pos, st.targets, self.heuristic_cfg, slice(i, i + 1))
        # next_step: the envs whose episode ended in the last step stand still in this one, then start anew
        restarting = torch.zeros_like(sim.finished) if self.same_step else sim.finished.clone()
        episode = st.episode.clone()
        start, target = st.pos[:, i: i + 1].contiguous(), st.targets[:, i: i + 1].contiguous()
        full = self.pilots.actions(sim, request)
        result = sim.step(full)
        restarted = result.done if self.same_step else restarting
        self.pilots.reset(restarted.nonzero().squeeze(-1))
        cause = result.cause[:, i]
        extra = learner_shaping(sim, full[:, i: i + 1], start, target, cause.unsqueeze(-1),
                                result.success.unsqueeze(-1), self.reward_cfg)[:, 0]
        terms = torch.where(restarting.unsqueeze(-1), 0.0, result.terms[:, i].contiguous())
        cause = torch.where(restarting, 0, cause)
        reward = torch.where(restarting, 0.0, terms.sum(-1) + extra).cpu().numpy().astype(np.float64)
        terminated, truncated = result.terminated.cpu().numpy(), result.timeout.cpu().numpy()
        infos = self._infos(terms, cause, result.success, torch.where(restarting, st.episode, episode))
        if self.same_step:
            done = terminated | truncated
            final = np.full(self.num_envs, None, dtype=object)
            if done.any():
                last = sim.final_obs[:, i].cpu().numpy().astype(np.float32)
                for e in np.flatnonzero(done).tolist():
                    final[e] = last[e]
            ended = {k: v for k, v in infos.items() if not k.startswith("_")}
            infos |= {"final_obs": final, "_final_obs": done,
                      "final_info": ended | {f"_{k}": done for k in ended}, "_final_info": done}
        return self._obs(), reward, terminated, truncated, infos
