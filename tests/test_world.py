"""Layouts, patterns, episodes, the heuristic and the Gymnasium view."""

from __future__ import annotations

import itertools

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import formation  # noqa: F401 - registers the Gymnasium id
from formation import rng
from formation.config import PATTERNS, EnvConfig, RewardConfig
from formation.controllers import Hover, Pilots
from formation.forest import sample_layout
from formation.heuristic import heuristic_scale, heuristic_velocity
from formation.patterns import centre_uav, formation_offsets
from formation.sim import ForestSim


@pytest.mark.parametrize(("pattern", "num_uavs"), list(itertools.product(PATTERNS, [1, 2, 3, 4, 9, 16, 25])))
def test_patterns_are_centred_and_spaced(pattern, num_uavs):
    offsets = formation_offsets(pattern, num_uavs, 0.6)
    assert offsets.shape == (num_uavs, 3)
    np.testing.assert_allclose(offsets.mean(0), 0.0, atol=1e-12)
    if num_uavs > 1:
        d = np.linalg.norm(offsets[:, None] - offsets[None], axis=-1) + np.eye(num_uavs) * 99
        assert d.min() >= 2 * 0.1 + 0.2 - 1e-9


def test_default_grid_is_a_wall_facing_the_flight_with_the_centre_uav_in_the_middle():
    offsets = formation_offsets("grid3x3_yz", 9, 0.6)
    assert np.all(offsets[:, 0] == 0)
    assert sorted(set(np.round(offsets[:, 1], 6))) == [-0.6, 0.0, 0.6]
    assert sorted(set(np.round(offsets[:, 2], 6))) == [-0.6, 0.0, 0.6]
    assert centre_uav(offsets) == 4 and np.allclose(offsets[4], 0)


def _layout(env: EnvConfig, episodes, split="eval", seed=3):
    offsets = torch.as_tensor(formation_offsets(env.pattern, env.num_uavs, env.spacing), dtype=torch.float32)
    keys = rng.episode_keys(split, seed, torch.as_tensor(episodes))
    return sample_layout(keys, offsets, env), offsets


def test_layouts_follow_the_rejection_rules_and_target_ranges():
    env = EnvConfig()
    layout, offsets = _layout(env, range(200))
    trees = layout.trees
    assert trees.shape == (200, 40, 2)
    assert (trees[..., 0] >= 0.5).all() and (trees[..., 0] <= 6.5).all()
    assert (trees[..., 1] >= -4).all() and (trees[..., 1] <= 4).all()
    anchors = torch.cat((layout.starts, layout.targets), 1)[..., :2]
    gap = torch.cdist(trees, anchors).min()
    assert gap >= env.tree_radius + env.uav_radius + env.tree_clearance_margin - 1e-6
    centre = layout.leader_target - layout.leader_start
    assert (centre[:, 0] >= 5).all() and (centre[:, 0] <= 6).all()
    assert (centre[:, 1].abs() <= 2).all()
    assert (layout.targets[..., 2].amin(-1) >= env.min_target_z - 1e-6).all()
    torch.testing.assert_close(layout.targets, layout.leader_target[:, None] + offsets)


def test_min_tree_gap_is_respected():
    env = EnvConfig(min_tree_gap=0.6)
    layout, _ = _layout(env, range(50))
    d = torch.cdist(layout.trees, layout.trees) + torch.eye(40) * 99
    assert d.min() >= 0.6 - 1e-6


def test_an_episode_depends_on_split_seed_and_index_only():
    env = EnvConfig()
    a, _ = _layout(env, [0, 1, 2, 3, 4])
    b, _ = _layout(env, [3, 4])
    torch.testing.assert_close(a.trees[3:], b.trees)
    other_seed, _ = _layout(env, [3, 4], seed=4)
    train, _ = _layout(env, [3, 4], split="train")
    assert not torch.allclose(other_seed.trees, b.trees) and not torch.allclose(train.trees, b.trees)


def _episodes_flown(sim: ForestSim, steps: int) -> dict[int, torch.Tensor]:
    """Trees of every episode the sim starts in ``steps`` steps of hovering, by episode index."""
    flown = {}
    for i in range(steps + 1):
        if i:
            sim.step(torch.zeros(sim.num_envs, sim.num_uavs, 3))
        for env_id in (sim.state.step == 0).nonzero().squeeze(-1).tolist():
            flown[int(sim.state.episode[env_id])] = sim.state.trees[env_id, : sim.env_cfg.num_trees].clone()
    return flown


