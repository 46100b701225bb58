"""Time of one APF step (``APF.act``) compiled as in training against eager, and the first call of a second
compiled instance, built outside inference mode as training builds its APFs (a recompile would take a
fraction of a second even from inductor's cache).

    python benchmarks/apf_step.py [--envs 1024] [--calls 200] [--threads 2]

Both APFs act on the same simulator state, in blocks of 50 calls that alternate between them, after 20 warm-up
steps; prints the median ms per call of each.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from formation.apf import APF  # noqa: E402
from formation.config import Config  # noqa: E402
from formation.sim import ForestSim  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = Config()
    sim = ForestSim(cfg.env, cfg.reward, args.envs, seed=3)
    apfs = {mode: APF(cfg.apf, cfg.env, args.envs, sim.num_uavs, sim.device, compile=mode) for mode in ("on", "off")}
    times: dict[str, list[float]] = {mode: [] for mode in apfs}
    with torch.inference_mode():
        for _ in range(20):
            sim.step(apfs["off"].act(sim))
            apfs["on"].act(sim)
        for _ in range(max(1, args.calls // 50)):
            for mode, apf in apfs.items():
                start = time.perf_counter()
                for _ in range(50):
                    apf.act(sim)
                times[mode].append((time.perf_counter() - start) / 50 * 1e3)
    # built outside inference mode, as the chain and the evaluation build theirs
    second = APF(cfg.apf, cfg.env, args.envs, sim.num_uavs, sim.device, compile="on")
    with torch.inference_mode():
        start = time.perf_counter()
        second.act(sim)
        first_call = time.perf_counter() - start
    print(f"APF step, {args.envs} envs x {sim.num_uavs} UAVs, {args.threads} threads: compiled "
          f"{statistics.median(times['on']):.2f} ms, eager {statistics.median(times['off']):.2f} ms; "
          f"first call of a second compiled instance {first_call * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
