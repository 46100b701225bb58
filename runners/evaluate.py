"""Evaluate a controller on a fixed list of episodes and write metrics.json and episodes.jsonl.

    python runners/evaluate.py controller=apf eval.episodes=1000 eval.seed=0
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation.apf import APF  # noqa: E402
from formation.config import Config, ConfigError  # noqa: E402
from formation.controllers import Hover, Pilots  # noqa: E402
from formation.evaluate import PilotsFactory, run_episodes  # noqa: E402
from formation.metrics import json_safe, summarize  # noqa: E402
from runners import common  # noqa: E402


def pilots_for(cfg: Config, controller: str) -> PilotsFactory:
    """The pilots factory for ``controller``: every UAV flown by it."""
    if controller == "apf":
        return lambda sim: Pilots(sim.num_uavs, APF(cfg.apf, cfg.env, sim.num_envs, sim.num_uavs, sim.device))
    if controller == "hover":
        return lambda sim: Pilots(sim.num_uavs, Hover())
    raise ConfigError("controller", f"{controller!r} is not available in this build")


def format_table(metrics: dict, title: str) -> str:
    """A plain-text table of the headline metrics with their 95% intervals."""

    def row(name: str, key: str, scale: float = 1.0, unit: str = "", ci_key: str | None = None) -> str:
        mean, ci = metrics.get(f"{key}_mean", metrics.get(key)), metrics.get(ci_key or f"{key}_ci95")
        if mean is None:
            return f"  {name:<24} n/a"
        text = f"{mean * scale:9.3f}{unit}"
        if ci and ci[0] is not None:
            text += f"   [{ci[0] * scale:.3f}, {ci[1] * scale:.3f}]"
        return f"  {name:<24}{text}"

    causes = ", ".join(f"{k} {v:.1%}" for k, v in metrics["collision_rate"].items())
    return "\n".join([
        title,
        row("success rate (%)", "success_rate", 100.0, ci_key="success_ci95"),
        row("path cost (m)", "path_cost"),
        row("stability score", "stability"),
        row("steps to success", "steps"),
        row("min clearance (m)", "min_clearance"),
        f"  {'time-outs':<24}{metrics['timeout_rate']:9.1%}",
        f"  {'collisions':<24}{causes}",
        f"  {'episodes':<24}{metrics['episodes']:9d}   (seed {metrics['seed']}, split {metrics.get('split', '?')})",
    ])


def write_results(out_dir: Path, rows: list[dict], metrics: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.json").write_text(json.dumps(json_safe(metrics), indent=2) + "\n")
    with open(out_dir / "episodes.jsonl", "w") as f:
        for r in rows:
            f.write(json.dumps(json_safe(r)) + "\n")


def evaluate(cfg: Config, controller: str) -> tuple[list[dict], dict]:
    """Run the evaluation of ``controller`` and return its rows and metrics."""
    if cfg.sim.threads:
        torch.set_num_threads(cfg.sim.threads)
    rows = run_episodes(cfg, pilots_for(cfg, controller))
    metrics = summarize(rows, cfg.eval.seed, cfg.env.dt)
    metrics.update(controller=controller, split=cfg.eval.split)
    return rows, metrics


def task(dcfg: DictConfig) -> dict:
    try:
        cfg = common.check_config(dcfg)
    except ConfigError as err:
        common.fail(str(err))
    rows, metrics = evaluate(cfg, cfg.controller)
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    metrics["git_commit"] = common.git_commit()
    write_results(out_dir, rows, metrics)
    (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(dcfg, resolve=True))
    print(format_table(metrics, f"{cfg.controller} on {cfg.eval.episodes} episodes -> {out_dir}"))
    return metrics


if __name__ == "__main__":
    common.main("evaluate", task)
