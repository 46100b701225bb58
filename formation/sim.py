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
from formation.direct import DirectCall
from formation.forest import sample_layout
from formation.kernels import ObsOut, StepParams
from formation.patterns import formation_offsets

PHANTOM = 1.0e4
"""Where padding trees stand (m) when a forest has fewer trees than observation slots."""
POOL_DRAW = 1 << 30
"""First draw of an episode's key that ``ForestSim.set_episode_pool`` uses (the forest's draws stay far below)."""


@dataclass
class SimState:
    """Batched state. E envs, N UAVs, T trees (padded to at least the observation's tree slots).

    After the first step every field of more than one axis is an (E, N, ...) view of env-last memory
    (:func:`kernels.env_last`): index it freely, but ``.view`` needs ``.reshape`` instead, and a reduction over
    the last axis gives the float results of the env-first layout only on a ``.contiguous()`` copy (what the
    APF, the heuristic and the reward shaping take)."""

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


StepResult = kernels.Outcome
"""One step's outcome (a NamedTuple of tensors, fields documented in :class:`kernels.Outcome`)."""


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


def compiled(fn, mode: str, direct: bool = False):
    """``fn`` compiled by torch.compile (``on``, ``auto``) or ``fn`` itself (``off``); with ``direct``, compiled the
    same way and called without TorchDynamo's per-call guards (:class:`formation.direct.DirectCall`; positional
    arguments only).

    torch.compile is lazy: a backend that cannot compile fails at the first call, not here. With ``auto`` the
    returned function therefore runs the compiled code and, the first time that raises where ``fn`` itself
    succeeds on the same arguments, warns and stays eager from then on. With ``on`` failures propagate.
    Compiled code is cached on disk by inductor (``TORCHINDUCTOR_CACHE_DIR``, default
    ``/tmp/torchinductor_$USER``), so a later run with the same shapes skips most of the compile time.
    """
    if mode == "off":
        return fn
    # dynamo keeps at most recompile_limit graphs per function across all simulators of a process: one per
    # shape, and a second when a step mixes inference tensors (made under torch.inference_mode) with the
    # normal tensors of a fresh state. Beyond the default limit (8) it would silently run eager.
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    try:
        fast = DirectCall(fn) if direct else torch.compile(fn, dynamic=False)
    except Exception as err:  # noqa: BLE001 - any backend failure falls back to eager
        if mode == "on":
            raise
        warnings.warn(f"torch.compile unavailable ({err}); running eager", stacklevel=2)
        return fn
    if mode == "on":
        return fast
    current = [fast]

    def run(*args, **kwargs):
        if current[0] is fn:
            return fn(*args, **kwargs)
        try:
            return current[0](*args, **kwargs)
        except Exception as err:  # noqa: BLE001 - see above
            result = fn(*args, **kwargs)  # an error of fn itself propagates from here, compiled code kept
            warnings.warn(f"torch.compile failed ({type(err).__name__}: {err}); running eager", stacklevel=2)
            current[0] = fn
            return result

    return run


