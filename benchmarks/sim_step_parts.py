"""Time per simulator step and how much of it is layout sampling (the forests of the envs that reset).

    python benchmarks/sim_step_parts.py [--envs 1024] [--steps 400] [--threads 2]

The production step (``ForestSim.step``, compiled), random actions uniform in [-0.5, 0.5] m/s as in
``sim_throughput.py`` (about 2.6% of the envs crash and reset each step), after 60 warm-up steps. Prints ms per
step, UAV-steps/s, the ms per step spent in ``LayoutQueue._sample`` and the resets per step.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.sim_throughput import _actions  # noqa: E402
from formation import kernels  # noqa: E402
from formation.config import EnvConfig, RewardConfig  # noqa: E402
from formation.sim import ForestSim  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sim = ForestSim(EnvConfig(), RewardConfig(), args.envs, compile="on")
    acts = _actions(args.envs, sim.num_uavs)
    sampling = [0.0]
    sample = kernels.LayoutQueue._sample

    def timed(self, *a):
        start = time.perf_counter()
        out = sample(self, *a)
        sampling[0] += time.perf_counter() - start
        return out

    kernels.LayoutQueue._sample = timed
    with torch.inference_mode():
        for i in range(60):
            sim.step(acts[i % len(acts)])
        time.sleep(2)  # let inductor's compile workers go idle
        sampling[0], resets = 0.0, 0
        start = time.perf_counter()
        for i in range(args.steps):
            resets += int(sim.step(acts[i % len(acts)]).done.sum())
        elapsed = time.perf_counter() - start
    n = args.steps
    print(f"{args.envs} envs, {args.threads} threads: {elapsed / n * 1e3:.3f} ms/step, "
          f"{args.envs * sim.num_uavs * n / elapsed / 1e6:.2f} M UAV-steps/s; layout sampling "
          f"{sampling[0] / n * 1e3:.3f} ms/step; {resets / n:.1f} resets/step")


if __name__ == "__main__":
    main()
