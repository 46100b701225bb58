"""Pure tensor functions of one batched step: path clearances, collisions, rewards, observation.

Shapes: E envs, N UAVs, T trees, K selected trees, S path samples. Every function takes and returns plain
tensors (no Python loop over envs or UAVs), so :func:`torch.compile` can fuse them; the eager path is the
same code. The public functions take and return the simulator's layout, env index first: (E, N, 3) and so
on. Inside, the work runs on the *env-last* layout (component, UAV, env), e.g. positions (3, N, E), trees
(2, T, E): every reduction (over trees, UAVs, path samples) then runs along a short outer axis while the
long env axis stays innermost and contiguous, which is what lets compiled code vectorise over envs.

Speed-ups that keep the meaning of SPEC 2-5:

- distances stay squared until a clearance is needed; the squared horizontal distance from a path sample
  p0 + s (p1 - p0) to a tree axis is the quadratic ``aa + s (2 ab + s bb)`` in the sample fraction s;
- the step's path is checked against the K trees nearest to the UAV at the start of the step (the ones the
  observation picked; ``path_check_exact`` says when that cannot differ from a check of every tree);
- nearest-k selection packs a quantised squared distance and the index into one integer, so that k
  value-only minima pick the k nearest (much faster than sort or topk on CPU), then exact values are
  recomputed for the picked ones;
- :func:`sim_step` fuses one whole simulator step (dynamics and rewards, episode bookkeeping, reset of the
  finished envs from pre-sampled layouts, observation) into one function, so it compiles to one graph.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from formation import rng
from formation.config import EnvConfig
from formation.forest import sample_layout
from formation.rewards import (
    formation_keeping,
    obstacle_penalty,
    path_cost,
    velocity_sync,
)

# Quantisation of squared distances for nearest-k selection: 2**-14 m^2 steps up to 2**10 m^2 (32 m).
_QUANT = float(1 << 14)
_INT32_MAX = (1 << 31) - 1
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


class ObsParams(NamedTuple):
    """Constants of the observation."""

    obs_trees: int
    """Tree slots in the observation (paper: 6)."""
    select: int
    """Nearest trees kept per UAV for the next step's path check (>= obs_trees)."""
    sense_radius: float
    """m."""
    normalize_dir: bool
    tree_shift: float = 0.0
    """m added to the length of every seen tree's vector (``observed_tree_radius - tree_radius``; 0: SPEC 3's)."""
    absent_neighbour: tuple[float, float, float] | None = None
    """The offset from a UAV's slot of its first missing neighbour (the second at minus it); None: zeros."""
    neighbour_scale: float = 1.0
    """Factor on the other UAVs' relative positions (``observed_spacing / spacing``; 1: SPEC 3's)."""


# ---------------------------------------------------------------------------------------------- layout
_REVERSED = tuple(tuple(range(n - 1, -1, -1)) for n in range(9))


def env_last(x: torch.Tensor) -> torch.Tensor:
    """A view with the axes reversed: (E, N, 3) -> (3, N, E), (E, T, 2) -> (2, T, E), (E, N) -> (N, E)."""
    return x.permute(_REVERSED[x.dim()])