def observation_params(env: EnvConfig, select: int) -> kernels.ObsParams:
    """The observation's constants for ``env`` (``select``: nearest trees kept per UAV): SPEC 3's, with the options
    that are ours (``observed_tree_radius``, ``absent_neighbour``, ``observed_spacing``; none set: SPEC 3's alone)."""
    tree_shift = 0.0 if env.observed_tree_radius is None else env.observed_tree_radius - env.tree_radius
    absent = None if env.absent_neighbour is None else tuple(float(x) for x in env.absent_neighbour)
    scale = 1.0 if env.observed_spacing is None else env.observed_spacing / env.spacing
    return kernels.ObsParams(env.obs_trees, select, env.sense_radius, env.normalize_dir, tree_shift, absent, scale)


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
            stay finished until :meth:`reset` (evaluation in fixed batches). ``"next_step"``: reset them at the
            next step instead, which they spend standing still (their outcome is not ``done``), so a step's
            observation of a finished env is its episode's last (Gymnasium's next-step autoreset).
        final_obs: with same-step resets (``auto_reset=True``), keep after every step the observation of every env
            before the resets in :attr:`final_obs` (the last observation of the episodes that ended; it costs a
            second observation per step).
        compile: ``off``, ``on`` or ``auto`` for the step (:func:`kernels.sim_step_t`); see :func:`compiled`.
        episode_pool: (episode keys, fraction) for :meth:`set_episode_pool`, from the first episode on.
    """

    def __init__(self, env: EnvConfig, reward: RewardConfig, num_envs: int, device: str | torch.device = "cpu",
                 split: str = "train", seed: int = 0, watched: torch.Tensor | None = None,
                 auto_reset: bool | str = True,
                 compile: str = "off", episode_pool: tuple[torch.Tensor, float] | None = None,
                 final_obs: bool = False):
        self.env_cfg, self.reward_cfg = env, reward
        self.num_envs, self.num_uavs = num_envs, env.num_uavs
        self.device = torch.device(device)
        if auto_reset not in (True, False, "next_step"):
            raise ValueError(f"auto_reset must be True, False or 'next_step', got {auto_reset!r}")
        self.split, self.seed, self.auto_reset = split, seed, bool(auto_reset)
        self.reset_next_step = auto_reset == "next_step"
        if final_obs and (not self.auto_reset or self.reset_next_step):
            raise ValueError("final_obs is for same-step resets (auto_reset=True)")
        self.keep_final_obs = final_obs
        self.final_obs: torch.Tensor | None = None
        """With ``final_obs``: the observation (E, N, D) of every env after the last step, before its resets."""
        self.offsets = torch.as_tensor(formation_offsets(env.pattern, env.num_uavs, env.spacing),
                                       dtype=torch.float32, device=self.device)
        self.watched = (torch.ones(env.num_uavs, dtype=torch.bool, device=self.device) if watched is None
                        else watched.to(self.device, torch.bool))
        self.params = step_params(env, reward)
        self.num_tree_slots = max(env.num_trees, env.obs_trees, 1)
        self.select = min(self.num_tree_slots, max(env.obs_trees, 6))
        self.obs_dim = 3 + 6 + 3 * env.obs_trees + 6
        self._obs_params = observation_params(env, self.select)
        # one graph for dynamics + rewards, episode bookkeeping, resets and observation (reset() observes eager)
        self.compile = compile
        """The step's compile mode; the APFs the chain and the evaluation build for this simulator follow it."""
        self._step_t = compiled(kernels.sim_step_t, compile, direct=True)
        self._layouts = kernels.LayoutQueue(self.offsets, env, self.num_tree_slots, ahead=max(256, min(num_envs, 1024)),
                                            phantom=PHANTOM)
        self._pool: tuple[torch.Tensor, float] | None = None
        self._layouts.keys = self._episode_keys
        if episode_pool is not None:
            self.set_episode_pool(*episode_pool)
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

    def set_episode_pool(self, keys: torch.Tensor | None, fraction: float = 0.0) -> None:
        """Fly a ``fraction`` of the stream's episodes from a pool of other episodes instead.

        ``keys`` are episode keys (``rng.episode_keys``) of any streams, such as the training forests where the
        APF failed. Episode i of the stream is replaced when a draw of its own key falls below ``fraction``, by
        the pool's episode at a second draw of it: the mix depends only on (split, seed, i), like the stream.
        ``None`` or 0 restores the stream's own episodes.
        """
        if keys is not None and fraction > 0 and len(keys) == 0:
            raise ValueError("an episode pool needs at least one episode")
        self._pool = None if keys is None or fraction <= 0 else (keys.to(self.device, torch.int64), float(fraction))
        self._layouts.stream = None  # layouts sampled ahead belong to the old mix

    def _episode_keys(self, split: str, seed: int, episodes: torch.Tensor) -> torch.Tensor:
        keys = rng.episode_keys(split, seed, episodes)
        if self._pool is None:
            return keys
        pool, fraction = self._pool
        draw = rng.uniform(keys, 2, offset=POOL_DRAW)
        pick = (draw[..., 1] * len(pool)).long().clamp(max=len(pool) - 1)
        return torch.where(draw[..., 0] < fraction, pool[pick], keys)

    def _start(self, env_ids: torch.Tensor, episodes: torch.Tensor) -> None:
        if len(env_ids) == 0:
            return
        keys = self._episode_keys(self.split, self.seed, episodes)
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
        st = self.state
        out: ObsOut = kernels.observe(st.pos, st.vel, st.targets, st.trees, st.leader, self.offsets,
                                      *self._obs_params)
        self.obs = out.obs
        st.tree_idx = out.tree_idx

    # ------------------------------------------------------------------ stepping
    def desired(self) -> torch.Tensor:
        """Formation slots p_des at the current time, (E, N, 3) m."""
        return (self.state.leader.unsqueeze(1) + self.offsets).contiguous()

    def step(self, actions: torch.Tensor) -> StepResult:
        """Fly every UAV with ``actions`` (E, N, 3) m/s (clipped here), end and reset finished episodes.

        One call of :func:`kernels.sim_step`; the finished envs restart (with ``auto_reset``) from layouts
        sampled ahead, the i-th finished env (in env order) taking the next episode index plus i.
        """
        st = self.state
        layouts, slot0, resets = None, 0, 0
        if self.auto_reset:
            layouts, slot0 = self._layouts.window(self.split, self.seed, self._next_episode, self.num_envs)
            if self.reset_next_step:
                resets = int(self.finished.sum())
        # kernels.EpisodeState is SimState plus ``finished``, field for field (a NamedTuple the graph can take)
        before = kernels.EpisodeState(**{f.name: getattr(st, f.name) for f in fields(st)}, finished=self.finished)
        scalars = torch.tensor([slot0, self._next_episode], dtype=torch.int64, device=self.device)
        after, self.obs, outcome, self.final_obs = kernels.sim_step(
            before, actions, self.offsets, self.watched, layouts, scalars[0], scalars[1], self.params,
            self._obs_params, self.env_cfg.max_steps, step_t=self._step_t, reset_finished=self.reset_next_step,
            final_obs=self.keep_final_obs)
        self._end_episodes(before, after)
        if self.auto_reset:
            self._next_episode += resets if self.reset_next_step else int(outcome.done.sum())
        return outcome

    def _end_episodes(self, before: kernels.EpisodeState, after: kernels.EpisodeState) -> None:
        """Store the state after a step: replace the fields of more than one axis (env-last views, see
        :class:`SimState`), write the per-env ones in place (references to them, such as a VecEnv's
        ``episode_length_buf``, stay valid)."""
        st = self.state
        st.pos, st.vel, st.leader, st.min_clearance, st.tree_idx = (
            after.pos, after.vel, after.leader, after.min_clearance, after.tree_idx)
        st.targets, st.trees, st.leader_target, st.term_sums = after.targets, after.trees, after.leader_target, \
            after.term_sums
        for name in ("step", "episode", "path_cost", "stability_sum", "finished"):
            old, new = getattr(before, name), getattr(after, name)
            if new.untyped_storage().data_ptr() != old.untyped_storage().data_ptr():  # else unchanged: old itself
                old.copy_(new)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """A copy of the state (for tests and logging)."""
        return {f.name: getattr(self.state, f.name).clone() for f in fields(self.state)}
