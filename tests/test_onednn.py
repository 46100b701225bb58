"""The networks' linear layers on oneDNN: the same network as rsl-rl's plain layers, and the runner uses them."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from formation import onednn
from formation.chain import StageRunner, train_cfg_dict
from formation.config import PPOConfig
from tests.test_training import make_actor, stage_with_rollout

pytestmark = pytest.mark.skipif(not onednn.available(), reason="torch without oneDNN")


def layer_types(model: nn.Module) -> list[str]:
    return [type(m).__name__ for m in model.mlp]


@pytest.mark.parametrize("memory", [0, 16])
def test_onednn_layers_give_the_plain_layers_outputs_and_gradients_and_swap_back(memory):
    torch.manual_seed(0)
    actor = make_actor(33, normalize=True, rnn_hidden_dim=memory)
    params = [id(p) for p in actor.parameters()]
    keys = list(actor.state_dict())
    obs = torch.randn(257, actor.mlp[0].in_features) * 2  # the MLP's input: observations, or a GRU's memory
    x = obs.clone().requires_grad_(True)
    plain = actor.mlp(x)
    plain.square().sum().backward()
    plain_grads = [p.grad.clone() for p in actor.mlp.parameters()]
    plain_x = x.grad.clone()

    assert onednn.use_onednn(actor) == 3
    assert layer_types(actor) == ["OneDNNLinear", "FoldedReLU", "OneDNNLinear", "FoldedReLU", "OneDNNLinear"]
    assert [id(p) for p in actor.parameters()] == params and list(actor.state_dict()) == keys
    actor.zero_grad(set_to_none=True)
    x.grad = None
    fast = actor.mlp(x)
    fast.square().sum().backward()
    torch.testing.assert_close(fast, plain, rtol=1e-5, atol=1e-5)
    for a, b in zip(actor.mlp.parameters(), plain_grads, strict=True):
        torch.testing.assert_close(a.grad, b, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(x.grad, plain_x, rtol=1e-4, atol=1e-4)
    # leading dimensions (a recurrent model's sequences) and inference mode
    with torch.inference_mode():
        torch.testing.assert_close(actor.mlp(obs.unsqueeze(0))[0], plain.detach(), rtol=1e-5, atol=1e-5)
    # without the weights' gradient (the critic's warm-up freezes the actor) only the input's is made
    actor.requires_grad_(False)
    x.grad = None
    actor.mlp(x).sum().backward()
    assert x.grad is not None and all(p.grad is None or p.grad.abs().sum() > 0 for p in actor.parameters())
    actor.requires_grad_(True)

    with onednn.plain_layers(actor):
        assert layer_types(actor) == ["Linear", "ReLU", "Linear", "ReLU", "Linear"]
        torch.testing.assert_close(actor.mlp(obs), plain.detach(), rtol=0, atol=0)  # the plain layers, bit for bit
    assert layer_types(actor)[0] == "OneDNNLinear"
    assert onednn.use_plain(actor) == 3 and layer_types(actor)[0] == "Linear"
    assert onednn.use_plain(actor) == 0


def test_the_runner_puts_its_networks_on_onednn_unless_told_not_to_or_in_mixed_precision():
    ppo = PPOConfig(num_envs=16, num_steps_per_env=6, num_mini_batches=3, num_learning_epochs=2)
    venv, runner = stage_with_rollout(ppo)  # the rollout ran on the oneDNN layers (inference mode)
    assert layer_types(runner.alg.actor)[0] == layer_types(runner.alg.critic)[0] == "OneDNNLinear"
    before = [p.detach().clone() for p in runner.alg.actor.parameters()]
    runner.alg.update()
    assert any(not torch.equal(a, b) for a, b in zip(before, runner.alg.actor.parameters(), strict=True))
    for off in (PPOConfig(onednn=False), PPOConfig(mixed_precision=True)):
        runner = StageRunner(venv, train_cfg_dict(off), None, "cpu")
        assert layer_types(runner.alg.actor)[0] == layer_types(runner.alg.critic)[0] == "Linear"


def test_a_run_made_before_the_option_resumes_with_it_and_other_changes_are_still_refused():
    from runners.run import _differences

    saved = {"ppo": {"learning_rate": 0.001}, "resume": False, "seed": 0}
    assert _differences(saved, {"ppo": {"learning_rate": 0.001, "onednn": True}, "resume": True, "seed": 0}) == []
    assert _differences(saved, {"ppo": {"learning_rate": 0.002, "onednn": False}, "seed": 0}) == ["ppo.learning_rate"]
