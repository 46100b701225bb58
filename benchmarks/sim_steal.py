"""How much of the simulator's speed on this machine is the machine's neighbours: the compiled step timed in
blocks, each beside the share of CPU time the hypervisor stole during it.

    python benchmarks/sim_steal.py [--envs 1024] [--threads 2] [--blocks 25] [--steps 400] [--plot steal.png]

The production step (``ForestSim.step``, compiled, random actions as in ``sim_throughput.py``) runs ``--blocks``
blocks of ``--steps`` steps (about a second each at 1024 envs) after a warm-up. For each block it prints ms per
step, UAV-steps/s and the steal (:func:`formation.host.steal_share`: the time the virtual CPUs were ready to run
while the hypervisor ran another guest, from ``/proc/stat``). Then the median over all blocks, the median over the
blocks with at most ``--quiet`` steal (default 2%), and Spearman's rank correlation between steal and speed
(scipy). On a shared virtual machine the first median says what an hour of it gives, the second what the code
does when the machine is its own. ``--plot`` saves the blocks as a scatter (matplotlib).

``--processes K`` runs the blocks in K fresh processes, one after another (each its own simulator, its compiled code
loaded from inductor's disk cache), and adds each process's median and a one-way analysis of variance of the
blocks' speeds between processes (scipy's ``f_oneway``) with the share of the variance that lies between them
(the intraclass correlation). On this machine consecutive processes, seconds apart, have differed more than the blocks
within one (72% of the variance between them in one run, 6% in the next), so one process's figure can be far from the
next one's (the processes run one after another, so this cannot tell a process's own effect, such as where its memory
lies, from the host's drift between them)."""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.sim_throughput import _actions  # noqa: E402
from formation import host  # noqa: E402
from formation.config import EnvConfig, RewardConfig  # noqa: E402
from formation.sim import ForestSim  # noqa: E402


def blocks(num_envs: int, count: int, steps: int) -> list[tuple[float, float | None]]:
    """(UAV-steps/s, steal share) of each block of ``steps`` compiled steps, after 60 warm-up steps."""
    sim = ForestSim(EnvConfig(), RewardConfig(), num_envs, compile="on")
    acts = _actions(num_envs, sim.num_uavs)
    out = []
    with torch.inference_mode():
        for i in range(60):
            sim.step(acts[i % len(acts)])
        time.sleep(2)  # let inductor's compile workers go idle
        for _ in range(count):
            ticks, start = host.cpu_ticks(), time.perf_counter()
            for i in range(steps):
                sim.step(acts[i % len(acts)])
            rate = num_envs * sim.num_uavs * steps / (time.perf_counter() - start)
            out.append((rate, host.steal_share(ticks)))
            print(f"  {1e3 * num_envs * sim.num_uavs / rate:7.3f} ms/step  {rate / 1e6:6.2f} M UAV-steps/s  "
                  f"steal {host.steal_text(out[-1][1]):>6}", flush=True)
    return out


def in_processes(args: argparse.Namespace) -> list[list[tuple[float, float | None]]]:
    """The blocks of each of ``args.processes`` child processes, run one after another."""
    groups = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.processes):
            out = Path(tmp) / f"rows{i}.json"
            cmd = [sys.executable, str(Path(__file__).resolve()), "--envs", str(args.envs), "--threads",
                   str(args.threads), "--blocks", str(args.blocks), "--steps", str(args.steps), "--rows-json", str(out)]
            print(f"process {i + 1} of {args.processes}:", flush=True)
            subprocess.run(cmd, check=True, stdout=sys.stdout, stderr=sys.stderr)
            groups.append([tuple(row) for row in json.loads(out.read_text())])
    return groups


