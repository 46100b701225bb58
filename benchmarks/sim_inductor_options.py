"""Interleaved A/B timing of the compiled simulator step under different inductor options.

    python benchmarks/sim_inductor_options.py '{"base": {}, "cpp": {"cpp_wrapper": true}}' [--envs 1024]
        [--blocks 20] [--threads 2]

Each variant is its own ``ForestSim`` whose step is compiled with ``torch.compile(..., options=...)``; blocks of
50 steps alternate between the variants, so a drift of the machine's speed hits all of them alike. Prints the
first step's time (the compile), then the median, first quartile and minimum ms per step, and whether each
variant's observation equals the first one's at the end (the options must not change results).
"""

from __future__ import annotations

import argparse
import json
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
    parser.add_argument("variants", help='JSON object: name -> inductor options, e.g. \'{"base": {}}\'')
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--blocks", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    try:
        variants = json.loads(args.variants)
    except json.JSONDecodeError as err:
        parser.error(f"variants is not JSON: {err}")
    if not isinstance(variants, dict) or not all(isinstance(v, dict) for v in variants.values()):
        parser.error("variants must be a JSON object of name -> options object")
    torch.set_num_threads(args.threads)
    acts = _actions(args.envs, EnvConfig().num_uavs)
    sims = {}
    with torch.inference_mode():
        for name, options in variants.items():
            sim = ForestSim(EnvConfig(), RewardConfig(), args.envs, compile="off")
            sim._step_t = torch.compile(kernels.sim_step_t, dynamic=False, options=options)
            start = time.perf_counter()
            sim.step(acts[0])
            print(f"{name}: first step (compile) {time.perf_counter() - start:.1f} s", flush=True)
            sims[name] = sim
        for sim in sims.values():
            for i in range(60):
                sim.step(acts[i % len(acts)])
        time.sleep(2)  # let inductor's compile workers go idle
        times: dict[str, list[float]] = {name: [] for name in sims}
        for _ in range(args.blocks):
            for name, sim in sims.items():
                start = time.perf_counter()
                for i in range(50):
                    sim.step(acts[i % len(acts)])
                times[name].append((time.perf_counter() - start) / 50 * 1e3)
    first = next(iter(sims.values())).obs
    for name, ms in times.items():
        q1 = statistics.quantiles(ms, n=4)[0] if len(ms) > 1 else ms[0]
        print(f"{name}: median {statistics.median(ms):.3f} ms/step, q25 {q1:.3f}, min {min(ms):.3f}; "
              f"observation equals the first variant's: {torch.equal(first, sims[name].obs)}")


if __name__ == "__main__":
    main()
