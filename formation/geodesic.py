"""Geodesic distance fields through the forest (ours): the goal term of a planner that knows the whole forest.

The APF's goal attraction points straight at the target, so a tree chain across that line holds a UAV in a local
minimum that only the escape gets it out of. With ``goal=geodesic`` (:class:`formation.apf.APF`) it points down the
UAV's shortest path to its target around the trees instead: a distance field with no local minimum but the target.
The field is privileged: it is computed from every tree of the forest, not from the six that the observation holds,
so the controller that uses it is a reference (how well could a controller that knows the forest fly?) and a
teacher for the imitation start (``apf@expert=geodesic``); ``ppo.observe_route`` gives a policy its direction
(:class:`Route`).

The trees are vertical cylinders taller than the flight band, so the field is horizontal. On a grid of ``cell`` m
over the region the episodes can reach, a cell is blocked when its centre is closer to a tree axis than
``tree_radius + uav_radius`` (a collision); the others cost ``1 + cost * (1 - c / band)^2`` per metre within
``band`` m of that distance (c the clearance) and 1 beyond, so the path keeps off the trees where it can and passes
through a narrow gap where it must. :func:`scipy.sparse.csgraph.dijkstra` over the 8-connected free cells gives each
UAV's distance to its target; a blocked cell takes its nearest free cell's distance plus ``5 m`` per metre to it,
so the field leads out of a tree's collision disc. One field per UAV of each env is computed when the env's episode
changes (a scipy call per env, at most once an episode; the step itself is batched: bilinear samples of the
fields by :func:`torch.nn.functional.grid_sample`).

With ``map="sensed"`` (ours) the fields know only the trees sensed so far: a tree joins an env's map once any UAV
of the formation has had its axis within ``env.sense_radius`` (the observation's range), and the env's fields are
recomputed over the map at the step it grows (trees not yet sensed count as free space). That is a formation that
shares what its UAVs see and plans over it, a map built in flight: no tree it has not sensed, but more than the
six of one UAV's observation, and memory of them. With ``map="own"`` (ours) each UAV's field knows only the trees
that UAV itself has had within the sensing radius (no sharing: its own memory of its own sensing), recomputed for
that UAV alone when its map grows.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from formation.config import GEODESIC_MAPS, EnvConfig
from formation.patterns import formation_offsets

PAD = 1.0
"""Margin of the grid around the forest box, the starts and the targets, m."""
BLOCKED_SLOPE = 5.0
"""Distance added per metre inside a tree's collision disc, m/m (leads the field out of it)."""


