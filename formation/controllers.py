"""Who flies each UAV: the seam between the simulator and its pilots.

A :class:`Controller` proposes actions for every UAV of every env from the simulator's state; a
:class:`Pilots` table says which controller flies which UAV, and which UAVs are flown from outside (the
learner). The chain runner only changes that table. Controllers are batched: one call covers all envs
and UAVs; the table loops over its few controllers, never over UAVs.
"""

from __future__ import annotations

from typing import Protocol

import torch

from formation.sim import ForestSim


class Controller(Protocol):
    """Anything that flies UAVs."""

    name: str

    def act(self, sim: ForestSim) -> torch.Tensor:
        """Requested velocities for every UAV, (E, N, 3) m/s; the caller keeps the columns it assigned."""
        ...

    def reset(self, env_ids: torch.Tensor) -> None:
        """Forget any per-episode memory of ``env_ids`` (called after they reset)."""
        ...


class Hover:
    """Zero velocity: the trivial controller (tests, and a floor for comparisons)."""

    name = "hover"

    def act(self, sim: ForestSim) -> torch.Tensor:
        return torch.zeros(sim.num_envs, sim.num_uavs, 3, device=sim.device)

    def reset(self, env_ids: torch.Tensor) -> None:
        pass


class Pilots:
    """Assignment of UAVs to controllers; UAVs assigned ``None`` take external actions (the learner).

    With a ``base`` controller (``ppo.residual``) every UAV flies the base's action plus its own: a policy's
    output, an external action, or nothing where the base itself is assigned (the base is called once per
    step for all UAVs, so a stateful base such as the APF advances once).

    With ``observe_base`` (``ppo.observe_base``) the policies also see the base's action: :meth:`observations`
    appends it to the simulator's observation. The base is then asked once per simulator state (a new
    ``sim.obs``, or a :meth:`reset`) and its answer and the observation built from it are kept, so what a policy
    observed is what the UAV flies on, however often the state is observed.

    With ``base_from_step`` T > 0 (``ppo.residual_from_step``) the additions to the base count only from step T of
    each episode on; before it every UAV flies the base alone.

    With a ``monitor`` (an APF, ``ppo.observe_escape``) the policies also see its escape state
    (:meth:`formation.apf.APF.escape_features`, 3 more dims, after the base's action): the monitor is stepped along
    the flight, once per simulator state as the base is, and flies nothing unless it is the base itself.

    With a ``route`` (:class:`formation.geodesic.Route`, ``ppo.observe_route``) they see each UAV's way along the
    geodesic around the trees last (3 more dims).

    With a ``shield`` (:class:`formation.shield.Shield`, ``eval.shield``) every UAV's final request, whoever made
    it, is filtered by it before the simulator flies it; a shield with a fallback controller (the APF) has it asked
    once per step for every UAV, so it can fly the UAVs the shield hands to it.
    """

    def __init__(self, num_uavs: int, default: Controller | None, base: Controller | None = None,
                 observe_base: bool = False, base_from_step: int = 0, monitor=None, route=None,
                 shield=None):
        if observe_base and base is None:
            raise ValueError("observe_base needs a base controller")
        if base_from_step and base is None:
            raise ValueError("base_from_step needs a base controller")
        if monitor is not None and not hasattr(monitor, "escape_features"):
            raise ValueError("a monitor must report its escape state (an APF)")
        self.base_from_step = base_from_step
        self.num_uavs = num_uavs
        self.assignment: list[Controller | None] = [default] * num_uavs
        self.base = base
        self.observe_base = observe_base
        self.monitor = monitor
        self.route = route
        self.shield = shield
        self._keep = observe_base or monitor is not None or route is not None
        """The observation is built once per simulator state (the base and the monitor act once per state)."""
        self._kept: tuple[torch.Tensor, torch.Tensor | None, torch.Tensor] | None = None
        """(the sim.obs it belongs to, the base's action or None, the observation built from them)."""

    def assign(self, uavs: list[int] | int, controller: Controller | None) -> Pilots:
        for uav in [uavs] if isinstance(uavs, int) else uavs:
            if not 0 <= uav < self.num_uavs:
                raise ValueError(f"UAV {uav} does not exist (num_uavs = {self.num_uavs})")
            self.assignment[uav] = controller
        return self

    @property
    def external(self) -> list[int]:
        """UAVs flown from outside, in index order."""
        return [i for i, c in enumerate(self.assignment) if c is None]

    def controllers(self) -> list[Controller]:
        unique: list[Controller] = []
        for c in self.assignment:
            if c is not None and all(c is not u for u in unique):
                unique.append(c)
        return unique

    def names(self) -> list[str]:
        """What flies each UAV (``external`` for the learner)."""
        names = ["external" if c is None else c.name for c in self.assignment]
        if self.base is not None:
            names = [n if c is self.base else f"{n}+{self.base.name}"
                     for n, c in zip(names, self.assignment, strict=True)]
        return names if self.shield is None else [f"{n}+{self.shield.name}" for n in names]

    def actions(self, sim: ForestSim, external: torch.Tensor | None = None) -> torch.Tensor:
        """Every UAV's requested velocity, (E, N, 3); ``external`` (E, len(self.external), 3) fills the rest."""
        actions = torch.zeros(sim.num_envs, sim.num_uavs, 3, device=sim.device)
        acted: dict[int, torch.Tensor] = {}
        for controller in self.controllers():
            if controller is self.base:
                continue  # its UAVs fly the base alone, added below
            mask = torch.tensor([c is controller for c in self.assignment], device=sim.device).view(1, -1, 1)
            acted[id(controller)] = controller.act(sim)
            actions = torch.where(mask, acted[id(controller)], actions)
        ext = self.external
        if ext:
            if external is None:
                raise ValueError(f"UAVs {ext} are flown externally but no actions were given")
            actions[:, ext] = external.to(actions.dtype)
        if self.base is not None:
            if self.base_from_step:
                actions = torch.where((sim.state.step >= self.base_from_step).view(-1, 1, 1), actions, 0.0)
            actions = actions + self.base_actions(sim)
        if self.shield is None:
            return actions
        fallback = self.shield.fallback
        if fallback is None:
            spare = None
        elif fallback is self.base:
            spare = self.base_actions(sim)
        else:  # what it flies where it is assigned, else asked once per step (a stateful APF advances once)
            spare = acted[id(fallback)] if id(fallback) in acted else fallback.act(sim)
        st = sim.state
        return self.shield(st.pos.contiguous(), st.trees.contiguous(), st.tree_idx.contiguous(), actions, spare)

    def base_actions(self, sim: ForestSim) -> torch.Tensor:
        """The base controller's actions (E, N, 3); kept for the current state where the observation holds it or
        the base is the monitor."""
        return self._observed(sim)[1] if self._keep else self.base.act(sim)

    def observations(self, sim: ForestSim) -> torch.Tensor:
        """What the policies observe, (E, N, D): ``sim.obs`` (D = 33), then the base's action with
        ``observe_base`` (+3), then the monitor's escape state with a ``monitor`` (+3), then the route (+3)."""
        return self._observed(sim)[2] if self._keep else sim.obs

    def _observed(self, sim: ForestSim) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        if self._kept is None or self._kept[0] is not sim.obs:
            action = self.base.act(sim) if self.base is not None else None
            parts = [sim.obs] + ([action] if self.observe_base else [])
            if self.monitor is not None:
                if self.monitor is not self.base:
                    self.monitor.act(sim)  # advances its escape state along the flight; its action is not used
                parts.append(self.monitor.escape_features())
            if self.route is not None:
                parts.append(self.route.features(sim))
            self._kept = (sim.obs, action, torch.cat(parts, dim=-1))
        return self._kept

    def reset(self, env_ids: torch.Tensor) -> None:
        self._kept = None  # the base's memory of these envs is about to change
        if len(env_ids):
            controllers = self.controllers()
            fallback = None if self.shield is None else self.shield.fallback
            if self.shield is not None:
                self.shield.reset(env_ids)
            for extra in (self.base, self.monitor, fallback):
                if extra is not None and all(extra is not c for c in controllers):
                    controllers.append(extra)
            for controller in controllers:
                controller.reset(env_ids)
            if self.route is not None:
                self.route.reset(env_ids)
