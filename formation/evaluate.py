"""Batched evaluation: run a fixed list of episodes with given pilots and collect one row per episode."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tqdm import tqdm

from formation.config import Config
from formation.controllers import Pilots
from formation.kernels import CAUSES
from formation.sim import ForestSim, StepResult

PilotsFactory = Callable[[ForestSim], Pilots]
"""Builds the pilots for a simulator (controllers size their memory to its envs)."""


class EpisodeHook:
    """Receives every step of an evaluation batch (for rollout logging); default does nothing."""

    def start_batch(self, sim: ForestSim, pilots: Pilots) -> None: ...

    def after_step(self, sim: ForestSim, result: StepResult, live: torch.Tensor) -> None: ...

    def end_batch(self, sim: ForestSim, rows: list[dict]) -> None: ...


def make_sim(cfg: Config, num_envs: int) -> ForestSim:
    """A simulator for evaluation: every UAV's collision ends the episode, no automatic reset.

    Evaluations run eager unless ``sim.compile=on``: one evaluation is too short to repay a compile.
    """
    return ForestSim(cfg.env, cfg.reward, num_envs, device=cfg.sim.device, split=cfg.eval.split,
                     seed=cfg.eval.seed, auto_reset=False, compile="on" if cfg.sim.compile == "on" else "off")


def _rows(result: StepResult, ended: torch.Tensor, seed: int, split: str) -> list[dict]:
    idx = ended.nonzero().squeeze(-1).tolist()
    fields = {k: getattr(result, k)[idx].tolist() for k in
              ("episode", "success", "timeout", "episode_cause", "path_cost", "stability", "steps", "min_clearance")}
    reached = result.reached[idx].sum(-1).tolist()
    return [{
        "episode": fields["episode"][i], "seed": seed, "split": split, "success": bool(fields["success"][i]),
        "collision": CAUSES[fields["episode_cause"][i]], "timeout": bool(fields["timeout"][i]),
        "path_cost": fields["path_cost"][i], "stability": fields["stability"][i], "steps": fields["steps"][i],
        "min_clearance": fields["min_clearance"][i], "reached": reached[i],
    } for i in range(len(idx))]


def run_episodes(cfg: Config, make_pilots: PilotsFactory, hook: EpisodeHook | None = None,
                 first_episode: int = 0) -> list[dict]:
    """Run episodes ``first_episode`` .. ``first_episode + cfg.eval.episodes - 1`` of (cfg.eval.split,
    cfg.eval.seed), in batches.

    The forest, start and target of episode k depend only on (split, seed, k), so two controllers
    evaluated with the same settings fly exactly the same episodes (paired comparison).
    """
    hook = hook or EpisodeHook()
    ev = cfg.eval
    rows: list[dict] = []
    bar = tqdm(total=ev.episodes, desc="evaluating", unit="ep", disable=not ev.progress, leave=False)
    sim = None
    stop = first_episode + ev.episodes
    for first in range(first_episode, stop, ev.batch_size):
        count = min(ev.batch_size, stop - first)
        if sim is None or sim.num_envs != count:
            sim = make_sim(cfg, count)
        with torch.inference_mode():  # a reused sim holds the inference tensors of the last batch's steps
            sim.reset(episodes=torch.arange(first, first + count, device=sim.device))
        pilots = make_pilots(sim)
        hook.start_batch(sim, pilots)
        batch: list[dict] = []
        with torch.inference_mode():
            while not bool(sim.finished.all()):
                live = ~sim.finished
                result = sim.step(pilots.actions(sim))
                hook.after_step(sim, result, live)
                if bool(result.done.any()):
                    new = _rows(result, result.done, ev.seed, ev.split)
                    batch.extend(new)
                    bar.update(len(new))
        batch.sort(key=lambda r: r["episode"])
        hook.end_batch(sim, batch)
        rows.extend(batch)
    bar.close()
    return rows
