"""Can each UAV reach its target at all? A check on the forest alone, for the question whether a success rate is
out of the forest's reach rather than the controller's.

    python -m analysis.feasibility --episodes 1000 --seed 2     # the evaluation episodes of results/

The trees are vertical cylinders taller than the flight band, so the horizontal plane decides. A UAV collides with
a tree when its centre comes closer to the axis than ``tree_radius + uav_radius`` (SPEC 2). On a grid of ``cell``
m, a cell is free when its centre keeps ``margin`` m more than that from every axis, and a UAV's target is
reachable when the cells of its start and its target are 4-connected through free cells
(:func:`scipy.ndimage.label`). Two neighbouring free centres are joined by a segment that stays clear of the trees
(the chord of 0.02 m dips 0.2 mm toward a circle of radius 0.3 m, well inside the 5 mm margin), so *reachable*
proves that a collision-free path exists; *unreachable* only says that none keeps that margin on that grid. The
grid extends ``pad`` m past the trees, starts and targets, so paths around the forest count. Other UAVs and the
500-step limit are not part of the check (at 0.4 m/s per axis 500 steps fly at least 20 m).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import ndimage


def free_cells(trees: np.ndarray, radius: float, origin: np.ndarray, shape: tuple[int, int], cell: float
               ) -> np.ndarray:
    """Cells (i, j) at ``origin + cell * (i, j)`` whose centre is at least ``radius`` m from every tree axis.

    Args:
        trees: tree axes (x, y), m. Shape: (T, 2).
    Returns:
        Shape: ``shape``, bool.
    """
    free = np.ones(shape, bool)
    reach = int(np.ceil(radius / cell)) + 1
    offsets = np.arange(-reach, reach + 1)
    for x, y in np.asarray(trees, float):
        ci, cj = np.round((np.array([x, y]) - origin) / cell).astype(int)
        i, j = ci + offsets, cj + offsets
        i, j = i[(i >= 0) & (i < shape[0])], j[(j >= 0) & (j < shape[1])]
        if len(i) == 0 or len(j) == 0:
            continue
        cx, cy = origin[0] + cell * i, origin[1] + cell * j
        inside = (cx[:, None] - x) ** 2 + (cy[None, :] - y) ** 2 < radius**2
        free[np.ix_(i, j)] &= ~inside
    return free


def reachable(trees: np.ndarray, starts: np.ndarray, targets: np.ndarray, radius: float, margin: float = 0.005,
              cell: float = 0.02, pad: float = 1.5) -> np.ndarray:
    """Whether each UAV's target can be reached from its start without a tree collision (module docstring).

    Args:
        trees: tree axes (x, y), m. Shape: (T, 2).
        starts, targets: UAV positions, m; only x and y are used. Shape: (N, 2) or (N, 3).
        radius: the axis distance below which a UAV collides, ``tree_radius + uav_radius``, m.
    Returns:
        Shape: (N,), bool.
    """
    starts, targets = np.asarray(starts, float)[:, :2], np.asarray(targets, float)[:, :2]
    points = np.concatenate([np.asarray(trees, float).reshape(-1, 2), starts, targets])
    origin = points.min(0) - pad
    shape = tuple(np.ceil((points.max(0) + pad - origin) / cell).astype(int) + 1)
    labels, _ = ndimage.label(free_cells(trees, radius + margin, origin, shape, cell))

    def label(p: np.ndarray) -> np.ndarray:
        i, j = np.round((p - origin) / cell).astype(int).T
        return labels[i, j]

    a, b = label(starts), label(targets)
    return (a > 0) & (a == b)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=2, help="evaluation seed (results/ uses 2)")
    parser.add_argument("--split", default="eval", choices=("eval", "train"))
    parser.add_argument("--margin", type=float, default=0.005, help="clearance kept beyond a collision, m")
    parser.add_argument("--cell", type=float, default=0.02, help="grid cell, m")
    args = parser.parse_args()
    if args.episodes < 1 or args.margin < 0 or not 0 < args.cell <= 0.05:
        parser.error("needs --episodes >= 1, --margin >= 0 and 0 < --cell <= 0.05")
    from formation.config import RewardConfig
    from formation.sim import PHANTOM, ForestSim
    from runners import common

    common.register_configs()
    env = common.check_config(common.compose("evaluate", [])).env
    sim = ForestSim(env, RewardConfig(), args.episodes, device="cpu", split=args.split, seed=args.seed,
                    auto_reset=False)
    st = sim.state
    trees, starts, targets = (x.contiguous().numpy() for x in (st.trees, st.pos, st.targets))
    started = time.perf_counter()
    ok = np.stack([reachable(t[np.abs(t).max(1) < PHANTOM / 2], s, g, env.tree_radius + env.uav_radius,
                             args.margin, args.cell) for t, s, g in zip(trees, starts, targets, strict=True)])
    blocked = np.flatnonzero(~ok.all(1))
    print(f"{args.split} seed {args.seed}, {args.episodes} episodes, {env.num_trees} trees, margin {args.margin} m, "
          f"cell {args.cell} m ({time.perf_counter() - started:.0f} s)")
    print(f"every UAV's target reachable: {args.episodes - len(blocked)} episodes; some UAV's not: {len(blocked)} "
          f"({int((~ok).sum())} UAVs)" + (f", episodes {blocked[:20].tolist()}" if len(blocked) else ""))


if __name__ == "__main__":
    main()
