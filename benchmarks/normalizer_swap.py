"""Is it the weights or the observation normaliser? Two actor checkpoints of one training run, flown with their
networks and normalisers swapped.

    python benchmarks/normalizer_swap.py RUN_DIR START END [--episodes 200]

    # the escape-aware DAgger start (kept by the selection run) against the end of stage 9 of the run without it
    python benchmarks/normalizer_swap.py outputs/reproduce/ours_shared_dagger_escape/seed0 \\
        outputs/reproduce/ours_shared_dagger_escape_select/seed0/stages/stage00_r0_all/best_actor.pt \\
        outputs/reproduce/ours_shared_dagger_escape/seed0/stages/stage08_r0_all/final.pt

START and END are rsl-rl actor checkpoints of a feed-forward shared policy: a stage's ``final.pt`` (its
``actor_state_dict``) or a selection's ``best_actor.pt``. rsl-rl's empirical normaliser goes on averaging every
rollout into its statistics, so the inputs a fitted network sees shift while PPO trains. Each of the four
combinations (START's or END's network, with START's or END's normaliser) flies every UAV of RUN_DIR's task on
the quick evaluation's episodes (training split, seed 10000 + the run's seed; deterministic mean action) and prints
its success. It also prints how far END's statistics moved (mean shift in START's std, std ratio) and its weights.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from omegaconf import OmegaConf
from rsl_rl.modules.normalization import EmpiricalNormalization

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation.chain import make_frozen_pilots, policy_extras  # noqa: E402
from formation.config import TrainConfig  # noqa: E402
from formation.evaluate import run_episodes  # noqa: E402
from formation.metrics import summarize  # noqa: E402
from formation.policies import policy_from_state  # noqa: E402
from runners import common  # noqa: E402

NORMALIZER = ("obs_normalizer._mean", "obs_normalizer._std", "obs_normalizer.count")


def load_actor(path: Path) -> dict[str, torch.Tensor]:
    """An actor's state dict from a stage checkpoint or a ``best_actor.pt``."""
    if not path.is_file():
        common.fail(f"{path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - truncated or foreign files raise many types
        common.fail(f"{path} is unreadable ({type(err).__name__})")
    state = state.get("actor_state_dict", state) if isinstance(state, dict) else None
    if not isinstance(state, dict) or any(k not in state for k in NORMALIZER) or "rnn.rnn.weight_ih_l0" in state:
        common.fail(f"{path} holds no feed-forward actor with an observation normaliser")
    return state


def policy(cfg: TrainConfig, net: dict, norm: dict) -> dict:
    """A policy file's dict from ``net``'s layers and ``norm``'s statistics (rsl-rl's normaliser eps, which no
    checkpoint holds)."""
    mixed = {k: v for k, v in net.items() if not k.startswith("obs_normalizer.")} | {k: norm[k] for k in NORMALIZER}
    mean_rows = 3 if cfg.ppo.std == "state" else None  # the mean's rows of the output layer
    return policy_from_state(mixed, cfg.ppo.activation, EmpiricalNormalization(1).eps, mean_rows) | policy_extras(cfg)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, help="the training run dir (its config.yaml gives the task)")
    parser.add_argument("start", type=Path, help="actor checkpoint: the earlier one")
    parser.add_argument("end", type=Path, help="actor checkpoint: the later one")
    parser.add_argument("--episodes", type=int, default=200, help="quick-evaluation episodes (default 200)")
    args = parser.parse_args()
    if args.episodes < 1:
        common.fail(f"--episodes must be at least 1, got {args.episodes}")
    config = args.run_dir / "config.yaml"
    if not config.is_file():
        common.fail(f"{args.run_dir} has no config.yaml: not a training run dir")
    cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(TrainConfig), OmegaConf.load(config)))
    if cfg.ppo.residual != "none" or cfg.ppo.observe_base or cfg.ppo.rnn_hidden_dim:
        common.fail("only runs of plain feed-forward policies (no residual base, no GRU) are supported")
    start, end = load_actor(args.start), load_actor(args.end)
    if start["mlp.0.weight"].shape != end["mlp.0.weight"].shape:
        common.fail("the two checkpoints are actors of different sizes")

    std = start["obs_normalizer._std"] + 1e-2
    shift = (end["obs_normalizer._mean"] - start["obs_normalizer._mean"]).abs() / std
    ratio = (end["obs_normalizer._std"] + 1e-2) / std
    print(f"normaliser samples: start {int(start['obs_normalizer.count']):,}, end {int(end['obs_normalizer.count']):,}")
    print(f"end's mean moved by up to {shift.max():.3f} of start's std (mean over inputs {shift.mean():.3f}); "
          f"std ratio end / start {ratio.min():.3f} to {ratio.max():.3f} (largest at input {int(ratio.argmax())})")
    moved = [float((e - s).norm() / s.norm())
             for s, e in zip(policy(cfg, start, start)["weights"], policy(cfg, end, end)["weights"], strict=True)]
    print("weights moved (|end - start| / |start| per layer): " + ", ".join(f"{m:.3f}" for m in moved))

    cfg.eval.episodes = cfg.eval.batch_size = args.episodes
    cfg.eval.split, cfg.eval.seed, cfg.eval.progress = "train", 10_000 + cfg.seed, False
    print(f"success on {args.episodes} episodes of the training split, seed {cfg.eval.seed}:")
    for name, net, norm in [("start network, start normaliser", start, start),
                            ("end network, end normaliser", end, end),
                            ("start network, end normaliser", start, end),
                            ("end network, start normaliser", end, start)]:
        p = policy(cfg, net, norm)
        rows = run_episodes(cfg, make_frozen_pilots(cfg, {u: p for u in range(cfg.env.num_uavs)}))
        print(f"  {name:32s} {summarize(rows, cfg.eval.seed, cfg.env.dt)['success_rate']:6.1%}")


if __name__ == "__main__":
    main()