def test_an_episode_pool_replaces_a_fraction_of_the_stream_the_same_way_at_every_reset():
    env = EnvConfig(num_uavs=3, max_steps=3)
    pool_episodes = [5, 17, 40]
    pool = rng.episode_keys("train", 99, torch.tensor(pool_episodes))
    pool_trees = _layout(env, pool_episodes, split="train", seed=99)[0].trees

    def flown(fraction: float | None) -> dict[int, torch.Tensor]:
        sim = ForestSim(env, RewardConfig(), num_envs=4, split="train", seed=3, auto_reset=True,
                        episode_pool=None if fraction is None else (pool, fraction))
        return _episodes_flown(sim, 30)  # all four time out every 3 steps: episodes 0 .. 43

    own, none, half, every = flown(None), flown(0.0), flown(0.5), flown(1.0)
    assert sorted(own) == sorted(half) == list(range(44))
    assert all(torch.equal(own[k], none[k]) for k in own)
    from_pool = [k for k in half if any(torch.equal(half[k], t) for t in pool_trees)]
    assert 10 < len(from_pool) < 34  # about half
    assert all(torch.equal(half[k], own[k]) for k in half if k not in from_pool)
    assert all(any(torch.equal(every[k], t) for t in pool_trees) for k in every)
    assert {k for k in every if torch.equal(every[k], half[k])} >= set(from_pool)  # the same draw picks the same
    # an explicit reset of an episode index (the start path) flies what an automatic reset (sampled ahead) flew
    sim = ForestSim(env, RewardConfig(), num_envs=2, split="train", seed=3, auto_reset=False)
    sim.set_episode_pool(pool, 0.5)
    sim.reset(episodes=torch.tensor(from_pool[-2:]))
    for env_id, k in enumerate(from_pool[-2:]):
        assert torch.equal(sim.state.trees[env_id, : env.num_trees], half[k])
    with pytest.raises(ValueError, match="at least one episode"):
        sim.set_episode_pool(pool[:0], 0.5)


def test_time_out_success_and_reset_in_place():
    env = EnvConfig(num_uavs=3, max_steps=4)
    sim = ForestSim(env, RewardConfig(), num_envs=3, auto_reset=True)
    sim.state.pos[1] = sim.state.targets[1] + 0.01  # env 1 will succeed on its first step
    sim._refresh_obs()
    first = sim.state.episode.clone()
    result = sim.step(torch.zeros(3, 3, 3))
    assert result.success.tolist() == [False, True, False] and result.done.tolist() == [False, True, False]
    assert int(sim.state.step[1]) == 0 and int(sim.state.episode[1]) == 3  # reset with the next episode
    assert torch.equal(sim.state.episode[[0, 2]], first[[0, 2]])
    for _ in range(3):
        result = sim.step(torch.zeros(3, 3, 3))
    assert result.timeout.tolist() == [True, False, True] and not result.terminated.any()
    assert result.steps.tolist()[0] == 4


def test_finished_envs_stay_put_without_auto_reset():
    env = EnvConfig(num_uavs=2, max_steps=2)
    sim = ForestSim(env, RewardConfig(), num_envs=2, auto_reset=False)
    pilots = Pilots(2, Hover())
    for _ in range(2):
        result = sim.step(pilots.actions(sim) + 0.3)
    assert result.done.all()
    frozen = sim.state.pos.clone()
    sim.step(torch.full((2, 2, 3), 0.3))
    assert torch.equal(sim.state.pos, frozen)


def test_watched_uavs_decide_whether_a_collision_ends_the_episode():
    env = EnvConfig(num_uavs=2)
    watched = torch.tensor([True, False])
    sim = ForestSim(env, RewardConfig(), num_envs=1, auto_reset=False, watched=watched)
    sim.state.pos[0, 1, 2] = 0.12  # UAV 1 dives into the ground: not watched, the episode goes on
    sim._refresh_obs()
    result = sim.step(torch.tensor([[[0.0, 0, 0], [0.0, 0, -0.4]]]))
    assert int(result.cause[0, 1]) != 0 and not bool(result.done[0])


def test_external_actions_and_controllers_share_a_step():
    env = EnvConfig(num_uavs=3)
    sim = ForestSim(env, RewardConfig(), num_envs=2)
    pilots = Pilots(3, Hover()).assign(1, None)
    assert pilots.external == [1] and pilots.names() == ["hover", "external", "hover"]
    actions = pilots.actions(sim, torch.full((2, 1, 3), 0.2))
    assert torch.equal(actions[:, 1], torch.full((2, 3), 0.2)) and not actions[:, [0, 2]].any()
    with pytest.raises(ValueError, match="externally"):
        pilots.actions(sim)
    with pytest.raises(ValueError, match="does not exist"):
        pilots.assign(5, Hover())


