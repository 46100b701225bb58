"""The compiled step called through TorchDynamo (``torch.compile``) against the same graph called directly
(:class:`formation.direct.DirectCall`, what ``ForestSim`` does), timed in one process.

    python benchmarks/sim_direct.py [--envs 1024] [--threads 2] [--blocks 20] [--steps 150]

Two simulators of the same seed take the same random actions (as in ``sim_throughput.py``); blocks of ``--steps``
steps alternate between them, the first of each pair switching sides, so a drift of the machine's speed hits both
alike. Prints each one's first steps (the compile, or inductor's disk cache), the median ms per step and
UAV-steps/s of each, in how many pairs the direct call was faster, and whether the two simulators' states and
observations are the same at the end (they must be, bit for bit).
"""

from __future__ import annotations

import argparse
import statistics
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
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--blocks", type=int, default=20, help="blocks per variant")
    parser.add_argument("--steps", type=int, default=150, help="steps per block")
    args = parser.parse_args()
    for name in ("envs", "threads", "blocks", "steps"):
        if getattr(args, name) < 1:
            sys.exit(f"--{name} must be at least 1")
    torch.set_num_threads(args.threads)
    env, reward = EnvConfig(), RewardConfig()
    sims = {"dynamo": ForestSim(env, reward, args.envs, compile="on"),
            "direct": ForestSim(env, reward, args.envs, compile="on")}
    sims["dynamo"]._step_t = torch.compile(kernels.sim_step_t, dynamic=False)
    acts = _actions(args.envs, sims["direct"].num_uavs)

    def block(sim: ForestSim, steps: int) -> float:
        start = time.perf_counter()
        for i in range(steps):
            sim.step(acts[i % len(acts)])
        return (time.perf_counter() - start) / steps

    times: dict[str, list[float]] = {name: [] for name in sims}
    with torch.inference_mode():
        for name, sim in sims.items():
            print(f"{name}: first 3 steps {block(sim, 3) * 3:.1f} s (compile or cache)", flush=True)
            block(sim, 60)
        time.sleep(2)  # let inductor's compile workers go idle
        for k in range(args.blocks):
            for name in (("dynamo", "direct") if k % 2 else ("direct", "dynamo")):
                times[name].append(block(sims[name], args.steps))
    for name, ts in times.items():
        med = statistics.median(ts)
        rate = args.envs * sims[name].num_uavs / med / 1e6
        print(f"{name:>7}: median {1e3 * med:.3f} ms/step, {rate:.2f} M UAV-steps/s")
    faster = sum(d < y for d, y in zip(times["direct"], times["dynamo"], strict=True))
    print(f"direct faster in {faster} of {args.blocks} pairs")
    a, b = sims["dynamo"], sims["direct"]
    same = torch.equal(a.obs, b.obs) and all(torch.equal(getattr(a.state, f), getattr(b.state, f))
                                             for f in ("pos", "vel", "path_cost", "term_sums", "tree_idx"))
    print(f"states and observations the same: {same}")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
