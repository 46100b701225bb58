"""Property tests (hypothesis): the batched clearance, collision and observation code agrees with the plain
numpy reference (``formation/reference.py``) on random states, including the hard cases.

Each hypothesis example draws the shape of a batch (UAVs, trees, action limit) and one of the scenarios below,
builds ``ENVS`` env states from it with a seeded numpy generator, steps them with one batched call of the
production step (``ForestSim.step``, through the nearest-tree candidates of its observation) and checks every
env against the reference. ``EXAMPLES`` x ``ENVS`` = 10,240 env states (about 50,000 UAV states, 1 to 9 UAVs
each), in a fixed, derandomised order so that CI is reproducible.

Scenarios: ``random`` (crowded near tree surfaces, close pairs), ``surface`` (UAV centres exactly on a tree
surface, or UAV surfaces exactly touching one), ``stacked`` (several UAVs at one point), ``dense`` (forests at
the density limit: a jittered lattice of touching trees, 2 * tree_radius axis to axis), ``pile`` (more trees than
fit, overlapping, in a 1 m box), ``invalid`` (NaN and inf actions among valid ones), ``high`` (UAVs near and above
the tree tops).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from formation import reference
from formation.config import EnvConfig, RewardConfig
from formation.kernels import BIG, CAUSES, sample_fractions, tree_path_clearance, uav_path_clearance
from formation.sim import PHANTOM, ForestSim

EXAMPLES = 80
ENVS = 128
SCENARIOS = ("random", "surface", "stacked", "dense", "pile", "invalid", "high")
TOL = 2e-5
"""Float32 against float64: clearances of a few metres agree to about 1e-6 m; 2e-5 leaves room."""

PROPS = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
_SIMS: dict[tuple, ForestSim] = {}
STATES_CHECKED = [0]


def _sim(env: EnvConfig) -> ForestSim:
    key = (env.num_uavs, env.num_trees, env.action_limit)
    if key not in _SIMS:
        _SIMS[key] = ForestSim(env, RewardConfig(), num_envs=ENVS, auto_reset=False)
    return _SIMS[key]


def _lattice(rng: np.random.Generator, count: int, radius: float) -> np.ndarray:
    """``count`` tree axes on a triangular lattice of touching trees (axes exactly 2 * radius apart: the
    densest forest of non-overlapping trees), shifted by a random offset."""
    pitch = 2 * radius
    cols = max(1, math.ceil(math.sqrt(count)))
    axes = [(c * pitch + (r % 2) * pitch / 2, r * pitch * math.sqrt(3) / 2) for r in range(cols + 1)
            for c in range(cols)]
    return np.array(axes[:count]) + rng.uniform([0.5, -1.5], [1.0, -1.0])


def _state(rng: np.random.Generator, scenario: str, n: int, t: int, env: EnvConfig):
    """Positions, actions, trees, targets, leader, leader target and velocities of ENVS envs."""
    e = ENVS
    if scenario == "dense":
        trees = np.stack([_lattice(rng, t, env.tree_radius) for _ in range(e)])
    elif scenario == "pile":
        trees = rng.uniform([1.0, -0.5], [2.0, 0.5], size=(e, t, 2))
    else:
        trees = rng.uniform([0.5, -2.0], [3.5, 2.0], size=(e, t, 2))
    pos = np.empty((e, n, 3))
    lo, hi = (trees.reshape(-1, 2).min(0), trees.reshape(-1, 2).max(0)) if t else (np.array([0.5, -2]), [3.5, 2])
    pos[..., :2] = rng.uniform(lo, hi, size=(e, n, 2))
    pos[..., 2] = rng.uniform(0.05, 3.0, size=(e, n))
    if t and scenario in ("random", "surface", "dense", "invalid", "high"):
        near = rng.random((e, n)) < (0.95 if scenario == "surface" else 0.6)
        pick = rng.integers(t, size=(e, n))
        angle = rng.uniform(0, 2 * math.pi, size=(e, n))
        if scenario == "surface":  # centre on the tree surface (clearance 0), or UAV surface touching it
            radius = env.tree_radius + np.where(rng.random((e, n)) < 0.5, 0.0, env.uav_radius)
        else:
            radius = rng.uniform(0.15, 0.7, size=(e, n))
        axis = np.take_along_axis(trees, pick[..., None], axis=1)
        ring = axis + radius[..., None] * np.stack([np.cos(angle), np.sin(angle)], -1)
        pos[..., :2] = np.where(near[..., None], ring, pos[..., :2])
    if n > 1 and scenario in ("random", "stacked", "dense"):
        if scenario == "stacked":  # groups of UAVs at one point: every UAV onto UAV 0, 1 or 2
            group = rng.integers(min(3, n), size=(e, n))
            pos = np.take_along_axis(pos, np.broadcast_to(group[..., None], (e, n, 3)), axis=1).copy()
        else:
            close = rng.random(e) < 0.3
            pos[close, 1] = pos[close, 0] + rng.normal(0, 0.15, size=(int(close.sum()), 3))
    if scenario == "high":
        pos[..., 2] = env.tree_height + rng.uniform(-0.05, 0.05, size=(e, n))
    actions = rng.uniform(-0.6, 0.6, size=(e, n, 3))
    if scenario == "stacked":
        actions[rng.random((e, n)) < 0.5] = 0.0  # some stacked UAVs stay stacked
    if scenario == "invalid":
        bad = rng.random((e, n)) < 0.2
        actions[bad, rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf], size=int(bad.sum()))
    # float32 is what the simulator holds: give the reference the same numbers
    pos, actions, trees = (x.astype(np.float32).astype(float) for x in (pos, actions, trees))
    targets = pos + rng.uniform(-3, 3, size=pos.shape)
    leader = pos.mean(axis=1) + rng.normal(0, 0.3, size=(e, 3))
    leader_target = leader + rng.uniform(-3, 3, size=(e, 3))
    vel = rng.uniform(-0.4, 0.4, size=pos.shape)
    return [x.astype(np.float32).astype(float) for x in (pos, actions, trees, targets, leader, leader_target, vel)]


def _place(sim: ForestSim, pos, trees, targets, leader, leader_target, vel) -> None:
    s = sim.state
    f32 = torch.float32
    s.pos, s.targets, s.vel = (torch.as_tensor(x, dtype=f32).clone() for x in (pos, targets, vel))
    s.leader, s.leader_target = torch.as_tensor(leader, dtype=f32), torch.as_tensor(leader_target, dtype=f32)
    s.trees = torch.full((len(pos), sim.num_tree_slots, 2), PHANTOM)
    s.trees[:, : trees.shape[1]] = torch.as_tensor(trees, dtype=f32)
    sim.finished[:] = False
    s.step[:] = 0
    s.min_clearance[:] = BIG
    sim._refresh_obs()


QUANTUM = 2.0**-14
"""The batched nearest-k selection orders by squared distance quantised to this step, m^2."""


def _slots_close(got: np.ndarray, want: np.ndarray, where: str) -> None:
    """Rows of 3 per UAV, nearest first. The i-th squared lengths agree to one quantum (the batched selection
    orders by quantised squared distance); the vectors agree wherever the slot's squared length is more than
    two quanta from every other slot's (else two near-equidistant trees or UAVs, e.g. stacked ones, may swap)."""
    d2g, d2w = np.square(got).sum(-1), np.square(want).sum(-1)
    np.testing.assert_allclose(d2g, d2w, atol=QUANTUM + 1e-5, err_msg=where)
    for g, w, d2 in zip(got, want, d2w, strict=True):
        gap = np.abs(d2[:, None] - d2[None, :]) + np.eye(len(d2)) * 1e9
        alone = gap.min(1) > 2 * QUANTUM
        if len(d2) and d2[-1] > 0:  # every slot filled: the last may tie with the first one left out
            alone[-1] = False
        np.testing.assert_allclose(g[alone], w[alone], atol=TOL, err_msg=where)


