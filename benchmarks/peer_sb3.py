"""Against what a user would pick instead: stable-baselines3 PPO on the Gymnasium id vs rsl-rl on our batched VecEnv.

    pip install -e ".[bench]" "torch==2.13.0"
    python benchmarks/peer_sb3.py [--budget 1000000] [--envs 1024] [--sb3-envs 8] [--sb3-vec dummy|subproc|batched]
                                  [--eval-episodes 1000] [--eval-seed 1] [--json PATH]

One chain stage, side by side in one run: the centre UAV (4) learns while the other 8 fly the tuned APF, our
training reward (``reward=ours``) and the paper's constant heuristic (lambda 0.05 m/s), for ``--budget``
learner samples (the learning UAV's env steps) on each side:

- **SB3**: ``stable_baselines3.PPO("MlpPolicy")`` on ``gymnasium.make("formation/Forest-v0")`` in its usual
  vectorised setup (``make_vec_env``: Monitor + DummyVecEnv or SubprocVecEnv, ``--sb3-envs`` envs);
  or (``--sb3-vec batched``, with ``--sb3-envs 1024``) on the batched simulator, through
  :class:`formation.sb3.ForestSB3VecEnv` (our step and APF compiled with ``--compile``), which leaves the two PPO
  implementations alone to compare;
- **ours**: rsl-rl's PPO through :class:`formation.chain.StageRunner` on :class:`LearnerVecEnv` (the batched
  :class:`ForestSim`, ``--envs`` envs, compiled step), as a chain stage runs it.

Same network and PPO settings where they map: actor and critic [64, 64] ReLU MLPs, Gaussian policy with a
state-independent std starting at ``--init-std`` m/s, Adam lr 3e-4 fixed, gamma 0.99, GAE lambda 0.95, clip
0.2, 5 epochs, 4 mini-batches, entropy 0, value-loss weight 1, gradient-norm clip 1, no observation
normalisation. The rollout per update is the same number of samples: ours ``--envs`` x 24 steps, SB3
``--sb3-envs`` x ``n_steps`` with ``n_steps = envs * 24 / sb3_envs`` (3072 with the defaults, near SB3's own
2048), so both make the same number of updates on mini-batches of the same size. What does not map: each
library's weight initialisation (SB3 orthogonal, rsl-rl PyTorch's default) and value loss (rsl-rl clips it).

Learner samples/s = samples / wall time of the training call, after a warm-up of a few env steps on each side
(which pays the one-off compile of the simulator step; the Gymnasium env runs eager unless ``--sb3-compile``).
Then both policies fly (deterministic mean action, no heuristic) with the APF teammates on the same
``--eval-episodes`` evaluation-split episodes through the project's evaluation (``formation.evaluate``), with
the APF alone on the same episodes for reference: success rate and its Wilson 95% interval. Prints a markdown
table and writes JSON (``--json``, default ``outputs/bench/peer_sb3.json``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from formation import host  # noqa: E402
from formation.apf import APF  # noqa: E402
from formation.chain import StageRunner, make_frozen_pilots, train_cfg_dict  # noqa: E402
from formation.config import EvalConfig, HeuristicConfig, PPOConfig, TrainConfig  # noqa: E402
from formation.controllers import Pilots  # noqa: E402
from formation.evaluate import run_episodes  # noqa: E402
from formation.host import retain_freed_memory  # noqa: E402
from formation.learner_env import LearnerVecEnv  # noqa: E402
from formation.metrics import json_safe, summarize  # noqa: E402
from formation.pettingzoo import reward_preset  # noqa: E402
from formation.policies import POLICY_FORMAT, policy_forward, policy_from_actor  # noqa: E402

LEARNER = 4


def task_config(args: argparse.Namespace) -> TrainConfig:
    """The stage both sides train: default world, reward=ours, the paper's heuristic, the PPO settings above."""
    ppo = PPOConfig(learning_rate=3e-4, gamma=0.99, lam=0.95, clip_param=0.2, num_learning_epochs=5, num_mini_batches=4,
                    entropy_coef=0.0, value_loss_coef=1.0, max_grad_norm=1.0, schedule="fixed", hidden_dims=[64, 64],
                    activation="relu", init_std=args.init_std, obs_normalization=False, num_envs=args.envs,
                    num_steps_per_env=args.steps_per_env)
    return TrainConfig(reward=reward_preset("ours"), heuristic=HeuristicConfig(lam=0.05, schedule="constant"), ppo=ppo,
                       seed=args.seed)


