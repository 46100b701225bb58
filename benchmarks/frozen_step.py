"""Time of one step of the frozen teammates (``FrozenPolicies.act``): the transposed products the controller uses
(``W x^T``) against the products it used before (``x W^T``), and whether the two give the same actions.

    python benchmarks/frozen_step.py [--envs 1024] [--policies 8] [--calls 200] [--threads 2]

The policies are a chain stage's 8 teammates ([64, 64] ReLU, freshly initialised actors, each its own weights) on
one simulator state; the two formulations act in blocks of 50 calls that alternate between them, after 20
warm-up calls each, with glibc's freed memory kept as training keeps it. Prints the median ms per call of each and
the largest difference between their actions (0 where they agree bit for bit).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from formation.chain import train_cfg_dict  # noqa: E402
from formation.config import Config, PPOConfig  # noqa: E402
from formation.host import retain_freed_memory  # noqa: E402
from formation.policies import FrozenPolicies, policy_from_actor  # noqa: E402
from formation.sim import ForestSim  # noqa: E402


class RowMajorPolicies(FrozenPolicies):
    """The controller as it multiplied before: activations (P, B, features) times W^T stored contiguous (P, in, out),
    ``baddbmm(b, x, W^T)``."""

    def __init__(self, policies: dict[int, dict], device: torch.device | str):
        super().__init__(policies, device)
        self.row_weights = [w.transpose(1, 2).contiguous() for w in self.weights]
        self.row_biases = [b.transpose(1, 2).contiguous() for b in self.biases]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = (obs - self.mean) * self.scale
        last = len(self.row_weights) - 1
        for i, (w, b) in enumerate(zip(self.row_weights, self.row_biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = self.activation(x)
        return x


def teammates(num_policies: int) -> dict[int, dict]:
    """``num_policies`` freshly initialised actors of the default PPO settings, as policy files hold them."""
    from rsl_rl.models import MLPModel
    from tensordict import TensorDict

    cfg = train_cfg_dict(PPOConfig())["actor"]
    obs = TensorDict({"policy": torch.zeros(1, 33)}, batch_size=[1])
    policies = {}
    for u in range(num_policies):
        torch.manual_seed(u)
        actor = MLPModel(obs, {"actor": ["policy"]}, "actor", 3, hidden_dims=cfg["hidden_dims"],
                         activation=cfg["activation"], obs_normalization=False,
                         distribution_cfg=cfg["distribution_cfg"])
        policies[u] = policy_from_actor(actor, cfg["activation"])
    return policies


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--policies", type=int, default=8)
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if min(args.envs, args.calls, args.threads) < 1 or not 1 <= args.policies <= 8:
        parser.error("--envs, --calls and --threads must be at least 1, --policies 1 to 8")
    torch.set_num_threads(args.threads)
    retain_freed_memory()
    cfg = Config()
    sim = ForestSim(cfg.env, cfg.reward, args.envs, seed=3)
    sim.reset()
    policies = teammates(args.policies)
    controllers = {"W x^T (now)": FrozenPolicies(policies, "cpu"), "x W^T (before)": RowMajorPolicies(policies, "cpu")}
    times: dict[str, list[float]] = {name: [] for name in controllers}
    with torch.inference_mode():
        actions = {name: c.act(sim) for name, c in controllers.items()}
        for c in controllers.values():
            for _ in range(20):
                c.act(sim)
        for _ in range(max(1, args.calls // 50)):
            for name, c in controllers.items():
                for _ in range(50):
                    t = time.perf_counter()
                    c.act(sim)
                    times[name].append(time.perf_counter() - t)
    now, before = actions.values()
    print(f"# frozen teammates' step: {args.policies} policies, {args.envs} envs, {args.threads} threads, "
          f"torch {torch.__version__}")
    print("| products | median ms per step | min | max |")
    print("|---|---:|---:|---:|")
    for name, ts in times.items():
        print(f"| {name} | {1e3 * statistics.median(ts):.3f} | {1e3 * min(ts):.3f} | {1e3 * max(ts):.3f} |")
    med = [statistics.median(ts) for ts in times.values()]
    print(f"now / before: {med[0] / med[1]:.3f}; largest difference between their actions: "
          f"{(now - before).abs().max().item():.1e}")


if __name__ == "__main__":
    main()