def _finite(x: np.ndarray) -> np.ndarray:
    """The batched code's stand-ins for "no tree" (BIG, or padding trees at PHANTOM m) as the reference's inf."""
    return np.where(x >= PHANTOM / 2, np.inf, x)


@PROPS
@given(num_uavs=st.integers(1, 9), num_trees=st.integers(0, 48), scenario=st.sampled_from(SCENARIOS),
       ball=st.booleans(), seed=st.integers(0, 2**32 - 1))
def test_batched_geometry_matches_the_reference(num_uavs, num_trees, scenario, ball, seed):
    if scenario in ("dense", "pile", "surface"):
        num_trees = max(num_trees, 12)
    env = EnvConfig(num_uavs=num_uavs, num_trees=num_trees, action_limit="ball" if ball else "box")
    reward = RewardConfig()
    rng = np.random.default_rng(seed)
    pos, actions, trees, targets, leader, leader_target, vel = _state(rng, scenario, num_uavs, num_trees, env)
    sim = _sim(env)
    _place(sim, pos, trees, targets, leader, leader_target, vel)
    obs = sim.obs.numpy().copy()
    p0 = sim.state.pos.clone()
    tree_idx = sim.state.tree_idx.clone()
    result = sim.step(torch.as_tensor(actions, dtype=torch.float32))
    p1 = sim.state.pos
    s = sample_fractions(env.path_samples, p0.device)
    tree_clear = _finite(tree_path_clearance(p0, p1, sim.state.trees, tree_idx, s, env.tree_radius,
                                             env.tree_height).numpy())
    uav_clear = _finite(uav_path_clearance(p0, p1, s, env.uav_radius).numpy())
    causes = result.cause.numpy()
    offsets = sim.offsets.numpy().astype(float)
    slots = env.obs_trees
    for e in range(ENVS):
        ref = reference.step(pos[e], actions[e], targets[e], trees[e], leader[e], leader_target[e], offsets, env,
                             reward)
        ref_obs = reference.observation(pos[e], vel[e], targets[e], trees[e], leader[e], offsets, env)
        where = f"env {e} of scenario {scenario} (seed {seed})"
        # observation: dir, vel, form exact; neighbours and trees up to the order of near ties
        plain = np.r_[0:3, 9 + 3 * slots: obs.shape[-1]]
        np.testing.assert_allclose(obs[e][:, plain], ref_obs[:, plain], atol=TOL, err_msg=where)
        _slots_close(obs[e][:, 3:9].reshape(num_uavs, 2, 3), ref_obs[:, 3:9].reshape(num_uavs, 2, 3), where)
        _slots_close(obs[e][:, 9: 9 + 3 * slots].reshape(num_uavs, slots, 3),
                     ref_obs[:, 9: 9 + 3 * slots].reshape(num_uavs, slots, 3), where)
        np.testing.assert_allclose(p1[e].numpy(), ref.new_pos, atol=TOL, err_msg=where)
        # clearances at every path sample (inf: above the trees, or no other UAV), except at samples within
        # float error of the tree tops, where either side of "above" is right
        heights = pos[e][:, None, 2] + s.numpy() * (ref.new_pos - pos[e])[:, None, 2]
        top = np.abs(heights - env.tree_height) < 1e-5
        np.testing.assert_allclose(np.where(top, 0, tree_clear[e]), np.where(top, 0, ref.tree_clearance), atol=TOL,
                                   err_msg=where)
        np.testing.assert_allclose(uav_clear[e], ref.uav_clearance, atol=TOL, err_msg=where)
        # collision causes, except where a clearance or height sits within float error of the threshold
        margin = np.min(np.abs(np.concatenate([tree_clear[e], uav_clear[e], heights], 1) - env.uav_radius), 1)
        boundary = (np.isfinite(margin) & (margin < 1e-5)) | top.any(1)
        got = [CAUSES[c] for c in causes[e]]
        for i in range(num_uavs):
            if not boundary[i]:
                assert got[i] == ref.cause[i], f"{where}, UAV {i}: {got[i]} != {ref.cause[i]}"
        STATES_CHECKED[0] += 1