# ------------------------------------------------------------------ ours: rsl-rl on the batched VecEnv
def train_ours(cfg: TrainConfig, iterations: int, compile_mode: str) -> tuple[dict, dict]:
    """rsl-rl PPO for ``iterations`` updates of ``num_envs x num_steps_per_env`` samples; (policy, timing)."""
    n, num_envs = cfg.env.num_uavs, cfg.ppo.num_envs
    torch.manual_seed(cfg.seed)
    apf = APF(cfg.apf, cfg.env, num_envs, n, torch.device("cpu"), compile=compile_mode)  # compiled as in training
    pilots = Pilots(n, apf).assign(LEARNER, None)
    venv = LearnerVecEnv(cfg.env, cfg.reward, cfg.heuristic, pilots, num_envs, seed=cfg.seed, compile=compile_mode)
    started = time.perf_counter()
    with torch.inference_mode():  # warm-up: the compile of the step (rsl-rl steps under inference mode too)
        for _ in range(3):
            venv.step(torch.zeros(num_envs, 3))
    warmup = time.perf_counter() - started
    runner = StageRunner(venv, train_cfg_dict(cfg.ppo), None, "cpu")
    start, ticks = time.perf_counter(), host.cpu_ticks()
    with contextlib.redirect_stdout(io.StringIO()):
        runner.learn(iterations)
    seconds = time.perf_counter() - start
    policy = policy_from_actor(runner.alg.get_policy(), cfg.ppo.activation)
    return policy, {"train_s": seconds, "warmup_s": warmup, "steal": host.steal_share(ticks)}


# ------------------------------------------------------------------ SB3 on the Gymnasium id
def make_forest(**kwargs):
    """The Gymnasium id (importable in SubprocVecEnv workers: registration happens on import of formation)."""
    import gymnasium

    import formation  # noqa: F401

    torch.set_num_threads(kwargs.pop("threads", 1))
    return gymnasium.make("formation/Forest-v0", **kwargs)


