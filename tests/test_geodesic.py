"""The geodesic planner (apf.goal=geodesic): its distance fields, and how it flies against the straight-line APF."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from formation.apf import APF
from formation.config import APFConfig, EnvConfig, RewardConfig
from formation.geodesic import GeodesicFields, distance_fields
from formation.sim import ForestSim
from runners import common

RADIUS = 0.3  # tree_radius + uav_radius


def wall_with_a_gap(gap_y: float = 1.5) -> np.ndarray:
    """Trees every 0.4 m along x = 2 from y = -3 to 3, but for a gap of 1 m around ``gap_y``."""
    ys = np.arange(-3.0, 3.01, 0.4)
    ys = ys[np.abs(ys - gap_y) > 0.55]
    return np.stack([np.full_like(ys, 2.0), ys], -1)


def test_the_field_goes_round_a_wall_through_its_gap():
    trees = wall_with_a_gap()
    origin, cell = np.array([-1.0, -4.0]), 0.05
    shape = (121, 161)  # x from -1 to 5, y from -4 to 4
    field = distance_fields(trees, np.array([[4.0, 0.0]]), RADIUS, origin, shape, cell, band=0.3, cost=3.0)[0]

    def at(x: float, y: float) -> float:
        return float(field[round((y - origin[1]) / cell), round((x - origin[0]) / cell)])

    via_gap = 2 * np.hypot(2.0, 1.5)  # (0, 0) -> (2, 1.5) -> (4, 0): 5 m
    assert at(4.0, 0.0) == pytest.approx(0.0, abs=1e-6)
    assert via_gap - 0.05 < at(0.0, 0.0) < via_gap * 1.15  # 8-connected steps and the cost near trees add a little
    assert at(0.0, 0.0) > at(2.0, 1.5) > at(4.0, 0.0)
    assert at(0.0, 0.0) < at(0.0, -1.5)  # the far side of the wall from its gap is further, though as near straight


def test_descending_the_field_reaches_the_target_without_touching_a_tree():
    env = EnvConfig(num_uavs=1, pattern="line")
    trees = wall_with_a_gap(gap_y=-1.0)
    fields = GeodesicFields(env, 1, 1, torch.device("cpu"), cell=0.05, band=0.3, cost=3.0)
    target = np.array([[4.0, 0.0, 2.0]])
    fields.fields[0] = torch.from_numpy(distance_fields(trees, target, RADIUS, fields.origin, fields.shape, 0.05,
                                                        0.3, 3.0))
    pos = torch.tensor([[[0.0, 0.0, 2.0]]])
    closest = np.inf
    for _ in range(400):
        _, direction = fields.descent(pos)
        pos[..., :2] += 0.04 * direction
        closest = min(closest, np.hypot(*(trees - pos[0, 0, :2].numpy()).T).min())
        if np.hypot(*(pos[0, 0, :2].numpy() - target[0, :2])) < 0.1:
            break
    assert np.hypot(*(pos[0, 0, :2].numpy() - target[0, :2])) < 0.1
    assert closest > RADIUS  # through the gap at y = -1, never inside a tree's collision distance


def fly(apf_cfg: APFConfig, episodes: int = 24) -> torch.Tensor:
    """Success of every UAV flown by the APF of ``apf_cfg`` over training episodes 0 .. episodes - 1 (seed 0)."""
    env = EnvConfig()
    sim = ForestSim(env, RewardConfig(), episodes, device="cpu", split="train", seed=0, auto_reset=False)
    apf = APF(apf_cfg, env, episodes, env.num_uavs, torch.device("cpu"))
    success = torch.zeros(episodes, dtype=torch.bool)
    with torch.inference_mode():
        while not bool(sim.finished.all()):
            result = sim.step(apf.act(sim))
            success |= result.done & result.success
    return success


def test_the_planner_flies_where_the_straight_line_apf_without_escape_stops():
    common.register_configs()
    geodesic = common.check_config(common.compose("evaluate", ["apf=geodesic"])).apf
    assert geodesic.goal == "geodesic"
    planner, straight = fly(geodesic), fly(APFConfig(escape=False))
    assert int(planner.sum()) >= 22  # of 24
    assert int(planner.sum()) > int(straight.sum())


def test_the_imitation_teacher_is_the_expert_group():
    from formation.imitation import apf_sequences

    common.register_configs()
    overrides = ["experiment=ours_imitation", "chain.mode=simultaneous_shared", "env.num_uavs=3", "ppo.num_envs=4"]
    plain = common.check_config(common.compose("run", overrides))
    planned = common.check_config(common.compose("run", [*overrides, "apf@expert=geodesic"]))
    assert plain.expert is None and plain.teacher is plain.apf
    moved = common.check_config(common.compose("run", [*overrides, "apf.k_slot=0.5"]))
    assert moved.teacher.k_slot == 0.5  # without apf@expert the teacher is the APF, overrides and all
    assert planned.teacher.goal == "geodesic" and planned.apf.goal == "target"
    obs_a, act_a, _ = apf_sequences(plain, 4, 30, seed=1)
    obs_b, act_b, _ = apf_sequences(planned, 4, 30, seed=1)
    assert torch.equal(obs_a[0], obs_b[0])  # the same first states, labelled by two different teachers
    assert not torch.allclose(act_a[0], act_b[0], atol=1e-3)
    teacher = APF(planned.teacher, planned.env, 4, 3, torch.device("cpu"))
    sim = ForestSim(planned.env, planned.reward, 4, device="cpu", split="train", seed=1, auto_reset=True)
    assert torch.allclose(teacher.act(sim).reshape(-1, 3), act_b[0], atol=1e-6)


def test_policies_that_observe_the_route_fly_on_it_and_record_its_grid(tmp_path):
    from formation.chain import make_frozen_pilots, policy_extras
    from formation.config import TrainConfig
    from formation.geodesic import Route, route_grid
    from formation.imitation import apf_sequences
    from formation.policies import PolicyError, load_policy, policy_forward, policy_from_actor, save_policy
    from tests.test_training import make_actor

    torch.manual_seed(0)
    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.ppo.observe_route = 3, True
    extras = policy_extras(cfg)
    assert extras["observe_route"] == {"cell": 0.1, "band": 0.3, "cost": 3.0}
    policy = policy_from_actor(make_actor(36, True), "relu") | extras
    sim = ForestSim(cfg.env, RewardConfig(), 5, seed=1)
    pilots = make_frozen_pilots(cfg, dict.fromkeys(range(3), policy))(sim)
    reference = Route(cfg.env, 5, 3, sim.device, route_grid(cfg.teacher))
    for _ in range(3):
        actions = pilots.actions(sim)
        way = reference.features(sim)
        assert (way.norm(dim=-1) <= 1.0 + 1e-5).all() and way.abs().sum() > 0
        seen = torch.cat([sim.obs, way], dim=-1)
        for u in range(3):
            torch.testing.assert_close(actions[:, u], policy_forward(policy, seen[:, u]))
        sim.step(actions)
    other = policy | {"observe_route": {"cell": 0.05, "band": 0.3, "cost": 3.0}}
    with pytest.raises(PolicyError, match="a route of another grid"):
        make_frozen_pilots(cfg, {0: policy, 1: other})
    path = tmp_path / "p.pt"
    save_policy(policy, path)
    assert load_policy(path, 33)["observe_route"]["cell"] == 0.1  # the task's 33 and the route's 3
    plain = policy_from_actor(make_actor(33, True), "relu")
    save_policy(plain | {"observe_route": extras["observe_route"]}, path)
    with pytest.raises(PolicyError, match=r"the task gives 33 \+ 3 \(its route\)"):
        load_policy(path, 33)
    obs = apf_sequences(cfg, num_envs=4, steps=20, seed=5)[0]
    assert obs.shape == (20, 12, 36)
    cfg.ppo.observe_route = False
    torch.testing.assert_close(obs[..., :33], apf_sequences(cfg, num_envs=4, steps=20, seed=5)[0])
    cfg.expert = common.check_config(common.compose("evaluate", ["apf=geodesic"])).apf  # a planner teacher shares
    cfg.ppo.observe_route = True                                                            # its fields with the route
    shared = apf_sequences(cfg, num_envs=4, steps=20, seed=5)[0]
    sim = ForestSim(cfg.env, cfg.reward, 4, device="cpu", split="train", seed=5, auto_reset=True)
    torch.testing.assert_close(shared[0, :, 33:], Route(cfg.env, 4, 3, "cpu", route_grid(cfg.teacher)).features(sim)
                               .reshape(-1, 3))


def sensed_planner(map: str, seed: int) -> tuple[EnvConfig, ForestSim, APF]:
    """The planner of ``apf={map}`` over three training episodes of this seed, its config checked."""
    common.register_configs()
    cfg = common.check_config(common.compose("evaluate", [f"apf={map}"])).apf
    assert cfg.geodesic_map == map
    env = EnvConfig()
    sim = ForestSim(env, RewardConfig(), 3, device="cpu", split="train", seed=seed, auto_reset=False)
    apf = APF(cfg, env, 3, env.num_uavs, torch.device("cpu"))
    assert apf.fields.grid["map"] == map
    return env, sim, apf


def test_a_sensed_map_holds_the_trees_the_formation_has_seen_and_grows_as_it_flies():
    env, sim, apf = sensed_planner("sensed", seed=2)
    fields = apf.fields
    radius = env.tree_radius + env.uav_radius
    seen_before = None
    for step in range(40):
        actions = apf.act(sim)
        trees, pos = sim.state.trees[:, : env.num_trees], sim.state.pos
        gap = (trees[:, None] - pos[..., None, :2]).norm(dim=-1)  # (E, N, T)
        near_now = (gap <= env.sense_radius).any(1)
        known = fields.known[:, : env.num_trees]
        assert (known | ~near_now).all()  # every tree in range now is on the map
        if seen_before is not None:
            assert (known | ~seen_before).all()  # and none leaves it
        seen_before = known.clone()
        if step in (0, 39):
            for e in range(3):
                own = distance_fields(trees[e][known[e]].numpy(), sim.state.targets[e].numpy(), radius,
                                      fields.origin, fields.shape, fields.cell, fields.band, fields.cost)
                torch.testing.assert_close(fields.fields[e], torch.from_numpy(own))
        sim.step(actions)
    assert 0 < int(seen_before.sum()) < 3 * env.num_trees  # some trees sensed, not the whole forest
    forest = GeodesicFields(env, env.num_uavs, 3, "cpu", fields.cell, fields.band, fields.cost)
    forest.update(sim)
    assert not torch.allclose(forest.fields, fields.fields)
    sim.reset(torch.arange(3))
    apf.reset(torch.arange(3))
    fields.update(sim)  # a new episode starts from what its starts sense alone
    gap = (sim.state.trees[:, None, : env.num_trees] - sim.state.pos[..., None, :2]).norm(dim=-1)
    assert torch.equal(fields.known[:, : env.num_trees], (gap <= env.sense_radius).any(1))


def test_each_uav_s_own_map_holds_what_it_has_sensed_itself_and_together_they_make_the_shared_map():
    env, sim, apf = sensed_planner("own", seed=4)
    fields = apf.fields
    shared = GeodesicFields(env, env.num_uavs, 3, "cpu", fields.cell, fields.band, fields.cost, map="sensed")
    radius = env.tree_radius + env.uav_radius
    seen = torch.zeros(3, env.num_uavs, env.num_trees, dtype=torch.bool)
    for step in range(40):
        actions = apf.act(sim)
        shared.update(sim)
        trees, pos = sim.state.trees[:, : env.num_trees], sim.state.pos
        seen |= (trees[:, None] - pos[..., None, :2]).norm(dim=-1) <= env.sense_radius  # (E, N, T), by hand
        known = fields.known[..., : env.num_trees]
        assert torch.equal(known, seen)  # each UAV's own sensing so far, nothing more
        assert torch.equal(known.any(1), shared.known[:, : env.num_trees])  # together: the formation's map
        if step in (0, 39):
            for e in range(3):
                for n in (0, 4, 8):
                    own = distance_fields(trees[e][known[e, n]].numpy(), sim.state.targets[e, n : n + 1].numpy(),
                                          radius, fields.origin, fields.shape, fields.cell, fields.band, fields.cost)
                    torch.testing.assert_close(fields.fields[e, n], torch.from_numpy(own[0]))
        sim.step(actions)
    assert (seen.sum(-1) < seen.any(1, keepdim=True).sum(-1)).any()  # some UAV knows less than the formation
    assert env.num_uavs * 3 < fields.recomputed  # UAVs replanned alone as their maps grew
    sim.reset(torch.arange(3))
    apf.reset(torch.arange(3))
    fields.update(sim)  # a new episode starts from each start's own sensing
    gap = (sim.state.trees[:, None, : env.num_trees] - sim.state.pos[..., None, :2]).norm(dim=-1)
    assert torch.equal(fields.known[..., : env.num_trees], gap <= env.sense_radius)


def test_a_route_over_the_sensed_map_is_recorded_and_rebuilt_with_its_map():
    from formation.chain import make_frozen_pilots, policy_extras
    from formation.policies import PolicyError, policy_from_actor
    from tests.test_training import make_actor

    common.register_configs()
    overrides = ["experiment=ours_imitation", "chain.mode=simultaneous_shared", "env.num_uavs=3",
                 "ppo.observe_route=true"]
    sensed = common.check_config(common.compose("run", [*overrides, "apf@expert=sensed"]))
    forest = common.check_config(common.compose("run", [*overrides, "apf@expert=geodesic"]))
    extras = policy_extras(sensed)
    assert extras["observe_route"] == {"cell": 0.1, "band": 0.3, "cost": 3.0, "map": "sensed"}
    assert policy_extras(forest)["observe_route"] == {"cell": 0.1, "band": 0.3, "cost": 3.0}  # as files before it
    policy = policy_from_actor(make_actor(36, True), "relu") | extras
    sim = ForestSim(sensed.env, RewardConfig(), 2, seed=1)
    pilots = make_frozen_pilots(sensed, dict.fromkeys(range(3), policy))(sim)
    pilots.actions(sim)
    assert pilots.route.fields.map == "sensed" and pilots.route.fields.known is not None
    other = policy | policy_extras(forest)
    with pytest.raises(PolicyError, match="a route of another grid"):
        make_frozen_pilots(sensed, {0: policy, 1: other})
