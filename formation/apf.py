"""Artificial potential field baseline controller (SPEC 9, 13), batched over envs and UAVs."""

from __future__ import annotations

import torch

from formation.config import APFConfig, EnvConfig
from formation.geodesic import GeodesicFields
from formation.kernels import selected_trees
from formation.sim import ForestSim, compiled


class APF:
    """Artificial potential field baseline (SPEC 9, 13), batched over envs and UAVs.

    Velocity field, per UAV:

    * attraction: ``k_slot * (p_des - p)`` to the formation slot plus ``k_target`` along the direction to
      the own target (a unit vector beyond 1 m, proportional within);
    * Khatib repulsion from the nearest trees the simulator selected (within ``tree_influence`` of the
      UAV's surface) and from the other UAVs (within ``uav_influence``). Tree repulsion is tapered by
      ``min(1, d_target / goal_taper)^2`` so that a tree standing next to a target cannot hold the UAV
      outside ``reach_radius`` (the "goal non-reachable with obstacles nearby" fix of Ge and Cui);
    * a bug-style escape from local minima (SPEC 13): when a UAV made under ``escape_progress`` m of
      progress toward its target over ``escape_window`` steps while still ``escape_min_distance`` away,
      it follows the boundary of the surrounding trees for up to ``escape_steps`` steps, or until it is
      ``escape_progress`` closer to its target than where it started, then hands back to the field. The
      boundary is the level set ``escape_gap`` of a soft minimum (temperature ``escape_softness``) of the
      clearances of the nearest trees, so the UAV traces the outline of a tree chain or C-shaped cluster
      rather than circling one tree into its neighbour. The first escape turns the way the target lies;
      each re-trigger turns the other way round.

    The output is scaled so its largest axis fits the action bound (``output=scale``) or clipped per axis
    (``clip``).

    With ``goal=geodesic`` (ours) the target attraction follows the UAV's shortest path around every tree of the
    forest (:mod:`formation.geodesic`): ``k_target`` times the vector (the horizontal descent direction times the
    geodesic distance, the height difference), shortened to unit length beyond 1 m; the escape then measures
    progress in that distance. The forest is known in full, so this is a privileged planner, not the paper's APF.
    """

    name = "apf"

    def __init__(self, cfg: APFConfig, env: EnvConfig, num_envs: int, num_uavs: int, device: torch.device,
                 compile: str = "off"):
        """``compile``: ``off`` (eager), ``on`` or ``auto``: :meth:`act` compiled by torch.compile as the simulator's
        step is (:func:`formation.sim.compiled`; training follows ``sim.compile``, evaluations stay eager)."""
        self.cfg, self.env = cfg, env
        e, n, w = num_envs, num_uavs, cfg.escape_window
        self.history = torch.zeros(e, n, w, device=device)
        self.escape_left = torch.zeros(e, n, dtype=torch.int64, device=device)
        self.escape_sign = torch.zeros(e, n, device=device)
        self.escape_from = torch.zeros(e, n, device=device)
        self.not_self = 1.0 - torch.eye(num_uavs, device=device)
        self.fields = None
        if cfg.goal == "geodesic":
            self.fields = GeodesicFields(env, num_uavs, num_envs, device, cfg.geodesic_cell, cfg.geodesic_band,
                                         cfg.geodesic_cost, cfg.geodesic_map)
        self._act = compiled(self._velocity, compile)

    def reset(self, env_ids: torch.Tensor) -> None:
        self.history[env_ids] = 0.0
        self.escape_left[env_ids] = 0
        self.escape_sign[env_ids] = 0.0
        self.escape_from[env_ids] = 0.0
        if self.fields is not None:
            self.fields.forget(env_ids)

    def act(self, sim: ForestSim) -> torch.Tensor:
        if self.fields is not None:
            self.fields.update(sim)  # the fields of envs on a new episode (scipy, outside the compiled step)
        return self._act(sim)

    def escape_features(self) -> torch.Tensor:
        """The escape state after the last :meth:`act`, (E, N, 3): the turn of the escape under way (+1 / -1, 0 when
        none is), the fraction of its steps left, and the turn kept for the next one (0 after an escape that ended
        closer to the target; the next escape then turns the way the target lies). ``ppo.observe_escape`` appends
        them to the policies' observation (:class:`formation.controllers.Pilots`)."""
        active = (self.escape_left > 0).to(self.escape_sign.dtype)
        return torch.stack((active * self.escape_sign, self.escape_left / self.cfg.escape_steps, self.escape_sign), -1)

    def _velocity(self, sim: ForestSim) -> torch.Tensor:
        cfg, st = self.cfg, sim.state
        # the state's fields are views of env-last memory (sim.SimState): reductions over the last axis of a
        # contiguous copy keep the float results of the env-first layout
        pos = st.pos.contiguous()
        to_target = st.targets.contiguous() - pos
        dist = to_target.norm(dim=-1)
        goal = to_target
        if self.fields is not None:
            goal = self.fields.way(pos, to_target)
            dist = goal.norm(dim=-1)
        attract = cfg.k_slot * (sim.desired() - pos) + cfg.k_target * goal / dist.clamp(min=1.0).unsqueeze(-1)
        radial, gap = self._nearest_trees(sim, pos)
        taper = (dist / cfg.goal_taper).clamp(max=1.0).square() if cfg.goal_taper > 0 else torch.ones_like(dist)
        tree_push = self._tree_repulsion(radial, gap) * taper.unsqueeze(-1)
        uav_push = self._uav_repulsion(pos)
        velocity = attract + tree_push + uav_push
        if cfg.escape:
            velocity = self._escape(sim, dist, to_target, velocity, attract, radial, gap, uav_push)
        return self._bound(velocity)

    def _nearest_trees(self, sim: ForestSim, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Unit horizontal vectors tree axis -> UAV (E, N, K, 2) and surface gaps (E, N, K) of the selected trees.

        The gap is the UAV-surface to tree-surface distance: a collision below 0.
        """
        st = sim.state
        vec = pos[..., :2].unsqueeze(2) - selected_trees(st.trees.contiguous(), st.tree_idx.contiguous())
        norm = vec.norm(dim=-1)
        gap = norm - self.env.tree_radius - self.env.uav_radius
        return vec / norm.clamp(min=1e-6).unsqueeze(-1), gap

    def _khatib(self, gap: torch.Tensor, gain: float, influence: float) -> torch.Tensor:
        g = gap.clamp(min=0.02)
        return torch.where(g < influence, gain * (1.0 / g - 1.0 / influence) / g.square(), 0.0)

    def _tree_repulsion(self, radial: torch.Tensor, gap: torch.Tensor) -> torch.Tensor:
        magnitude = self._khatib(gap, self.cfg.k_tree, self.cfg.tree_influence)
        push = (magnitude.unsqueeze(-1) * radial).sum(2)
        return torch.cat((push, torch.zeros_like(push[..., :1])), dim=-1)

    def _uav_repulsion(self, pos: torch.Tensor) -> torch.Tensor:
        rel = pos.unsqueeze(2) - pos.unsqueeze(1)
        dist = rel.norm(dim=-1)
        gap = dist - 2 * self.env.uav_radius
        magnitude = self._khatib(gap, self.cfg.k_uav, self.cfg.uav_influence) * self.not_self
        return (magnitude.unsqueeze(-1) * rel / dist.clamp(min=1e-6).unsqueeze(-1)).sum(2)

    def _boundary(self, radial: torch.Tensor, gap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Soft-min gap over the selected trees (E, N) and its horizontal gradient, a unit normal (E, N, 2)."""
        tau = self.cfg.escape_softness
        weights = torch.softmax(-gap / tau, dim=-1)
        soft_gap = -tau * torch.logsumexp(-gap / tau, dim=-1)
        normal = (weights.unsqueeze(-1) * radial).sum(2)
        normal = normal / normal.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        return soft_gap, normal

    def _escape(self, sim: ForestSim, dist: torch.Tensor, to_target: torch.Tensor, velocity: torch.Tensor,
                attract: torch.Tensor, radial: torch.Tensor, gap: torch.Tensor, uav_push: torch.Tensor
                ) -> torch.Tensor:
        cfg, st = self.cfg, sim.state
        slot = (st.step % cfg.escape_window).view(-1, 1, 1).expand(-1, sim.num_uavs, 1)
        progress = self.history.gather(2, slot).squeeze(-1) - dist
        self.history.scatter_(2, slot, dist.unsqueeze(-1))
        warm = (st.step >= cfg.escape_window).unsqueeze(-1)
        stuck = warm & (progress < cfg.escape_progress) & (dist > cfg.escape_min_distance)
        # an escape ends once the UAV is escape_leave closer to its target than where it began; the next one
        # then turns the way the target lies again (a re-trigger after an unsuccessful one turns the other way)
        done = (self.escape_left > 0) & (dist < self.escape_from - cfg.escape_leave)
        self.escape_left = torch.where(done, 0, self.escape_left)
        self.escape_sign = torch.where(done, 0.0, self.escape_sign)
        trigger = stuck & (self.escape_left == 0)
        soft_gap, normal = self._boundary(radial, gap)
        tangent = torch.stack((-normal[..., 1], normal[..., 0]), dim=-1)
        toward = torch.where((tangent * to_target[..., :2]).sum(-1) >= 0, 1.0, -1.0)
        sign = torch.where(self.escape_sign == 0, toward, -self.escape_sign)
        self.escape_from = torch.where(trigger, dist, self.escape_from)
        self.escape_sign = torch.where(trigger, sign, self.escape_sign)
        self.escape_left = torch.where(trigger, cfg.escape_steps, self.escape_left)
        # restart the progress window so a finished escape is judged on fresh progress
        self.history = torch.where(trigger.unsqueeze(-1), dist.unsqueeze(-1), self.history)
        active = self.escape_left > 0
        self.escape_left = (self.escape_left - active.long()).clamp(min=0)
        limit = self.env.max_speed
        hold = (cfg.escape_gain * (cfg.escape_gap - soft_gap)).clamp(-limit, limit).unsqueeze(-1)
        horizontal = limit * self.escape_sign.unsqueeze(-1) * tangent + hold * normal
        # a barrier that only acts inside the followed level set keeps the UAV off the trees where the soft
        # boundary's normal is ill-defined (between two trees)
        barrier = (self._khatib(gap, cfg.k_tree, cfg.escape_gap).unsqueeze(-1) * radial).sum(2)
        follow = torch.cat((horizontal + barrier, attract[..., 2:]), dim=-1) + uav_push
        return torch.where(active.unsqueeze(-1), follow, velocity)

    def _bound(self, velocity: torch.Tensor) -> torch.Tensor:
        limit = self.env.max_speed
        if self.cfg.output == "clip":
            return velocity.clamp(-limit, limit)
        largest = velocity.abs().amax(dim=-1, keepdim=True)
        return velocity * (limit / largest.clamp(min=limit))