def sb3_policy(model) -> dict:
    """SB3's MlpPolicy actor as a project policy file (same layout as :func:`policy_from_actor`)."""
    net = [m for m in model.policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
    layers = [*net, model.policy.action_net]
    obs_dim = layers[0].in_features
    return {"format": POLICY_FORMAT, "activation": "relu",
            "weights": [m.weight.detach().cpu().clone() for m in layers],
            "biases": [m.bias.detach().cpu().clone() for m in layers],
            "obs_mean": torch.zeros(obs_dim), "obs_std": torch.ones(obs_dim), "obs_eps": 0.0}


def train_sb3(cfg: TrainConfig, iterations: int, args: argparse.Namespace) -> tuple[dict, dict]:
    """SB3 PPO for ``iterations`` rollouts of ``sb3_envs x n_steps``; (policy, timing)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    total = cfg.ppo.num_envs * cfg.ppo.num_steps_per_env
    n_steps = math.ceil(total / args.sb3_envs)
    batch_size = n_steps * args.sb3_envs // cfg.ppo.num_mini_batches
    env_kwargs = {"learner": LEARNER, "env": asdict(cfg.env), "reward": asdict(cfg.reward),
                  "apf": asdict(cfg.apf), "heuristic": asdict(cfg.heuristic), "teammates": "apf",
                  "compile": args.sb3_compile, "threads": args.sb3_threads}
    vec_cls = SubprocVecEnv if args.sb3_vec == "subproc" else DummyVecEnv
    torch.set_num_threads(args.sb3_threads)
    started = time.perf_counter()
    if args.sb3_vec == "batched":
        from formation.sb3 import ForestSB3VecEnv

        kwargs = {k: v for k, v in env_kwargs.items() if k != "threads"} | {"compile": args.compile}
        vec = ForestSB3VecEnv(args.sb3_envs, seed=cfg.seed, **kwargs)
    else:
        vec = make_vec_env(make_forest, n_envs=args.sb3_envs, seed=cfg.seed, vec_env_cls=vec_cls,
                           env_kwargs=env_kwargs)
    vec.reset()
    for _ in range(3):  # warm-up (and the compile, with --sb3-compile auto)
        vec.step(np.zeros((args.sb3_envs, 3), dtype=np.float32))
    warmup = time.perf_counter() - started
    model = PPO("MlpPolicy", vec, learning_rate=cfg.ppo.learning_rate, n_steps=n_steps, batch_size=batch_size,
                n_epochs=cfg.ppo.num_learning_epochs, gamma=cfg.ppo.gamma, gae_lambda=cfg.ppo.lam,
                clip_range=cfg.ppo.clip_param, ent_coef=cfg.ppo.entropy_coef, vf_coef=cfg.ppo.value_loss_coef,
                max_grad_norm=cfg.ppo.max_grad_norm, seed=cfg.seed, device="cpu", verbose=0,
                policy_kwargs={"net_arch": {"pi": list(cfg.ppo.hidden_dims), "vf": list(cfg.ppo.hidden_dims)},
                               "activation_fn": torch.nn.ReLU, "log_std_init": math.log(cfg.ppo.init_std)})
    samples = iterations * n_steps * args.sb3_envs
    start, ticks = time.perf_counter(), host.cpu_ticks()
    model.learn(total_timesteps=samples)
    seconds, steal = time.perf_counter() - start, host.steal_share(ticks)
    policy = sb3_policy(model)
    check = torch.randn(64, policy["weights"][0].shape[1])
    ours = policy_forward(policy, check).clamp(-cfg.env.max_speed, cfg.env.max_speed).numpy()
    theirs, _ = model.predict(check.numpy(), deterministic=True)
    if not np.allclose(ours, theirs, atol=1e-5):
        raise RuntimeError("the SB3 actor did not convert to a policy file faithfully")
    vec.close()
    return policy, {"train_s": seconds, "warmup_s": warmup, "samples": samples, "n_steps": n_steps,
                    "batch_size": batch_size, "steal": steal}


def evaluate(cfg: TrainConfig, policy: dict | None, episodes: int, seed: int) -> dict:
    """Formation success of ``policy`` on UAV 4 (None: the APF alone) with APF teammates, evaluation split."""
    ev = TrainConfig(env=cfg.env, reward=cfg.reward, heuristic=cfg.heuristic, apf=cfg.apf,
                     eval=EvalConfig(episodes=episodes, seed=seed, split="eval", batch_size=min(episodes, 1000),
                                     progress=False))
    rows = run_episodes(ev, make_frozen_pilots(ev, {} if policy is None else {LEARNER: policy}))
    return summarize(rows, seed, cfg.env.dt)


def _pct(m: dict) -> str:
    lo, hi = m["success_ci95"]
    return f"{100 * m['success_rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--budget", type=int, default=1_000_000, help="learner samples for each side")
    parser.add_argument("--envs", type=int, default=1024, help="our batched envs")
    parser.add_argument("--steps-per-env", type=int, default=24, help="our rollout length per env and update")
    parser.add_argument("--sb3-envs", type=int, default=8, help="SB3's vectorised envs (its usual 2-8)")
    parser.add_argument("--sb3-vec", default="dummy", choices=["dummy", "subproc", "batched"],
                        help="SB3's DummyVecEnv or SubprocVecEnv of the Gymnasium id, or (batched) the batched "
                             "simulator as an SB3 VecEnv (formation.sb3): the learners alone compared")
    parser.add_argument("--sb3-compile", default="off", choices=["off", "auto", "on"],
                        help="compile the Gymnasium env's simulator step (off: the id's default)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads of our side")
    parser.add_argument("--sb3-threads", type=int, default=None,
                        help="torch threads of the SB3 side (default: --threads; one env may run faster on 1)")
    parser.add_argument("--compile", default="auto", choices=["auto", "on", "off"], help="our simulator step")
    parser.add_argument("--init-std", type=float, default=0.3, help="initial policy std, m/s, both sides")
    parser.add_argument("--eval-episodes", type=int, default=1000)
    parser.add_argument("--eval-seed", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-sb3", action="store_true", help="only our side (the SB3 side takes longest)")
    parser.add_argument("--json", type=Path, default=ROOT / "outputs" / "bench" / "peer_sb3.json")
    args = parser.parse_args()
    if args.sb3_threads is None:
        args.sb3_threads = args.threads
    cfg = task_config(args)
    retained = retain_freed_memory()  # as training does (sim.retain_memory), for both sides of this process
    per_update = args.envs * args.steps_per_env
    iterations = max(1, math.ceil(args.budget / per_update))
    print(f"# peer comparison: {host.describe()}; "
          f"budget {args.budget:,} learner samples -> {iterations} updates of {per_update:,} samples each side; "
          f"malloc {'retains freed memory' if retained else 'default'}", flush=True)
    results: dict = {"meta": {"budget": args.budget, "iterations": iterations, "samples_per_update": per_update,
                              "torch": torch.__version__, "args": {k: str(v) for k, v in vars(args).items()},
                              "ppo": asdict(cfg.ppo), "reward": asdict(cfg.reward)}}
    sides = []
    if not args.skip_sb3:
        policy, timing = train_sb3(cfg, iterations, args)
        timing["samples_per_s"] = timing["samples"] / timing["train_s"]
        label = (f"SB3 PPO, our batched VecEnv, {args.sb3_envs} envs" if args.sb3_vec == "batched"
                 else f"SB3 PPO, {args.sb3_envs} {args.sb3_vec.capitalize()}VecEnv, Gymnasium id")
        sides.append(("sb3", label, policy, timing))
        print(f"sb3: {timing['samples']:,} samples in {timing['train_s']:.1f} s", flush=True)
    torch.set_num_threads(args.threads)
    policy, timing = train_ours(cfg, iterations, args.compile)
    timing["samples"] = iterations * per_update
    timing["samples_per_s"] = timing["samples"] / timing["train_s"]
    sides.append(("ours", f"ours: rsl-rl PPO, batched VecEnv, {args.envs} envs", policy, timing))
    print(f"ours: {timing['samples']:,} samples in {timing['train_s']:.1f} s", flush=True)
    torch.set_num_threads(args.threads)
    for key, label, policy, timing in sides:
        results[key] = {"label": label, **timing, "eval": evaluate(cfg, policy, args.eval_episodes, args.eval_seed)}
    results["apf"] = {"eval": evaluate(cfg, None, args.eval_episodes, args.eval_seed)}
    if "sb3" in results:
        results["ratio_samples_per_s"] = results["ours"]["samples_per_s"] / results["sb3"]["samples_per_s"]
    keys = [k for k, *_ in sides]
    print()
    print("| | " + " | ".join(results[k]["label"] for k in keys) + " |")
    print("|---|" + "---:|" * len(keys))
    print("| learner samples | " + " | ".join(f"{results[k]['samples']:,}" for k in keys) + " |")
    print("| training wall time, s | " + " | ".join(f"{results[k]['train_s']:.1f}" for k in keys) + " |")
    print("| learner samples/s | " + " | ".join(f"{results[k]['samples_per_s']:,.0f}" for k in keys) + " |")
    print("| CPU time the hypervisor stole meanwhile | "
          + " | ".join(host.steal_text(results[k].get("steal")) for k in keys) + " |")
    if "ratio_samples_per_s" in results:
        print(f"| ratio (ours / SB3) | 1x | **{results['ratio_samples_per_s']:.1f}x** |")
    print(f"| formation success, {args.eval_episodes} eval episodes (seed {args.eval_seed}) | "
          + " | ".join(_pct(results[k]["eval"]) for k in keys) + " |")
    print(f"| APF alone on the same episodes | {_pct(results['apf']['eval'])} |" + " |" * (len(keys) - 1))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(json_safe(results), indent=2) + "\n")
    print(f"\nwritten: {args.json}")


if __name__ == "__main__":
    main()
