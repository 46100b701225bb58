"""The paper's four reward terms (SPEC 5) as pure functions; weights come from config only.

``R = R_obs + R_pc + R_fc + R_vs``. Each returns one value per UAV, shape (E, N).
"""

from __future__ import annotations

import torch

TERMS = ("R_obs", "R_pc", "R_fc", "R_vs")
"""Term names, in the order of the last axis of ``StepOut.terms``."""


def obstacle_penalty(clearance: torch.Tensor, near_band: float, danger_band: float, near_penalty: float,
                     danger_penalty: float) -> torch.Tensor:
    """R_obs for one obstacle kind: sum over the path samples (last axis) of the banded f(d) (paper).

    f(d) = 0 if d > near_band, near_penalty if danger_band <= d <= near_band, danger_penalty if d < danger_band.
    """
    per_sample = torch.where(clearance < danger_band, danger_penalty,
                             torch.where(clearance <= near_band, near_penalty, 0.0))
    return per_sample.sum(-1)


def path_cost(velocity: torch.Tensor, alpha: float) -> torch.Tensor:
    """R_pc = -alpha |a|, a the executed action (E, N, 3) m/s."""
    return -alpha * velocity.norm(dim=-1)


def formation_keeping(slot_error: torch.Tensor, beta: float, eps: float) -> torch.Tensor:
    """R_fc = beta / (|p - p_des| + eps); ``slot_error`` = |p - p_des| (E, N) m."""
    return beta / (slot_error + eps)


def velocity_sync(velocity: torch.Tensor, leader_velocity: torch.Tensor, bonus: float, tolerance: float
                  ) -> torch.Tensor:
    """R_vs = bonus if |v - v_leader| < tolerance else 0."""
    return bonus * ((velocity - leader_velocity).norm(dim=-1) < tolerance).float()


def shaping(cause: torch.Tensor, success: torch.Tensor, dist_before: torch.Tensor, dist_after: torch.Tensor,
            collision_penalty: float, progress_weight: float, arrival_bonus: float) -> torch.Tensor:
    """Our training-only additions to a learner's reward (all zero in the paper preset), shape (E,).

    ``collision_penalty`` on a step where the learner collides (``cause`` != 0), ``progress_weight`` times
    the reduction of its distance to its target (m), ``arrival_bonus`` on the step the episode succeeds.
    """
    return (collision_penalty * (cause != 0).float() + progress_weight * (dist_before - dist_after)
            + arrival_bonus * success.float())
