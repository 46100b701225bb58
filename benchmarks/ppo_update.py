"""Seconds per rsl-rl PPO update: two settings of one thing training sets, alternated on one rollout.

    python benchmarks/ppo_update.py [--envs 1024] [--repeats 10] [--threads 2] [--compare adam|layers]

``--compare adam`` (the default): the Adam training uses (multi-tensor) against torch's CPU default (a loop).
``--compare layers``: the networks' linear layers on oneDNN (``ppo.onednn``, :mod:`formation.onednn`) against
torch's plain layers (MKL); their weights after the update agree to float32 rounding, not bit for bit.

One chain stage as ``train_throughput.py`` builds it (UAV 4 learns, 8 compiled APF teammates, 24 steps per env,
5 epochs x 4 mini-batches, [64, 64]). One rollout is collected, then the update runs on it ``--repeats`` times
for each setting, alternating between them (the weights, Adam's moments and the random draw of the
mini-batches are restored before each), so that this machine's drift between runs falls on both alike. Prints
the median seconds per update of each setting, their ratio, and whether the two gave the same weights (for the
layers, the largest difference).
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
from formation.onednn import use_onednn, use_plain  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--compare", default="adam", choices=["adam", "layers"])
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
    names = ("multi-tensor", "loop") if args.compare == "adam" else ("oneDNN", "MKL")
    seconds: dict[str, list[float]] = {name: [] for name in names}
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
                group["foreach"], group["lr"] = name != "loop", start[3]
            for net in (alg.actor, alg.critic):
                if name == "MKL":
                    use_plain(net)
                else:
                    use_onednn(net)
            torch.manual_seed(0)
            t = time.perf_counter()
            alg.update()
            seconds[name].append(time.perf_counter() - t)
            weights[name] = [p.detach().clone() for p in alg.optimizer.param_groups[0]["params"]]
    pairs = list(zip(weights[names[0]], weights[names[1]], strict=True))
    same = all(torch.equal(a, b) for a, b in pairs)
    diff = max((a - b).abs().max().item() for a, b in pairs)
    med = {k: statistics.median(v) for k, v in seconds.items()}
    print(f"# PPO update, {args.envs} envs ({args.envs * cfg.ppo.num_steps_per_env} samples), {args.threads} "
          f"threads, {args.repeats} alternating repeats, torch {torch.__version__}")
    print(f"| {'Adam' if args.compare == 'adam' else 'linear layers'} | median s per update | min | max |")
    print("|---|---:|---:|---:|")
    for k, v in seconds.items():
        print(f"| {k} | {med[k]:.4f} | {min(v):.4f} | {max(v):.4f} |")
    print(f"{names[0]} / {names[1]}: {med[names[0]] / med[names[1]]:.3f}; "
          f"same weights after the update: {'yes' if same else f'no (largest difference {diff:.2e})'}")


if __name__ == "__main__":
    main()
