"""Learner samples/s of one chain stage: APF teammates vs 8 frozen policies, split into its parts.

    python benchmarks/train_throughput.py [--envs 256 1024 4096] [--iterations 6] [--threads 2] [--compile auto]
                                          [--mixed-precision off on] [--gather once rsl]
                                          [--apf compiled eager] [--distribution axis rsl]
                                          [--malloc retain|default] [--layers onednn mkl]

For each num_envs and teammate kind it runs a few rsl-rl PPO iterations of one learner (24 steps per env, 5 epochs, 4
mini-batches, [64, 64]) after one warm-up iteration, and reports the median iteration split into simulation, teammate
inference (APF or the batched frozen policies), the learner's own inference and bookkeeping, and the PPO update, with
the share of CPU time the hypervisor stole during the timed iterations (``steal``, :func:`formation.host.steal_share`:
a shared virtual machine's neighbours). ``--mixed-precision off on`` measures both settings of ``ppo.mixed_precision``
(bfloat16 autocast in the PPO update); ``--gather once rsl`` measures our mini-batches gathered once per update
(:func:`formation.chain.gather_once_mini_batches`, the default) against rsl-rl's own generator, which gathers them
again every epoch (the same batches); ``--apf compiled eager`` measures the APF compiled with the step (what training
does, ``APF(compile=...)``) against the eager APF; ``--distribution axis rsl`` measures the per-axis Gaussian training
uses (:class:`formation.noise.AxisGaussianDistribution`) against rsl-rl's own ``GaussianDistribution`` (the same
policy). ``--malloc default`` leaves glibc malloc as it is; training's ``sim.retain_memory``
(:func:`formation.host.retain_freed_memory`, the default ``retain``) keeps freed memory for reuse. It applies to the
whole process, so compare the two in separate runs. ``--layers onednn mkl`` measures the actor's and critic's linear
layers on oneDNN (``ppo.onednn``, the default: :mod:`formation.onednn`) against torch's plain layers (MKL). Prints a
markdown table.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
import time
from pathlib import Path
from types import MethodType

import torch
from rsl_rl.storage import RolloutStorage

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation import host  # noqa: E402
from formation.apf import APF  # noqa: E402
from formation.chain import StageRunner, train_cfg_dict  # noqa: E402
from formation.config import TrainConfig  # noqa: E402
from formation.controllers import Pilots  # noqa: E402
from formation.host import retain_freed_memory  # noqa: E402
from formation.learner_env import LearnerVecEnv  # noqa: E402
from formation.policies import FrozenPolicies, policy_from_actor  # noqa: E402

LEARNER = 4
"""The UAV that learns (the formation's centre, the chain's first)."""


def build_stage(num_envs: int, compile_mode: str, mixed_precision: bool = False, apf: str = "compiled",
                distribution: str = "axis", layers: str = "onednn"
                ) -> tuple[TrainConfig, Pilots, LearnerVecEnv, StageRunner]:
    """One chain stage on CPU: UAV 4 learns, the APF flies the other 8 (``benchmarks/ppo_update.py`` uses it too)."""
    cfg = TrainConfig()
    cfg.ppo.num_envs = num_envs
    cfg.ppo.mixed_precision = mixed_precision
    cfg.ppo.onednn = layers == "onednn"
    device = torch.device("cpu")
    n = cfg.env.num_uavs
    pilots = Pilots(n, APF(cfg.apf, cfg.env, num_envs, n, device, compile=compile_mode if apf == "compiled" else "off"))
    venv = LearnerVecEnv(cfg.env, cfg.reward, cfg.heuristic, pilots.assign(LEARNER, None), num_envs, device=device,
                         compile=compile_mode)
    train_cfg = train_cfg_dict(cfg.ppo)
    if distribution == "rsl":
        train_cfg["actor"]["distribution_cfg"]["class_name"] = "GaussianDistribution"
    return cfg, pilots, venv, StageRunner(venv, train_cfg, None, "cpu")


def collect(runner: StageRunner, venv: LearnerVecEnv, steps: int) -> None:
    """One rollout of ``steps`` per env into the runner's storage, and its returns (rsl-rl's loop)."""
    with torch.inference_mode():
        obs = venv.get_observations()
        for _ in range(steps):
            actions = runner.alg.act(obs)
            obs, rewards, dones, extras = venv.step(actions)
            runner.alg.process_env_step(obs, rewards, dones, extras)
        runner.alg.compute_returns(obs)


def measure(num_envs: int, teammates: str, iterations: int, compile_mode: str, mixed_precision: bool = False,
            gather: str = "once", apf: str = "compiled", distribution: str = "axis", layers: str = "onednn") -> dict:
    cfg, pilots, venv, runner = build_stage(num_envs, compile_mode, mixed_precision, apf, distribution, layers)
    if gather == "rsl":
        runner.alg.storage.mini_batch_generator = MethodType(RolloutStorage.mini_batch_generator, runner.alg.storage)
    if teammates == "policies":
        policy = policy_from_actor(runner.alg.get_policy(), cfg.ppo.activation)
        mates = [u for u in range(cfg.env.num_uavs) if u != LEARNER]
        pilots.assign(mates, FrozenPolicies({u: policy for u in mates}, torch.device("cpu")))
    # the loop of rsl-rl's OnPolicyRunner.learn, timed part by part
    rows, ticks = [], None
    for it in range(iterations + 1):
        if it == 1:
            ticks = host.cpu_ticks()
        venv.timing.update(sim=0.0, teammates=0.0)
        start = time.perf_counter()
        collect(runner, venv, cfg.ppo.num_steps_per_env)
        collected = time.perf_counter() - start
        runner.alg.update()
        total = time.perf_counter() - start
        if it > 0:  # the first iteration warms up (and compiles)
            rows.append({"total": total, "collect": collected, "learn": total - collected, **venv.timing})
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    samples = num_envs * cfg.ppo.num_steps_per_env
    med["learner_other"] = med["collect"] - med["sim"] - med["teammates"]
    med["samples_per_s"] = samples / med["total"]
    med["steal"] = host.steal_share(ticks)
    return med


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, nargs="+", default=[256, 1024, 4096])
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--compile", default="auto", choices=["auto", "on", "off"])
    parser.add_argument("--mixed-precision", nargs="+", default=["off"], choices=["off", "on"],
                        help="ppo.mixed_precision settings to measure")
    parser.add_argument("--gather", nargs="+", default=["once"], choices=["once", "rsl"],
                        help="mini-batch gathering: ours once per update, or rsl-rl's once per epoch")
    parser.add_argument("--apf", nargs="+", default=["compiled"], choices=["compiled", "eager"],
                        help="the APF compiled like the step (training's default) or eager")
    parser.add_argument("--distribution", nargs="+", default=["axis"], choices=["axis", "rsl"],
                        help="the policy's Gaussian: per axis (training's default) or rsl-rl's own")
    parser.add_argument("--malloc", default="retain", choices=["retain", "default"],
                        help="glibc malloc keeps freed memory (training's sim.retain_memory) or runs as it is")
    parser.add_argument("--layers", nargs="+", default=["onednn"], choices=["onednn", "mkl"],
                        help="the networks' linear layers on oneDNN (training's ppo.onednn) or torch's plain ones")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    retained = args.malloc == "retain" and retain_freed_memory()
    print(f"# train throughput: {host.describe()}, "
          f"{args.threads} threads, compile={args.compile}, "
          f"malloc {'retains freed memory' if retained else 'default'}, "
          "1 learner + 8 teammates, 24 steps/env, 5x4 updates")
    print("| num_envs | teammates | APF | gather | mixed precision | Gaussian | layers | learner samples/s | sim % "
          "| teammates % | learner act % | PPO update % | PPO update, s | steal |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for num_envs in args.envs:
        for teammates in ("apf", "policies"):
            apfs = args.apf if teammates == "apf" else args.apf[:1]  # frozen teammates fly no APF
            for apf, gather, mixed, dist, layers in itertools.product(apfs, args.gather, args.mixed_precision,
                                                                      args.distribution, args.layers):
                m = measure(num_envs, teammates, args.iterations, args.compile, mixed == "on", gather, apf, dist,
                            layers)
                share = {k: 100 * m[k] / m["total"] for k in ("sim", "teammates", "learner_other", "learn")}
                kind = "APF" if teammates == "apf" else "8 frozen policies"
                print(f"| {num_envs} | {kind} | {apf if teammates == 'apf' else '-'} | {gather} | {mixed} | {dist} | "
                      f"{layers} | "
                      f"{m['samples_per_s']:,.0f} | {share['sim']:.0f} | {share['teammates']:.0f} | "
                      f"{share['learner_other']:.0f} | {share['learn']:.0f} | {m['learn']:.2f} | "
                      f"{host.steal_text(m['steal'])} |", flush=True)


if __name__ == "__main__":
    main()
