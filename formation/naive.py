"""A naive batched eager version of the step, for the benchmark only (benchmarks/sim_throughput.py).

The same step as :mod:`formation.kernels` (SPEC 2-5), written the obvious batched way: sqrt distances at
every path sample, every tree checked, a full sort to find the nearest trees and UAVs. Not used by the
simulator; it shows what the tricks of :mod:`formation.kernels` buy.
"""

from __future__ import annotations

import torch

from formation import kernels
from formation.kernels import BIG, ObsOut, StepOut, StepParams
from formation.rewards import formation_keeping, obstacle_penalty, path_cost, velocity_sync
from formation.sim import ForestSim, StepResult


def physics_step(pos: torch.Tensor, actions: torch.Tensor, targets: torch.Tensor, trees: torch.Tensor,
                 leader: torch.Tensor, leader_target: torch.Tensor, offsets: torch.Tensor, prm: StepParams) -> StepOut:
    """:func:`kernels.physics_step` checking every tree at every sample with sqrt distances. (E, N, ...) layout."""
    vel, invalid = kernels.clip_action(actions, prm.max_speed, prm.ball)
    new_pos = pos + prm.dt * vel
    new_leader, leader_vel = kernels.leader_advance(leader, leader_target, prm.leader_speed, prm.dt)
    desired = new_leader.unsqueeze(1) + offsets
    s = kernels.sample_fractions(prm.path_samples, pos.device).view(1, 1, -1, 1)
    points = pos.unsqueeze(2) + s * (new_pos - pos).unsqueeze(2)  # (E, N, S, 3)
    horizontal = points[..., None, :2] - trees[:, None, None]  # (E, N, S, T, 2)
    tree_clear = horizontal.norm(dim=-1).min(dim=-1).values - prm.tree_radius
    tree_clear = torch.where(points[..., 2] > prm.tree_height, BIG, tree_clear)
    num_uavs = pos.shape[1]
    pair = (points.unsqueeze(2) - points.unsqueeze(1)).norm(dim=-1)  # (E, N, N, S)
    eye = torch.eye(num_uavs, dtype=torch.bool, device=pos.device).view(1, num_uavs, num_uavs, 1)
    uav_clear = torch.where(eye, BIG, pair).min(dim=2).values - prm.uav_radius
    z = points[..., 2]
    cause = kernels._cause((tree_clear < prm.uav_radius).any(-1), (uav_clear < prm.uav_radius).any(-1),
                           (z < prm.uav_radius).any(-1), invalid, prm.ground_collision)
    bands = (prm.near_band, prm.danger_band, prm.near_penalty, prm.danger_penalty)
    r_obs = obstacle_penalty(tree_clear, *bands)
    if prm.uav_penalties:
        r_obs = r_obs + obstacle_penalty(uav_clear, *bands)
    slot_error = (new_pos - desired).norm(dim=-1)
    terms = torch.stack((prm.obstacle_scale * r_obs, path_cost(vel, prm.alpha),
                         formation_keeping(slot_error, prm.beta, prm.formation_eps),
                         velocity_sync(vel, leader_vel.unsqueeze(1), prm.velocity_bonus, prm.velocity_tolerance)), -1)
    reached = (new_pos - targets).norm(dim=-1) < prm.reach_radius
    min_clear = torch.minimum(tree_clear, uav_clear).min(-1).values
    return StepOut(new_pos, vel, new_leader, desired, terms, cause, reached, min_clear, 1.0 / (1.0 + slot_error))


