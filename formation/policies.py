"""Frozen policies: plain-tensor policy files and a controller that runs many of them in one batched call.

A policy file holds an rsl-rl ``MLPModel`` actor as plain tensors (linear layers, observation normaliser,
activation name), so it loads with ``torch.load(..., weights_only=True)`` and cannot execute code. The
:class:`FrozenPolicies` controller stacks the weights of P policies and evaluates them together with
``torch.baddbmm`` (one matrix product per layer for all policies), deterministic mean action, no heuristic.
An ``RNNModel`` actor with a one-layer GRU (``ppo.rnn_hidden_dim``) adds a ``gru`` entry (its four weight
tensors); the controller then keeps each policy's hidden state per env, zeroed when the env resets.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from rsl_rl.modules.distribution import HeteroscedasticGaussianDistribution

from formation.sim import ForestSim

POLICY_FORMAT = 1
_ACTIVATIONS = {"relu": F.relu, "elu": F.elu, "tanh": torch.tanh, "selu": F.selu, "leaky_relu": F.leaky_relu,
                "gelu": F.gelu, "sigmoid": torch.sigmoid, "identity": lambda x: x}


class PolicyError(RuntimeError):
    """A policy file that is missing, unreadable or does not fit the task."""


def policy_from_actor(actor: torch.nn.Module, activation: str) -> dict:
    """Plain-tensor description of an rsl-rl MLPModel actor (Linear layers in order, normaliser, activation)."""
    state = {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()}
    distribution = getattr(actor, "distribution", None)
    mean_rows = (distribution.output_dim if isinstance(distribution, HeteroscedasticGaussianDistribution)
                 else None)  # the mean's rows, then a log std per state
    normalizer = getattr(actor, "obs_normalizer", None)
    return policy_from_state(state, activation, float(getattr(normalizer, "eps", 0.0)), mean_rows)


def policy_from_state(state: dict[str, torch.Tensor], activation: str, obs_eps: float,
                      mean_rows: int | None = None) -> dict:
    """:func:`policy_from_actor` from an actor's state dict: ``obs_eps`` is its normaliser's eps (not part of the
    state), ``mean_rows`` the output rows that are the mean where the last layer also outputs a std per state."""
    layer_ids = sorted({int(m.group(1)) for k in state if (m := re.fullmatch(r"mlp\.(\d+)\.weight", k))})
    weights = [state[f"mlp.{i}.weight"] for i in layer_ids]
    biases = [state[f"mlp.{i}.bias"] for i in layer_ids]
    if mean_rows is not None:
        weights[-1], biases[-1] = weights[-1][:mean_rows], biases[-1][:mean_rows]
    gru = None
    if "rnn.rnn.weight_ih_l0" in state:
        hh = state["rnn.rnn.weight_hh_l0"]  # a GRU's three gates (an LSTM has four)
        if "rnn.rnn.weight_ih_l1" in state or hh.shape[0] != 3 * hh.shape[1]:
            raise PolicyError("only a one-layer GRU memory can be frozen into a policy file")
        gru = {k: state[f"rnn.rnn.{k}_l0"] for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")}
    obs_dim = (gru["weight_ih"] if gru else weights[0]).shape[1]
    if "obs_normalizer._mean" in state:
        mean, std = state["obs_normalizer._mean"].reshape(obs_dim), state["obs_normalizer._std"].reshape(obs_dim)
        eps = obs_eps
    else:
        mean, std, eps = torch.zeros(obs_dim), torch.ones(obs_dim), 0.0
    policy = {"format": POLICY_FORMAT, "activation": activation, "weights": weights, "biases": biases,
              "obs_mean": mean, "obs_std": std, "obs_eps": eps}
    return policy | {"gru": gru} if gru else policy


def load_actor_from_policy(actor: torch.nn.Module, policy: dict, source: str = "the policy") -> None:
    """Set an rsl-rl actor's layers, GRU memory and observation normaliser to a policy file's (the inverse of
    :func:`policy_from_actor`; ``chain.init_run``). The exploration std and the normaliser's sample count keep
    the actor's own values. Raises :class:`PolicyError` where the shapes differ (another ``ppo.hidden_dims``,
    ``ppo.rnn_hidden_dim`` or observation)."""
    state = actor.state_dict()
    layer_ids = sorted({int(m.group(1)) for k in state if (m := re.fullmatch(r"mlp\.(\d+)\.weight", k))})
    distribution = getattr(actor, "distribution", None)
    if isinstance(distribution, HeteroscedasticGaussianDistribution):
        raise PolicyError("a policy file holds no per-state std: start ppo.std=state from scratch")
    gru = state["rnn.rnn.weight_hh_l0"].shape[1] if "rnn.rnn.weight_hh_l0" in state else 0
    check_policy_fits(policy, [tuple(state[f"mlp.{i}.weight"].shape) for i in layer_ids], gru, source)
    has_gru = "gru" in policy
    new = dict(state)
    for i, w, b in zip(layer_ids, policy["weights"], policy["biases"], strict=True):
        new[f"mlp.{i}.weight"], new[f"mlp.{i}.bias"] = w, b
    if has_gru:
        for k, v in policy["gru"].items():
            if tuple(state[f"rnn.rnn.{k}_l0"].shape) != tuple(v.shape):
                raise PolicyError(f"{source} has a GRU {k} of shape {tuple(v.shape)}, this run's actor "
                                  f"{tuple(state[f'rnn.rnn.{k}_l0'].shape)}: set ppo.rnn_hidden_dim as the run that "
                                  "made it")
            new[f"rnn.rnn.{k}_l0"] = v
    if "obs_normalizer._mean" in state:
        shape = state["obs_normalizer._mean"].shape
        new["obs_normalizer._mean"] = policy["obs_mean"].reshape(shape)
        new["obs_normalizer._std"] = policy["obs_std"].reshape(shape)
        new["obs_normalizer._var"] = policy["obs_std"].reshape(shape).square()
        if policy["obs_eps"] and abs(policy["obs_eps"] - actor.obs_normalizer.eps) > 1e-12:
            raise PolicyError(f"{source} normalises with eps {policy['obs_eps']}, this run's actor with "
                              f"{actor.obs_normalizer.eps}")
    elif not (torch.all(policy["obs_mean"] == 0) and torch.all(policy["obs_std"] == 1)):
        raise PolicyError(f"{source} normalises its observations, this run's actor does not: set "
                          "ppo.obs_normalization=true")
    actor.load_state_dict({k: v.to(state[k].device, state[k].dtype) for k, v in new.items()})


def check_policy_fits(policy: dict, layers: list[tuple[int, int]], rnn_hidden_dim: int, source: str) -> None:
    """Raise :class:`PolicyError` unless a policy file has a GRU memory of ``rnn_hidden_dim`` units (none for 0)
    and MLP layers of these (out, in) shapes: what an actor of ``ppo.hidden_dims`` and ``ppo.rnn_hidden_dim`` has."""
    has_gru = "gru" in policy
    if has_gru != (rnn_hidden_dim > 0):
        raise PolicyError(f"{source} {'has' if has_gru else 'has no'} GRU memory, this run's actor "
                          f"{'has' if rnn_hidden_dim else 'has none'}: set ppo.rnn_hidden_dim as the run that made it")
    theirs = [tuple(w.shape) for w in policy["weights"]]
    if theirs != [tuple(x) for x in layers] or (has_gru and policy["gru"]["weight_hh"].shape[1] != rnn_hidden_dim):
        raise PolicyError(f"{source} has layers {theirs}, this run's actor {layers}: set ppo.hidden_dims and "
                          "ppo.rnn_hidden_dim as the run that made it")


def policy_obs_dim(policy: dict) -> int:
    """Observation size a policy expects."""
    return (policy["gru"]["weight_ih"] if "gru" in policy else policy["weights"][0]).shape[1]


def save_atomic(obj, path: str | Path) -> None:
    """``torch.save`` under a temporary name, then rename: a file under its final name is whole (checkpoints,
    policies, the imitation's rounds)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def save_policy(policy: dict, path: str | Path) -> None:
    """Write a policy file atomically (:func:`save_atomic`)."""
    save_atomic(policy, path)


def load_policy(path: str | Path, obs_dim: int | None = None, action_dim: int = 3, num_uavs: int | None = None
                ) -> dict:
    """Read a policy file safely (``weights_only=True``) and check it fits ``obs_dim`` and ``action_dim``, and,
    where the file records the formation it was trained in (``num_uavs``), that it is ``num_uavs``.

    ``obs_dim`` is the task's observation size; a policy that observes its base (``observe_base``) takes the
    base's 3-dim action after it, and one that observes the APF's escape state (``observe_escape``) 3 more."""
    path = Path(path)
    if not path.is_file():
        raise PolicyError(f"policy file {path} does not exist")
    try:
        policy = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - truncated or foreign files raise many types
        reason = f"{type(err).__name__}: truncated or not a policy"
        raise PolicyError(f"policy file {path} is unreadable ({reason})") from err
    if not isinstance(policy, dict) or policy.get("format") != POLICY_FORMAT or "weights" not in policy:
        raise PolicyError(f"policy file {path} is not a policy of this project")
    got_obs, got_act = policy_obs_dim(policy), policy["weights"][-1].shape[0]
    if policy.get("observe_base") and policy.get("base") is None:
        raise PolicyError(f"policy file {path} observes a base controller but records none")
    parts = ([" + 3 (its base's action)"] if policy.get("observe_base") else []) + (
        [" + 3 (the APF's escape state)"] if policy.get("observe_escape") else []) + (
        [" + 3 (its route)"] if policy.get("observe_route") else [])
    if obs_dim is not None and got_obs != obs_dim + 3 * len(parts):
        seen = f"{obs_dim}" + "".join(parts)
        raise PolicyError(f"policy file {path} expects {got_obs}-dim observations, the task gives {seen}")
    if got_act != action_dim:
        raise PolicyError(f"policy file {path} outputs {got_act} actions, the task takes {action_dim}")
    if policy.get("residual_from_step") and policy.get("base") is None:
        raise PolicyError(f"policy file {path} delays a correction to a base controller but records none")
    if policy.get("base") not in (None, "apf"):
        raise PolicyError(f"policy file {path} flies on an unknown base controller {policy['base']!r}")
    trained_with = policy.get("num_uavs")
    if num_uavs is not None and trained_with is not None and trained_with != num_uavs:
        raise PolicyError(f"policy file {path} was trained with {trained_with} UAVs, the task has {num_uavs}")
    return policy


def policy_forward(policy: dict, obs: torch.Tensor, hidden: torch.Tensor | None = None
                   ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Mean action of one policy, (B, 3), from observations (B, obs_dim): the per-policy reference.

    A recurrent policy takes and returns its hidden state too, ``(actions, hidden)`` with hidden (B, H)
    (zeros at an episode's start; ``None`` means zeros), computed with ``torch.nn.GRUCell``."""
    act = _ACTIVATIONS[policy["activation"]]
    x = (obs - policy["obs_mean"].to(obs)) / (policy["obs_std"].to(obs) + policy["obs_eps"])
    if "gru" in policy:
        gru = policy["gru"]
        cell = torch.nn.GRUCell(gru["weight_ih"].shape[1], gru["weight_hh"].shape[1]).to(obs)
        cell.load_state_dict(gru)
        x = hidden = cell(x, hidden)
    last = len(policy["weights"]) - 1
    for i, (w, b) in enumerate(zip(policy["weights"], policy["biases"], strict=True)):
        x = F.linear(x, w.to(obs), b.to(obs))
        if i < last:
            x = act(x)
    return (x, hidden) if "gru" in policy else x


def architecture(policy: dict) -> tuple:
    """What policies must share to be stacked in one batched pass: layer shapes, activation, memory size."""
    return (tuple(tuple(w.shape) for w in policy["weights"]), policy["activation"],
            tuple(policy["gru"]["weight_hh"].shape) if "gru" in policy else None)


def stacking_problem(members: list[dict[int, dict]]) -> str | None:
    """Why K sets of policies (one per run, UAV -> policy) cannot fly in one batched pass, or None where they can:
    every set for the same UAVs, every policy of one :func:`architecture`."""
    uavs = sorted(members[0]) if members else []
    if any(sorted(m) != uavs for m in members):
        return "an ensemble's members need policies for the same UAVs"
    if len({architecture(p) for m in members for p in m.values()}) > 1:
        return "frozen policies must share one architecture to be stacked"
    return None


class FrozenPolicies:
    """Flies UAVs ``uavs`` with their frozen policies, all evaluated in one batched pass per layer."""

    name = "policy"

    def __init__(self, policies: dict[int, dict], device: torch.device | str,
                 observe: Callable[[ForestSim], torch.Tensor] | None = None):
        """``observe(sim)`` gives the observations (E, N, D) the policies take (default ``sim.obs``; policies
        that observe their base take :meth:`formation.controllers.Pilots.observations`)."""
        if not policies:
            raise ValueError("FrozenPolicies needs at least one policy")
        self.uavs = sorted(policies)
        stack = [policies[u] for u in self.uavs]
        problem = stacking_problem([policies])
        if problem:
            raise ValueError(problem)
        self.activation = _ACTIVATIONS[stack[0]["activation"]]
        self.observe = observe
        self.obs_dim = policy_obs_dim(stack[0])
        # the layers run on transposed activations (P, features, B): W (P, out, in) times x^T, biases (P, out, 1)
        self.weights = [torch.stack([p["weights"][i] for p in stack]).contiguous().to(device)
                        for i in range(len(stack[0]["weights"]))]
        self.biases = [torch.stack([p["biases"][i] for p in stack]).unsqueeze(-1).to(device)
                       for i in range(len(stack[0]["biases"]))]
        self.mean = torch.stack([p["obs_mean"] for p in stack]).unsqueeze(1).to(device)
        self.scale = 1.0 / (torch.stack([p["obs_std"] for p in stack]).unsqueeze(1).to(device)
                            + torch.tensor([p["obs_eps"] for p in stack], device=device).view(-1, 1, 1))
        self.gru = None  # stacked GRU weights, transposed for baddbmm: (P, in, 3H), biases (P, 1, 3H)
        self.hidden: torch.Tensor | None = None  # (P, E, H), allocated at the first step
        if "gru" in stack[0]:
            self.gru = {k: torch.stack([p["gru"][k] for p in stack]).to(device) for k in stack[0]["gru"]}
            for k in ("weight_ih", "weight_hh"):
                self.gru[k] = self.gru[k].transpose(1, 2).contiguous()
            for k in ("bias_ih", "bias_hh"):
                self.gru[k] = self.gru[k].unsqueeze(1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Mean actions (P, B, 3) of the P policies from their observations (P, B, obs_dim); recurrent
        policies advance their hidden state one step.

        The MLP layers multiply the transposed activations, ``W x^T`` per policy in one ``baddbmm``, which MKL runs
        faster than ``x W^T`` for these shapes, the 3-wide output layer most (``benchmarks/frozen_step.py``: a step
        of 8 teammates at 1024 envs took 0.81-0.94 of the time in four runs, 1.25 against 1.55 ms in the first;
        4.73 against 5.54 ms at 4096). The envs are padded to a
        multiple of 4, without which a policy's sums changed with its place among the policies of the product. On this
        project's AMD CPU (MKL in torch 2.13) the actions equal those of ``x W^T`` bit for bit from 12 envs on
        (tested up to 4096) and to float32 rounding below. The result is a transposed view."""
        x = (obs - self.mean) * self.scale
        if self.gru is not None:
            g = self.gru
            if self.hidden is None or self.hidden.shape[1] != x.shape[1]:
                self.hidden = x.new_zeros(x.shape[0], x.shape[1], g["weight_hh"].shape[1])
            i_r, i_z, i_n = torch.baddbmm(g["bias_ih"], x, g["weight_ih"]).chunk(3, -1)
            h_r, h_z, h_n = torch.baddbmm(g["bias_hh"], self.hidden, g["weight_hh"]).chunk(3, -1)
            r, z = torch.sigmoid(i_r + h_r), torch.sigmoid(i_z + h_z)
            n = torch.tanh(i_n + r * h_n)
            x = self.hidden = torch.lerp(n, self.hidden, z)  # (1 - z) * n + z * h, as torch's GRU
        last, batch = len(self.weights) - 1, x.shape[1]
        x = x.transpose(1, 2)
        if batch % 4:  # else MKL's sums for a policy depend on its place in the product: pad the envs
            x = F.pad(x, (0, -batch % 4))
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, w, x)
            if i < last:
                x = self.activation(x)
        return x[..., :batch].transpose(1, 2)

    def observations(self, sim: ForestSim) -> torch.Tensor:
        """The observations (U, E, obs_dim) of the UAVs these policies fly, UAV-major."""
        obs = (sim.obs if self.observe is None else self.observe(sim))[:, self.uavs].transpose(0, 1)
        if obs.shape[-1] != self.obs_dim:
            raise PolicyError(f"the frozen policies take {self.obs_dim}-dim observations, they were given "
                              f"{obs.shape[-1]} (policies that observe their base need Pilots.observations)")
        return obs

    def act(self, sim: ForestSim) -> torch.Tensor:
        actions = torch.zeros(sim.num_envs, sim.num_uavs, 3, device=sim.device)
        actions[:, self.uavs] = self.forward(self.observations(sim)).transpose(0, 1)
        return actions

    def reset(self, env_ids: torch.Tensor) -> None:
        if self.hidden is not None:
            self.hidden[:, env_ids] = 0.0


class EnsemblePolicies(FrozenPolicies):
    """Flies UAVs with the mean of the mean actions of K frozen policies each (K runs' policies for the same UAVs,
    one architecture), all K x N evaluated in one batched pass per layer, each with its own hidden state."""

    name = "ensemble"

    def __init__(self, members: list[dict[int, dict]], device: torch.device | str,
                 observe: Callable[[ForestSim], torch.Tensor] | None = None):
        uavs = sorted(members[0]) if members else []
        problem = stacking_problem(members) if uavs else "an ensemble needs at least one policy"
        if problem:
            raise ValueError(problem)
        super().__init__({k * len(uavs) + j: m[u] for k, m in enumerate(members) for j, u in enumerate(uavs)},
                         device, observe)
        self.uavs, self.members = uavs, len(members)

    def act(self, sim: ForestSim) -> torch.Tensor:
        actions = torch.zeros(sim.num_envs, sim.num_uavs, 3, device=sim.device)
        each = self.forward(self.observations(sim).repeat(self.members, 1, 1))  # (K N, E, 3), member-major
        actions[:, self.uavs] = each.view(self.members, len(self.uavs), *each.shape[1:]).mean(0).transpose(0, 1)
        return actions
