"""Pure tensor functions of one batched step: path clearances, collisions, rewards, observation.

Shapes: E envs, N UAVs, T trees, K selected trees, S path samples. Every function takes and returns plain
tensors (no Python loop over envs or UAVs), so :func:`torch.compile` can fuse them; the eager path is the
same code. Distances are kept squared until a value is needed, and nearest-k selection packs a
quantised squared distance and the index into one integer so that value-only minima pick the nearest.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from formation.rewards import (
    formation_keeping,
    obstacle_penalty,
    path_cost,
    velocity_sync,
)

# Quantisation of squared distances for nearest-k selection: 2**-14 m^2 steps up to 2**17 m^2.
_QUANT = float(1 << 14)
_MAX_Q = (1 << 31) // 64 - 1
BIG = 1.0e6
"""Clearance, m, used for "nothing there" (no other UAV, above every tree)."""

CAUSE_NONE, CAUSE_TREE, CAUSE_UAV, CAUSE_GROUND, CAUSE_INVALID = 0, 1, 2, 3, 4
CAUSES = ("none", "tree", "uav", "ground", "invalid_action")


class StepParams(NamedTuple):
    """Constants of the step (floats and ints only, so a compiled step specialises on them)."""

    dt: float
    max_speed: float
    ball: bool
    tree_radius: float
    tree_height: float
    uav_radius: float
    leader_speed: float
    reach_radius: float
    path_samples: int
    ground_collision: bool
    near_band: float
    danger_band: float
    near_penalty: float
    danger_penalty: float
    uav_penalties: bool
    obstacle_scale: float
    alpha: float
    beta: float
    formation_eps: float
    velocity_bonus: float
    velocity_tolerance: float


def clip_action(actions: torch.Tensor, max_speed: float, ball: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Executed velocity from a requested one, (E, N, 3) m/s, and a mask (E, N) of non-finite requests.

    Non-finite requests fly zero velocity (and are reported, so the episode can be failed).
    """
    invalid = ~torch.isfinite(actions).all(-1)
    actions = torch.where(invalid.unsqueeze(-1), torch.zeros_like(actions), actions)
    if ball:
        norm = actions.norm(dim=-1, keepdim=True)
        return actions * (max_speed / norm.clamp(min=max_speed)), invalid
    return actions.clamp(-max_speed, max_speed), invalid


