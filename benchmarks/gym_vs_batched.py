"""Env steps/s: the Gymnasium id stepped one env at a time (what a Gymnasium user gets) vs the batched simulator.

    python benchmarks/gym_vs_batched.py [--envs 1024] [--gym-steps 3000] [--batched-steps 60] [--threads 2]
                                        [--compile auto] [--json PATH]

Both sides do the same work per env step: one UAV (the centre) takes a random action in [-0.4, 0.4]^3 m/s and the
other 8 are flown by a controller, either the APF (the chain's first stage) or ``hover`` (zero velocity: the
simulator alone). The Gymnasium side is ``gymnasium.make("formation/Forest-v0")`` with its default wrappers, one
env, resets on episode end, random actions from ``action_space.sample()``. The batched side is
:class:`formation.sim.ForestSim` with ``--envs`` envs, automatic resets and the same pilots (compiled step and APF
with ``--compile auto``, as in training, after a warm-up that pays the compile). The Gymnasium env runs its step
and APF eager by default and compiled with ``compile="auto"`` (``--gym-compile``). Reported: env steps/s, UAV
steps/s (= env steps/s x 9: every UAV of the env is stepped) and the ratio batched / Gymnasium. The id's vector env
(``gymnasium.make_vec("formation/Forest-v0", num_envs)``: the envs in one batch, numpy in and out) runs with the
batched side's envs and compile mode. Prints a markdown table; ``--json`` also writes the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import formation  # noqa: E402,F401 - registers formation/Forest-v0
from formation import host  # noqa: E402
from formation.apf import APF  # noqa: E402
from formation.config import TrainConfig  # noqa: E402
from formation.controllers import Hover, Pilots  # noqa: E402
from formation.sim import ForestSim  # noqa: E402

LEARNER = 4


def gym_steps_per_s(teammates: str, steps: int, compile_mode: str = "off", seed: int = 0) -> float:
    """Env steps/s of ``formation/Forest-v0`` stepped one env at a time with random actions."""
    env = gymnasium.make("formation/Forest-v0", teammates=teammates, compile=compile_mode)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    for _ in range(20):  # warm-up: first calls allocate
        env.step(env.action_space.sample())
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def vector_steps_per_s(teammates: str, num_envs: int, steps: int, compile_mode: str, warmup: int = 5,
                       seed: int = 0) -> float:
    """Env steps/s of ``gymnasium.make_vec("formation/Forest-v0", num_envs)`` (the batched vector env: numpy
    actions in, numpy observations out, next-step autoreset) with random actions."""
    venv = gymnasium.make_vec("formation/Forest-v0", num_envs=num_envs, teammates=teammates, compile=compile_mode)
    venv.action_space.seed(seed)
    venv.reset(seed=seed)
    for _ in range(warmup):
        venv.step(venv.action_space.sample())
    start = time.perf_counter()
    for _ in range(steps):
        venv.step(venv.action_space.sample())
    return num_envs * steps / (time.perf_counter() - start)


def batched_steps_per_s(teammates: str, num_envs: int, steps: int, compile_mode: str, warmup: int = 5) -> float:
    """Env steps/s of ``ForestSim`` with ``num_envs`` envs, one random learner and ``teammates`` pilots."""
    cfg = TrainConfig()
    n = cfg.env.num_uavs
    watched = torch.zeros(n, dtype=torch.bool)
    watched[LEARNER] = cfg.reward.collision_ends_episode
    sim = ForestSim(cfg.env, cfg.reward, num_envs, watched=watched, auto_reset=True, compile=compile_mode)
    mate = APF(cfg.apf, cfg.env, num_envs, n, sim.device, compile=compile_mode) if teammates == "apf" else Hover()
    pilots = Pilots(n, mate).assign(LEARNER, None)
    gen = torch.Generator().manual_seed(0)
    limit = cfg.env.max_speed

    def one_step() -> None:
        request = (torch.rand(num_envs, 1, 3, generator=gen) * 2 - 1) * limit
        result = sim.step(pilots.actions(sim, request))
        pilots.reset(result.done.nonzero().squeeze(-1))

    with torch.inference_mode():
        for _ in range(warmup):
            one_step()
        start = time.perf_counter()
        for _ in range(steps):
            one_step()
        elapsed = time.perf_counter() - start
    return num_envs * steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, default=1024, help="envs of the batched simulator")
    parser.add_argument("--gym-steps", type=int, default=3000, help="timed steps of the Gymnasium env")
    parser.add_argument("--batched-steps", type=int, default=60, help="timed steps of the batched simulator")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--compile", default="auto", choices=["auto", "on", "off"])
    parser.add_argument("--gym-compile", nargs="+", default=["off", "auto"], choices=["off", "auto", "on"],
                        help="compile modes of the Gymnasium env's step (off: the id's default)")
    parser.add_argument("--teammates", nargs="+", default=["apf", "hover"], choices=["apf", "hover"])
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    n = TrainConfig().env.num_uavs
    print(f"# gym vs batched: {host.describe()}, "
          f"{args.threads} threads, batched: {args.envs} envs, compile={args.compile}; 1 random learner + {n - 1} "
          f"teammates")
    print("| teammates | simulator | envs stepped at once | env steps/s | UAV-steps/s | batched / this |")
    print("|---|---|---:|---:|---:|---:|")
    rows = []
    for teammates in args.teammates:
        batched_sps = batched_steps_per_s(teammates, args.envs, args.batched_steps, args.compile)
        gym = {mode: gym_steps_per_s(teammates, args.gym_steps, mode) for mode in args.gym_compile}
        vector_sps = vector_steps_per_s(teammates, args.envs, args.batched_steps, args.compile)
        row = {"teammates": teammates, "batched_envs": args.envs, "batched_env_steps_per_s": batched_sps,
               "batched_uav_steps_per_s": batched_sps * n, "vector_env_steps_per_s": vector_sps,
               "vector_ratio": batched_sps / vector_sps,
               "gym": {mode: {"env_steps_per_s": sps, "uav_steps_per_s": sps * n, "ratio": batched_sps / sps}
                       for mode, sps in gym.items()}}
        rows.append(row)
        for mode, sps in gym.items():
            name = "Gymnasium id" + ("" if mode == "off" else f", compile={mode}")
            print(f"| {teammates} | {name} | 1 | {sps:,.0f} | {sps * n:,.0f} | **{batched_sps / sps:,.0f}x** |")
        print(f"| {teammates} | `gymnasium.make_vec` (batched vector env), compile={args.compile} | {args.envs} | "
              f"{vector_sps:,.0f} | {vector_sps * n:,.0f} | **{batched_sps / vector_sps:,.1f}x** |")
        print(f"| {teammates} | batched ForestSim, compile={args.compile} | {args.envs} | {batched_sps:,.0f} | "
              f"{batched_sps * n:,.0f} | 1x |", flush=True)
    if args.json is not None:
        meta = {"torch": torch.__version__, "threads": args.threads, "compile": args.compile,
                "gym_steps": args.gym_steps, "batched_steps": args.batched_steps, "numpy": np.__version__}
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