def test_heuristic_velocity_by_hand():
    pos = torch.zeros(1, 2, 3)
    targets = torch.tensor([[[3.0, 0, 0], [0, 4.0, 0]]])
    v = heuristic_velocity(pos, targets, lam=0.05)
    torch.testing.assert_close(v, torch.tensor([[[0.03, 0, 0], [0, 0.04, 0]]]))
    assert heuristic_velocity(targets, targets, 0.05).abs().max() == 0  # arrived: no division by zero


def test_heuristic_schedules():
    from formation.config import HeuristicConfig

    assert heuristic_scale(HeuristicConfig(), 0.7) == 1.0
    assert heuristic_scale(HeuristicConfig(schedule="linear_decay"), 0.25) == 0.75
    assert heuristic_scale(HeuristicConfig(schedule="off"), 0.0) == 0.0


def test_gymnasium_id_passes_the_env_checker_and_is_deterministic():
    env = gymnasium.make("formation/Forest-v0", env={"num_trees": 40}, heuristic={"lam": 0.05})
    check_env(env.unwrapped, skip_render_check=True)
    obs_a, _ = env.reset(seed=11)
    traj_a = [env.step(np.array([0.4, 0.0, 0.0], np.float32))[:3] for _ in range(5)]
    obs_b, _ = env.reset(seed=11)
    traj_b = [env.step(np.array([0.4, 0.0, 0.0], np.float32))[:3] for _ in range(5)]
    np.testing.assert_array_equal(obs_a, obs_b)
    for (oa, ra, ta), (ob, rb, tb) in zip(traj_a, traj_b, strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert ra == rb and ta == tb
    assert env.observation_space.shape == (33,)


def test_every_tensor_lives_on_the_configured_device():
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        sim = ForestSim(EnvConfig(num_uavs=3), RewardConfig(), num_envs=2, device=device)
        result = sim.step(torch.zeros(2, 3, 3, device=device))
        tensors = list(sim.state_dict().values()) + [sim.obs, sim.offsets, result.terms, result.done]
        assert all(t.device.type == torch.device(device).type for t in tensors)


def test_the_state_stays_env_last_between_steps_and_pilots_get_the_env_first_floats():
    """After a step the state's fields are views of env-last memory (no copies per step); the APF and the
    heuristic computed on them equal, bit for bit, the same controllers on contiguous env-first copies."""
    from types import SimpleNamespace

    from formation.apf import APF
    from formation.config import APFConfig

    env = EnvConfig()
    sim = ForestSim(env, RewardConfig(), 64, seed=3)
    views, copies = (APF(APFConfig(), env, 64, env.num_uavs, sim.device) for _ in range(2))
    for _ in range(40):
        st = sim.state
        flat = SimpleNamespace(**{k: v.contiguous() for k, v in vars(st).items()})
        twin = SimpleNamespace(state=flat, num_envs=64, num_uavs=env.num_uavs,
                               desired=lambda f=flat: f.leader.unsqueeze(1) + sim.offsets)
        a = views.act(sim)
        assert torch.equal(a, copies.act(twin))
        assert torch.equal(heuristic_velocity(st.pos, st.targets, 0.3), heuristic_velocity(flat.pos, flat.targets, 0.3))
        sim.step(a)
    ptr = sim.state.pos.untyped_storage().data_ptr()
    assert not sim.state.pos.is_contiguous() and sim.state.pos.permute(2, 1, 0).is_contiguous()
    sim.step(views.act(sim))
    assert sim.state.pos.permute(2, 1, 0).is_contiguous() and sim.state.pos.untyped_storage().data_ptr() != ptr


def test_the_forests_of_the_reported_evaluation_seed_never_change():
    """The committed results pair every arm on the forests of eval seed 2: a faster sampler must draw the
    same ones, to the last bit (figures recorded from the sampler that produced results/)."""
    env = EnvConfig()
    offsets = torch.as_tensor(formation_offsets(env.pattern, env.num_uavs, env.spacing), dtype=torch.float32)
    layout = sample_layout(rng.episode_keys("eval", 2, torch.arange(256)), offsets, env)
    trees = layout.trees.double()
    assert float(trees.sum()) == 35557.437519311905
    assert float((trees * torch.arange(1, 41, dtype=torch.float64).view(1, 40, 1)).sum()) == 733981.3607840538
    assert layout.trees[7, :3].tolist() == [[1.015857458114624, 0.2649540901184082],
                                            [3.7054872512817383, -3.1021037101745605],
                                            [3.50071382522583, 3.840181350708008]]
    assert layout.targets[7, 4].tolist() == [5.881610870361328, -1.9361627101898193, 1.100000023841858]