def observe(pos: torch.Tensor, vel: torch.Tensor, targets: torch.Tensor, trees: torch.Tensor, leader: torch.Tensor,
            offsets: torch.Tensor, obs_trees: int, select: int, sense_radius: float, normalize_dir: bool,
            tree_shift: float = 0.0, absent_neighbour: tuple[float, float, float] | None = None,
            neighbour_scale: float = 1.0) -> ObsOut:
    """:func:`kernels.observe` with sqrt distances and full sorts."""
    num_envs, num_uavs, _ = pos.shape
    direction = targets - pos
    if normalize_dir:
        direction = direction / direction.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    rel = pos.unsqueeze(1) - pos.unsqueeze(2)
    dist = rel.norm(dim=-1) + torch.eye(num_uavs, device=pos.device) * BIG
    order = dist.sort(dim=-1, stable=True).indices[..., : min(2, num_uavs - 1)]
    neighbours = torch.gather(rel, 2, order.unsqueeze(-1).expand(-1, -1, -1, 3)).reshape(num_envs, num_uavs, -1)
    neighbours = neighbours * neighbour_scale
    form = leader.unsqueeze(1) + offsets - pos
    if absent_neighbour is None:
        missing = torch.zeros(num_envs, num_uavs, 6 - neighbours.shape[-1])
    else:
        shift = torch.tensor(absent_neighbour)
        missing = torch.cat((form + shift, form - shift), -1)[..., neighbours.shape[-1]:]
    neighbours = torch.cat((neighbours, missing), -1)
    horizontal = trees.unsqueeze(1) - pos[..., :2].unsqueeze(2)
    tree_dist = horizontal.norm(dim=-1)
    tree_idx = tree_dist.sort(dim=-1, stable=True).indices[..., :select]
    near = torch.gather(horizontal, 2, tree_idx[..., :obs_trees, None].expand(-1, -1, -1, 2))
    near_dist = torch.gather(tree_dist, 2, tree_idx[..., :obs_trees])
    near = near * (near_dist <= sense_radius).unsqueeze(-1)
    if tree_shift:
        near = near * ((near_dist + tree_shift).clamp(min=0.0) / near_dist.clamp(min=1e-9)).unsqueeze(-1)
    tree_obs = torch.cat((near, torch.zeros_like(near[..., :1])), -1).view(num_envs, num_uavs, 3 * obs_trees)
    return ObsOut(torch.cat((direction, neighbours, tree_obs, vel, form), dim=-1), tree_idx)


class NaiveForestSim(ForestSim):
    """:class:`ForestSim` stepped by the naive functions above, resetting with ``ForestSim._start`` (eager)."""

    def step(self, actions: torch.Tensor) -> StepResult:
        st, prm = self.state, self.params
        out = physics_step(st.pos, actions, st.targets, st.trees, st.leader, st.leader_target, self.offsets, prm)
        before = kernels.EpisodeState(st.pos, st.vel, st.targets, st.trees, st.leader, st.leader_target, st.step,
                                      st.episode, st.tree_idx, st.path_cost, st.stability_sum, st.min_clearance,
                                      st.term_sums, self.finished)
        # kernels.end_episodes works on env-last tensors: reverse every axis on the way in and out
        after, outcome = kernels.end_episodes(kernels.EpisodeState(*(kernels.env_last(x) for x in before)),
                                              StepOut(*(kernels.env_last(x) for x in out)),
                                              self.watched.unsqueeze(-1), prm.dt, self.env_cfg.max_steps)
        after = kernels.EpisodeState(*(kernels.env_first(x) for x in after))
        for name in ("pos", "vel", "leader", "step", "path_cost", "stability_sum", "min_clearance", "term_sums",
                     "finished"):
            getattr(before, name).copy_(getattr(after, name))
        result = StepResult(**{k: kernels.env_first(v) for k, v in outcome._asdict().items()})
        if self.auto_reset:  # the i-th finished env takes the next episode index plus i, as ForestSim.step does
            env_ids = result.done.nonzero().squeeze(-1)
            if len(env_ids):
                self._start(env_ids, self._next_episode + torch.arange(len(env_ids), device=self.device))
                self._next_episode += len(env_ids)
        obs = observe(st.pos, st.vel, st.targets, st.trees, st.leader, self.offsets, *self._obs_params)
        self.obs, st.tree_idx = obs.obs, obs.tree_idx
        return result
