"""The batched simulator agrees with the plain numpy reference, and with hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from formation import reference
from formation.config import ConfigError, EnvConfig, RewardConfig, validate_env
from formation.kernels import CAUSES
from formation.sim import PHANTOM, ForestSim


def place(sim: ForestSim, pos, trees, targets=None, leader=None, leader_target=None, vel=None) -> None:
    """Overwrite the state of every env and recompute the observation."""
    st = sim.state
    st.pos = torch.as_tensor(np.asarray(pos), dtype=torch.float32).clone()
    trees = torch.as_tensor(np.asarray(trees), dtype=torch.float32)
    st.trees = torch.full((trees.shape[0], sim.num_tree_slots, 2), PHANTOM)
    st.trees[:, : trees.shape[1]] = trees
    if targets is not None:
        st.targets = torch.as_tensor(np.asarray(targets), dtype=torch.float32).clone()
    if leader is not None:
        st.leader = torch.as_tensor(np.asarray(leader), dtype=torch.float32).clone()
    if leader_target is not None:
        st.leader_target = torch.as_tensor(np.asarray(leader_target), dtype=torch.float32).clone()
    if vel is not None:
        st.vel = torch.as_tensor(np.asarray(vel), dtype=torch.float32).clone()
    sim.finished[:] = False
    st.step[:] = 0
    sim._refresh_obs()


def random_states(rng: np.random.Generator, num_envs: int, num_uavs: int, num_trees: int):
    """Positions crowded among trees (many inside penalty bands, some colliding) and random actions."""
    trees = rng.uniform([0.5, -2.0], [3.5, 2.0], size=(num_envs, num_trees, 2))
    pos = np.empty((num_envs, num_uavs, 3))
    for e in range(num_envs):
        for i in range(num_uavs):
            if rng.random() < 0.6:  # near a tree surface
                tree = trees[e, rng.integers(num_trees)]
                angle, radius = rng.uniform(0, 2 * math.pi), rng.uniform(0.15, 0.7)
                pos[e, i, :2] = tree + radius * np.array([math.cos(angle), math.sin(angle)])
            else:
                pos[e, i, :2] = rng.uniform([0.5, -2.0], [3.5, 2.0])
            pos[e, i, 2] = rng.uniform(0.05, 3.0)
        if num_uavs > 1 and rng.random() < 0.3:  # a close pair
            pos[e, 1] = pos[e, 0] + rng.normal(0, 0.15, 3)
    actions = rng.uniform(-0.6, 0.6, size=(num_envs, num_uavs, 3))
    targets = pos + rng.uniform(-3, 3, size=pos.shape)
    leader = pos.mean(axis=1) + rng.normal(0, 0.3, size=(num_envs, 3))
    leader_target = leader + rng.uniform(-3, 3, size=(num_envs, 3))
    vel = rng.uniform(-0.4, 0.4, size=pos.shape)
    return pos, actions, trees, targets, leader, leader_target, vel


def _assert_slots_close(got: np.ndarray, want: np.ndarray) -> None:
    """Slots (rows of 3) ordered by distance: equal distances, and equal vectors unless two nearly tie
    (nearest-k selection orders by squared distance quantised to 2**-14 m^2)."""
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), np.linalg.norm(want, axis=-1), atol=1e-4)
    for g, w in zip(got, want, strict=True):
        d2 = np.square(w).sum(-1)
        if np.all(np.diff(d2[d2 > 0]) > 2e-4):
            np.testing.assert_allclose(g, w, atol=2e-5)


def assert_obs_close(got: np.ndarray, want: np.ndarray, slots: int) -> None:
    """Equal observations (SPEC 3), up to the order of nearly equidistant neighbours or trees."""
    n = len(got)
    plain = np.r_[0:3, 9 + 3 * slots: got.shape[-1]]
    np.testing.assert_allclose(got[:, plain], want[:, plain], atol=2e-5)
    _assert_slots_close(got[:, 3:9].reshape(n, 2, 3), want[:, 3:9].reshape(n, 2, 3))
    trees = slice(9, 9 + 3 * slots)
    _assert_slots_close(got[:, trees].reshape(n, slots, 3), want[:, trees].reshape(n, slots, 3))


@pytest.mark.parametrize("action_limit", ["box", "ball"])
def test_batched_step_matches_reference_on_random_states(action_limit):
    rng = np.random.default_rng(7)
    env = EnvConfig(num_uavs=5, num_trees=12, action_limit=action_limit)
    reward = RewardConfig()
    sim = ForestSim(env, reward, num_envs=64, auto_reset=False)
    mismatched_causes = 0
    for _ in range(4):
        pos, actions, trees, targets, leader, leader_target, vel = random_states(rng, 64, 5, 12)
        place(sim, pos, trees, targets, leader, leader_target, vel)
        obs = sim.obs.numpy().copy()
        result = sim.step(torch.as_tensor(actions, dtype=torch.float32))
        new_pos = sim.state.pos.numpy()
        offsets = sim.offsets.numpy()
        for e in range(64):
            ref = reference.step(pos[e], actions[e], targets[e], trees[e], leader[e], leader_target[e], offsets,
                                 env, reward)
            ref_obs = reference.observation(pos[e], vel[e], targets[e], trees[e], leader[e], offsets, env)
            assert_obs_close(obs[e], ref_obs, env.obs_trees)
            np.testing.assert_allclose(new_pos[e], ref.new_pos, atol=1e-5)
            np.testing.assert_allclose(result.terms[e, :, 1:].numpy(), ref.terms[:, 1:], atol=1e-4)
            # a banded penalty can flip where a clearance sits within float error of a threshold
            close = np.abs(ref.tree_clearance[..., None] - [0.22, 0.35]).min() < 1e-5
            if not close:
                np.testing.assert_allclose(result.terms[e, :, 0].numpy(), ref.terms[:, 0], atol=1e-3)
            got = [CAUSES[c] for c in result.cause[e].tolist()]
            mismatched_causes += got != ref.cause
    assert mismatched_causes == 0


def test_banded_tree_penalty_by_hand():
    """A UAV hovering with tree clearance 0.21 / 0.30 / 0.40 m gets -50 / -10 / 0 at each of the 5 samples."""
    env = EnvConfig(num_uavs=1, num_trees=1)
    sim = ForestSim(env, RewardConfig(), num_envs=3, auto_reset=False)
    clearances = [0.21, 0.30, 0.40]
    pos = [[[0.0, env.tree_radius + c, 2.0]] for c in clearances]
    place(sim, pos, [[[0.0, 0.0]]] * 3, targets=[[[5.0, 0.0, 2.0]]] * 3, leader=[[0.0, 0.0, 2.0]] * 3,
          leader_target=[[0.0, 0.0, 2.0]] * 3)
    result = sim.step(torch.zeros(3, 1, 3))
    assert result.terms[:, 0, 0].tolist() == [-250.0, -50.0, 0.0]
    assert result.cause[:, 0].tolist() == [0, 0, 0]


def test_collision_in_the_middle_of_a_step_is_caught():
    """Both ends of the path are clear of the tree, the middle samples are inside it."""
    env = EnvConfig(num_uavs=1, num_trees=1, dt=1.0)
    sim = ForestSim(env, RewardConfig(), num_envs=1, auto_reset=False)
    start = [-0.2, 0.25, 2.0]
    place(sim, [[start]], [[[0.0, 0.0]]], targets=[[[5.0, 0.0, 2.0]]], leader=[[0, 0, 2.0]],
          leader_target=[[0, 0, 2.0]])
    ends = [math.hypot(x, 0.25) - env.tree_radius for x in (-0.2, 0.2)]
    assert min(ends) >= env.uav_radius  # the two ends are clear
    result = sim.step(torch.tensor([[[0.4, 0.0, 0.0]]]))
    assert CAUSES[int(result.cause[0, 0])] == "tree"
    assert bool(result.done[0]) and not bool(result.success[0])


def test_collision_between_samples_of_a_short_step():
    """At dt = 0.1 s: ends 0.3008 m from the axis (clear), the sample at s = 0.4 0.2996 m (inside)."""
    env = EnvConfig(num_uavs=1, num_trees=1)
    sim = ForestSim(env, RewardConfig(), num_envs=1, auto_reset=False)
    h = 0.2995
    place(sim, [[[-0.02, h - 0.02, 2.0]]], [[[0.0, 0.0]]], targets=[[[5.0, 0.0, 2.0]]], leader=[[0, 0, 2.0]],
          leader_target=[[0, 0, 2.0]])
    # path from (-0.02, h - 0.02) to (0.02, h + 0.02): closest to the axis at its middle
    result = sim.step(torch.tensor([[[0.4, 0.4, 0.0]]]))
    assert CAUSES[int(result.cause[0, 0])] == "tree"


def test_uav_on_its_slot_gets_beta_over_eps_and_the_velocity_bonus():
    env, reward = EnvConfig(num_uavs=9), RewardConfig()
    sim = ForestSim(env, reward, num_envs=2, auto_reset=False)
    st = sim.state
    to_go = st.leader_target - st.leader
    leader_vel = to_go / to_go.norm(dim=-1, keepdim=True) * env.leader_speed
    result = sim.step(leader_vel.unsqueeze(1).expand(-1, 9, -1))
    np.testing.assert_allclose(result.terms[..., 2].numpy(), reward.beta / reward.formation_eps, rtol=1e-3)
    assert (result.terms[..., 3] == reward.velocity_bonus).all()


def test_uav_clearance_and_collision_between_uavs():
    env = EnvConfig(num_uavs=2, num_trees=1)
    sim = ForestSim(env, RewardConfig(), num_envs=1, auto_reset=False)
    # 0.25 m apart, closing at 0.8 m/s: 0.17 m apart after the step (clearance 0.07 < 0.1: collision)
    place(sim, [[[1.0, 0.0, 2.0], [1.25, 0.0, 2.0]]], [[[-5.0, -5.0]]], targets=[[[5, 0, 2], [5, 1, 2]]],
          leader=[[1, 0, 2.0]], leader_target=[[1, 0, 2.0]])
    result = sim.step(torch.tensor([[[0.4, 0, 0], [-0.4, 0, 0]]]))
    assert [CAUSES[c] for c in result.cause[0].tolist()] == ["uav", "uav"]


def test_ground_collision_and_its_option():
    for ground, expected in ((True, "ground"), (False, "none")):
        env = EnvConfig(num_uavs=1, num_trees=1, ground_collision=ground)
        sim = ForestSim(env, RewardConfig(), num_envs=1, auto_reset=False)
        place(sim, [[[1.0, 0.0, 0.12]]], [[[-5.0, -5.0]]], targets=[[[5, 0, 2]]], leader=[[1, 0, 2.0]],
              leader_target=[[1, 0, 2.0]])
        result = sim.step(torch.tensor([[[0.0, 0.0, -0.4]]]))
        assert CAUSES[int(result.cause[0, 0])] == expected


def test_non_finite_actions_fly_zero_and_end_the_episode():
    env = EnvConfig(num_uavs=3)
    sim = ForestSim(env, RewardConfig(), num_envs=2, auto_reset=False)
    before = sim.state.pos.clone()
    actions = torch.zeros(2, 3, 3)
    actions[0, 1, 0] = float("nan")
    result = sim.step(actions)
    assert torch.equal(sim.state.pos, before)
    assert CAUSES[int(result.episode_cause[0])] == "invalid_action" and bool(result.done[0])
    assert not bool(result.done[1])


@pytest.mark.parametrize("observed", [0.05, 0.35])
def test_the_observed_tree_radius_moves_each_seen_tree_as_the_reference_does(observed):
    """``env.observed_tree_radius`` lengthens (or shortens) each seen tree's vector by itself less the radius:
    the batched observation, before and after a step, equals the reference's, and differs from SPEC 3's."""
    rng = np.random.default_rng(11)
    env = EnvConfig(num_uavs=4, num_trees=12, observed_tree_radius=observed)
    plain = ForestSim(EnvConfig(num_uavs=4, num_trees=12), RewardConfig(), num_envs=32, auto_reset=False)
    sim = ForestSim(env, RewardConfig(), num_envs=32, auto_reset=False)
    pos, actions, trees, targets, leader, leader_target, vel = random_states(rng, 32, 4, 12)
    for s in (sim, plain):
        place(s, pos, trees, targets, leader, leader_target, vel)
    trees_slots = slice(9, 9 + 3 * env.obs_trees)
    assert not np.allclose(sim.obs[..., trees_slots].numpy(), plain.obs[..., trees_slots].numpy(), atol=1e-3)
    sim.step(torch.as_tensor(actions, dtype=torch.float32))
    for e in range(32):
        ref = reference.observation(sim.state.pos[e].numpy(), sim.state.vel[e].numpy(), targets[e], trees[e],
                                    sim.state.leader[e].numpy(), sim.offsets.numpy(), env)
        assert_obs_close(sim.obs[e].numpy(), ref, env.obs_trees)


def test_the_observed_tree_radius_by_hand():
    """A UAV 0.5 m from the axis of a 0.1 m tree (a 0.4 m gap) sees it 0.6 m away when the observation shows 0.2 m
    trees, 0.45 m away for 0.05 m ones; a tree out of sensing range stays an empty slot."""
    for observed, length in ((None, 0.5), (0.2, 0.6), (0.05, 0.45)):
        env = EnvConfig(num_uavs=1, num_trees=2, tree_radius=0.1, observed_tree_radius=observed)
        sim = ForestSim(env, RewardConfig(), num_envs=1, auto_reset=False)
        place(sim, [[[0.0, 0.0, 2.0]]], [[[0.3, 0.4], [3.0, 0.0]]])
        first, second = sim.obs[0, 0, 9:12], sim.obs[0, 0, 12:15]
        np.testing.assert_allclose(first.numpy(), [0.3 * length / 0.5, 0.4 * length / 0.5, 0.0], atol=1e-6)
        assert second.abs().sum() == 0


def test_an_observed_tree_radius_must_be_positive():
    with pytest.raises(ConfigError, match="env.observed_tree_radius"):
        validate_env(EnvConfig(observed_tree_radius=0.0))


@pytest.mark.parametrize("num_uavs", [1, 2])
def test_absent_neighbours_hold_their_slots_either_side_as_in_the_reference(num_uavs):
    """With ``env.absent_neighbour`` a UAV short of two neighbours sees the missing ones at its slot plus and
    minus the offset (relative to itself), as the reference computes; without it, zeros (SPEC 3)."""
    rng = np.random.default_rng(5)
    env = EnvConfig(num_uavs=num_uavs, num_trees=12, absent_neighbour=(0.1, 0.6, -0.2))
    sim = ForestSim(env, RewardConfig(), num_envs=16, auto_reset=False)
    plain = ForestSim(EnvConfig(num_uavs=num_uavs, num_trees=12), RewardConfig(), num_envs=16, auto_reset=False)
    pos, actions, trees, targets, leader, leader_target, vel = random_states(rng, 16, num_uavs, 12)
    for s in (sim, plain):
        place(s, pos, trees, targets, leader, leader_target, vel)
    missing = slice(3 * num_uavs, 9)
    assert plain.obs[..., missing].abs().sum() == 0
    for e in range(16):
        ref = reference.observation(pos[e], vel[e], targets[e], trees[e], leader[e], sim.offsets.numpy(), env)
        assert_obs_close(sim.obs[e].numpy(), ref, env.obs_trees)
        slot = leader[e] + sim.offsets.numpy()[0] - pos[e][0]
        np.testing.assert_allclose(sim.obs[e, 0, 6:9].numpy(), slot - [0.1, 0.6, -0.2], atol=1e-5)
    sim.step(torch.as_tensor(actions, dtype=torch.float32))
    st = sim.state
    for e in range(16):
        ref = reference.observation(st.pos[e].numpy(), st.vel[e].numpy(), targets[e], trees[e], st.leader[e].numpy(),
                                    sim.offsets.numpy(), env)
        assert_obs_close(sim.obs[e].numpy(), ref, env.obs_trees)


def test_the_observed_spacing_scales_the_neighbours_as_the_reference_does():
    """``env.observed_spacing`` scales the other UAVs' relative positions by itself over ``env.spacing`` (here 0.6
    over 0.4), before and after a step, as the reference does; the rest of the observation is SPEC 3's."""
    rng = np.random.default_rng(9)
    env = EnvConfig(num_uavs=5, num_trees=12, spacing=0.4, observed_spacing=0.6)
    sim = ForestSim(env, RewardConfig(), num_envs=16, auto_reset=False)
    plain = ForestSim(EnvConfig(num_uavs=5, num_trees=12, spacing=0.4), RewardConfig(), num_envs=16, auto_reset=False)
    pos, actions, trees, targets, leader, leader_target, vel = random_states(rng, 16, 5, 12)
    for s in (sim, plain):
        place(s, pos, trees, targets, leader, leader_target, vel)
    torch.testing.assert_close(sim.obs[..., 3:9], plain.obs[..., 3:9] * 1.5)
    torch.testing.assert_close(sim.obs[..., 9:], plain.obs[..., 9:])
    sim.step(torch.as_tensor(actions, dtype=torch.float32))
    st = sim.state
    for e in range(16):
        ref = reference.observation(st.pos[e].numpy(), st.vel[e].numpy(), targets[e], trees[e], st.leader[e].numpy(),
                                    sim.offsets.numpy(), env)
        assert_obs_close(sim.obs[e].numpy(), ref, env.obs_trees)
    with pytest.raises(ConfigError, match="env.observed_spacing"):
        validate_env(EnvConfig(observed_spacing=-0.6))


def test_an_absent_neighbour_is_three_numbers():
    with pytest.raises(ConfigError, match="env.absent_neighbour"):
        validate_env(EnvConfig(absent_neighbour=(0.0, 0.6)))
    with pytest.raises(ConfigError, match="env.absent_neighbour"):
        validate_env(EnvConfig(absent_neighbour=(0.0, float("nan"), 0.0)))