def env_first(x: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`env_last` (the same axis reversal), made contiguous in the env-first layout."""
    return x.permute(_REVERSED[x.dim()]).contiguous()


def _view(x: torch.Tensor) -> torch.Tensor:
    """:func:`env_last` (its own inverse), skipped for one axis (a no-op there that still costs a call)."""
    return x if x.dim() <= 1 else x.permute(_REVERSED[x.dim()])


# ---------------------------------------------------------------------------------------------- pieces
def clip_action(actions: torch.Tensor, max_speed: float, ball: bool, dim: int = -1
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Executed velocity from a requested one, m/s, and a mask of non-finite requests. ``dim``: the xyz axis
    (default last: (E, N, 3) -> (E, N, 3), (E, N)).

    Non-finite requests fly zero velocity (and are reported, so the episode can be failed).
    """
    invalid = ~torch.isfinite(actions).all(dim)
    actions = torch.where(invalid.unsqueeze(dim), torch.zeros_like(actions), actions)
    return limit_speed(actions, max_speed, ball, dim), invalid


def limit_speed(v: torch.Tensor, max_speed: float, ball: bool, dim: int = -1) -> torch.Tensor:
    """Velocities within the action limits: each axis clipped (box) or the norm (ball); a non-finite velocity stays
    non-finite (:func:`clip_action` zeroes those first)."""
    if ball:
        return v * (max_speed / v.norm(dim=dim, keepdim=True).clamp(min=max_speed))
    return v.clamp(-max_speed, max_speed)


def _key_shift(count: int) -> int:
    return 6 if count <= 64 else (count - 1).bit_length()


def nearest_keys(d2: torch.Tensor, k: int, dim: int = -1) -> torch.Tensor:
    """Packed keys ``quantised(d2) << shift | index`` (int32) of the k smallest entries of ``d2`` (>= 0) along
    ``dim``, nearest first, in place of that axis (size k). Decode the index with ``key & (2**shift - 1)``,
    ``shift = _key_shift(d2.shape[dim])`` (6 up to 64 candidates).

    Ties of the quantised value (2**-14 m^2 steps; everything beyond 2**10 m^2, i.e. 32 m) go to
    the lower index. Each pick is the minimum of the keys above the previous pick (keys are unique), so the
    keys are recomputed, never rewritten: compiled code fuses the k passes into k reductions.
    """
    count = d2.shape[dim]
    shift = _key_shift(count)
    max_q = _max_quant(shift)
    shape = [1] * d2.dim()
    shape[dim] = count
    index = torch.arange(count, device=d2.device, dtype=torch.int32).view(shape)
    key = (d2 * _QUANT).clamp(max=max_q).to(torch.int32) * (1 << shift) + index
    picks = [key.amin(dim=dim, keepdim=True)]
    for _ in range(k - 1):
        picks.append(torch.where(key > picks[-1], key, _INT32_MAX).amin(dim=dim, keepdim=True))
    return torch.cat(picks, dim=dim)


def _insertion_keys(d2: torch.Tensor, k: int) -> torch.Tensor:
    """The keys of :func:`nearest_keys` along axis 0, in one pass: each candidate's key is inserted into a
    sorted list of the k best by a min/max chain. The same picks (keys are unique); fewer operations once
    compiled (the loop over candidates unrolls into one fused kernel), more ops in eager mode."""
    count = d2.shape[0]
    shift = _key_shift(count)
    max_q = _max_quant(shift)
    best: list[torch.Tensor] = []
    for index, row in enumerate(d2.unbind(0)):
        key = (row * _QUANT).clamp(max=max_q).to(torch.int32) * (1 << shift) + index
        for j in range(len(best)):
            best[j], key = torch.minimum(best[j], key), torch.maximum(best[j], key)
        if len(best) < k:
            best.append(key)
    return torch.stack(best, dim=0)


def _max_quant(shift: int) -> int:
    """Largest quantised value: it must survive the float32 clamp exactly (<= 2**24 - 1; 2**25 - 1 would
    round up to 2**25) and leave ``shift`` bits for the index inside int32."""
    return min((1 << (31 - shift)) - 1, (1 << 24) - 1)


def nearest_k(d2: torch.Tensor, k: int, dim: int = -1) -> torch.Tensor:
    """Indices (int64) of the k smallest entries of ``d2`` (>= 0) along ``dim``, nearest first.

    Exact for the ordering up to the 2**-14 m^2 quantisation of :func:`nearest_keys`.
    """
    mask = (1 << _key_shift(d2.shape[dim])) - 1
    return (nearest_keys(d2, k, dim) & mask).long()


def leader_advance(leader: torch.Tensor, leader_target: torch.Tensor, speed: float, dt: float, dim: int = -1
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Virtual leader after one step and its velocity over that step (SPEC 1); ``dim`` is the xyz axis."""
    to_go = leader_target - leader
    dist = to_go.norm(dim=dim, keepdim=True)
    move = torch.minimum(dist, torch.full_like(dist, speed * dt))
    new = leader + to_go * (move / dist.clamp(min=1e-9))
    return new, (new - leader) / dt


def sample_fractions(samples: int, device: torch.device) -> torch.Tensor:
    """Fractions s_j = j / n, j = 1..n, of a step's straight path at which clearances are checked."""
    return torch.arange(1, samples + 1, device=device, dtype=torch.float32) / samples


def _fractions(samples: int) -> list[float]:
    """The fractions of :func:`sample_fractions` as Python floats (compiled code folds them in)."""
    return [j / samples for j in range(1, samples + 1)]


def _gather_trees(trees: torch.Tensor, tree_idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Axes (x and y, each (K, N, E)) of the trees ``tree_idx`` (K, N, E) of env-last ``trees`` (2, T, E)."""
    k, n, e = tree_idx.shape
    flat = tree_idx.reshape(k * n, e)
    return torch.gather(trees[0], 0, flat).view(k, n, e), torch.gather(trees[1], 0, flat).view(k, n, e)


def selected_trees(trees: torch.Tensor, tree_idx: torch.Tensor) -> torch.Tensor:
    """Axes (E, N, K, 2) of the trees ``tree_idx`` (E, N, K) of env-first ``trees`` (E, T, 2)."""
    e, n, k = tree_idx.shape
    return torch.gather(trees, 1, tree_idx.reshape(e, n * k, 1).expand(-1, -1, 2)).view(e, n, k, 2)


def _tree_clearances(p0: torch.Tensor, p1: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor, fractions: list[float],
                     tree_radius: float, tree_height: float) -> list[torch.Tensor]:
    """Tree clearance (N, E) at each path fraction, env-last: p0, p1 (3, N, E), candidate axes cx, cy (K, N, E).

    The horizontal offset to a tree along the path is a + s b, so its squared length is the quadratic
    aa + s (2 ab + s bb): per candidate, three products serve every sample. The loop runs over the K
    candidates and the samples (not over envs or UAVs), so compiled code keeps every sample of a UAV in
    registers and loads each candidate once. Run eagerly, the same arithmetic goes over all K candidates at once
    (one op per term instead of K): the same values bit for bit, as a minimum is exact.
    """
    bx, by = p1[0] - p0[0], p1[1] - p0[1]
    bb = bx * bx + by * by
    best: list[torch.Tensor] = []
    at_once = not torch.compiler.is_compiling() and cx.shape[0] > 0
    for cxk, cyk in [(cx, cy)] if at_once else zip(cx.unbind(0), cy.unbind(0), strict=True):
        ax, ay = p0[0] - cxk, p0[1] - cyk
        aa, ab = ax * ax + ay * ay, ax * bx + ay * by
        d2 = [aa + s * (2.0 * ab + s * bb) for s in fractions]
        if at_once:
            d2 = [d.amin(0) for d in d2]
        best = d2 if not best else [torch.minimum(b, d) for b, d in zip(best, d2, strict=True)]
    dz = p1[2] - p0[2]
    return [torch.where(p0[2] + s * dz > tree_height, BIG, d2.clamp(min=0.0).sqrt() - tree_radius)
            for s, d2 in zip(fractions, best, strict=True)]


def _uav_clearances(p0: torch.Tensor, p1: torch.Tensor, fractions: list[float], uav_radius: float
                    ) -> list[torch.Tensor]:
    """UAV clearance (N, E) at each path fraction, env-last: p0, p1 (3, N, E)."""
    num_uavs, num_envs = p0.shape[1], p0.shape[2]
    if num_uavs == 1:
        return [torch.full((1, num_envs), BIG, device=p0.device) for _ in fractions]
    rel = p0.unsqueeze(2) - p0.unsqueeze(1)
    step = p1 - p0
    drel = step.unsqueeze(2) - step.unsqueeze(1)
    aa, ab, bb = rel.square().sum(0), (rel * drel).sum(0), drel.square().sum(0)
    eye = torch.eye(num_uavs, dtype=torch.bool, device=p0.device).view(num_uavs, num_uavs, 1)
    return [torch.where(eye, BIG * BIG, aa + s * (2.0 * ab + s * bb)).amin(dim=1).clamp(min=0.0).sqrt() - uav_radius
            for s in fractions]


def tree_path_clearance(p0: torch.Tensor, p1: torch.Tensor, trees: torch.Tensor, tree_idx: torch.Tensor | None,
                        s: torch.Tensor, tree_radius: float, tree_height: float) -> torch.Tensor:
    """Tree clearance at each path sample, (E, N, S) m: horizontal distance to the nearest candidate axis
    minus the tree radius; BIG above the trees. ``tree_idx`` (E, N, K) are the candidate trees per UAV
    (None: every tree). p0, p1 (E, N, 3), trees (E, T, 2), s (S,) the fractions.
    """
    p0t, p1t, trees_t = env_last(p0), env_last(p1), env_last(trees)
    if tree_idx is None:
        cx, cy = trees_t[0].unsqueeze(1), trees_t[1].unsqueeze(1)
    else:
        cx, cy = _gather_trees(trees_t, env_last(tree_idx))
    out = _tree_clearances(p0t, p1t, cx, cy, s.tolist(), tree_radius, tree_height)
    return torch.stack(out, dim=-1).transpose(0, 1)


def uav_path_clearance(p0: torch.Tensor, p1: torch.Tensor, s: torch.Tensor, uav_radius: float) -> torch.Tensor:
    """UAV clearance at each path sample, (E, N, S) m: centre distance to the nearest other UAV (both
    moving along their own paths) minus the UAV radius; BIG when there is no other UAV."""
    out = _uav_clearances(env_last(p0), env_last(p1), s.tolist(), uav_radius)
    return torch.stack(out, dim=-1).transpose(0, 1)


def path_check_exact(p0: torch.Tensor, p1: torch.Tensor, trees: torch.Tensor, tree_idx: torch.Tensor) -> torch.Tensor:
    """(E, N) bool: the path check against the K trees of ``tree_idx`` (nearest to p0, nearest first) is
    provably the same as a check of every tree. Along the path a sample moves at most |b| (the horizontal
    step) from p0, so a tree outside the K cannot be nearest where d_K(p0) - d_1(p0) >= 2 |b|."""
    near = torch.gather(trees, 1, tree_idx[..., [0, -1]].reshape(len(trees), -1, 1).expand(-1, -1, 2))
    d = (p0[..., None, :2] - near.view(*tree_idx.shape[:2], 2, 2)).norm(dim=-1)
    step = (p1 - p0)[..., :2].norm(dim=-1)
    return d[..., 1] - d[..., 0] >= 2.0 * step


def collision_cause(tree_clear: torch.Tensor, uav_clear: torch.Tensor, p0: torch.Tensor, p1: torch.Tensor,
                    s: torch.Tensor, invalid: torch.Tensor, prm: StepParams) -> torch.Tensor:
    """Per-UAV collision cause code (E, N) int: CAUSE_TREE > CAUSE_UAV > CAUSE_GROUND > CAUSE_INVALID.

    Clearances (E, N, S), p0 and p1 (E, N, 3), s (S,), invalid (E, N)."""
    z = p0[..., 2:3] + s * (p1 - p0)[..., 2:3]
    return _cause((tree_clear < prm.uav_radius).any(-1), (uav_clear < prm.uav_radius).any(-1),
                  (z < prm.uav_radius).any(-1), invalid, prm.ground_collision)


def _cause(tree: torch.Tensor, uav: torch.Tensor, ground: torch.Tensor, invalid: torch.Tensor,
           ground_collision: bool) -> torch.Tensor:
    """The cause code from per-UAV hit masks, in priority order."""
    cause = torch.where(invalid, CAUSE_INVALID, CAUSE_NONE)
    if ground_collision:
        cause = torch.where(ground, CAUSE_GROUND, cause)
    cause = torch.where(uav, CAUSE_UAV, cause)
    return torch.where(tree, CAUSE_TREE, cause)


def _any(masks: list[torch.Tensor]) -> torch.Tensor:
    out = masks[0]
    for mask in masks[1:]:
        out = out | mask
    return out


# ---------------------------------------------------------------------------------------------- physics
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


def _physics_t(pos: torch.Tensor, actions: torch.Tensor, targets: torch.Tensor, trees: torch.Tensor,
               tree_idx: torch.Tensor | None, leader: torch.Tensor, leader_target: torch.Tensor,
               offsets: torch.Tensor, prm: StepParams) -> StepOut:
    """:func:`physics_step` on the env-last layout: pos, actions, targets (3, N, E), trees (2, T, E),
    tree_idx (K, N, E), leader, leader_target (3, E), offsets (3, N, 1). Returns the env-last StepOut
    (pos (3, N, E), leader (3, E), terms (4, N, E), per-UAV values (N, E))."""
    vel, invalid = clip_action(actions, prm.max_speed, prm.ball, dim=0)
    new_pos = pos + prm.dt * vel
    new_leader, leader_vel = leader_advance(leader, leader_target, prm.leader_speed, prm.dt, dim=0)
    desired = new_leader.unsqueeze(1) + offsets
    fractions = _fractions(prm.path_samples)
    if tree_idx is None:
        cx, cy = trees[0].unsqueeze(1), trees[1].unsqueeze(1)
    else:
        cx, cy = _gather_trees(trees, tree_idx)
    tree_clear = _tree_clearances(pos, new_pos, cx, cy, fractions, prm.tree_radius, prm.tree_height)
    uav_clear = _uav_clearances(pos, new_pos, fractions, prm.uav_radius)
    dz = new_pos[2] - pos[2]
    ground = _any([pos[2] + s * dz < prm.uav_radius for s in fractions])
    cause = _cause(_any([c < prm.uav_radius for c in tree_clear]), _any([c < prm.uav_radius for c in uav_clear]),
                   ground, invalid, prm.ground_collision)
    bands = (prm.near_band, prm.danger_band, prm.near_penalty, prm.danger_penalty)
    # per sample, then summed: the same sum over samples as obstacle_penalty on (..., S)
    penalised = tree_clear + uav_clear if prm.uav_penalties else tree_clear
    r_obs = sum(obstacle_penalty(c.unsqueeze(-1), *bands) for c in penalised)
    min_clear = tree_clear[0]
    for c in tree_clear[1:] + uav_clear:
        min_clear = torch.minimum(min_clear, c)
    vel_last = vel.permute(1, 2, 0)
    slot_error = (new_pos - desired).norm(dim=0)
    terms = torch.stack((
        prm.obstacle_scale * r_obs,
        path_cost(vel_last, prm.alpha),
        formation_keeping(slot_error, prm.beta, prm.formation_eps),
        velocity_sync(vel_last, leader_vel.T.unsqueeze(0), prm.velocity_bonus, prm.velocity_tolerance),
    ), dim=0)
    reached = (new_pos - targets).square().sum(0) < prm.reach_radius**2
    return StepOut(new_pos, vel, new_leader, desired, terms, cause, reached, min_clear, 1.0 / (1.0 + slot_error))


def physics_step(pos: torch.Tensor, actions: torch.Tensor, targets: torch.Tensor, trees: torch.Tensor,
                 tree_idx: torch.Tensor | None, leader: torch.Tensor, leader_target: torch.Tensor,
                 offsets: torch.Tensor, prm: StepParams) -> StepOut:
    """Advance every UAV by its action (clipped), move the leader, compute clearances, causes and rewards.

    pos, actions, targets (E, N, 3); trees (E, T, 2); tree_idx (E, N, K) (None: check every tree);
    leader, leader_target (E, 3); offsets (N, 3).
    """
    idx = None if tree_idx is None else env_last(tree_idx)
    out = _physics_t(env_last(pos), env_last(actions), env_last(targets), env_last(trees), idx, env_last(leader),
                     env_last(leader_target), env_last(offsets).unsqueeze(-1), prm)
    return StepOut(*(env_first(x) for x in out))


# ---------------------------------------------------------------------------------------------- observation
class ObsOut(NamedTuple):
    obs: torch.Tensor
    """The 33-dim observation per UAV. (E, N, 3 + 6 + 3 K + 6)."""
    tree_idx: torch.Tensor
    """The K nearest trees per UAV, nearest first, for the next step's path check. (E, N, K)."""


def _observe_t(pos: torch.Tensor, vel: torch.Tensor, targets: torch.Tensor, trees: torch.Tensor,
               leader: torch.Tensor, offsets: torch.Tensor, op: ObsParams) -> ObsOut:
    """:func:`observe` on the env-last layout (see :func:`_physics_t`); returns obs (D, N, E) and tree_idx
    (K, N, E) int64."""
    direction = targets - pos
    if op.normalize_dir:
        direction = direction / direction.norm(dim=0, keepdim=True).clamp(min=1e-6)
    form = leader.unsqueeze(1) + offsets - pos
    neighbours = _nearest_neighbours_t(pos, form, op.absent_neighbour, op.neighbour_scale)
    hx = trees[0].unsqueeze(1) - pos[0]
    hy = trees[1].unsqueeze(1) - pos[1]
    d2 = hx * hx + hy * hy
    if torch.compiler.is_compiling():
        keys = _insertion_keys(d2, op.select)
    else:
        keys = nearest_keys(d2, op.select, dim=0)
    tree_idx = (keys & ((1 << _key_shift(trees.shape[1])) - 1)).long()
    # exact offsets of the picked trees (the keys only ordered them)
    cx, cy = _gather_trees(trees, tree_idx[: op.obs_trees])
    near_x, near_y = cx - pos[0], cy - pos[1]
    k, n, e = near_x.shape
    seen = near_x * near_x + near_y * near_y <= op.sense_radius**2
    near_x, near_y = near_x * seen, near_y * seen
    if op.tree_shift != 0.0:
        near_x, near_y = _shift_trees(near_x, near_y, op.tree_shift)
    # (K, 3, N, E) -> (3 K, N, E), per tree slot dx, dy, 0
    tree_obs = torch.stack((near_x, near_y, torch.zeros_like(near_x)), dim=1).reshape(3 * k, n, e)
    return ObsOut(torch.cat((direction, neighbours, tree_obs, vel, form), dim=0), tree_idx)


def _shift_trees(dx: torch.Tensor, dy: torch.Tensor, shift: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Tree vectors (dx, dy) each lengthened by ``shift`` m along itself (shortened for a negative one, to no less
    than zero); absent slots (zeros) stay zeros."""
    dist = torch.sqrt(dx * dx + dy * dy)
    scale = (dist + shift).clamp(min=0.0) / dist.clamp(min=1e-9) * (dist > 0)
    return dx * scale, dy * scale


def observe(pos: torch.Tensor, vel: torch.Tensor, targets: torch.Tensor, trees: torch.Tensor, leader: torch.Tensor,
            offsets: torch.Tensor, obs_trees: int, select: int, sense_radius: float, normalize_dir: bool,
            tree_shift: float = 0.0, absent_neighbour: tuple[float, float, float] | None = None,
            neighbour_scale: float = 1.0) -> ObsOut:
    """Observation ``[dir, nbr1, nbr2, obs_1..obs_K, vel, form]`` (SPEC 3) and the nearest-tree indices.

    pos, vel, targets (E, N, 3); trees (E, T, 2); leader (E, 3); offsets (N, 3). ``tree_shift``,
    ``absent_neighbour`` and ``neighbour_scale``: see :class:`ObsParams`.
    """
    out = _observe_t(env_last(pos), env_last(vel), env_last(targets), env_last(trees), env_last(leader),
                     env_last(offsets).unsqueeze(-1),
                     ObsParams(obs_trees, select, sense_radius, normalize_dir, tree_shift, absent_neighbour,
                               neighbour_scale))
    return ObsOut(env_first(out.obs), env_first(out.tree_idx))


def _nearest_neighbours_t(pos: torch.Tensor, form: torch.Tensor, absent: tuple[float, float, float] | None,
                          scale: float) -> torch.Tensor:
    """Relative positions (other minus self) of the two nearest other UAVs, nearest first, times ``scale``; when
    there are fewer, zeros, or with ``absent`` neighbours at ``form`` + ``absent`` and ``form`` - ``absent`` (form:
    slot minus position, (3, N, E)). pos (3, N, E) -> (6, N, E)."""
    num_uavs, num_envs = pos.shape[1], pos.shape[2]
    k = min(2, num_uavs - 1)
    slots = []
    if k > 0:
        # rel[c, i, j] = p_j - p_i
        rel = pos.unsqueeze(1) - pos.unsqueeze(2)
        eye = torch.eye(num_uavs, device=pos.device).view(num_uavs, num_uavs, 1)
        d2 = rel.square().sum(0) + eye * BIG
        idx = nearest_k(d2, k, dim=1)
        picked = torch.gather(rel, 2, idx.unsqueeze(0).expand(3, -1, -1, -1))
        picked = picked.permute(2, 0, 1, 3).reshape(3 * k, num_uavs, num_envs)
        slots.append(picked if scale == 1.0 else picked * scale)
    if k < 2:
        if absent is None:
            slots.append(torch.zeros(3 * (2 - k), num_uavs, num_envs, device=pos.device))
        else:
            shift = torch.tensor(absent, dtype=pos.dtype, device=pos.device).view(3, 1, 1)
            slots.extend((form + shift, form - shift)[k:])
    return slots[0] if len(slots) == 1 else torch.cat(slots, dim=0)


# ---------------------------------------------------------------------------------------------- whole step
class EpisodeState(NamedTuple):
    """The simulator state that one step reads (the fields of ``sim.SimState`` and ``finished``)."""

    pos: torch.Tensor
    vel: torch.Tensor
    targets: torch.Tensor
    trees: torch.Tensor
    leader: torch.Tensor
    leader_target: torch.Tensor
    step: torch.Tensor
    episode: torch.Tensor
    tree_idx: torch.Tensor
    path_cost: torch.Tensor
    stability_sum: torch.Tensor
    min_clearance: torch.Tensor
    term_sums: torch.Tensor
    finished: torch.Tensor
    """Envs whose episode has ended and not restarted. (E,) bool."""


class Layouts(NamedTuple):
    """Pre-sampled episode layouts for resets, env-last: entry m is episode ``first + m`` of the stream."""

    starts: torch.Tensor
    """(3, N, M) m."""
    targets: torch.Tensor
    """(3, N, M) m."""
    trees: torch.Tensor
    """(2, T, M) m, padded like ``SimState.trees``."""
    leader_start: torch.Tensor
    """(3, M) m."""
    leader_target: torch.Tensor
    """(3, M) m."""


class Outcome(NamedTuple):
    """One step's per-env outcome (``sim.StepResult``). Episode figures are meaningful where ``done``; they
    are taken before the reset. From :func:`sim_step` the fields of more than one axis are env-first views of
    env-last memory (not contiguous): copy a selection (``.contiguous()``) before summing over its last axis."""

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


def end_episodes(st: EpisodeState, out: StepOut, watched: torch.Tensor, dt: float, max_steps: int
                 ) -> tuple[EpisodeState, Outcome]:
    """Episode bookkeeping after a step, env-last (every tensor's last axis is the env axis; ``watched`` is
    (N, 1)): accumulators of the live envs, the episode ends (SPEC 7) and their causes. Returns the state
    after the step (finished envs not yet reset) and the outcome."""
    live = ~st.finished
    step = st.step + live.long()
    path = st.path_cost + live * (out.vel.norm(dim=0).sum(0) * dt)
    stability_sum = st.stability_sum + live * out.stability.mean(0)
    min_clear = torch.where(live, torch.minimum(st.min_clearance, out.min_clearance.amin(0)), st.min_clearance)
    term_sums = st.term_sums + live * out.terms
    ending = torch.where(watched, out.cause, CAUSE_NONE)
    crashed = (ending != CAUSE_NONE).any(0)
    # the episode's cause is the first in the priority order of the causes among the watched UAVs
    nonzero = torch.where(ending == CAUSE_NONE, 99, ending)
    episode_cause = torch.where(crashed, nonzero.amin(0), CAUSE_NONE)
    success = out.reached.all(0) & ~crashed & live
    terminated = (success | crashed) & live
    timeout = (step >= max_steps) & ~terminated & live
    done = terminated | timeout
    new = EpisodeState(
        pos=torch.where(live, out.pos, st.pos), vel=torch.where(live, out.vel, st.vel), targets=st.targets,
        trees=st.trees, leader=torch.where(live, out.leader, st.leader), leader_target=st.leader_target,
        step=step, episode=st.episode, tree_idx=st.tree_idx, path_cost=path, stability_sum=stability_sum,
        min_clearance=min_clear, term_sums=term_sums, finished=st.finished | done)
    outcome = Outcome(
        terms=out.terms, cause=out.cause, done=done, success=success, terminated=terminated, timeout=timeout,
        episode_cause=torch.where(done, episode_cause, CAUSE_NONE), episode=st.episode.clone(), steps=step,
        path_cost=path, stability=stability_sum / step.clamp(min=1), min_clearance=min_clear, term_sums=term_sums,
        reached=out.reached)
    return new, outcome


def reset_from_layouts(st: EpisodeState, done: torch.Tensor, layouts: Layouts, slot0: torch.Tensor,
                       next_episode: torch.Tensor) -> EpisodeState:
    """Start the next episodes in the ``done`` envs of env-last ``st``, in env order: the i-th done env gets
    episode ``next_episode + i``, whose layout is ``layouts[slot0 + i]`` (0-dim int64 tensors, so a compiled
    step does not specialise on them). The same state as ``ForestSim._start`` writes; fixed shapes, no sync."""
    order = torch.cumsum(done.long(), 0) - 1
    slot = (slot0 + order).clamp(0, layouts.starts.shape[-1] - 1)
    zero = torch.zeros((), device=done.device)

    def pick(x: torch.Tensor) -> torch.Tensor:
        return x[..., slot]

    return EpisodeState(
        pos=torch.where(done, pick(layouts.starts), st.pos), vel=torch.where(done, zero, st.vel),
        targets=torch.where(done, pick(layouts.targets), st.targets),
        trees=torch.where(done, pick(layouts.trees), st.trees),
        leader=torch.where(done, pick(layouts.leader_start), st.leader),
        leader_target=torch.where(done, pick(layouts.leader_target), st.leader_target),
        step=torch.where(done, 0, st.step), episode=torch.where(done, next_episode + order, st.episode),
        tree_idx=st.tree_idx, path_cost=torch.where(done, zero, st.path_cost),
        stability_sum=torch.where(done, zero, st.stability_sum),
        min_clearance=torch.where(done, BIG, st.min_clearance), term_sums=torch.where(done, zero, st.term_sums),
        finished=st.finished & ~done)


def sim_step_t(st: EpisodeState, actions: torch.Tensor, offsets: torch.Tensor, watched: torch.Tensor,
               layouts: Layouts | None, slot0: torch.Tensor, next_episode: torch.Tensor, prm: StepParams,
               op: ObsParams, max_steps: int, reset_finished: bool = False, final_obs: bool = False
               ) -> tuple[EpisodeState, torch.Tensor, Outcome, torch.Tensor | None]:
    """:func:`sim_step` on env-last tensors (offsets (3, N, 1), watched (N, 1)); returns env-last tensors, the
    observations (D, N, E) too. This is the function the simulator compiles."""
    out = _physics_t(st.pos, actions, st.targets, st.trees, st.tree_idx, st.leader, st.leader_target, offsets, prm)
    new, outcome = end_episodes(st, out, watched, prm.dt, max_steps)
    final = None
    if layouts is not None:
        if final_obs:  # every env's observation before the resets: the last one of the episodes that ended
            final = _observe_t(new.pos, new.vel, new.targets, new.trees, new.leader, offsets, op).obs
        # the envs whose episode ended in this step, or (``reset_finished``) those that had ended before it
        new = reset_from_layouts(new, st.finished if reset_finished else outcome.done, layouts, slot0, next_episode)
    obs = _observe_t(new.pos, new.vel, new.targets, new.trees, new.leader, offsets, op)
    return new._replace(tree_idx=obs.tree_idx), obs.obs, outcome, final


def sim_step(st: EpisodeState, actions: torch.Tensor, offsets: torch.Tensor, watched: torch.Tensor,
             layouts: Layouts | None, slot0: torch.Tensor, next_episode: torch.Tensor, prm: StepParams,
             op: ObsParams, max_steps: int, step_t=sim_step_t, reset_finished: bool = False,
             final_obs: bool = False) -> tuple[EpisodeState, torch.Tensor, Outcome, torch.Tensor | None]:
    """One whole simulator step: fly ``actions`` (E, N, 3), book the episodes, restart the finished envs from
    ``layouts`` (env-last, see :class:`LayoutQueue`; None: no automatic reset), observe. The envs restarted are
    those whose episode ended in this step, or with ``reset_finished`` those that had ended before it (they stood
    still in this step): their episode's last observation was the previous step's (Gymnasium's next-step reset).
    With ``final_obs`` and automatic resets the fourth output is every env's observation before the resets (E, N, D):
    the last one of an episode that ended in this step; otherwise None.

    Takes and returns the env-first shapes of ``sim.SimState``: the new state (with the new ``tree_idx``),
    the observation (E, N, D) and the step's outcome. The work is ``step_t`` (:func:`sim_step_t`, or its
    compiled version) on env-last tensors, so that compiled code loops over envs innermost (vectorised). The
    state comes back as env-first views of env-last memory, so the next step's packing
    (``env_last(x).contiguous()``) copies nothing; an input in another layout (a fresh state) is copied once.
    The outcome comes back env-first too, as views of env-last memory (its fields of more than one axis, ``terms``,
    ``cause``, ``term_sums`` and ``reached``, are not contiguous: their env-first copies cost 9-15% of the step).
    A consumer that reduces over a float field's last axis takes a contiguous copy of what it selects first (a
    strided reduction may add in another order), so every sum is the one of a contiguous outcome, bit for bit.
    The observations (and ``final_obs``'s) come back the same way, (E, N, D) views of (D, N, E) memory: their
    env-first copy in the graph was 4% of the step, and a consumer that takes one UAV's rows, (E, D) with strides
    (1, N E), hands them to a matmul as a transposed matrix without a copy. Packing and views are eager: inside a
    compiled graph each output view would cost more than the view. ``step_t`` gets every argument by position (as
    :class:`formation.direct.DirectCall` requires).
    """
    packed = EpisodeState(*(_view(x).contiguous() for x in st))
    new, obs, outcome, final = step_t(packed, env_last(actions).contiguous(), env_last(offsets).unsqueeze(-1),
                                      watched.unsqueeze(-1), layouts, slot0, next_episode, prm, op, max_steps,
                                      reset_finished, final_obs)
    return (EpisodeState(*(_view(x) for x in new)), env_last(obs), Outcome(*(_view(x) for x in outcome)),
            None if final is None else env_last(final))


# ---------------------------------------------------------------------------------------------- reset layouts
class LayoutQueue:
    """Layouts of the next episodes of a stream, sampled ahead in batches for :func:`reset_from_layouts`.

    The layout of an episode depends only on (split, seed, episode), not on the batch it is sampled in, so
    sampling ahead gives the same episodes as sampling at each reset, at a fraction of the cost per layout.

    Args:
        offsets: formation offsets (N, 3).
        env: the world settings.
        num_slots: tree slots per env (``SimState.trees`` is padded to it with ``phantom`` trees).
        ahead: episodes sampled beyond what a step can need.
        phantom: where padding trees stand, m.
    """

    CHUNK = 1024
    """Layouts sampled per call of the sampler (larger batches cost more per layout on CPU)."""

    def __init__(self, offsets: torch.Tensor, env: EnvConfig, num_slots: int, ahead: int, phantom: float):
        self.offsets, self.env, self.num_slots, self.ahead, self.phantom = offsets, env, num_slots, ahead, phantom
        self.keys: Callable[[str, int, torch.Tensor], torch.Tensor] = rng.episode_keys
        """Episode keys of (split, seed, episode indices): the stream's own, or a mix (``ForestSim.set_episode_pool``;
        set ``stream`` to None when it changes)."""
        self.stream: tuple[str, int] | None = None
        self.first = 0
        self.layouts: Layouts | None = None

    def window(self, split: str, seed: int, first: int, count: int) -> tuple[Layouts, int]:
        """Layouts holding episodes ``first .. first + count - 1`` of (split, seed), and the slot of ``first``."""
        have = 0 if self.layouts is None else self.layouts.starts.shape[-1]
        if self.stream == (split, seed) and self.first <= first and first + count <= self.first + have:
            return self.layouts, first - self.first
        keep = None
        if self.stream == (split, seed) and self.first <= first < self.first + have:
            keep = Layouts(*(x[..., first - self.first:] for x in self.layouts))
        start = first + (0 if keep is None else keep.starts.shape[-1])
        parts = [] if keep is None else [keep]
        stop = first + count + self.ahead
        for lo in range(start, stop, self.CHUNK):
            parts.append(self._sample(split, seed, lo, min(lo + self.CHUNK, stop)))
        self.layouts = Layouts(*(torch.cat(xs, dim=-1) for xs in zip(*parts, strict=True)))
        self.stream, self.first = (split, seed), first
        return self.layouts, 0

    def _sample(self, split: str, seed: int, lo: int, hi: int) -> Layouts:
        device = self.offsets.device
        keys = self.keys(split, seed, torch.arange(lo, hi, device=device))
        layout = sample_layout(keys, self.offsets, self.env)
        trees = torch.full((hi - lo, self.num_slots, 2), self.phantom, device=device)
        trees[:, : layout.trees.shape[1]] = layout.trees
        parts = (layout.starts, layout.targets, trees, layout.leader_start, layout.leader_target)
        return Layouts(*(env_last(x).contiguous() for x in parts))
