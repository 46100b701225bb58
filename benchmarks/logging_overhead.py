"""What the rollout logs cost: the same APF evaluation with and without rollouts.mcap and rollouts.rrd.

    python benchmarks/logging_overhead.py                  # 1000 episodes, 3 repeats each, in one process
    python benchmarks/logging_overhead.py --episodes 200 --repeats 1
    python benchmarks/logging_overhead.py --mcap-compression small  # the smaller, slower MCAP chunks

Prints the wall time of each variant (median of the repeats, unlogged and logged runs alternating; a warm-up run
comes first; the first logged run also imports mcap and rerun, about 0.7 s) with the share of CPU time the
hypervisor stole during each run (:func:`formation.host.steal_share`), the overhead of logging in percent, and
the size of both files. The target (issue): logging adds at most 50% to the evaluation's wall time, and the two
files stay under about 100 MB for 1000 episodes.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation import host  # noqa: E402
from formation.rollouts import MCAP_NAME, RRD_NAME, ZSTD_SETTINGS, RolloutRecorder, RolloutWriter, World  # noqa: E402
from runners import common  # noqa: E402
from runners.evaluate import pilots_for, run_episodes  # noqa: E402


class _Timed(RolloutRecorder):
    """The recorder, with the time spent writing at the end of each batch added up."""

    writing = 0.0

    def end_batch(self, sim, rows):
        start = time.perf_counter()
        super().end_batch(sim, rows)
        _Timed.writing += time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--batch-size", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--mcap-compression", choices=sorted(ZSTD_SETTINGS), default="fast",
                        help="zstd setting of the MCAP chunks (eval.mcap_compression)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    common.register_configs()
    cfg = common.check_config(common.compose("evaluate", [
        f"eval.episodes={args.episodes}", f"eval.batch_size={args.batch_size}", "eval.progress=false"]))
    factory = pilots_for(cfg, "apf")
    plain, logged, sizes, writing, steal = [], [], {}, [], {"plain": [], "logged": []}
    run_episodes(cfg, factory)  # warm-up
    for _ in range(args.repeats):
        start, ticks = time.perf_counter(), host.cpu_ticks()
        run_episodes(cfg, factory)
        plain.append(time.perf_counter() - start)
        steal["plain"].append(host.steal_share(ticks))
        with tempfile.TemporaryDirectory() as tmp:
            _Timed.writing = 0.0
            start, ticks = time.perf_counter(), host.cpu_ticks()
            with RolloutWriter(Path(tmp), World.from_env(cfg.env), {"config": ""},
                               mcap_compression=args.mcap_compression) as writer:
                run_episodes(cfg, factory, _Timed(writer, cfg.eval.seed, cfg.eval.split))
            logged.append(time.perf_counter() - start)
            steal["logged"].append(host.steal_share(ticks))
            writing.append(_Timed.writing)
            sizes = {name: (Path(tmp) / name).stat().st_size / 1e6 for name in (MCAP_NAME, RRD_NAME)}
    a, b = statistics.median(plain), statistics.median(logged)
    print(f"# {host.describe()}")
    print(f"episodes {args.episodes}, batch {args.batch_size}, torch threads {torch.get_num_threads()}, "
          f"repeats {args.repeats}, MCAP compression {args.mcap_compression}")
    print(f"  without logs  {a:7.2f} s   (runs: {', '.join(f'{t:.2f}' for t in plain)}; hypervisor steal "
          f"{', '.join(host.steal_text(x) for x in steal['plain'])})")
    print(f"  with logs     {b:7.2f} s   (runs: {', '.join(f'{t:.2f}' for t in logged)}; "
          f"writing at batch ends {statistics.median(writing):.2f} s; steal "
          f"{', '.join(host.steal_text(x) for x in steal['logged'])})")
    paired = [100 * (lg - pl) / pl for pl, lg in zip(plain, logged, strict=True)]
    print(f"  overhead      {100 * (b - a) / a:7.1f} %   (target: at most 50 %; each repeat against the unlogged run "
          f"just before it: {', '.join(f'{p:.0f}' for p in paired)} %)")
    print(f"  rollouts.mcap {sizes[MCAP_NAME]:7.1f} MB")
    print(f"  rollouts.rrd  {sizes[RRD_NAME]:7.1f} MB")
    print(f"  together      {sum(sizes.values()):7.1f} MB   (target: about 100 MB for 1000 episodes)")


if __name__ == "__main__":
    main()