def region(env: EnvConfig, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The low corner (x, y) and the high corner of the grid: the forest box, every start and every target that
    the episode distribution can draw, widened by :data:`PAD`."""
    offsets = np.asarray(offsets, float)[:, :2]
    centre = np.asarray(env.start_center, float)[:2]
    lo = np.minimum(np.array([env.forest_x[0], env.forest_y[0]]), centre + offsets.min(0))
    lo = np.minimum(lo, centre + np.array([env.target_dx[0], env.target_dy[0]]) + offsets.min(0))
    hi = np.maximum(np.array([env.forest_x[1], env.forest_y[1]]), centre + offsets.max(0))
    hi = np.maximum(hi, centre + np.array([env.target_dx[1], env.target_dy[1]]) + offsets.max(0))
    return lo - PAD, hi + PAD


def distance_fields(trees: np.ndarray, targets: np.ndarray, radius: float, origin: np.ndarray,
                    shape: tuple[int, int], cell: float, band: float, cost: float) -> np.ndarray:
    """Each target's geodesic distance field around the trees (module docstring).

    Args:
        trees: tree axes (x, y) of one forest, m (no padding trees). Shape: (T, 2).
        targets: the UAVs' targets, m; only x and y are used. Shape: (N, 2) or (N, 3).
        radius: the axis distance below which a UAV collides, ``tree_radius + uav_radius``, m.
        origin: the (x, y) of cell (0, 0)'s centre, m; shape: (nx, ny) cells.
    Returns:
        Distances, m, indexed [uav, iy, ix] (x the last axis, as grid_sample reads it). Shape: (N, ny, nx), float32.
    """
    nx, ny = shape
    xs, ys = origin[0] + cell * np.arange(nx), origin[1] + cell * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys)  # (ny, nx)
    trees = np.asarray(trees, float).reshape(-1, 2)
    if len(trees):
        axis = np.sqrt(((gx[..., None] - trees[:, 0]) ** 2 + (gy[..., None] - trees[:, 1]) ** 2).min(-1))
    else:
        axis = np.full(gx.shape, np.inf)
    clearance = axis - radius
    free = clearance >= 0
    weight = 1.0 + cost * np.clip(1.0 - clearance / band, 0.0, 1.0) ** 2
    index = np.arange(nx * ny).reshape(ny, nx)
    rows, cols, vals = [], [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(0, ny - dy), slice(max(0, -dx), nx - max(0, dx)))
        b = (slice(dy, ny), slice(max(0, dx), nx - max(0, -dx)))
        both = free[a] & free[b]
        rows.append(index[a][both])
        cols.append(index[b][both])
        vals.append(cell * np.hypot(dx, dy) * 0.5 * (weight[a][both] + weight[b][both]))
    graph = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(nx * ny, nx * ny)).tocsr()
    targets = np.asarray(targets, float)[:, :2]
    ix = np.clip(np.round((targets[:, 0] - origin[0]) / cell).astype(int), 0, nx - 1)
    iy = np.clip(np.round((targets[:, 1] - origin[1]) / cell).astype(int), 0, ny - 1)
    dist = dijkstra(graph, directed=False, indices=index[iy, ix]).reshape(-1, ny, nx)
    finite = np.isfinite(dist)
    worst = dist[finite].max() if finite.any() else 0.0
    dist = np.where(finite, dist, worst + 10.0)  # cut-off pockets of free space: uphill everywhere
    if (~free).any() and free.any():
        depth, (near_y, near_x) = ndimage.distance_transform_edt(~free, return_indices=True)
        dist = np.where(free, dist, dist[:, near_y, near_x] + BLOCKED_SLOPE * cell * depth)
    return dist.astype(np.float32)


def grid_record(cell: float, band: float, cost: float, map: str = "forest") -> dict:
    """The fields' grid as a policy file's ``observe_route`` records it: ``map`` only when it is not the whole
    forest, so the files written before it read the same."""
    return {"cell": float(cell), "band": float(band), "cost": float(cost)} | ({"map": map} if map != "forest" else {})


class GeodesicFields:
    """Every UAV's field of every env, recomputed when the env's episode changes (and, over a sensed map, when the
    map grows); sampled in batch.

    Args:
        env: the task (its pattern and spacing place the formation, for the grid's region).
        cell, band, cost: the grid and the cost near trees (module docstring).
        map: ``forest`` (every tree), ``sensed`` (the trees the formation has sensed so far) or ``own`` (the trees
            each UAV has sensed so far; module docstring).
    """

    def __init__(self, env: EnvConfig, num_uavs: int, num_envs: int, device: torch.device | str, cell: float,
                 band: float, cost: float, map: str = "forest"):
        if map not in GEODESIC_MAPS:
            raise ValueError(f"map must be one of {GEODESIC_MAPS}, got {map!r}")
        self.env, self.cell, self.band, self.cost, self.map = env, cell, band, cost, map
        self.grid = grid_record(cell, band, cost, map)
        """What :class:`Route` records in a policy file."""
        self.known: torch.Tensor | None = None
        """Per env and tree slot, whether the map holds the tree: (E, T) bool with ``map="sensed"``; per env, UAV and
        tree slot, (E, N, T), with ``map="own"``."""
        self.recomputed = 0
        """Fields computed so far: an env's (all its UAVs' at once), or with ``map="own"`` one UAV's (a count, for
        the benchmarks)."""
        device = torch.device(device)
        lo, hi = region(env, np.asarray(formation_offsets(env.pattern, num_uavs, env.spacing), float))
        self.shape = (int(np.ceil((hi[0] - lo[0]) / cell)) + 1, int(np.ceil((hi[1] - lo[1]) / cell)) + 1)
        self.origin = lo
        nx, ny = self.shape
        self.fields = torch.zeros(num_envs, num_uavs, ny, nx, device=device)
        self.episode = torch.full((num_envs,), -1, dtype=torch.int64, device=device)
        """The episode each env's fields belong to (-1: none yet, or reset since)."""
        span = torch.tensor([cell * (nx - 1), cell * (ny - 1)], device=device)
        self._lo = torch.as_tensor(lo, dtype=torch.float32, device=device)
        self._span = span

    def forget(self, env_ids: torch.Tensor) -> None:
        """These envs' fields are recomputed at the next :meth:`update`."""
        self.episode[env_ids] = -1

    def update(self, sim) -> None:
        """Compute the fields of every env whose episode is not the one they were computed for, and over a sensed
        map those of every env (``sensed``) or UAV (``own``) whose map has just gained a tree (at the state's
        positions)."""
        st = sim.state
        new_episode = self.episode != st.episode
        envs, known, uavs = new_episode.nonzero().squeeze(-1), None, None
        if self.map != "forest":
            gap = st.pos[..., None, :2] - st.trees[:, None]
            sensed = (gap * gap).sum(-1) <= self.env.sense_radius ** 2  # (E, N, T): a UAV's axis distance in range
            if self.map == "sensed":
                sensed = sensed.any(1)  # what the formation shares, (E, T)
            if self.known is None:  # the simulator's tree slots, known at the first update
                self.known = torch.zeros_like(sensed)
            self.known[new_episode] = False
            grown = (sensed & ~self.known).any(-1)  # (E,) or (E, N)
            self.known |= sensed
            if self.map == "sensed":
                envs = (new_episode | grown).nonzero().squeeze(-1)
                known = self.known[envs]
            else:
                envs, uavs = (grown | new_episode[:, None]).nonzero(as_tuple=True)
                known = self.known[envs, uavs]
        self._compute(st, envs, known, uavs)
        self.episode[new_episode] = st.episode[new_episode]

    def _compute(self, st, envs: torch.Tensor, known: torch.Tensor | None, uavs: torch.Tensor | None) -> None:
        """The fields of these envs (``uavs`` None: every UAV's, over the env's map ``known`` (E', T) or the whole
        forest) or of one UAV per entry (``uavs``, over that UAV's map ``known`` (E', T))."""
        from formation.sim import PHANTOM

        if len(envs) == 0:
            return
        trees, targets = st.trees.contiguous()[envs].cpu().numpy(), st.targets.contiguous()[envs].cpu().numpy()
        if uavs is not None:
            targets = targets[np.arange(len(envs)), uavs.cpu().numpy()][:, None]
        keep = np.abs(trees).max(-1) < PHANTOM / 2
        if known is not None:
            keep &= known.cpu().numpy()
        radius = self.env.tree_radius + self.env.uav_radius
        fields = torch.from_numpy(np.stack([
            distance_fields(t[k], g, radius, self.origin, self.shape, self.cell, self.band, self.cost)
            for t, k, g in zip(trees, keep, targets, strict=True)])).to(self.fields.device)
        if uavs is None:
            self.fields[envs] = fields
        else:
            self.fields[envs, uavs] = fields[:, 0]
        self.recomputed += len(envs)

    def descent(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The geodesic distance at each UAV (E, N) and the unit horizontal direction down the field (E, N, 2).

        Sampled bilinearly at the position and one cell either side along x and y (a central difference); a UAV
        outside the grid gets distance 0 and direction 0 there (the caller falls back to the straight line).
        """
        e, n = pos.shape[:2]
        h = self.cell
        steps = torch.tensor([[0.0, 0.0], [h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]], device=pos.device)
        points = pos[..., :2].unsqueeze(2) + steps  # (E, N, 5, 2)
        grid = 2.0 * (points - self._lo) / self._span - 1.0
        values = torch.nn.functional.grid_sample(self.fields.reshape(e * n, 1, *self.fields.shape[2:]),
                                                 grid.reshape(e * n, 1, 5, 2), mode="bilinear",
                                                 padding_mode="border", align_corners=True).view(e, n, 5)
        grad = torch.stack((values[..., 1] - values[..., 2], values[..., 3] - values[..., 4]), -1) / (2 * h)
        inside = (grid.abs() <= 1.0).all(-1).all(-1)
        direction = -grad / grad.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        return torch.where(inside, values[..., 0], 0.0), torch.where(inside.unsqueeze(-1), direction, 0.0)


    def way(self, pos: torch.Tensor, to_target: torch.Tensor) -> torch.Tensor:
        """Each UAV's way to its target (E, N, 3): the descent direction times the geodesic distance, then the height
        difference of ``to_target``; ``to_target`` itself off the grid or on the target's cell."""
        along, direction = self.descent(pos)
        return torch.where((along == 0).unsqueeze(-1), to_target,
                           torch.cat((direction * along.unsqueeze(-1), to_target[..., 2:]), -1))


class Route:
    """What ``ppo.observe_route`` (ours, privileged) gives a policy: each UAV's way to its target along the geodesic,
    3 more inputs: :meth:`GeodesicFields.way` shortened to unit length beyond 1 m (the planner's goal term over
    ``k_target``). A policy that takes it knows the forest through its planner, as a UAV with a map and a global
    planner would, or, over a sensed map, the trees its formation has sensed so far (``own``: the trees that UAV has
    sensed itself); the paper's policies do not.

    Args:
        grid: the fields' ``{"cell", "band", "cost"}`` and, when not the whole forest, ``"map"`` (a policy file's
            ``observe_route`` records them).
        fields: fields of that grid already kept for the same simulator (a planner teacher's), shared instead of
            computed twice.
    """

    def __init__(self, env: EnvConfig, num_envs: int, num_uavs: int, device: torch.device | str, grid: dict,
                 fields: GeodesicFields | None = None):
        grid = grid_record(grid["cell"], grid["band"], grid["cost"], grid.get("map", "forest"))
        if fields is not None and fields.grid != grid:
            raise ValueError(f"shared fields of grid {fields.grid} for a route of grid {grid}")
        self.fields = fields or GeodesicFields(env, num_uavs, num_envs, device, **grid)
        self.grid = grid

    def reset(self, env_ids: torch.Tensor) -> None:
        self.fields.forget(env_ids)

    def features(self, sim) -> torch.Tensor:
        """(E, N, 3) for the simulator's current state."""
        self.fields.update(sim)
        pos = sim.state.pos.contiguous()
        way = self.fields.way(pos, sim.state.targets.contiguous() - pos)
        return way / way.norm(dim=-1, keepdim=True).clamp(min=1.0)


def route_grid(apf) -> dict:
    """The route's grid from an APF config's ``geodesic_*`` keys."""
    return grid_record(apf.geodesic_cell, apf.geodesic_band, apf.geodesic_cost, apf.geodesic_map)