def test_enough_states_were_checked():
    """Runs after the property test (file order): at least 10,000 env states went through it."""
    assert EXAMPLES * ENVS >= 10_000
    if STATES_CHECKED[0]:
        assert STATES_CHECKED[0] >= 10_000


def test_eager_tree_clearance_over_all_candidates_equals_the_loop_the_compiler_traces():
    """Run eagerly, the tree clearances take every candidate in one op; traced for the compiler, one candidate at a
    time (``torch.compiler.is_compiling``). Both must give the same floats, NaN where the other has NaN."""
    from unittest import mock

    from formation import kernels

    g = torch.Generator().manual_seed(0)
    for case in range(60):
        e, n, k = (int(torch.randint(1, hi, (1,), generator=g)) for hi in (200, 10, 41))
        p0 = torch.randn(3, n, e, generator=g) * 3
        p1 = p0 + torch.randn(3, n, e, generator=g) * 0.2
        if case % 5 == 0:
            p0[0, 0, 0] = float("nan")
        shared = case % 2 == 0  # every tree for every UAV (N = 1, broadcast) or candidates per UAV
        cx, cy = (torch.randn(k, 1 if shared else n, e, generator=g) * 3 for _ in range(2))
        fractions = [0.0, 0.25, 0.5, 0.75, 1.0][: 1 + case % 5]
        eager = kernels._tree_clearances(p0, p1, cx, cy, fractions, 0.2, 5.0)
        with mock.patch("torch.compiler.is_compiling", return_value=True):
            traced = kernels._tree_clearances(p0, p1, cx, cy, fractions, 0.2, 5.0)
        assert len(eager) == len(traced) == len(fractions)
        for a, b in zip(eager, traced, strict=True):
            assert torch.equal(a.isnan(), b.isnan())
            assert torch.equal(a.nan_to_num(-7.0), b.nan_to_num(-7.0)), f"case {case}"
