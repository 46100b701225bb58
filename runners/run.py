"""Train a chain of PPO policies (or a simultaneous baseline) and evaluate it against the APF.

    python runners/run.py reward.beta=0.05 chain.rounds=3
    python runners/run.py experiment=quick
    python runners/run.py ... resume=true hydra.run.dir=<that run's dir>
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path

import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation import host  # noqa: E402
from formation.chain import STATE_FILE, ChainTrainer, RunError, describe, make_frozen_pilots, write_json  # noqa: E402
from formation.config import ConfigError, TrainConfig  # noqa: E402
from formation.evaluate import run_episodes  # noqa: E402
from formation.metrics import summarize  # noqa: E402
from formation.policies import PolicyError  # noqa: E402
from runners import common  # noqa: E402
from runners.evaluate import format_table, pilots_for, run_logged, write_results  # noqa: E402

RUN_FILES = ("stages", "policies", "export", "eval", STATE_FILE, "train.jsonl", "run.json", "config.yaml")
IGNORED_ON_RESUME = ("resume", "overwrite", "ppo.onednn")
"""Keys a resumed run may change: the two that ask for the resume, and the layers' kernels (the same network to
float32 rounding; a run made before ``ppo.onednn`` existed resumes with either)."""


def prepare_run_dir(run_dir: Path, cfg: TrainConfig, dcfg: DictConfig) -> None:
    """Refuse to clobber a run, check a resumed run's config, clear it when overwrite=true."""
    has_run = (run_dir / STATE_FILE).exists()
    if cfg.resume and not has_run:
        common.fail(f"resume=true but {run_dir} holds no run (no {STATE_FILE}); give its dir with hydra.run.dir=")
    if has_run and not cfg.resume and not cfg.overwrite:
        common.fail(f"{run_dir} already holds a run: pass resume=true to continue it or overwrite=true to replace it")
    resolved = OmegaConf.to_container(dcfg, resolve=True)
    if cfg.resume:
        diff = sorted(_differences(saved_config(run_dir), resolved))
        if diff:
            common.fail(f"resume=true with a config that differs from the run's in {', '.join(diff[:5])}")
        return
    if cfg.overwrite:
        for name in RUN_FILES:
            path = run_dir / name
            shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / "config.yaml.tmp"
    tmp.write_text(OmegaConf.to_yaml(dcfg, resolve=True))
    os.replace(tmp, run_dir / "config.yaml")
    meta = {"git_commit": common.git_commit(), "command": sys.argv, "seed": cfg.seed,
            "overrides": list(HydraConfig.get().overrides.task), "torch": torch.__version__, **describe(cfg)}
    write_json(run_dir / "run.json", meta)


def saved_config(run_dir: Path) -> dict:
    """A run's ``config.yaml``; a key added to the schema after the run started takes its default (what the
    run used), so adding an option does not stop older runs from resuming."""
    saved = OmegaConf.load(run_dir / "config.yaml")
    try:
        saved = OmegaConf.merge(OmegaConf.structured(TrainConfig), saved)
    except Exception:  # noqa: BLE001 - keys the schema no longer has: compared as saved, they differ
        pass
    return OmegaConf.to_container(saved, resolve=True)


def _differences(a, b, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b)):
            if f"{prefix}{key}" in IGNORED_ON_RESUME:
                continue
            out += _differences(a.get(key), b.get(key), f"{prefix}{key}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def stage_evaluator(cfg: TrainConfig):
    """The quick evaluation after each stage: training split (never the reported one), trained policies
    plus the APF for UAVs without one; episodes 0 .. E - 1 of seed 10_000 + seed, or with
    ``chain.stage_eval_fresh`` stage k's own E episodes of that seed."""

    def evaluate(policies: dict[int, dict], stage: int) -> dict:
        quick = TrainConfig(**{k: getattr(cfg, k) for k in ("env", "reward", "heuristic", "apf", "sim")})
        quick.eval.episodes = quick.eval.batch_size = cfg.chain.stage_eval_episodes
        quick.eval.split, quick.eval.seed, quick.eval.progress = "train", 10_000 + cfg.seed, False
        first = stage * quick.eval.episodes if cfg.chain.stage_eval_fresh else 0
        rows = run_episodes(quick, make_frozen_pilots(quick, policies), first_episode=first)
        return summarize(rows, quick.eval.seed, cfg.env.dt) | {"stage": stage, "first_episode": first}

    return evaluate


def final_evaluation(cfg: TrainConfig, run_dir: Path, policies: dict[int, dict]) -> dict:
    """The trained policies and the APF on the same evaluation episodes; both metrics.json under eval/."""
    results = {}
    for name, factory in (("ppo", make_frozen_pilots(cfg, policies)), ("apf", pilots_for(cfg, "apf"))):
        rows = run_logged(cfg, factory, run_dir / "eval" / name, OmegaConf.to_yaml(cfg))
        metrics = summarize(rows, cfg.eval.seed, cfg.env.dt) | {"controller": name, "split": cfg.eval.split,
                                                               "git_commit": common.git_commit()}
        write_results(run_dir / "eval" / name, rows, metrics)
        print(format_table(metrics, f"{name} on {cfg.eval.episodes} evaluation episodes (seed {cfg.eval.seed})"))
        results[name] = metrics
    return results


def check_init_run(cfg: TrainConfig) -> None:
    """``chain.init_run``'s policy files exist and fit this run's task and options (before Hydra starts)."""
    if not cfg.chain.init_run:
        return
    try:
        ChainTrainer(cfg, Path(cfg.chain.init_run), progress=False).init_policies()
    except (RunError, PolicyError) as err:
        raise ConfigError("chain.init_run", str(err).removeprefix("chain.init_run: ")) from err


def task(dcfg: DictConfig) -> None:
    try:
        cfg: TrainConfig = common.check_config(dcfg)
    except ConfigError as err:
        common.fail(str(err))
    host.apply(cfg.sim)
    started, ticks = time.time(), host.cpu_ticks()
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    prepare_run_dir(run_dir, cfg, dcfg)
    trainer = ChainTrainer(cfg, run_dir, progress=True, stage_eval=stage_evaluator(cfg))
    try:
        trainer.run()
        policies = trainer.policies()
    except (RunError, PolicyError) as err:
        common.fail(str(err))
    if cfg.final_eval:
        final_evaluation(cfg, run_dir, policies)
    steal = host.steal_share(ticks)
    # the wall time depends on the machine as much as on the run: say how much CPU time the hypervisor took
    print(f"run finished: {run_dir} ({time.time() - started:.0f} s"
          + ("" if steal is None else f"; the hypervisor took {host.steal_text(steal)} of the CPU time meanwhile")
          + ")")


if __name__ == "__main__":
    common.main("run", task, check_init_run)
