"""How well the APF imitation flies before any PPO: closed-loop success after the APF fit and each DAgger round.

    python benchmarks/imitation_rounds.py                        # MLP, 4 DAgger rounds, 200 episodes of eval seed 0
    python benchmarks/imitation_rounds.py --rounds 4 ppo.rnn_hidden_dim=64        # the same with a GRU of 64 units
    python benchmarks/imitation_rounds.py --rounds 4 ppo.observe_escape=true      # the MLP seeing the APF's escape

The shared actor is fitted as ``chain.imitation_steps`` fits it (``experiment=ours_imitation
chain.mode=simultaneous_shared`` and any overrides given), then flies all nine UAVs, deterministic mean action, no
heuristic, on evaluation episodes after the fit to the APF's demonstrations (round 0) and after each DAgger round
(``chain.imitation_rounds``). Prints one row per fit: samples, the fit's mse, success with its Wilson interval and the
failure causes. Evaluation seed 0 is the tuning seed; report on seed 2 only what was fixed without it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation.apf import APF  # noqa: E402
from formation.chain import (  # noqa: E402
    StageRunner,
    escape_monitor,
    make_frozen_pilots,
    policy_extras,
    train_cfg_dict,
)
from formation.controllers import Pilots  # noqa: E402
from formation.evaluate import run_episodes  # noqa: E402
from formation.geodesic import Route, route_grid  # noqa: E402
from formation.imitation import apf_sequences, imitate  # noqa: E402
from formation.learner_env import LearnerVecEnv  # noqa: E402
from formation.metrics import summarize  # noqa: E402
from formation.policies import policy_from_actor  # noqa: E402
from runners import common  # noqa: E402


def _models(cfg) -> tuple[torch.nn.Module, torch.nn.Module]:
    """A fresh actor and critic, built by rsl-rl's runner from the PPO config as a stage builds them."""
    n = cfg.env.num_uavs
    device = torch.device(cfg.sim.device)
    monitor = escape_monitor(cfg, cfg.ppo.observe_escape, 1, device, "off")  # 3 more inputs with the option
    route = Route(cfg.env, 1, n, device, route_grid(cfg.teacher)) if cfg.ppo.observe_route else None
    pilots = Pilots(n, APF(cfg.apf, cfg.env, 1, n, device), monitor=monitor, route=route).assign(0, None)
    venv = LearnerVecEnv(cfg.env, cfg.reward, cfg.heuristic, pilots, 1)
    runner = StageRunner(venv, train_cfg_dict(cfg.ppo), None, cfg.sim.device)
    return runner.alg.actor, runner.alg.critic


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=4, help="DAgger rounds after the APF fit")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--eval-seed", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0, help="training seed (demonstrations, DAgger episodes, init)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the run config")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    common.register_configs()
    cfg = common.check_config(common.compose("run", [
        "experiment=ours_imitation", "chain.mode=simultaneous_shared", f"chain.imitation_rounds={args.rounds}",
        f"eval.episodes={args.episodes}", f"eval.seed={args.eval_seed}", "eval.progress=false", f"seed={args.seed}",
        *args.overrides]))
    torch.manual_seed(args.seed)
    actor, critic = _models(cfg)
    steps = max(1, -(-cfg.chain.imitation_steps // cfg.ppo.num_envs))
    demonstrations = apf_sequences(cfg, cfg.ppo.num_envs, steps, seed=args.seed * 100_003 + 50_000)
    per_round = demonstrations[0].shape[0] * demonstrations[0].shape[1]
    memory = f"GRU {cfg.ppo.rnn_hidden_dim}" if cfg.ppo.rnn_hidden_dim else "MLP"
    print(f"{memory} actor, {per_round:,} samples per fit's new data, eval split seed {args.eval_seed}, "
          f"{args.episodes} episodes, all {cfg.env.num_uavs} UAVs fly the fitted actor")
    print(f"{'fit':>4} {'samples':>11} {'mse':>8} {'success':>8} {'95% Wilson':>15}  failures  (seconds: fit, eval)")
    started = time.perf_counter()

    def report(k: int, mse: float) -> None:
        fitted = time.perf_counter()
        policy = policy_from_actor(actor, cfg.ppo.activation) | policy_extras(cfg)
        rows = run_episodes(cfg, make_frozen_pilots(cfg, dict.fromkeys(range(cfg.env.num_uavs), policy)))
        m = summarize(rows, cfg.eval.seed, cfg.env.dt)
        lo, hi = m["success_ci95"]
        causes = m["collision_rate"] | {"time-out": m["timeout_rate"]}
        failures = ", ".join(f"{c} {v:.1%}" for c, v in sorted(causes.items(), key=lambda x: -x[1]) if v > 0)
        nonlocal started
        print(f"{k:>4} {per_round * (k + 1):>11,} {mse:>8.5f} {m['success_rate']:>8.1%} "
              f"[{lo:6.1%}, {hi:6.1%}]  {failures}  ({fitted - started:.0f}, {time.perf_counter() - fitted:.0f})",
              flush=True)
        started = time.perf_counter()

    imitate(cfg, actor, critic, demonstrations, seed=args.seed * 100_003, on_fit=report)


if __name__ == "__main__":
    main()
