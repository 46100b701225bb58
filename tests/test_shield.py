"""The safety filter (eval.shield): its bounds, its projection, and flights it keeps off trees, UAVs and the ground."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from formation.chain import make_frozen_pilots
from formation.config import Config, EnvConfig
from formation.evaluate import run_episodes
from formation.shield import Shield

ENV = EnvConfig()
DT, LIMIT = ENV.dt, ENV.max_speed


def one_uav(pos, trees):
    """Tensors of one env, one UAV (every tree selected)."""
    trees = torch.tensor([trees], dtype=torch.float32)
    idx = torch.arange(trees.shape[1]).view(1, 1, -1)
    return torch.tensor([[pos]], dtype=torch.float32), trees, idx


def gaps(pos, trees):
    """Every UAV's smallest tree gap, surface to surface, m (E, N)."""
    d = (pos[..., None, :2] - trees[:, None]).norm(dim=-1)
    return d.min(-1).values - ENV.tree_radius - ENV.uav_radius


def test_a_request_far_from_everything_passes_unchanged():
    pos, trees, idx = one_uav([0.0, 0.0, 2.5], [[3.0, 0.0], [0.0, 3.0]])
    request = torch.tensor([[[0.3, -0.2, 0.1]]])
    out = Shield(ENV, margin=0.03, gamma=0.5, sweeps=10)(pos, trees, idx, request)
    assert torch.equal(out, request)
    # beyond the limits it is clipped as the simulator would clip it (the box)
    out = Shield(ENV, 0.03, 0.5, 10)(pos, trees, idx, torch.tensor([[[0.9, -0.2, -0.7]]]))
    assert torch.allclose(out, torch.tensor([[[LIMIT, -0.2, -LIMIT]]]))


def test_by_hand_flying_straight_at_a_tree():
    # 0.2 m of gap to the tree ahead; the bound lets it close half of what is beyond the 0.05 m margin per step
    pos, trees, idx = one_uav([0.0, 0.0, 2.5], [[0.5, 0.0]])
    shield = Shield(ENV, margin=0.05, gamma=0.5, sweeps=10)
    out = shield(pos, trees, idx, torch.tensor([[[0.4, 0.0, 0.0]]]))
    assert out[0, 0, 0].item() == pytest.approx(0.5 * (0.2 - 0.05) / DT, rel=1e-5) or out[0, 0, 0] == LIMIT
    # the tangential part passes: it slides along the tree
    out = shield(pos, trees, idx, torch.tensor([[[0.4, 0.3, 0.0]]]))
    assert out[0, 0, 1].item() == pytest.approx(0.3, abs=1e-6)
    assert out[0, 0, 0].item() <= 0.5 * (0.2 - 0.05) / DT + 1e-6


def test_pushing_into_a_tree_for_many_steps_never_closes_the_margin():
    pos, trees, idx = one_uav([0.0, 0.02, 2.5], [[0.5, 0.0], [0.3, 0.45]])
    shield = Shield(ENV, margin=0.02, gamma=1.0, sweeps=3)
    request = torch.tensor([[[0.4, 0.0, -0.4]]])
    history = []
    for _ in range(100):
        pos = pos + DT * shield(pos, trees, idx, request)
        history.append(gaps(pos, trees).item())
    assert min(history) >= 0.02 - 1e-6
    assert history[-1] == pytest.approx(0.02, abs=2e-3)  # it got there, and stopped


def test_two_uavs_flying_at_each_other_never_collide():
    pos = torch.tensor([[[0.0, 0.0, 2.5], [0.6, 0.0, 2.5]]])
    trees, idx = torch.tensor([[[5.0, 5.0]]]), torch.zeros(1, 2, 1, dtype=torch.long)
    shield = Shield(ENV, margin=0.01, gamma=1.0, sweeps=10)
    request = torch.tensor([[[0.4, 0.0, 0.0], [-0.4, 0.0, 0.0]]])
    for _ in range(50):
        pos = pos + DT * shield(pos, trees, idx, request)
        assert (pos[0, 1] - pos[0, 0]).norm().item() >= 2 * ENV.uav_radius + 0.01 - 1e-5


def test_descending_stops_above_the_ground():
    pos, trees, idx = one_uav([0.0, 0.0, 0.5], [[3.0, 3.0]])
    shield = Shield(ENV, margin=0.05, gamma=0.5, sweeps=10)
    for _ in range(60):
        pos = pos + DT * shield(pos, trees, idx, torch.tensor([[[0.0, 0.0, -0.4]]]))
    assert ENV.uav_radius + 0.05 - 1e-6 <= pos[0, 0, 2].item() < ENV.uav_radius + 0.06


def random_crowded(seed: int, envs: int = 40, uavs: int = 3, num_trees: int = 6):
    """States with gaps all above a 0.02 m margin (so every bound can be met) and many bounds near activity."""
    gen = torch.Generator().manual_seed(seed)
    trees = torch.rand(envs, num_trees, 2, generator=gen) * 2.0 - 1.0
    pos = torch.rand(envs, uavs, 3, generator=gen) * torch.tensor([2.0, 2.0, 0.4]) + torch.tensor([-1.0, -1.0, 0.2])
    d_tree = gaps(pos, trees)
    d_uav = (pos.unsqueeze(1) - pos.unsqueeze(2)).norm(dim=-1) + torch.eye(uavs) * 9 - 2 * ENV.uav_radius
    keep = (d_tree > 0.02).all(-1) & (d_uav.amin(-1) > 0.02).all(-1) & (pos[..., 2] > ENV.uav_radius + 0.02).all(-1)
    pos, trees = pos[keep], trees[keep]
    idx = torch.arange(num_trees).expand(len(pos), uavs, -1).contiguous()
    request = (torch.rand(len(pos), uavs, 3, generator=gen) * 2 - 1) * 0.6
    return pos, trees, idx, request


