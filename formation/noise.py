"""rsl-rl's Gaussian policy with one std per action axis, computed per axis (:class:`AxisGaussianDistribution`,
what ``ppo.std=axis`` trains), and exploration noise correlated in time (``ppo.noise_correlation``, ours)."""

from __future__ import annotations

import math

import torch
from rsl_rl.modules.distribution import GaussianDistribution

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class AxisGaussianDistribution(GaussianDistribution):
    """rsl-rl's ``GaussianDistribution`` (one learned std per action axis, shared by every state) whose
    log-probability and entropy take the log of the D stds once, not of the std broadcast to every sample.

    ``torch.distributions.Normal`` broadcasts the std to the batch's shape, and its ``log_prob`` and ``entropy``
    then take ``log`` and ``square`` of that stride-0 view element by element, a slow path on CPU (``aten::log``
    alone was 3% of rsl-rl's PPO update at 4096 envs). Here
    ``log_prob(x) = -0.5 * sum(((x - mean) / std)^2) - sum(log std) - D log(sqrt(2 pi))`` and
    ``entropy = sum(0.5 + log(sqrt(2 pi)) + log std)``, the same expressions summed in another order (equal to
    about 1e-6; tested). Sampling, the mean, the std and the KL are rsl-rl's; the D stds are read back from
    rsl-rl's distribution, not computed again.
    """

    @property
    def _axis_std(self) -> torch.Tensor:
        """The D stds: one sample's row of the broadcast std (a view, so gradients reach rsl-rl's std parameter)."""
        scale = self._distribution.scale  # type: ignore[union-attr]
        return scale[(0,) * (scale.dim() - 1)]

    @property
    def entropy(self) -> torch.Tensor:
        mean = self._distribution.mean  # type: ignore[union-attr]
        return (0.5 + _LOG_SQRT_2PI + self._axis_std.log()).sum().expand(mean.shape[:-1])

    def log_prob(self, outputs: torch.Tensor) -> torch.Tensor:
        mean, std = self._distribution.mean, self._axis_std  # type: ignore[union-attr]
        z = (outputs - mean) / std
        return -0.5 * z.square().sum(dim=-1) - (std.log().sum() + std.numel() * _LOG_SQRT_2PI)


class CorrelatedGaussianDistribution(AxisGaussianDistribution):
    """rsl-rl's Gaussian policy (one learned std per axis) whose rollout samples are ``mean + std * e_t`` with
    ``e_t = rho e_(t-1) + sqrt(1 - rho^2) z_t``, z_t ~ N(0, I): an AR(1) process per env and axis, each e_t still
    N(0, I), so each action's marginal density is rsl-rl's N(mean, std), and PPO's log-probabilities, KL and
    entropy are computed as rsl-rl computes them. Given the previous step's noise the draw is N(mean + std rho
    e_(t-1), std^2 (1 - rho^2)), so PPO's ratio against the marginal is an approximation of the behaviour policy's
    (as with state-dependent exploration noise held over several steps). A deviation lasts about 1 / (1 - rho)
    steps instead of one, long enough to carry a UAV off the APF's path (a detour) rather than jitter around it.

    Only sampling in rollouts (under ``torch.inference_mode``, where rsl-rl collects) follows the process;
    samples drawn with gradients enabled (the update's) are independent, as rsl-rl's. The process restarts from
    N(0, I) when the batch of envs changes shape; it is not reset at episode ends (it is stationary).
    """

    def __init__(self, output_dim: int, init_std: float = 1.0, correlation: float = 0.0, **kwargs):
        super().__init__(output_dim, init_std=init_std, **kwargs)
        if not 0.0 <= correlation < 1.0:
            raise ValueError(f"correlation must be in [0, 1), got {correlation}")
        self.correlation = correlation
        self._noise: torch.Tensor | None = None

    def sample(self) -> torch.Tensor:
        mean, std = self._distribution.mean, self._distribution.stddev  # type: ignore[union-attr]
        if not torch.is_inference_mode_enabled():
            return super().sample()
        fresh = torch.randn_like(mean)
        if self._noise is None or self._noise.shape != mean.shape:
            self._noise = fresh
        else:
            rho = self.correlation
            self._noise = rho * self._noise + math.sqrt(1.0 - rho * rho) * fresh
        return mean + std * self._noise
