"""Artificial potential field baseline controller (SPEC 9, 13), batched over envs and UAVs."""

from __future__ import annotations

import torch

from formation.config import APFConfig, EnvConfig
from formation.sim import ForestSim


class APF:
    """Artificial potential field baseline (SPEC 9, 13), batched over envs and UAVs.

    Attraction to the formation slot and to the target; Khatib-style repulsion from the nearest trees
    (those the simulator selected, within ``tree_influence``) and from UAVs within ``uav_influence``; a
    bug-style escape from local minima: when a UAV made under ``escape_progress`` m of progress toward its
    target over ``escape_window`` steps while still ``escape_min_distance`` away, it follows the tangent of
    its nearest tree for up to ``escape_steps`` steps (or until it has gained that much progress), and
    turns the other way round the next time it triggers. The output is scaled so its largest axis fits
    the action bound (``output=scale``) or clipped per axis (``clip``).
    """

    name = "apf"

    def __init__(self, cfg: APFConfig, env: EnvConfig, num_envs: int, num_uavs: int, device: torch.device):
        self.cfg, self.env = cfg, env
        e, n, w = num_envs, num_uavs, cfg.escape_window
        self.history = torch.zeros(e, n, w, device=device)
        self.escape_left = torch.zeros(e, n, dtype=torch.int64, device=device)
        self.escape_sign = torch.zeros(e, n, device=device)
        self.escape_tree = torch.zeros(e, n, dtype=torch.int64, device=device)
        self.escape_from = torch.zeros(e, n, device=device)

    def reset(self, env_ids: torch.Tensor) -> None:
        self.escape_left[env_ids] = 0
        self.escape_sign[env_ids] = 0.0

    def act(self, sim: ForestSim) -> torch.Tensor:
        cfg, st = self.cfg, sim.state
        pos = st.pos
        to_target = st.targets - pos
        dist = to_target.norm(dim=-1)
        attract = cfg.k_slot * (sim.desired() - pos) + cfg.k_target * to_target / dist.clamp(min=1.0).unsqueeze(-1)
        tree_vec, tree_gap = self._nearest_trees(sim)
        repulse = self._tree_repulsion(tree_vec, tree_gap) + self._uav_repulsion(pos)
        velocity = attract + repulse
        if cfg.escape:
            velocity = self._escape(sim, dist, to_target, velocity, repulse, attract)
        return self._bound(velocity)

    def _nearest_trees(self, sim: ForestSim) -> tuple[torch.Tensor, torch.Tensor]:
        """Horizontal vectors tree-axis -> UAV (E, N, K, 2) and surface gaps (E, N, K) of the selected trees."""
        st = sim.state
        e, n, k = st.tree_idx.shape
        centres = torch.gather(st.trees, 1, st.tree_idx.reshape(e, n * k, 1).expand(-1, -1, 2)).view(e, n, k, 2)
        vec = st.pos[..., :2].unsqueeze(2) - centres
        gap = vec.norm(dim=-1) - self.env.tree_radius - self.env.uav_radius
        return vec, gap

    def _khatib(self, gap: torch.Tensor, gain: float, influence: float) -> torch.Tensor:
        g = gap.clamp(min=0.02)
        return torch.where(g < influence, gain * (1.0 / g - 1.0 / influence) / g.square(), 0.0)

    def _tree_repulsion(self, vec: torch.Tensor, gap: torch.Tensor) -> torch.Tensor:
        magnitude = self._khatib(gap, self.cfg.k_tree, self.cfg.tree_influence)
        push = (magnitude.unsqueeze(-1) * vec / vec.norm(dim=-1, keepdim=True).clamp(min=1e-6)).sum(2)
        return torch.cat((push, torch.zeros_like(push[..., :1])), dim=-1)

    def _uav_repulsion(self, pos: torch.Tensor) -> torch.Tensor:
        rel = pos.unsqueeze(2) - pos.unsqueeze(1)
        dist = rel.norm(dim=-1)
        gap = dist - 2 * self.env.uav_radius
        magnitude = self._khatib(gap, self.cfg.k_uav, self.cfg.uav_influence)
        magnitude = magnitude * (1.0 - torch.eye(pos.shape[1], device=pos.device))
        return (magnitude.unsqueeze(-1) * rel / dist.clamp(min=1e-6).unsqueeze(-1)).sum(2)

    def _escape(self, sim: ForestSim, dist: torch.Tensor, to_target: torch.Tensor, velocity: torch.Tensor,
                repulse: torch.Tensor, attract: torch.Tensor) -> torch.Tensor:
        cfg, st = self.cfg, sim.state
        slot = (st.step % cfg.escape_window).view(-1, 1, 1).expand(-1, sim.num_uavs, 1)
        progress = self.history.gather(2, slot).squeeze(-1) - dist
        self.history.scatter_(2, slot, dist.unsqueeze(-1))
        warm = (st.step >= cfg.escape_window).unsqueeze(-1)
        stuck = warm & (progress < cfg.escape_progress) & (dist > cfg.escape_min_distance)
        done = (self.escape_left > 0) & (dist < self.escape_from - cfg.escape_progress)
        self.escape_left = torch.where(done, 0, self.escape_left)
        trigger = stuck & (self.escape_left == 0)
        nearest = st.tree_idx[..., 0]
        tangent = self._tangent(st.trees, nearest, st.pos)
        toward = torch.where((tangent * to_target[..., :2]).sum(-1) >= 0, 1.0, -1.0)
        sign = torch.where(self.escape_sign == 0, toward, -self.escape_sign)
        self.escape_sign = torch.where(trigger, sign, self.escape_sign)
        self.escape_tree = torch.where(trigger, nearest, self.escape_tree)
        self.escape_from = torch.where(trigger, dist, self.escape_from)
        self.escape_left = torch.where(trigger, cfg.escape_steps, self.escape_left)
        # restart the progress window so a finished escape is judged on fresh progress
        self.history = torch.where(trigger.unsqueeze(-1), dist.unsqueeze(-1), self.history)
        active = self.escape_left > 0
        self.escape_left = (self.escape_left - active.long()).clamp(min=0)
        follow = self._follow(st.trees, self.escape_tree, st.pos, self.escape_sign)
        follow = follow + torch.cat((torch.zeros_like(attract[..., :2]), attract[..., 2:]), dim=-1) + repulse * 0.5
        return torch.where(active.unsqueeze(-1), follow, velocity)

    def _tangent(self, trees: torch.Tensor, tree: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        centre = torch.gather(trees, 1, tree.unsqueeze(-1).expand(-1, -1, 2))
        radial = pos[..., :2] - centre
        radial = radial / radial.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        return torch.stack((-radial[..., 1], radial[..., 0]), dim=-1)

    def _follow(self, trees: torch.Tensor, tree: torch.Tensor, pos: torch.Tensor, sign: torch.Tensor
                ) -> torch.Tensor:
        """Wall-following velocity round ``tree``: tangential at full speed, radial to keep ``escape_gap``."""
        centre = torch.gather(trees, 1, tree.unsqueeze(-1).expand(-1, -1, 2))
        radial = pos[..., :2] - centre
        dist = radial.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        radial = radial / dist
        tangent = torch.stack((-radial[..., 1], radial[..., 0]), dim=-1) * sign.unsqueeze(-1)
        clearance = dist - self.env.tree_radius
        horizontal = self.env.max_speed * tangent + 2.0 * (self.cfg.escape_gap - clearance) * radial
        return torch.cat((horizontal, torch.zeros_like(horizontal[..., :1])), dim=-1)

    def _bound(self, velocity: torch.Tensor) -> torch.Tensor:
        limit = self.env.max_speed
        if self.cfg.output == "clip":
            return velocity.clamp(-limit, limit)
        largest = velocity.abs().amax(dim=-1, keepdim=True)
        return velocity * (limit / largest.clamp(min=limit))
