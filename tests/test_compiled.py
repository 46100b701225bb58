"""The compiled production step (torch.compile of kernels.sim_step_t) matches the eager one."""

from __future__ import annotations

from typing import NamedTuple

import pytest
import torch

from formation.config import EnvConfig, RewardConfig
from formation.sim import ForestSim


@pytest.mark.parametrize("resets", ["same_step", "next_step", "same_step_final_obs"])
def test_compiled_step_matches_eager(resets):
    """Also with the vector env's resets: a finished env standing still for a step (``auto_reset="next_step"``),
    and every env observed before the resets too (``final_obs``)."""
    env, reward = EnvConfig(), RewardConfig()
    options = {"auto_reset": "next_step" if resets == "next_step" else True, "final_obs": resets.endswith("final_obs")}
    eager = ForestSim(env, reward, num_envs=8, seed=5, compile="off", **options)
    fast = ForestSim(env, reward, num_envs=8, seed=5, compile="on", **options)
    torch.testing.assert_close(fast.obs, eager.obs)
    gen = torch.Generator().manual_seed(0)
    dones = 0
    for _ in range(20):
        # some requests beyond the 0.4 m/s bound, so clipping is exercised; some UAVs crash and envs reset
        actions = (torch.rand(8, env.num_uavs, 3, generator=gen) - 0.5) * 1.2
        a, b = eager.step(actions), fast.step(actions)
        for name in ("done", "success", "terminated", "timeout", "cause", "episode_cause", "episode", "steps",
                     "reached"):
            assert torch.equal(getattr(a, name), getattr(b, name)), name
        for name in ("terms", "path_cost", "stability", "min_clearance", "term_sums"):
            torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=1e-5, atol=1e-4, msg=name)
        torch.testing.assert_close(fast.state.pos, eager.state.pos, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(fast.obs, eager.obs, rtol=1e-5, atol=1e-5)
        if options["final_obs"]:
            torch.testing.assert_close(fast.final_obs, eager.final_obs, rtol=1e-5, atol=1e-5)
        assert torch.equal(fast.state.tree_idx, eager.state.tree_idx)
        assert torch.equal(fast.finished, eager.finished)
        dones += int(a.done.sum())
    assert dones > 0, "no episode ended: the reset path was not compared"


class _Pair(NamedTuple):
    a: torch.Tensor
    b: torch.Tensor


def _toy(pair: _Pair, x: torch.Tensor, scale: float, keep: bool):
    """Outputs of every kind DirectCall rebuilds: a NamedTuple holding a new tensor and an input passed through,
    a tensor twice, and None or not by a constant."""
    a = pair.a * scale + x.sum()
    y = (x + pair.b).relu()
    return _Pair(a, pair.b), y, y, (y * 2 if keep else None)


def test_direct_call_matches_eager_and_keeps_one_graph_per_constants_and_shapes(monkeypatch):
    from formation.direct import DirectCall

    call = DirectCall(_toy)
    gen = torch.Generator().manual_seed(0)
    pair, x = _Pair(torch.randn(5, generator=gen), torch.randn(5, generator=gen)), torch.randn(5, generator=gen)
    for scale, keep, n in ((2.0, True, 5), (2.0, True, 5), (3.0, True, 5), (3.0, False, 5), (3.0, False, 7)):
        if n != len(x):
            pair, x = _Pair(torch.randn(n, generator=gen), torch.randn(n, generator=gen)), torch.randn(n, generator=gen)
        x = x + 1.0  # new values each call: the graph must not have kept the first call's
        out, y, again, z = call(pair, x, scale, keep)
        want = _toy(pair, x, scale, keep)
        torch.testing.assert_close(out.a, want[0].a)
        torch.testing.assert_close(y, want[1])
        assert isinstance(out, _Pair) and out.b is pair.b and again is y
        assert (z is None) == (not keep)
        if keep:
            torch.testing.assert_close(z, want[3])
    assert len(call.graphs) == 4  # (2.0, True), (3.0, True), (3.0, False) at 5, and at 7
    # another DirectCall of the same function (a new simulator) reuses those graphs: no trace, no compile
    import formation.direct as direct

    def fail(*args):
        raise AssertionError("a graph was built again")

    monkeypatch.setattr(direct, "_Graph", fail)
    other = DirectCall(_toy)
    out, y, again, z = other(pair, x, 3.0, False)
    torch.testing.assert_close(y, _toy(pair, x, 3.0, False)[1])
    assert list(other.graphs.values()) == [call.graphs[next(reversed(call.graphs))]]


def test_auto_falls_back_to_eager_when_compiled_code_fails(monkeypatch):
    from formation import sim as sim_module

    def broken_compile(fn, **kwargs):
        def run(*args, **kw):
            raise RuntimeError("no C++ compiler")
        return run

    monkeypatch.setattr(sim_module.torch, "compile", broken_compile)
    double = sim_module.compiled(lambda x: 2 * x, "auto")
    with pytest.warns(UserWarning, match="running eager"):
        assert torch.equal(double(torch.ones(2)), torch.full((2,), 2.0))
    assert torch.equal(double(torch.ones(2)), torch.full((2,), 2.0))
    with pytest.raises(RuntimeError):
        sim_module.compiled(lambda x: 2 * x, "on")(torch.ones(2))
    direct = sim_module.compiled(lambda x: 2 * x, "auto", direct=True)
    with pytest.warns(UserWarning, match="running eager"):
        assert torch.equal(direct(torch.ones(2)), torch.full((2,), 2.0))


def test_compiled_apf_matches_eager_on_the_same_states():
    """The APF compiled with the step (training, ``sim.compile``) gives the eager APF's velocities and memory on
    the same states, through escapes (triggers, ends, re-triggers)."""
    from formation.apf import APF
    from formation.config import APFConfig

    env, cfg = EnvConfig(), APFConfig()
    sim = ForestSim(env, RewardConfig(), num_envs=16, seed=3, compile="off", auto_reset=False)
    eager, fast = (APF(cfg, env, 16, env.num_uavs, sim.device, compile=mode) for mode in ("off", "on"))
    escapes = 0
    with torch.inference_mode():  # as in training's rollouts, with resets written into the compiled outputs
        for step in range(60):
            a, b = eager.act(sim), fast.act(sim)
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
            for name in ("history", "escape_sign", "escape_from"):
                torch.testing.assert_close(getattr(fast, name), getattr(eager, name), rtol=1e-5, atol=1e-5, msg=name)
            assert torch.equal(fast.escape_left, eager.escape_left)
            escapes += int((eager.escape_left > 0).sum())
            sim.step(a)
            if step == 40:
                again = torch.tensor([2, 5])
                sim.reset(again)
                eager.reset(again), fast.reset(again)
    assert escapes > 0, "no UAV escaped: the escape path was not compared"
