"""A plain reference of one env's step, written for clarity with numpy and Python loops.

It recomputes from SPEC 2-5 what the batched kernels compute, checking every tree at every path sample
(no nearest-tree shortcut, no squared-distance tricks), so tests can compare the two on random states.
Not used by the simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from formation.config import EnvConfig, RewardConfig

CAUSES = ("none", "tree", "uav", "ground", "invalid_action")


@dataclass
class ReferenceStep:
    """One env's step outcome, N UAVs, S path samples."""

    new_pos: np.ndarray
    """(N, 3) m."""
    velocity: np.ndarray
    """Executed velocity (N, 3) m/s."""
    tree_clearance: np.ndarray
    """(N, S) m."""
    uav_clearance: np.ndarray
    """(N, S) m; inf without another UAV."""
    cause: list[str]
    """Collision cause per UAV."""
    terms: np.ndarray
    """(N, 4): R_obs, R_pc, R_fc, R_vs."""
    reached: np.ndarray
    """(N,) bool."""
    leader: np.ndarray
    """New leader position (3,) m."""


def clip(action: np.ndarray, env: EnvConfig) -> np.ndarray:
    action = np.array(action, dtype=float)
    if not np.all(np.isfinite(action)):
        return np.zeros(3)
    if env.action_limit == "ball":
        norm = np.linalg.norm(action)
        return action if norm <= env.max_speed else action * env.max_speed / norm
    return np.clip(action, -env.max_speed, env.max_speed)


def tree_clearance(point: np.ndarray, trees: np.ndarray, env: EnvConfig) -> float:
    """Horizontal distance from ``point`` to the nearest tree axis minus the tree radius (inf above trees)."""
    if point[2] > env.tree_height or len(trees) == 0:
        return math.inf
    best = math.inf
    for tree in trees:
        best = min(best, math.hypot(point[0] - tree[0], point[1] - tree[1]) - env.tree_radius)
    return best


def band(d: float, reward: RewardConfig) -> float:
    """The paper's f(d)."""
    if d > reward.near_band:
        return 0.0
    if d >= reward.danger_band:
        return reward.near_penalty
    return reward.danger_penalty


def leader_step(leader: np.ndarray, leader_target: np.ndarray, env: EnvConfig) -> tuple[np.ndarray, np.ndarray]:
    to_go = leader_target - leader
    dist = np.linalg.norm(to_go)
    move = min(dist, env.leader_speed * env.dt)
    new = leader if dist == 0 else leader + to_go / dist * move
    return new, (new - leader) / env.dt


def step(pos: np.ndarray, actions: np.ndarray, targets: np.ndarray, trees: np.ndarray, leader: np.ndarray,
         leader_target: np.ndarray, offsets: np.ndarray, env: EnvConfig, reward: RewardConfig) -> ReferenceStep:
    """One step of one env: positions (N, 3), actions (N, 3), trees (T, 2) axes, leader (3,)."""
    n = len(pos)
    velocity = np.array([clip(a, env) for a in actions])
    invalid = [not np.all(np.isfinite(a)) for a in actions]
    new_pos = pos + env.dt * velocity
    new_leader, leader_vel = leader_step(leader, leader_target, env)
    fractions = [(j + 1) / env.path_samples for j in range(env.path_samples)]
    tree_clear = np.zeros((n, len(fractions)))
    uav_clear = np.full((n, len(fractions)), math.inf)
    heights = np.zeros((n, len(fractions)))
    for i in range(n):
        for j, s in enumerate(fractions):
            point = pos[i] + s * (new_pos[i] - pos[i])
            heights[i, j] = point[2]
            tree_clear[i, j] = tree_clearance(point, trees, env)
            for k in range(n):
                if k != i:
                    other = pos[k] + s * (new_pos[k] - pos[k])
                    uav_clear[i, j] = min(uav_clear[i, j], np.linalg.norm(point - other) - env.uav_radius)
    cause = []
    terms = np.zeros((n, 4))
    for i in range(n):
        if np.any(tree_clear[i] < env.uav_radius):
            cause.append("tree")
        elif np.any(uav_clear[i] < env.uav_radius):
            cause.append("uav")
        elif env.ground_collision and np.any(heights[i] < env.uav_radius):
            cause.append("ground")
        elif invalid[i]:
            cause.append("invalid_action")
        else:
            cause.append("none")
        r_obs = sum(band(d, reward) for d in tree_clear[i])
        if reward.uav_penalties:
            r_obs += sum(band(d, reward) for d in uav_clear[i])
        desired = new_leader + offsets[i]
        terms[i, 0] = reward.obstacle_scale * r_obs
        terms[i, 1] = -reward.alpha * np.linalg.norm(velocity[i])
        terms[i, 2] = reward.beta / (np.linalg.norm(new_pos[i] - desired) + reward.formation_eps)
        synced = np.linalg.norm(velocity[i] - leader_vel) < reward.velocity_tolerance
        terms[i, 3] = reward.velocity_bonus if synced else 0.0
    reached = np.linalg.norm(new_pos - targets, axis=1) < env.reach_radius
    return ReferenceStep(new_pos, velocity, tree_clear, uav_clear, cause, terms, reached, new_leader)


def observation(pos: np.ndarray, vel: np.ndarray, targets: np.ndarray, trees: np.ndarray, leader: np.ndarray,
                offsets: np.ndarray, env: EnvConfig) -> np.ndarray:
    """The 33-dim observation of every UAV of one env, (N, 33)."""
    n = len(pos)
    rows = []
    for i in range(n):
        direction = targets[i] - pos[i]
        if env.normalize_dir:
            direction = direction / max(np.linalg.norm(direction), 1e-6)
        others = sorted((np.linalg.norm(pos[k] - pos[i]), k) for k in range(n) if k != i)
        neighbours = np.zeros(6)
        for slot, (_, k) in enumerate(others[:2]):
            neighbours[3 * slot: 3 * slot + 3] = pos[k] - pos[i]
            if env.observed_spacing is not None:  # as in a formation of that spacing
                neighbours[3 * slot: 3 * slot + 3] *= env.observed_spacing / env.spacing
        if env.absent_neighbour is not None:  # missing ones hold their slots either side of this UAV's
            slot_of_self = leader + offsets[i]
            for slot in range(len(others[:2]), 2):
                sign = 1.0 if slot == 0 else -1.0
                neighbours[3 * slot: 3 * slot + 3] = slot_of_self + sign * np.asarray(env.absent_neighbour) - pos[i]
        near = sorted((math.hypot(t[0] - pos[i][0], t[1] - pos[i][1]), idx) for idx, t in enumerate(trees))
        tree_obs = np.zeros(3 * env.obs_trees)
        slot = 0
        for dist, idx in near:
            if dist > env.sense_radius or slot == env.obs_trees:
                break
            tree_obs[3 * slot: 3 * slot + 2] = trees[idx] - pos[i][:2]
            if env.observed_tree_radius is not None and dist > 0:  # the gap to the surface as round that radius
                shown = max(dist + env.observed_tree_radius - env.tree_radius, 0.0)
                tree_obs[3 * slot: 3 * slot + 2] *= shown / dist
            slot += 1
        form = leader + offsets[i] - pos[i]
        rows.append(np.concatenate([direction, neighbours, tree_obs, vel[i], form]))
    return np.array(rows)