def nearest_k(d2: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k smallest entries along the last axis, nearest first. d2 >= 0, last axis <= 64.

    Packs ``quantised(d2) * 64 + index`` into one int32 and takes k successive minima: exact for the
    ordering up to the 2**-14 m^2 quantisation, and much faster on CPU than sort or topk.
    """
    count = d2.shape[-1]
    index = torch.arange(count, device=d2.device, dtype=torch.int32)
    quant = (d2 * _QUANT).clamp(max=_MAX_Q).to(torch.int32)
    key = quant * 64 + index
    picks = []
    for _ in range(k):
        low = key.amin(dim=-1, keepdim=True)
        picks.append(low)
        key = torch.where(key == low, torch.iinfo(torch.int32).max, key)
    return (torch.cat(picks, dim=-1) % 64).long()


def leader_advance(leader: torch.Tensor, leader_target: torch.Tensor, speed: float, dt: float
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Virtual leader after one step and its velocity over that step, (E, 3) each (SPEC 1)."""
    to_go = leader_target - leader
    dist = to_go.norm(dim=-1, keepdim=True)
    move = torch.minimum(dist, torch.full_like(dist, speed * dt))
    new = leader + to_go * (move / dist.clamp(min=1e-9))
    return new, (new - leader) / dt


def sample_fractions(samples: int, device: torch.device) -> torch.Tensor:
    """Fractions s_j = j / n, j = 1..n, of a step's straight path at which clearances are checked."""
    return torch.arange(1, samples + 1, device=device, dtype=torch.float32) / samples


def tree_path_clearance(p0: torch.Tensor, p1: torch.Tensor, trees: torch.Tensor, tree_idx: torch.Tensor,
                        s: torch.Tensor, tree_radius: float, tree_height: float) -> torch.Tensor:
    """Tree clearance at each path sample, (E, N, S) m: horizontal distance to the nearest candidate axis
    minus the tree radius; BIG above the trees. ``tree_idx`` (E, N, K) are the candidate trees per UAV.

    The horizontal offset to a tree along the path is a + s b, so its squared length is a quadratic in s.
    """
    num_envs, num_uavs, k = tree_idx.shape
    centres = torch.gather(trees, 1, tree_idx.reshape(num_envs, num_uavs * k, 1).expand(-1, -1, 2))
    a = p0[..., :2].unsqueeze(2) - centres.view(num_envs, num_uavs, k, 2)
    b = (p1 - p0)[..., :2].unsqueeze(2)
    aa = a.square().sum(-1, keepdim=True)
    ab = (a * b).sum(-1, keepdim=True)
    bb = b.square().sum(-1, keepdim=True)
    d2 = aa + s * (2.0 * ab + s * bb)
    clearance = d2.amin(dim=2).clamp(min=0.0).sqrt() - tree_radius
    z = p0[..., 2:3] + s * (p1 - p0)[..., 2:3]
    return torch.where(z > tree_height, torch.full_like(clearance, BIG), clearance)


def uav_path_clearance(p0: torch.Tensor, p1: torch.Tensor, s: torch.Tensor, uav_radius: float) -> torch.Tensor:
    """UAV clearance at each path sample, (E, N, S) m: centre distance to the nearest other UAV (both
    moving along their own paths) minus the UAV radius; BIG when there is no other UAV."""
    num_uavs = p0.shape[1]
    if num_uavs == 1:
        return torch.full((*p0.shape[:2], s.shape[0]), BIG, device=p0.device)
    rel = p0.unsqueeze(2) - p0.unsqueeze(1)
    drel = (p1 - p0).unsqueeze(2) - (p1 - p0).unsqueeze(1)
    aa = rel.square().sum(-1, keepdim=True)
    ab = (rel * drel).sum(-1, keepdim=True)
    bb = drel.square().sum(-1, keepdim=True)
    d2 = aa + s * (2.0 * ab + s * bb)
    eye = torch.eye(num_uavs, dtype=torch.bool, device=p0.device).view(1, num_uavs, num_uavs, 1)
    d2 = torch.where(eye, torch.full_like(d2, BIG * BIG), d2)
    return d2.amin(dim=2).clamp(min=0.0).sqrt() - uav_radius


def collision_cause(tree_clear: torch.Tensor, uav_clear: torch.Tensor, p0: torch.Tensor, p1: torch.Tensor,
                    s: torch.Tensor, invalid: torch.Tensor, prm: StepParams) -> torch.Tensor:
    """Per-UAV collision cause code (E, N) int: CAUSE_TREE > CAUSE_UAV > CAUSE_GROUND > CAUSE_INVALID."""
    tree = (tree_clear < prm.uav_radius).any(-1)
    uav = (uav_clear < prm.uav_radius).any(-1)
    z = p0[..., 2:3] + s * (p1 - p0)[..., 2:3]
    ground = (z < prm.uav_radius).any(-1) & prm.ground_collision
    cause = torch.where(invalid, CAUSE_INVALID, CAUSE_NONE)
    cause = torch.where(ground, CAUSE_GROUND, cause)
    cause = torch.where(uav, CAUSE_UAV, cause)
    return torch.where(tree, CAUSE_TREE, cause)


class StepOut(NamedTuple):
    """Everything one step produces, before episode bookkeeping."""

    pos: torch.Tensor
    """New positions, m. (E, N, 3)."""
    vel: torch.Tensor
    """Executed velocities, m/s. (E, N, 3)."""
    leader: torch.Tensor
    """New virtual leader position, m. (E, 3)."""
    desired: torch.Tensor
    """Formation slots p_des at the new time, m. (E, N, 3)."""
    terms: torch.Tensor
    """Reward terms R_obs, R_pc, R_fc, R_vs per UAV. (E, N, 4)."""
    cause: torch.Tensor
    """Collision cause code per UAV. (E, N) int64."""
    reached: torch.Tensor
    """UAV within reach_radius of its target. (E, N) bool."""
    min_clearance: torch.Tensor
    """Smallest tree or UAV clearance over the step's samples, m. (E, N)."""
    stability: torch.Tensor
    """Formation stability 1 / (1 + |p - p_des|) per UAV. (E, N)."""


def physics_step(pos: torch.Tensor, actions: torch.Tensor, targets: torch.Tensor, trees: torch.Tensor,
                 tree_idx: torch.Tensor, leader: torch.Tensor, leader_target: torch.Tensor, offsets: torch.Tensor,
                 prm: StepParams) -> StepOut:
    """Advance every UAV by its action (clipped), move the leader, compute clearances, causes and rewards."""
    vel, invalid = clip_action(actions, prm.max_speed, prm.ball)
    new_pos = pos + prm.dt * vel
    new_leader, leader_vel = leader_advance(leader, leader_target, prm.leader_speed, prm.dt)
    desired = new_leader.unsqueeze(1) + offsets
    s = sample_fractions(prm.path_samples, pos.device)
    tree_clear = tree_path_clearance(pos, new_pos, trees, tree_idx, s, prm.tree_radius, prm.tree_height)
    uav_clear = uav_path_clearance(pos, new_pos, s, prm.uav_radius)
    cause = collision_cause(tree_clear, uav_clear, pos, new_pos, s, invalid, prm)
    r_obs = obstacle_penalty(tree_clear, prm.near_band, prm.danger_band, prm.near_penalty, prm.danger_penalty)
    if prm.uav_penalties:
        r_obs = r_obs + obstacle_penalty(uav_clear, prm.near_band, prm.danger_band, prm.near_penalty,
                                         prm.danger_penalty)
    slot_error = (new_pos - desired).norm(dim=-1)
    terms = torch.stack((
        prm.obstacle_scale * r_obs,
        path_cost(vel, prm.alpha),
        formation_keeping(slot_error, prm.beta, prm.formation_eps),
        velocity_sync(vel, leader_vel.unsqueeze(1), prm.velocity_bonus, prm.velocity_tolerance),
    ), dim=-1)
    reached = (new_pos - targets).square().sum(-1) < prm.reach_radius**2
    min_clear = torch.minimum(tree_clear, uav_clear).amin(-1)
    return StepOut(new_pos, vel, new_leader, desired, terms, cause, reached, min_clear, 1.0 / (1.0 + slot_error))


class ObsOut(NamedTuple):
    obs: torch.Tensor
    """The 33-dim observation per UAV. (E, N, 3 + 6 + 3 K + 6)."""
    tree_idx: torch.Tensor
    """The K nearest trees per UAV, nearest first, for the next step's path check. (E, N, K)."""


def observe(pos: torch.Tensor, vel: torch.Tensor, targets: torch.Tensor, trees: torch.Tensor, leader: torch.Tensor,
            offsets: torch.Tensor, obs_trees: int, select: int, sense_radius: float, normalize_dir: bool) -> ObsOut:
    """Observation ``[dir, nbr1, nbr2, obs_1..obs_K, vel, form]`` (SPEC 3) and the nearest-tree indices."""
    num_envs, num_uavs, _ = pos.shape
    direction = targets - pos
    if normalize_dir:
        direction = direction / direction.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    neighbours = _nearest_neighbours(pos)
    horizontal = trees.unsqueeze(1) - pos[..., :2].unsqueeze(2)
    d2 = horizontal.square().sum(-1)
    tree_idx = nearest_k(d2, select)
    near = torch.gather(horizontal, 2, tree_idx[..., :obs_trees, None].expand(-1, -1, -1, 2))
    near_d2 = torch.gather(d2, 2, tree_idx[..., :obs_trees])
    near = near * (near_d2 <= sense_radius**2).unsqueeze(-1)
    tree_obs = torch.cat((near, torch.zeros_like(near[..., :1])), dim=-1).view(num_envs, num_uavs, 3 * obs_trees)
    form = leader.unsqueeze(1) + offsets - pos
    return ObsOut(torch.cat((direction, neighbours, tree_obs, vel, form), dim=-1), tree_idx)


def _nearest_neighbours(pos: torch.Tensor) -> torch.Tensor:
    """Relative positions (other minus self) of the two nearest other UAVs, nearest first; zeros when
    there are fewer. Shape (E, N, 6)."""
    num_envs, num_uavs, _ = pos.shape
    if num_uavs == 1:
        return torch.zeros(num_envs, num_uavs, 6, device=pos.device)
    rel = pos.unsqueeze(1) - pos.unsqueeze(2)
    d2 = rel.square().sum(-1)
    d2 = d2 + torch.eye(num_uavs, device=pos.device) * BIG
    k = min(2, num_uavs - 1)
    idx = nearest_k(d2, k) if num_uavs <= 64 else torch.topk(d2, k, largest=False).indices
    picked = torch.gather(rel, 2, idx.unsqueeze(-1).expand(-1, -1, -1, 3)).reshape(num_envs, num_uavs, 3 * k)
    if k < 2:
        picked = torch.cat((picked, torch.zeros_like(picked)), dim=-1)
    return picked
