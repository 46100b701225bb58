"""The heuristic guidance velocity (SPEC 6), training only."""

from __future__ import annotations

import torch

from formation.config import HeuristicConfig


def heuristic_velocity(pos: torch.Tensor, targets: torch.Tensor, lam: float, eps: float = 1e-6) -> torch.Tensor:
    """V_h^i = lambda (p_tar^i - p_cur^i) / ||P_tar - P_cur||_F, shape (E, N, 3) m/s.

    The Frobenius norm runs over all UAVs of an env, so a UAV that lags behind the others gets a
    stronger push; |V_h^i| <= lambda. ``eps`` guards the division when every UAV has arrived.
    """
    remaining = targets.contiguous() - pos.contiguous()  # the float sums of the env-first layout (sim.SimState)
    frobenius = remaining.square().sum(dim=(-2, -1), keepdim=True).sqrt()
    return lam * remaining / frobenius.clamp(min=eps)


def guided(request: torch.Tensor, pos: torch.Tensor, targets: torch.Tensor, cfg: HeuristicConfig | None,
           learners, scale: float | None = None) -> torch.Tensor:
    """The learners' requested velocities ``request`` (E, k, 3) plus the heuristic velocity (lambda times ``scale``)
    of the UAVs ``learners`` (an index tensor or a slice of the N UAVs), before clipping; ``request`` itself
    where ``cfg`` is None or the heuristic adds nothing (lambda or the scale 0). ``scale`` defaults to the
    schedule's value at a stage's start (:func:`heuristic_scale`; 0 for ``off``). pos, targets (E, N, 3).
    Every env that trains a policy (the chain's VecEnv, the Gymnasium and PettingZoo envs) guides through here."""
    if cfg is None:
        return request
    scale = heuristic_scale(cfg, 0.0) if scale is None else scale
    if scale <= 0 or cfg.lam <= 0:
        return request
    return request + heuristic_velocity(pos, targets, cfg.lam * scale, cfg.eps)[:, learners]


def heuristic_scale(cfg: HeuristicConfig, progress: float) -> float:
    """Multiplier on lambda at ``progress`` in [0, 1] of a stage: 1 (constant), 1 - progress, or 0 (off)."""
    if cfg.schedule == "off":
        return 0.0
    if cfg.schedule == "linear_decay":
        return max(0.0, 1.0 - progress)
    return 1.0
