"""Soak test: many evaluation episodes with rollout logging, in chunks; memory must stay flat.

    python benchmarks/soak.py                       # 100,000 APF episodes, logged, 1000 per batch
    python benchmarks/soak.py --episodes 5000       # a short check
    python benchmarks/soak.py --no-log              # without the MCAP / RRD writers

The episodes run in chunks of ``--chunk`` (one ``formation.evaluate.run_episodes`` call each, batches of
``--batch``, chunk k on evaluation seed k so that no episode repeats). With logging, every chunk writes its
``rollouts.mcap`` and ``rollouts.rrd`` (``formation.rollouts``) into a temporary dir, deleted after the chunk.
After the first and the last chunk the script prints the peak RSS (``getrusage``: the high-water mark) and the
current RSS (``/proc/self/statm``); it exits 1 if the peak grew by more than ``--tolerance`` (default 10%)
between the two, i.e. if memory is not flat. Not part of the test suite: 100,000 episodes take about an hour.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation.apf import APF  # noqa: E402
from formation.config import Config  # noqa: E402
from formation.controllers import Pilots  # noqa: E402
from formation.evaluate import run_episodes  # noqa: E402


def peak_rss_mib() -> float:
    """The process's peak resident set size so far, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def current_rss_mib() -> float:
    """The process's resident set size now, MiB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def run_chunk(cfg: Config, log: bool) -> int:
    """One chunk of episodes (with rollout files in a temporary dir, deleted afterwards); episodes run."""

    def apf(sim):
        return Pilots(sim.num_uavs, APF(cfg.apf, cfg.env, sim.num_envs, sim.num_uavs, sim.device))

    if not log:
        return len(run_episodes(cfg, apf))
    from formation.rollouts import RolloutRecorder, RolloutWriter, World, run_metadata

    out = Path(tempfile.mkdtemp(prefix="soak-"))
    try:
        with RolloutWriter(out, World.from_env(cfg.env), run_metadata("", "soak")) as writer:
            rows = run_episodes(cfg, apf, RolloutRecorder(writer, cfg.eval.seed, cfg.eval.split))
        return len(rows)
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=100_000)
    parser.add_argument("--chunk", type=int, default=5000, help="episodes per run_episodes call")
    parser.add_argument("--batch", type=int, default=1000, help="envs stepped together")
    parser.add_argument("--max-steps", type=int, default=500, help="episode step limit (env.max_steps)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-log", action="store_true", help="no MCAP / RRD writing")
    parser.add_argument("--tolerance", type=float, default=0.10, help="allowed growth of the peak RSS")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = Config()
    cfg.env.max_steps = args.max_steps
    cfg.eval.batch_size, cfg.eval.progress = args.batch, False
    chunks = max(1, -(-args.episodes // args.chunk))
    started = time.time()
    done = 0
    first = None
    for k in range(chunks):
        cfg.eval.episodes = min(args.chunk, args.episodes - done)
        cfg.eval.seed = k
        done += run_chunk(cfg, not args.no_log)
        peak, now = peak_rss_mib(), current_rss_mib()
        if k == 0:
            first = peak
            print(f"after chunk 1 ({done:,} episodes): peak RSS {peak:.0f} MiB, current {now:.0f} MiB", flush=True)
        elif (k + 1) % 5 == 0:
            print(f"  {done:,} episodes, {time.time() - started:.0f} s: peak RSS {peak:.0f} MiB, current "
                  f"{now:.0f} MiB", flush=True)
    peak, now = peak_rss_mib(), current_rss_mib()
    wall = time.time() - started
    print(f"after chunk {chunks} ({done:,} episodes, {wall:.0f} s, {done / wall:.0f} episodes/s, logging "
          f"{'off' if args.no_log else 'on'}): peak RSS {peak:.0f} MiB, current {now:.0f} MiB")
    growth = peak / first - 1
    print(f"peak RSS growth from the first chunk to the last: {growth:+.1%} (tolerance {args.tolerance:.0%})")
    sys.exit(0 if growth <= args.tolerance else 1)


if __name__ == "__main__":
    main()
