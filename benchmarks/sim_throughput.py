"""Simulator throughput in UAV-steps/s (num_envs x num_uavs x steps / seconds), printed as a markdown table.

Rows: num_envs x torch threads. Columns:
- ``compiled``: the production step, ``ForestSim.step(actions)`` with ``compile="on"`` (one graph per shape),
  including the observation refresh and the reset of finished envs;
- ``eager``: the same step without torch.compile;
- ``naive``: :class:`formation.naive.NaiveForestSim` (sqrt distances, every tree, sorts), eager;
- ``reference``: the numpy reference (``formation/reference.py``), one env at a time in a Python loop
  (step + observation; a few envs and steps only: it does not depend on num_envs);
- ``steal``: the share of the machine's CPU time its hypervisor gave to other guests during the compiled column's
  timed runs (the eager column's with ``--no-compile``), from ``/proc/stat``: on a shared virtual machine a run
  with steal above a few percent measures the neighbours as much as the step.

Actions are uniform random in [-0.5, 0.5] m/s per axis (so some are clipped and UAVs crash now and then:
about 2% of the envs end an episode each step and are reset). Each figure is the median of ``--repeats``
timed runs (each about ``--run-seconds``, 0.25 s) after a warm-up (``--warmup-seconds``, 0.5 s; for the compiled
column after ``--settle`` seconds, 2, of sleep that let the compile workers go idle). Compile time (first call,
per shape and thread count) is reported apart; inductor caches compiled code on disk, so a second run of this script
compiles much faster.

    .venv/bin/python benchmarks/sim_throughput.py            # full table, a few minutes
    .venv/bin/python benchmarks/sim_throughput.py --quick    # 64 and 1024 envs, 2 threads
    .venv/bin/python benchmarks/sim_throughput.py --exactness 2000   # also: K-nearest path check vs all trees
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from formation import host, kernels, reference  # noqa: E402
from formation.config import EnvConfig, RewardConfig  # noqa: E402
from formation.naive import NaiveForestSim  # noqa: E402
from formation.sim import ForestSim  # noqa: E402


def _actions(num_envs: int, num_uavs: int, count: int = 8) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    return [torch.rand(num_envs, num_uavs, 3, generator=gen) - 0.5 for _ in range(count)]


def time_sim(sim: ForestSim, repeats: int, run_seconds: float = 0.25, warmup_seconds: float = 0.5,
             settle: float = 0.0) -> tuple[float, float, float | None, int]:
    """(median UAV-steps/s, seconds of the first two calls, the share of CPU time the hypervisor stole during the
    timed runs (:func:`formation.host.steal_share`), steps per timed run).

    The first two calls compile (a fresh state, then one holding the inference tensors of a step); ``settle``
    seconds of sleep after them let inductor's compile workers go idle. A warm-up of ``warmup_seconds`` (at least
    3 steps) follows, whose pace sets the steps of each timed run so that it lasts about ``run_seconds``."""
    acts = _actions(sim.num_envs, sim.num_uavs)
    with torch.inference_mode():
        start = time.perf_counter()
        sim.step(acts[0])
        sim.step(acts[1])
        first = time.perf_counter() - start
        if settle:
            time.sleep(settle)
        done, start = 0, time.perf_counter()
        while done < 3 or time.perf_counter() - start < warmup_seconds:
            sim.step(acts[done % len(acts)])
            done += 1
        steps = max(3, round(run_seconds * done / (time.perf_counter() - start)))
        rates, ticks = [], host.cpu_ticks()
        for _ in range(repeats):
            start = time.perf_counter()
            for i in range(steps):
                sim.step(acts[i % len(acts)])
            rates.append(sim.num_envs * sim.num_uavs * steps / (time.perf_counter() - start))
    return statistics.median(rates), first, host.steal_share(ticks), steps


def time_reference(env: EnvConfig, reward: RewardConfig, envs: int, steps: int, repeats: int) -> float:
    """UAV-steps/s of the numpy reference, one env at a time: step + observation."""
    sim = ForestSim(env, reward, envs)
    st = {k: v.numpy().astype(np.float64) for k, v in sim.state_dict().items()}
    offsets = sim.offsets.numpy().astype(np.float64)
    acts = [a.numpy().astype(np.float64) for a in _actions(envs, env.num_uavs)]
    rates = []
    for _ in range(repeats):
        pos, vel, leader = st["pos"].copy(), st["vel"].copy(), st["leader"].copy()
        start = time.perf_counter()
        for t in range(steps):
            for e in range(envs):
                out = reference.step(pos[e], acts[t % len(acts)][e], st["targets"][e], st["trees"][e], leader[e],
                                     st["leader_target"][e], offsets, env, reward)
                pos[e], vel[e], leader[e] = out.new_pos, out.velocity, out.leader
                reference.observation(pos[e], vel[e], st["targets"][e], st["trees"][e], leader[e], offsets, env)
        rates.append(envs * env.num_uavs * steps / (time.perf_counter() - start))
    return statistics.median(rates)


def exactness(env: EnvConfig, reward: RewardConfig, num_envs: int, steps: int) -> dict[str, float]:
    """Random flights: how often the path check against the K nearest trees differs from a check of all."""
    sim = ForestSim(env, reward, num_envs, seed=7)
    prm = sim.params
    s = kernels.sample_fractions(prm.path_samples, sim.device)
    counts = {"uav_steps": 0, "clearance_differs": 0, "reward_or_collision_differs": 0, "not_provably_exact": 0}
    acts = _actions(num_envs, sim.num_uavs, 16)
    with torch.inference_mode():
        for t in range(steps):
            st = sim.state
            vel, _ = kernels.clip_action(acts[t % len(acts)], prm.max_speed, prm.ball)
            new = st.pos + prm.dt * vel
            near = kernels.tree_path_clearance(st.pos, new, st.trees, st.tree_idx, s, prm.tree_radius,
                                               prm.tree_height)
            full = kernels.tree_path_clearance(st.pos, new, st.trees, None, s, prm.tree_radius, prm.tree_height)
            live = (~sim.finished).view(-1, 1)
            bands = (prm.near_band, prm.danger_band, prm.near_penalty, prm.danger_penalty)
            differs = (near != full).any(-1) & live
            decision = ((kernels.obstacle_penalty(near, *bands) != kernels.obstacle_penalty(full, *bands))
                        | ((near < prm.uav_radius).any(-1) != (full < prm.uav_radius).any(-1))) & live
            provable = kernels.path_check_exact(st.pos, new, st.trees, st.tree_idx)
            counts["uav_steps"] += int(live.sum()) * sim.num_uavs
            counts["clearance_differs"] += int(differs.sum())
            counts["reward_or_collision_differs"] += int(decision.sum())
            counts["not_provably_exact"] += int((~provable & live).sum())
            sim.step(acts[t % len(acts)])
    return counts


def _fmt(rate: float | None) -> str:
    return "-" if rate is None else f"{rate / 1e6:.3f} M"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="64 and 1024 envs, 2 threads only")
    parser.add_argument("--envs", type=int, nargs="*", default=None, help="num_envs values")
    parser.add_argument("--threads", type=int, nargs="*", default=None, help="torch thread counts")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--run-seconds", type=float, default=0.25, help="about how long each timed run lasts")
    parser.add_argument("--warmup-seconds", type=float, default=0.5, help="untimed steps before the timed runs")
    parser.add_argument("--settle", type=float, default=2.0,
                        help="seconds of sleep after compiling, before the warm-up (inductor's workers go idle)")
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled column")
    parser.add_argument("--no-naive", action="store_true", help="skip the naive column")
    parser.add_argument("--exactness", type=int, default=0, metavar="STEPS",
                        help="also measure the K-nearest path check against all trees over STEPS steps of 1024 envs")
    args = parser.parse_args()
    if args.repeats < 1 or args.run_seconds <= 0 or args.warmup_seconds < 0 or args.settle < 0:
        parser.error("--repeats must be at least 1, --run-seconds positive, --warmup-seconds and --settle not negative")
    envs = args.envs or ([64, 1024] if args.quick else [1, 64, 256, 1024, 4096])
    threads = args.threads or ([2] if args.quick else [1, 2])
    env, reward = EnvConfig(), RewardConfig()
    print(f"# {host.describe()}", flush=True)
    rows, compile_times = [], []
    for num_threads in threads:
        torch.set_num_threads(num_threads)
        ref = time_reference(env, reward, envs=4, steps=3, repeats=3)
        for num_envs in envs:
            row = {"envs": num_envs, "threads": num_threads, "reference": ref}
            timing = {"repeats": args.repeats, "run_seconds": args.run_seconds, "warmup_seconds": args.warmup_seconds}
            if not args.no_compile:
                sim = ForestSim(env, reward, num_envs, compile="on")
                row["compiled"], first, row["steal"], row["steps"] = time_sim(sim, settle=args.settle, **timing)
                compile_times.append((num_envs, num_threads, first))
            row["eager"], _, eager_steal, _ = time_sim(ForestSim(env, reward, num_envs), **timing)
            row.setdefault("steal", eager_steal)
            if not args.no_naive:
                row["naive"], _, _, _ = time_sim(NaiveForestSim(env, reward, num_envs), **timing)
            rows.append(row)
            print("  " + ", ".join(f"{k}={_fmt(v) if k != 'steal' and isinstance(v, float) else v}"
                                   for k, v in row.items() if k != "steal")
                  + f", steal={host.steal_text(row['steal'])}", flush=True)
    print("\nUAV-steps/s (num_envs x 9 UAVs x steps / s), median of", args.repeats, "runs, random actions; steal: the "
          "share of CPU time the hypervisor took during the first column's timed runs (/proc/stat):\n")
    print("| num_envs | threads | compiled | eager | naive | numpy reference | steal |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['envs']} | {r['threads']} | {_fmt(r.get('compiled'))} | {_fmt(r.get('eager'))} | "
              f"{_fmt(r.get('naive'))} | {_fmt(r['reference'])} | {host.steal_text(r['steal'])} |")
    if compile_times:
        print("\nFirst two calls of the compiled step (compile, or load from the inductor cache), s:\n")
        print("| num_envs | threads | first two calls, s |")
        print("|---:|---:|---:|")
        for num_envs, num_threads, first in compile_times:
            print(f"| {num_envs} | {num_threads} | {first:.1f} |")
    if args.exactness:
        torch.set_num_threads(max(threads))
        counts = exactness(env, reward, 1024, args.exactness)
        total = counts["uav_steps"]
        print(f"\nK-nearest path check vs all trees, {args.exactness} steps x 1024 envs, {total} UAV-steps:")
        for key in ("clearance_differs", "reward_or_collision_differs", "not_provably_exact"):
            print(f"- {key}: {counts[key]} ({100 * counts[key] / max(total, 1):.4f}%)")


if __name__ == "__main__":
    main()
