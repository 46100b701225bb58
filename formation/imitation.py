"""Imitation warm start (ours): fit a UAV's first policy to the APF before PPO takes over.

The paper trains every policy from scratch, guided in training by the heuristic velocity. This option
gives PPO a better starting point: the APF flies every UAV of a batch of training episodes, and the
actor's mean is fitted by least squares to the APF's velocity on the observations it saw (every UAV's
samples: the observation is local, so one fit serves any slot). The APF only guides training, like the
heuristic: the evaluated policy is the PPO-trained network alone, which never sees the APF's internal
escape state. ``chain.critic_warmup`` then lets the critic learn the new actor's values for a few PPO
iterations before the actor moves, so the first policy-gradient steps do not follow a random critic.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from formation.apf import APF
from formation.config import TrainConfig
from formation.controllers import Pilots
from formation.sim import ForestSim


def apf_demonstrations(cfg: TrainConfig, num_envs: int, steps: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Observations and APF actions of every UAV over ``steps`` batched steps of training episodes.

    Returns:
        ``(obs, actions)``, shapes (steps * num_envs * N, obs_dim) and (steps * num_envs * N, 3), m/s.
    """
    device = torch.device(cfg.sim.device)
    sim = ForestSim(cfg.env, cfg.reward, num_envs, device=device, split="train", seed=seed, auto_reset=True)
    apf = APF(cfg.apf, cfg.env, num_envs, cfg.env.num_uavs, device)
    pilots = Pilots(cfg.env.num_uavs, apf)
    obs, actions = [], []
    with torch.inference_mode():
        for _ in range(steps):
            act = pilots.actions(sim)
            obs.append(sim.obs.reshape(-1, sim.obs_dim).clone())
            actions.append(act.reshape(-1, 3).clone())
            before = sim.state.episode.clone()
            sim.step(act)
            restarted = (sim.state.episode != before).nonzero().squeeze(-1)
            pilots.reset(restarted)
    return torch.cat(obs).clone(), torch.cat(actions).clone()  # normal tensors, usable by autograd


def fit_actor(actor: torch.nn.Module, critic: torch.nn.Module, obs: torch.Tensor, actions: torch.Tensor,
              epochs: int, seed: int, batch_size: int = 4096, lr: float = 1e-3) -> float:
    """Fit ``actor``'s mean output to ``actions`` (mean squared error, Adam) and return the last epoch's MSE.

    Both models' observation normalisers (rsl-rl ``MLPModel``) take their statistics from ``obs`` first, so
    PPO continues with a normaliser that matches the fitted weights.
    """
    for model in (actor, critic):
        model.update_normalization(TensorDict({"policy": obs}, batch_size=[len(obs)]))
    params = list(actor.mlp.parameters())
    optimizer = torch.optim.Adam(params, lr=lr)
    gen = torch.Generator().manual_seed(seed)
    loss_sum, batches = 0.0, 0
    for _ in range(epochs):
        order = torch.randperm(len(obs), generator=gen).to(obs.device)
        loss_sum, batches = 0.0, 0
        for first in range(0, len(obs), batch_size):
            idx = order[first:first + batch_size]
            mean = actor(TensorDict({"policy": obs[idx]}, batch_size=[len(idx)]))
            loss = torch.nn.functional.mse_loss(mean, actions[idx])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            loss_sum, batches = loss_sum + loss.item(), batches + 1
    return loss_sum / max(batches, 1)

