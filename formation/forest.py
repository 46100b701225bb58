"""Episode layouts: forest, starts, targets and the virtual leader's line (SPEC 1), sampled in batch."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from formation import rng
from formation.config import EnvConfig

_TARGET_DRAWS = 0
_TREE_DRAWS = 16
MAX_ROUNDS = 400


class ForestError(RuntimeError):
    """The rejection rules could not place every tree."""


@dataclass
class Layout:
    """What one reset samples, for E envs."""

    trees: torch.Tensor
    """Tree axis positions (x, y), m. Shape: (E, num_trees, 2)."""
    starts: torch.Tensor
    """UAV start positions, m. Shape: (E, num_uavs, 3)."""
    targets: torch.Tensor
    """UAV target positions, m. Shape: (E, num_uavs, 3)."""
    leader_start: torch.Tensor
    """Virtual leader start (the start centre), m. Shape: (E, 3)."""
    leader_target: torch.Tensor
    """Virtual leader target (the centre target), m. Shape: (E, 3)."""


def sample_targets(keys: torch.Tensor, offsets: torch.Tensor, env: EnvConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre start and centre target per env, shape (E, 3) each; the target raised so no UAV target is low."""
    start = torch.tensor(env.start_center, dtype=torch.float32, device=keys.device).expand(len(keys), 3)
    u = rng.uniform(keys, 3, _TARGET_DRAWS)
    lows = torch.tensor([env.target_dx[0], env.target_dy[0], env.target_dz[0]], device=keys.device)
    highs = torch.tensor([env.target_dx[1], env.target_dy[1], env.target_dz[1]], device=keys.device)
    target = start + lows + (highs - lows) * u
    lowest = target[:, 2] + offsets[:, 2].min()
    target[:, 2] += (env.min_target_z - lowest).clamp(min=0.0)
    return start.clone(), target


def _exclusion_ok(candidates: torch.Tensor, anchors: torch.Tensor, min_dist: float) -> torch.Tensor:
    """(E, T) mask: candidate tree axes at least ``min_dist`` (horizontal) from every anchor (E, A, 3)."""
    dx = candidates[..., 0].unsqueeze(2) - anchors[:, None, :, 0]
    dy = candidates[..., 1].unsqueeze(2) - anchors[:, None, :, 1]
    return (dx * dx + dy * dy >= min_dist**2).all(-1)  # the sum of two squares: the same floats as a .sum(-1)


def sample_trees(keys: torch.Tensor, anchors: torch.Tensor, env: EnvConfig) -> torch.Tensor:
    """Tree axes (E, num_trees, 2) by rejection: away from every anchor (starts and targets) and each other.

    Each unplaced slot draws a fresh candidate per round from its own episode key, so the forest of an
    episode does not depend on the other episodes in the batch.
    """
    num_envs, num_trees = len(keys), env.num_trees
    trees = torch.zeros(num_envs, num_trees, 2, device=keys.device)
    placed = torch.zeros(num_envs, num_trees, dtype=torch.bool, device=keys.device)
    if num_trees == 0:
        return trees
    exclusion = env.tree_radius + env.uav_radius + env.tree_clearance_margin
    lower = torch.triu(torch.ones(num_trees, num_trees, dtype=torch.bool, device=keys.device), 1).T
    active = torch.arange(num_envs, device=keys.device)  # envs with a tree still to place: only they draw again
    for round_index in range(MAX_ROUNDS):
        own_keys, own_placed, own_trees = keys[active], placed[active], trees[active]
        u = rng.uniform(own_keys, 2 * num_trees, _TREE_DRAWS + round_index * 2 * num_trees).view(-1, num_trees, 2)
        candidates = torch.stack(
            (env.forest_x[0] + (env.forest_x[1] - env.forest_x[0]) * u[..., 0],
             env.forest_y[0] + (env.forest_y[1] - env.forest_y[0]) * u[..., 1]), dim=-1)
        candidates = torch.where(own_placed.unsqueeze(-1), own_trees, candidates)
        ok = own_placed | _exclusion_ok(candidates, anchors[active], exclusion)
        if env.min_tree_gap > 0:
            close = torch.cdist(candidates, candidates) < env.min_tree_gap
            # a pending candidate yields to every placed tree and to every lower-index pending candidate
            blocking = (own_placed.unsqueeze(1) | (ok & ~own_placed).unsqueeze(1) & lower) & close
            blocking &= ~torch.eye(num_trees, dtype=torch.bool, device=keys.device)
            ok = own_placed | (ok & ~blocking.any(-1))
        trees[active] = torch.where(ok.unsqueeze(-1), candidates, own_trees)
        placed[active] = ok
        active = active[~ok.all(-1)]
        if len(active) == 0:
            return trees
    missing = int((~placed).sum())
    raise ForestError(f"could not place {missing} of {num_envs * num_trees} trees in {MAX_ROUNDS} rounds: "
                      "the forest box is too small for env.num_trees under the rejection rules")


def sample_layout(keys: torch.Tensor, offsets: torch.Tensor, env: EnvConfig) -> Layout:
    """Sample one episode layout per key. ``offsets``: formation offsets, shape (num_uavs, 3)."""
    start, target = sample_targets(keys, offsets, env)
    starts = start.unsqueeze(1) + offsets
    targets = target.unsqueeze(1) + offsets
    # UAVs stacked in z share one horizontal anchor (the tree check is horizontal): each is checked once
    xy = offsets[:, :2]
    first = (xy.unsqueeze(1) == xy.unsqueeze(0)).all(-1).int().argmax(1)  # the first UAV with the same (x, y)
    columns = torch.nonzero(first == torch.arange(len(xy), device=xy.device)).squeeze(-1)
    trees = sample_trees(keys, torch.cat((starts[:, columns], targets[:, columns]), dim=1), env)
    return Layout(trees=trees, starts=starts, targets=targets, leader_start=start, leader_target=target)
