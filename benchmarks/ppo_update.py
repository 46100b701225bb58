"""Seconds per rsl-rl PPO update with the Adam training uses (multi-tensor) against torch's CPU default (a loop).

    python benchmarks/ppo_update.py [--envs 1024] [--repeats 10] [--threads 2]

One chain stage as ``train_throughput.py`` builds it (UAV 4 learns, 8 compiled APF teammates, 24 steps per env,
5 epochs x 4 mini-batches, [64, 64]). One rollout is collected, then the update runs on it ``--repeats`` times
for each optimizer setting, alternating between them (the weights, Adam's moments and the random draw of the
mini-batches are restored before each), so that this machine's drift between runs falls on both alike. Prints
the median seconds per update of each setting, their ratio, and whether the two gave the same weights.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.train_throughput import build_stage, collect  # noqa: E402
from formation.host import retain_freed_memory  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if args.envs < 1 or args.repeats < 1 or args.threads < 1:
        parser.error("--envs, --repeats and --threads must be at least 1")
    torch.set_num_threads(args.threads)
    retain_freed_memory()
    cfg, _, venv, runner = build_stage(args.envs, "auto")
    collect(runner, venv, cfg.ppo.num_steps_per_env)
    alg = runner.alg
    alg.update()  # warm-up; Adam now has moments, as in every update after a stage's first
    start = (copy.deepcopy(alg.actor.state_dict()), copy.deepcopy(alg.critic.state_dict()),
             {p: {k: v.clone() for k, v in s.items()} for p, s in alg.optimizer.state.items()}, alg.learning_rate)
    seconds: dict[str, list[float]] = {"multi-tensor": [], "loop": []}
    weights: dict[str, list[torch.Tensor]] = {}
    for _ in range(args.repeats):
        for name in seconds:
            alg.actor.load_state_dict(start[0])
            alg.critic.load_state_dict(start[1])
            for param, state in start[2].items():  # in place: the optimizer keeps its tensors
                for k, v in state.items():
                    alg.optimizer.state[param][k].copy_(v)
            alg.learning_rate = start[3]
            for group in alg.optimizer.param_groups:
                group["foreach"], group["lr"] = name == "multi-tensor", start[3]
            torch.manual_seed(0)
            t = time.perf_counter()
            alg.update()
            seconds[name].append(time.perf_counter() - t)
            weights[name] = [p.detach().clone() for p in alg.optimizer.param_groups[0]["params"]]
    same = all(torch.equal(a, b) for a, b in zip(weights["multi-tensor"], weights["loop"], strict=True))
    med = {k: statistics.median(v) for k, v in seconds.items()}
    print(f"# PPO update, {args.envs} envs ({args.envs * cfg.ppo.num_steps_per_env} samples), {args.threads} "
          f"threads, {args.repeats} alternating repeats, torch {torch.__version__}")
    print("| Adam | median s per update | min | max |")
    print("|---|---:|---:|---:|")
    for k, v in seconds.items():
        print(f"| {k} | {med[k]:.4f} | {min(v):.4f} | {max(v):.4f} |")
    print(f"multi-tensor / loop: {med['multi-tensor'] / med['loop']:.3f}; "
          f"same weights after the update: {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
