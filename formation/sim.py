"""The batched forest simulator: E envs of N UAVs each, stepped together in torch.

One :class:`ForestSim` holds the state of every env as tensors shaped (E, N, ...), steps them with the
pure functions of :mod:`formation.kernels`, keeps per-episode accumulators, and resets in place the envs
whose episode ended. Who produces the actions (a learner, the APF baseline, frozen policies) is not the
simulator's business: see :mod:`formation.controllers`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, fields

import torch

from formation import kernels, rng
from formation.config import EnvConfig, RewardConfig
from formation.forest import sample_layout
from formation.kernels import CAUSE_NONE, ObsOut, StepOut, StepParams
from formation.patterns import formation_offsets

PHANTOM = 1.0e4
"""Where padding trees stand (m) when a forest has fewer trees than observation slots."""


@dataclass
class SimState:
    """Batched state. E envs, N UAVs, T trees (padded to at least the observation's tree slots)."""

    pos: torch.Tensor
    """UAV positions, m. Shape: (E, N, 3)."""
    vel: torch.Tensor
    """Last executed velocities, m/s. Shape: (E, N, 3)."""
    targets: torch.Tensor
    """UAV targets, m. Shape: (E, N, 3)."""
    trees: torch.Tensor
    """Tree axes (x, y), m. Shape: (E, T, 2)."""
    leader: torch.Tensor
    """Virtual leader position, m. Shape: (E, 3)."""
    leader_target: torch.Tensor
    """Virtual leader target (the centre target), m. Shape: (E, 3)."""
    step: torch.Tensor
    """Steps taken in the current episode. Shape: (E,) int64."""
    episode: torch.Tensor
    """Episode index of each env (its forest is drawn from (split, seed, episode)). Shape: (E,) int64."""
    tree_idx: torch.Tensor
    """Nearest trees per UAV at the current position, nearest first. Shape: (E, N, K) int64."""
    path_cost: torch.Tensor
    """Distance flown by all UAVs in this episode, m. Shape: (E,)."""
    stability_sum: torch.Tensor
    """Sum over steps of the mean over UAVs of 1 / (1 + |p - p_des|). Shape: (E,)."""
    min_clearance: torch.Tensor
    """Smallest tree or UAV clearance so far this episode, m. Shape: (E,)."""
    term_sums: torch.Tensor
    """Per-UAV sums of R_obs, R_pc, R_fc, R_vs this episode. Shape: (E, N, 4)."""


@dataclass
class StepResult:
    """One step's outcome. Episode figures are meaningful where ``done``; they are taken before the reset."""

    terms: torch.Tensor
    """Reward terms per UAV (R_obs, R_pc, R_fc, R_vs). Shape: (E, N, 4)."""
    cause: torch.Tensor
    """Collision cause code per UAV this step (kernels.CAUSES). Shape: (E, N)."""
    done: torch.Tensor
    """The episode ended this step. Shape: (E,) bool."""
    success: torch.Tensor
    """Ended with every UAV within reach_radius and no ending collision. Shape: (E,) bool."""
    terminated: torch.Tensor
    """Ended by success or by a collision of a watched UAV. Shape: (E,) bool."""
    timeout: torch.Tensor
    """Ended by the step limit and nothing else. Shape: (E,) bool."""
    episode_cause: torch.Tensor
    """The cause that ended the episode (0 for success and time-outs). Shape: (E,) int64."""
    episode: torch.Tensor
    """Episode index. Shape: (E,) int64."""
    steps: torch.Tensor
    """Episode length, steps. Shape: (E,) int64."""
    path_cost: torch.Tensor
    """Episode path cost, m. Shape: (E,)."""
    stability: torch.Tensor
    """Episode formation stability score in (0, 1]. Shape: (E,)."""
    min_clearance: torch.Tensor
    """Episode minimum clearance, m. Shape: (E,)."""
    term_sums: torch.Tensor
    """Episode sums of the reward terms per UAV. Shape: (E, N, 4)."""
    reached: torch.Tensor
    """UAVs within reach_radius at the last step. Shape: (E, N) bool."""


def step_params(env: EnvConfig, reward: RewardConfig) -> StepParams:
    return StepParams(
        dt=env.dt, max_speed=env.max_speed, ball=env.action_limit == "ball", tree_radius=env.tree_radius,
        tree_height=env.tree_height, uav_radius=env.uav_radius, leader_speed=env.leader_speed,
        reach_radius=env.reach_radius, path_samples=env.path_samples, ground_collision=env.ground_collision,
        near_band=reward.near_band, danger_band=reward.danger_band, near_penalty=reward.near_penalty,
        danger_penalty=reward.danger_penalty, uav_penalties=reward.uav_penalties,
        obstacle_scale=reward.obstacle_scale, alpha=reward.alpha, beta=reward.beta,
        formation_eps=reward.formation_eps, velocity_bonus=reward.velocity_bonus,
        velocity_tolerance=reward.velocity_tolerance)


def compiled(fn, mode: str):
    """``fn`` compiled by torch.compile when ``mode`` is on/auto and compile works; eager otherwise."""
    if mode == "off":
        return fn
    try:
        return torch.compile(fn, dynamic=False)
    except Exception as err:  # noqa: BLE001 - any backend failure falls back to eager
        if mode == "on":
            raise
        warnings.warn(f"torch.compile unavailable ({err}); running eager", stacklevel=2)
        return fn


class ForestSim:
    """Batched simulator of ``num_envs`` forests with ``env.num_uavs`` UAVs each.

    Args:
        env: world and episode settings.
        reward: reward weights.
        num_envs: envs stepped together.
        device: torch device of every tensor.
        split: ``train`` or ``eval``; hashed with ``seed`` and the episode index into every forest.
        seed: seed of the episode stream.
        watched: UAVs whose collision ends the episode, shape (N,) bool; default all (evaluation).
        auto_reset: reset finished envs in place with the next episode index (training); otherwise they
            stay finished until :meth:`reset` (evaluation in fixed batches).
        compile: ``off``, ``on`` or ``auto`` for the step and observation kernels.
    """

    def __init__(self, env: EnvConfig, reward: RewardConfig, num_envs: int, device: str | torch.device = "cpu",
                 split: str = "train", seed: int = 0, watched: torch.Tensor | None = None, auto_reset: bool = True,
                 compile: str = "off"):
        self.env_cfg, self.reward_cfg = env, reward
        self.num_envs, self.num_uavs = num_envs, env.num_uavs
        self.device = torch.device(device)
        self.split, self.seed, self.auto_reset = split, seed, auto_reset
        self.offsets = torch.as_tensor(formation_offsets(env.pattern, env.num_uavs, env.spacing),
                                       dtype=torch.float32, device=self.device)
        self.watched = (torch.ones(env.num_uavs, dtype=torch.bool, device=self.device) if watched is None
                        else watched.to(self.device, torch.bool))
        self.params = step_params(env, reward)
        self.num_tree_slots = max(env.num_trees, env.obs_trees, 1)
        self.select = min(self.num_tree_slots, max(env.obs_trees, 6))
        self.obs_dim = 3 + 6 + 3 * env.obs_trees + 6
        self._physics = compiled(kernels.physics_step, compile)
        self._observe = compiled(kernels.observe, compile)
        self._next_episode = 0
        self.state = self._empty_state()
        self.obs = torch.zeros(num_envs, self.num_uavs, self.obs_dim, device=self.device)
        self.finished = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        self.reset()

    def _empty_state(self) -> SimState:
        e, n, d = self.num_envs, self.num_uavs, self.device
        zeros3 = torch.zeros(e, n, 3, device=d)
        return SimState(
            pos=zeros3.clone(), vel=zeros3.clone(), targets=zeros3.clone(),
            trees=torch.full((e, self.num_tree_slots, 2), PHANTOM, device=d),
            leader=torch.zeros(e, 3, device=d), leader_target=torch.zeros(e, 3, device=d),
            step=torch.zeros(e, dtype=torch.int64, device=d), episode=torch.zeros(e, dtype=torch.int64, device=d),
            tree_idx=torch.zeros(e, n, self.select, dtype=torch.int64, device=d),
            path_cost=torch.zeros(e, device=d), stability_sum=torch.zeros(e, device=d),
            min_clearance=torch.full((e,), kernels.BIG, device=d), term_sums=torch.zeros(e, n, 4, device=d))

    # ------------------------------------------------------------------ resets
    def reset(self, env_ids: torch.Tensor | None = None, episodes: torch.Tensor | None = None) -> torch.Tensor:
        """Start new episodes in ``env_ids`` (default all) and return the observation of every env.

        ``episodes`` gives their episode indices; by default the next unused indices of the stream.
        """
        if env_ids is None:
            env_ids = torch.arange(self.num_envs, device=self.device)
        if episodes is None:
            episodes = self._next_episode + torch.arange(len(env_ids), device=self.device)
            self._next_episode += len(env_ids)
        self._start(env_ids, episodes.to(self.device))
        self._refresh_obs()
        return self.obs

    def set_episode_stream(self, seed: int, split: str | None = None, next_episode: int = 0) -> None:
        """Point automatic resets at another stream of episodes."""
        self.seed, self.split, self._next_episode = seed, split or self.split, next_episode

    def _start(self, env_ids: torch.Tensor, episodes: torch.Tensor) -> None:
        if len(env_ids) == 0:
            return
        keys = rng.episode_keys(self.split, self.seed, episodes)
        layout = sample_layout(keys, self.offsets, self.env_cfg)
        st = self.state
        st.pos[env_ids] = layout.starts
        st.vel[env_ids] = 0.0
        st.targets[env_ids] = layout.targets
        st.trees[env_ids, : self.env_cfg.num_trees] = layout.trees
        st.leader[env_ids] = layout.leader_start
        st.leader_target[env_ids] = layout.leader_target
        st.step[env_ids] = 0
        st.episode[env_ids] = episodes
        st.path_cost[env_ids] = 0.0
        st.stability_sum[env_ids] = 0.0
        st.min_clearance[env_ids] = kernels.BIG
        st.term_sums[env_ids] = 0.0
        self.finished[env_ids] = False

    def _refresh_obs(self) -> None:
        st, cfg = self.state, self.env_cfg
        out: ObsOut = self._observe(st.pos, st.vel, st.targets, st.trees, st.leader, self.offsets, cfg.obs_trees,
                                    self.select, cfg.sense_radius, cfg.normalize_dir)
        self.obs = out.obs
        st.tree_idx = out.tree_idx

    # ------------------------------------------------------------------ stepping
    def desired(self) -> torch.Tensor:
        """Formation slots p_des at the current time, (E, N, 3) m."""
        return self.state.leader.unsqueeze(1) + self.offsets

    def step(self, actions: torch.Tensor) -> StepResult:
        """Fly every UAV with ``actions`` (E, N, 3) m/s (clipped here), end and reset finished episodes."""
        st = self.state
        out: StepOut = self._physics(st.pos, actions, st.targets, st.trees, st.tree_idx, st.leader,
                                     st.leader_target, self.offsets, self.params)
        live = ~self.finished
        live3 = live.view(-1, 1, 1)
        st.pos = torch.where(live3, out.pos, st.pos)
        st.vel = torch.where(live3, out.vel, st.vel)
        st.leader = torch.where(live.view(-1, 1), out.leader, st.leader)
        st.step += live.long()
        st.path_cost += live * (out.vel.norm(dim=-1).sum(-1) * self.params.dt)
        st.stability_sum += live * out.stability.mean(-1)
        st.min_clearance = torch.where(live, torch.minimum(st.min_clearance, out.min_clearance.amin(-1)),
                                       st.min_clearance)
        st.term_sums += live3 * out.terms
        result = self._end_episodes(out, live)
        if self.auto_reset:
            self._auto_reset(result.done)
        self._refresh_obs()
        return result

    def _end_episodes(self, out: StepOut, live: torch.Tensor) -> StepResult:
        st = self.state
        ending = torch.where(self.watched, out.cause, CAUSE_NONE)
        crashed = (ending != CAUSE_NONE).any(-1)
        # the episode's cause is the first in kernels' priority order among the watched UAVs
        nonzero = torch.where(ending == CAUSE_NONE, 99, ending)
        episode_cause = torch.where(crashed, nonzero.amin(-1), CAUSE_NONE)
        success = out.reached.all(-1) & ~crashed & live
        terminated = (success | crashed) & live
        timeout = (st.step >= self.env_cfg.max_steps) & ~terminated & live
        done = terminated | timeout
        self.finished |= done
        return StepResult(
            terms=out.terms, cause=out.cause, done=done, success=success, terminated=terminated, timeout=timeout,
            episode_cause=torch.where(done, episode_cause, CAUSE_NONE), episode=st.episode.clone(),
            steps=st.step.clone(), path_cost=st.path_cost.clone(),
            stability=st.stability_sum / st.step.clamp(min=1), min_clearance=st.min_clearance.clone(),
            term_sums=st.term_sums.clone(), reached=out.reached)

    def _auto_reset(self, done: torch.Tensor) -> None:
        env_ids = done.nonzero().squeeze(-1)
        if len(env_ids):
            episodes = self._next_episode + torch.arange(len(env_ids), device=self.device)
            self._next_episode += len(env_ids)
            self._start(env_ids, episodes)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """A copy of the state (for tests and logging)."""
        return {f.name: getattr(self.state, f.name).clone() for f in fields(self.state)}