def between(groups: list[list[tuple[float, float | None]]]) -> None:
    """Print each process's median and how much of the blocks' spread lies between the processes."""
    from scipy.stats import f_oneway

    medians = [statistics.median(r for r, _ in g) for g in groups]
    for i, (g, m) in enumerate(zip(groups, medians, strict=True)):
        steal = [s for _, s in g if s is not None]
        print(f"process {i + 1}: median {m / 1e6:.2f} M (min {min(r for r, _ in g) / 1e6:.2f}, max "
              f"{max(r for r, _ in g) / 1e6:.2f}); median steal "
              f"{host.steal_text(statistics.median(steal)) if steal else '-'}")
    print(f"median of the {len(groups)} processes' medians: {statistics.median(medians) / 1e6:.2f} M "
          f"(min {min(medians) / 1e6:.2f}, max {max(medians) / 1e6:.2f})")
    size = len(groups[0])
    if size < 2:
        return
    test = f_oneway(*[[r / 1e6 for r, _ in g] for g in groups])
    within = statistics.mean(statistics.variance([r / 1e6 for r, _ in g]) for g in groups)
    means = [statistics.mean(r / 1e6 for r, _ in g) for g in groups]
    between_var = max(0.0, statistics.variance(means) - within / size)  # the spread of the means less its noise
    share = between_var / (between_var + within)
    print(f"between processes: F = {test.statistic:.1f} (p = {test.pvalue:.1e}); share of the blocks' variance "
          f"between processes (intraclass correlation) {share:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--blocks", type=int, default=25)
    parser.add_argument("--steps", type=int, default=400, help="steps per block")
    parser.add_argument("--quiet", type=float, default=0.02, help="steal share at most which a block counts as quiet")
    parser.add_argument("--plot", type=Path, default=None, help="save a scatter of speed against steal here")
    parser.add_argument("--processes", type=int, default=1, help="run the blocks in this many fresh processes")
    parser.add_argument("--rows-json", type=Path, default=None, help=argparse.SUPPRESS)  # a child's blocks go here
    args = parser.parse_args()
    if args.blocks < 1 or args.steps < 1 or args.processes < 1:
        parser.error("--blocks, --steps and --processes must be at least 1")
    if host.cpu_ticks() is None:
        parser.error("no /proc/stat here: the steal cannot be read on this system")
    torch.set_num_threads(args.threads)
    print(f"# {host.describe()}, {args.threads} threads, {args.envs} envs, {args.steps} steps per block"
          + (f", {args.processes} processes" if args.processes > 1 else ""), flush=True)
    if args.processes > 1:
        groups = in_processes(args)
        rows = [row for group in groups for row in group]
        between(groups)
    else:
        rows = blocks(args.envs, args.blocks, args.steps)
    if args.rows_json is not None:
        args.rows_json.write_text(json.dumps(rows))
        return
    rates = [r for r, _ in rows]
    quiet = [r for r, s in rows if s is not None and s <= args.quiet]
    measured = [(r, s) for r, s in rows if s is not None]
    print(f"all {len(rows)} blocks: median {statistics.median(rates) / 1e6:.2f} M UAV-steps/s "
          f"(min {min(rates) / 1e6:.2f}, max {max(rates) / 1e6:.2f}); median steal "
          f"{host.steal_text(statistics.median(s for _, s in measured)) if measured else '-'}")
    if quiet:
        print(f"{len(quiet)} blocks with steal <= {100 * args.quiet:.0f}%: median "
              f"{statistics.median(quiet) / 1e6:.2f} M (min {min(quiet) / 1e6:.2f}, max {max(quiet) / 1e6:.2f})")
    else:
        print(f"no block with steal <= {100 * args.quiet:.0f}%")
    if len(measured) >= 3 and len({s for _, s in measured}) > 1:
        from scipy.stats import spearmanr

        rho = spearmanr([s for _, s in measured], [r for r, _ in measured])
        print(f"Spearman's rho between steal and speed: {rho.statistic:+.2f} (p = {rho.pvalue:.1e})")
    if args.plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.scatter([100 * s for _, s in measured], [r / 1e6 for r, _ in measured], s=14)
        ax.axhline(5.0, color="grey", lw=0.8, ls="--", label="issue's target, 5 M")
        ax.set_xlabel("CPU time stolen by the hypervisor during the block, %")
        ax.set_ylabel("M UAV-steps/s")
        ax.set_title(f"compiled step, {args.envs} envs, {args.threads} threads", fontsize=9)
        ax.legend(fontsize=8)
        fig.tight_layout()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=120)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