def test_every_bound_and_limit_is_met_and_the_result_is_the_projection():
    shield = Shield(ENV, margin=0.02, gamma=0.2, sweeps=300)
    pos, trees, idx, request = random_crowded(0, envs=60)
    assert len(pos) >= 10
    a, b = shield.bounds(pos, trees, idx)
    out = shield.project(request, a, b)
    assert ((a * out.unsqueeze(2)).sum(-1) <= b + 1e-5).all()
    assert (out.abs() <= LIMIT + 1e-6).all()
    active = 0
    for e in range(len(pos)):
        for n in range(pos.shape[1]):
            A, B, r = a[e, n].double().numpy(), b[e, n].double().numpy(), request[e, n].double().numpy()
            cons = [{"type": "ineq", "fun": lambda v, A=A, B=B: B - A @ v}]
            qp = minimize(lambda v, r=r: 0.5 * np.sum((v - r) ** 2), np.zeros(3), jac=lambda v, r=r: v - r,
                          bounds=[(-LIMIT, LIMIT)] * 3, constraints=cons, method="SLSQP",
                          options={"ftol": 1e-12, "maxiter": 500})
            assert qp.success
            assert np.allclose(out[e, n].double().numpy(), qp.x, atol=2e-3), (e, n, out[e, n], qp.x)
            active += int(not np.allclose(qp.x, np.clip(r, -LIMIT, LIMIT), atol=1e-6))
    assert active >= 10  # the check saw bounds at work, not just the limits


def test_few_sweeps_still_meet_every_bound():
    shield = Shield(ENV, margin=0.02, gamma=1.0, sweeps=1)
    pos, trees, idx, request = random_crowded(1)
    a, b = shield.bounds(pos, trees, idx)
    out = shield.project(request, a, b)
    assert ((a * out.unsqueeze(2)).sum(-1) <= b + 1e-5).all()


def test_the_shielded_apf_flies_a_dense_forest_without_a_collision():
    cfg = Config()
    cfg.env.num_trees, cfg.env.num_uavs = 70, 4
    cfg.eval.episodes = cfg.eval.batch_size = 24
    cfg.eval.progress, cfg.eval.split = False, "train"
    cfg.apf.k_tree = 0.0  # an APF that does not steer round the trees: left alone it hits them
    plain = run_episodes(cfg, make_frozen_pilots(cfg, {}))
    assert sum(r["collision"] == "tree" for r in plain) >= 3
    for mode in ("filter", "filter_apf"):
        cfg.eval.shield = mode
        shielded = run_episodes(cfg, make_frozen_pilots(cfg, {}))
        assert all(r["collision"] == "none" for r in shielded), mode
        assert min(r["min_clearance"] for r in shielded) >= ENV.uav_radius + cfg.eval.shield_margin - 1e-4


class Constant:
    """Flies every UAV at one velocity, counting its calls."""

    def __init__(self, velocity, name="constant"):
        self.velocity, self.name, self.calls, self.resets = torch.tensor(velocity), name, 0, 0

    def act(self, sim):
        self.calls += 1
        return self.velocity.expand(sim.num_envs, sim.num_uavs, 3).clone()

    def reset(self, env_ids):
        self.resets += 1


def test_a_blocked_uav_flies_the_fallback_for_its_steps_then_its_own_again():
    pos, trees, idx = one_uav([0.0, 0.0, 2.5], [[0.31, 0.0]])  # 0.01 m from the tree, flying at it
    sideways = torch.tensor([[[0.0, 0.4, 0.0]]])
    shield = Shield(ENV, margin=0.003, gamma=1.0, sweeps=10, fallback=Constant([0.0, 0.4, 0.0]), fallback_steps=3)
    request = torch.tensor([[[0.4, 0.0, 0.0]]])
    flown = [shield(pos, trees, idx, request, sideways) for _ in range(6)]
    assert flown[0][0, 0, 0].item() < 0.1 and flown[0][0, 0, 1].item() == 0.0  # cut, not yet handed over
    assert all(torch.allclose(f, sideways) for f in flown[1:4])  # the fallback's three steps
    assert flown[4][0, 0, 0].item() < 0.1  # its own request again: blocked again
    assert torch.allclose(flown[5], sideways) and int(shield.handed) == 4 and shield.name == "shield_constant"
    with pytest.raises(ValueError, match="fallback"):
        shield(pos, trees, idx, request)


def test_the_fallback_is_asked_once_per_step_and_reset_with_the_episode():
    from formation.controllers import Pilots
    from formation.sim import ForestSim

    cfg = Config()
    cfg.env.num_uavs = 3
    sim = ForestSim(cfg.env, cfg.reward, 4, auto_reset=False)
    sim.reset(episodes=torch.arange(4))
    apf = Constant([0.0, 0.1, 0.0], name="apf")
    for assigned in (True, False):
        apf.calls = 0
        own = Constant([0.4, 0.0, 0.0])
        pilots = Pilots(3, own, shield=Shield(cfg.env, 0.003, 1.0, 10, fallback=apf, fallback_steps=5))
        if assigned:
            pilots.assign(0, apf)
        for _ in range(3):
            sim.step(pilots.actions(sim))
        assert apf.calls == 3, assigned
        assert pilots.names()[1] == "constant+shield_apf"
        resets = apf.resets
        pilots.reset(torch.tensor([1]))
        assert apf.resets == resets + 1 and pilots.shield.timer is not None
