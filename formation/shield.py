"""A safety filter on the requested velocities (ours, ``eval.shield``): the nearest velocity to each UAV's request
that keeps it off the trees, the ground and the other UAVs for one step.

Each obstacle gives one linear bound on the velocity v of a UAV, a discrete-time control barrier function on its
gap g (surface to surface, m; a collision below 0) less a margin m::

    tree (each selected tree, unit n from the UAV to its axis, horizontal):  v . n <= gamma (g - m) / dt
    ground (g = z - uav_radius):                                              -v_z <= gamma (g - m) / dt
    UAV pair (unit n from one to the other, g = distance - 2 uav_radius):    v . n <= gamma (g - m) / (2 dt)

A tree's bound keeps the whole step inside the half-space on the UAV's side of the tangent to the tree's disc
(grown by the UAV's radius), so no point of the step's straight path can hit it; a UAV pair's halves add up to the
same bound on their relative motion when both UAVs are filtered (every UAV is). With gamma <= 1 and every gap at
least m, zero velocity meets every bound, so the filtered velocity exists: the Euclidean projection of the request
onto the bounds and the action limits (the box or the ball of ``env.action_limit``), found by Dykstra's alternating
projections (a fixed number of sweeps over the bounds, batched over envs and UAVs), then scaled toward zero until
it meets every bound exactly (the sweeps only approach the projection), a bound below zero (a UAV already inside a
margin) held at zero: no gap ever shrinks below the smaller of the margin and itself, so a filtered UAV never
collides once all its gaps are at least zero.

What a UAV uses is what the APF uses: its position and height, the trees the simulator selected for it (the nearest
``max(obs_trees, 6)`` axes), the other UAVs' positions, the radii and ``dt``.
"""

from __future__ import annotations

import torch

from formation.config import EnvConfig
from formation.kernels import limit_speed, selected_trees


class Shield:
    """Projects every UAV's requested velocity (E, N, 3) onto the set :mod:`formation.shield` describes.

    With a ``fallback`` controller (the APF, ``eval.shield=filter_apf``): a UAV whose request the filter cut by more
    than ``cut`` of its length (a request into a tree, or into a gap too narrow to pass) flies the fallback's action
    instead for the next ``fallback_steps`` steps, filtered too, then its own controller's again.
    """

    def __init__(self, env: EnvConfig, margin: float, gamma: float, sweeps: int, fallback=None,
                 fallback_steps: int = 0, cut: float = 0.5):
        if fallback is not None and fallback_steps < 1:
            raise ValueError(f"a fallback flies at least one step, got fallback_steps={fallback_steps}")
        self.env, self.margin, self.gamma, self.sweeps = env, margin, gamma, sweeps
        self.fallback, self.fallback_steps, self.cut = fallback, fallback_steps, cut
        self.name = "shield" if fallback is None else f"shield_{fallback.name}"
        self.timer: torch.Tensor | None = None
        """Steps each UAV still flies the fallback, (E, N) int64 (None until the first step)."""
        self.handed: torch.Tensor | int = 0
        """UAV-steps flown by the fallback so far (a tensor once counted: no host sync per step)."""

    def reset(self, env_ids: torch.Tensor) -> None:
        if self.timer is not None:
            self.timer[env_ids] = 0

    def bounds(self, pos: torch.Tensor, trees: torch.Tensor, tree_idx: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """The bounds ``a . v <= b`` per UAV: unit normals a (E, N, C, 3) and b (E, N, C), m/s; C = the selected
        trees, the ground, then the N - 1 other UAVs. pos (E, N, 3), trees (E, T, 2), tree_idx (E, N, K)."""
        env, rate = self.env, self.gamma / self.env.dt
        e, n, _ = tree_idx.shape
        to_tree = selected_trees(trees, tree_idx) - pos[..., :2].unsqueeze(2)
        dist = to_tree.norm(dim=-1)
        tree_a = torch.cat((to_tree / dist.clamp(min=1e-6).unsqueeze(-1), torch.zeros_like(dist).unsqueeze(-1)), -1)
        tree_b = rate * (dist - env.tree_radius - env.uav_radius - self.margin)
        ground_a = pos.new_tensor([0.0, 0.0, -1.0]).expand(e, n, 1, 3)
        ground_b = rate * (pos[..., 2:] - env.uav_radius - self.margin)
        parts_a, parts_b = [tree_a, ground_a], [tree_b, ground_b]
        if n > 1:
            rel = pos.unsqueeze(1) - pos.unsqueeze(2)  # [e, i, j] = p_j - p_i
            others = ~torch.eye(n, dtype=torch.bool, device=pos.device)
            rel = rel[:, others].view(e, n, n - 1, 3)
            gap = rel.norm(dim=-1)
            parts_a.append(rel / gap.clamp(min=1e-6).unsqueeze(-1))
            parts_b.append(0.5 * rate * (gap - 2 * env.uav_radius - self.margin))
        return torch.cat(parts_a, dim=2), torch.cat(parts_b, dim=2)

    def project(self, request: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """The velocity nearest ``request`` (E, N, 3) within the bounds (a, b) and the action limits (Dykstra).

        A bound already met by the request costs nothing; so far from every obstacle the request passes unchanged
        (after the limits)."""
        limit, ball = self.env.max_speed, self.env.action_limit == "ball"
        sets = a.shape[2] + 1
        x = request
        corrections = [torch.zeros_like(request) for _ in range(sets)]
        for _ in range(self.sweeps):
            for c in range(sets):
                y = x + corrections[c]
                if c == sets - 1:
                    x = limit_speed(y, limit, ball)
                else:
                    ac = a[:, :, c]
                    excess = ((ac * y).sum(-1, keepdim=True) - b[:, :, c:c + 1]).clamp(min=0.0)
                    x = y - excess * ac
                corrections[c] = y - x
        # the sweeps approach the projection; scaled toward zero (which meets the limits and every bound with
        # b >= 0) until it meets every bound exactly, b held at no less than zero (a UAV inside a margin does not
        # close in further), the step is safe however far the sweeps got
        floor = b.clamp(min=0.0)
        reach = (a * x.unsqueeze(2)).sum(-1)
        scale = torch.where(reach > floor, floor / reach.clamp(min=1e-12), 1.0).amin(-1, keepdim=True)
        return x * scale

    def __call__(self, pos: torch.Tensor, trees: torch.Tensor, tree_idx: torch.Tensor, request: torch.Tensor,
                 fallback: torch.Tensor | None = None) -> torch.Tensor:
        """The filtered velocities (E, N, 3) for ``request``; ``fallback`` (E, N, 3): the fallback controller's
        actions this step (needed when the shield has one)."""
        if self.fallback is not None:
            if fallback is None:
                raise ValueError("this shield hands UAVs to a fallback controller: pass its actions")
            if self.timer is None:
                self.timer = torch.zeros(request.shape[:2], dtype=torch.int64, device=request.device)
            handed = self.timer > 0
            request = torch.where(handed.unsqueeze(-1), fallback, request)
        a, b = self.bounds(pos, trees, tree_idx)
        out = self.project(request, a, b)
        if self.fallback is not None:
            limited = limit_speed(request, self.env.max_speed, self.env.action_limit == "ball")
            cut = (out - limited).norm(dim=-1) > self.cut * limited.norm(dim=-1)
            self.timer = torch.where(handed, self.timer - 1, torch.where(cut, self.fallback_steps, 0))
            self.handed = self.handed + handed.sum()
        return out
