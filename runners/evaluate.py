"""Evaluate a controller on a fixed list of episodes and write metrics.json and episodes.jsonl.

    python runners/evaluate.py controller=apf eval.episodes=1000 eval.seed=0
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import asdict
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation import host  # noqa: E402
from formation.chain import STATE_FILE, make_frozen_pilots  # noqa: E402
from formation.config import APFConfig, Config, ConfigError, EnvConfig, validate_apf, validate_env  # noqa: E402
from formation.controllers import Hover, Pilots  # noqa: E402
from formation.evaluate import PilotsFactory, run_episodes  # noqa: E402
from formation.metrics import json_safe, summarize  # noqa: E402
from formation.policies import PolicyError, load_policy  # noqa: E402
from formation.rollouts import RolloutRecorder, RolloutWriter, World, run_metadata  # noqa: E402
from runners import common  # noqa: E402


def run_policies(run_dir: Path, cfg: Config) -> dict[int, dict]:
    """The final policies of a finished training run (UAVs without one fly the APF, as in training); a run of one
    shared policy flies it in every UAV of any ``env.num_uavs``, a run of one policy per UAV only its own number."""
    state = run_dir / STATE_FILE
    if not state.exists() or not (run_dir / "policies").is_dir():
        raise ConfigError("run", f"{run_dir} holds no policies (is it a training run dir?)")
    progress = json.loads(state.read_text())
    if len(progress.get("finished", [])) < progress.get("stages", 0):
        raise ConfigError("run", f"{run_dir} is not finished ({len(progress['finished'])} of {progress['stages']} "
                                 "stages): resume it first")
    obs_dim = 3 + 6 + 3 * cfg.env.obs_trees + 6
    saved = OmegaConf.load(run_dir / "config.yaml") if (run_dir / "config.yaml").is_file() else OmegaConf.create()
    if OmegaConf.select(saved, "chain.mode") == "simultaneous_shared":
        return _shared_policy(run_dir, cfg, obs_dim)
    trained = OmegaConf.select(saved, "env.num_uavs")
    if trained is not None and trained != cfg.env.num_uavs:
        raise ConfigError("env.num_uavs", f"{cfg.env.num_uavs} UAVs, but {run_dir} trained one policy per UAV of "
                                          f"{trained}: only a run of one shared policy (chain.mode="
                                          "simultaneous_shared) flies a formation of another size")
    files = {u: run_dir / "policies" / f"uav{u}.pt" for u in range(cfg.env.num_uavs)}
    missing = [u for u in _trained_uavs(run_dir, cfg.env.num_uavs) if not files.get(u, Path()).is_file()]
    if missing:
        raise ConfigError("run", f"{run_dir} lacks the policy of UAV {missing[0]} ({run_dir / 'policies'}/"
                                 f"uav{missing[0]}.pt), which the run trained")
    try:
        policies = {u: load_policy(path, obs_dim, num_uavs=cfg.env.num_uavs) for u, path in files.items()
                    if path.exists()}
    except PolicyError as err:
        raise ConfigError("run", str(err)) from err
    if not policies:
        raise ConfigError("run", f"{run_dir} holds no policies")
    return policies


def _shared_policy(run_dir: Path, cfg: Config, obs_dim: int) -> dict[int, dict]:
    """A shared policy's run: its one policy for every UAV, in a formation of any size. Its observation (SPEC 3: the
    two nearest UAVs, the sensed trees, its own slot) does not depend on the number of UAVs, so a formation of
    ``env.num_uavs`` other than the run's flies it as it is."""
    path = run_dir / "policies" / "uav0.pt"
    try:
        policy = load_policy(path, obs_dim)
    except PolicyError as err:
        raise ConfigError("run", str(err)) from err
    return dict.fromkeys(range(cfg.env.num_uavs), policy)


def _trained_uavs(run_dir: Path, num_uavs: int) -> list[int]:
    """The UAVs the run's stage plan (``run.json``) trained; every one must have its policy file."""
    try:
        stages = json.loads((run_dir / "run.json").read_text())["stages"]
    except (OSError, ValueError, KeyError, TypeError):
        return []
    uavs = {s["uav"] for s in stages}
    return list(range(num_uavs)) if -1 in uavs else sorted(uavs)


def run_env(run_dir: Path, cfg: Config, overrides: list[str], apf: bool = False) -> Config:
    """``cfg`` with the run's own env group (the task its policies learned), then the command line's env.* keys;
    for residual policies (``ppo.residual=apf``), or with ``apf`` (the APF the run was compared with), the run's
    apf group too, then the command line's apf.* keys."""
    path = run_dir / "config.yaml"
    if not path.exists():
        raise ConfigError("run", f"{run_dir} has no config.yaml: not a training run dir")
    saved = OmegaConf.load(path)
    groups = [("env", EnvConfig)]
    if apf or OmegaConf.select(saved, "ppo.residual", default="none") != "none":
        groups.append(("apf", APFConfig))
    for name, schema in groups:
        group = OmegaConf.merge(OmegaConf.structured(schema), saved[name])
        mine = [o[len(name) + 1:] for o in overrides if o.startswith(f"{name}.")]
        if mine:
            group = OmegaConf.merge(group, OmegaConf.from_dotlist(mine))
        setattr(cfg, name, OmegaConf.to_object(group))
    validate_env(cfg.env)
    validate_apf(cfg.apf, cfg.env)
    return cfg


def ensemble_policies(run_dir: Path, cfg: Config, ensemble: list[str]) -> list[dict[int, dict]]:
    """The policies of each run of ``ensemble`` (``controller=ppo ensemble=[DIR, ...]``), each trained on run_dir's
    task (the same env group: the policies of an ensemble learned one task)."""
    own = _trained_env(run_dir)
    members = []
    for other in map(Path, ensemble):
        theirs = _trained_env(other)
        differ = sorted(k for k in set(own) | set(theirs) if own.get(k) != theirs.get(k))
        if differ:
            raise ConfigError("ensemble", f"{other} was trained on another task than {run_dir} (env.{differ[0]})")
        members.append(run_policies(other, cfg))
    return members


def _trained_env(run_dir: Path) -> dict:
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise ConfigError("ensemble", f"{run_dir} has no config.yaml: not a training run dir")
    return OmegaConf.to_container(OmegaConf.load(path).get("env", {}))


def pilots_for(cfg: Config, controller: str, run_dir: Path | None = None, ensemble: list[str] | None = None
               ) -> PilotsFactory:
    """The pilots factory for ``controller``: every UAV flown by it (with ``ensemble``, the mean of those runs'
    policies and run_dir's)."""
    if ensemble and controller != "ppo":
        raise ConfigError("ensemble", f"is for controller=ppo, not {controller}")
    if controller == "ppo":
        if run_dir is None:
            raise ConfigError("run", "controller=ppo needs run=<a training run dir>")
        members = ensemble_policies(run_dir, cfg, ensemble or [])
        try:
            return make_frozen_pilots(cfg, run_policies(run_dir, cfg), members)
        except PolicyError as err:
            raise ConfigError("ensemble", str(err)) from err
    if controller == "apf":
        return make_frozen_pilots(cfg, {})  # no policies: every UAV flies the APF
    if controller == "hover":
        return lambda sim: Pilots(sim.num_uavs, Hover())
    raise ConfigError("controller", f"{controller!r} is not available in this build")


def format_table(metrics: dict, title: str) -> str:
    """A plain-text table of the headline metrics with their 95% intervals."""

    def row(name: str, key: str, scale: float = 1.0, unit: str = "", ci_key: str | None = None) -> str:
        mean, ci = metrics.get(f"{key}_mean", metrics.get(key)), metrics.get(ci_key or f"{key}_ci95")
        if mean is None or mean != mean:  # missing or nan (no successful episode)
            return f"  {name:<24} n/a"
        text = f"{mean * scale:9.3f}{unit}"
        if ci and ci[0] is not None and ci[0] == ci[0]:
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
    """``episodes.jsonl`` then ``metrics.json``, each atomically (temporary name, then rename)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / "episodes.jsonl.tmp"
    with open(tmp, "w") as f:
        for r in rows:
            f.write(json.dumps(json_safe(r)) + "\n")
    os.replace(tmp, out_dir / "episodes.jsonl")
    tmp = out_dir / "metrics.json.tmp"
    tmp.write_text(json.dumps(json_safe(metrics), indent=2) + "\n")
    os.replace(tmp, out_dir / "metrics.json")


def run_logged(cfg: Config, factory: PilotsFactory, out_dir: Path | None, config_yaml: str = "") -> list[dict]:
    """``run_episodes``, and with ``eval.rollouts`` every episode into ``out_dir``'s rollouts.mcap and .rrd."""
    if not cfg.eval.rollouts or out_dir is None:
        return run_episodes(cfg, factory)
    meta = run_metadata(config_yaml, common.git_commit())
    with RolloutWriter(out_dir, World.from_env(cfg.env), meta, mcap_compression=cfg.eval.mcap_compression) as writer:
        return run_episodes(cfg, factory, RolloutRecorder(writer, cfg.eval.seed, cfg.eval.split))


def evaluate(cfg: Config, controller: str, run_dir: Path | None = None, out_dir: Path | None = None,
             config_yaml: str = "", ensemble: list[str] | None = None) -> tuple[list[dict], dict]:
    """Run the evaluation of ``controller`` and return its rows and metrics (rollout logs into ``out_dir``)."""
    host.apply(cfg.sim)
    rows = run_logged(cfg, pilots_for(cfg, controller, run_dir, ensemble), out_dir, config_yaml)
    metrics = summarize(rows, cfg.eval.seed, cfg.env.dt)
    metrics.update(controller=controller, split=cfg.eval.split)
    return rows, metrics


def task(dcfg: DictConfig) -> dict:
    try:
        cfg, run_dir = checked_task(common.check_config(dcfg), list(HydraConfig.get().overrides.task))
    except ConfigError as err:
        common.fail(str(err))
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    held = [name for name in ("metrics.json", STATE_FILE) if (out_dir / name).exists()]
    if held and not cfg.overwrite:
        common.fail(f"{out_dir} already holds results ({held[0]}): pass overwrite=true to replace them, or give "
                    "another hydra.run.dir=")
    flown = flown_config(dcfg, cfg)
    rows, metrics = evaluate(cfg, cfg.controller, run_dir, out_dir, flown, cfg.ensemble)
    metrics["git_commit"] = common.git_commit()
    write_results(out_dir, rows, metrics)
    tmp = out_dir / "config.yaml.tmp"
    tmp.write_text(flown)
    os.replace(tmp, out_dir / "config.yaml")
    print(format_table(metrics, f"{cfg.controller} on {cfg.eval.episodes} episodes -> {out_dir}"))
    return metrics


def flown_config(dcfg: DictConfig, cfg: Config) -> str:
    """The resolved config as YAML with the env and apf groups that flew (a run's own, with ``run=``)."""
    flown = OmegaConf.to_container(dcfg, resolve=True)
    flown["env"], flown["apf"] = asdict(cfg.env), asdict(cfg.apf)
    return OmegaConf.to_yaml(flown)


def checked_task(cfg: Config, overrides: list[str]) -> tuple[Config, Path | None]:
    """The config an evaluation flies and its run dir: with ``run=`` (controller ppo or apf) the run's own task, then
    ``overrides``' env.* keys; ConfigError where the controller cannot fly it (controller=ppo needs a run dir with
    a config and every policy, an ensemble runs of that task; controller=apf with a run dir flies that run's task and
    APF, so the dir needs its config)."""
    run_dir = Path(cfg.run) if cfg.run else None
    if run_dir is not None and cfg.controller in ("ppo", "apf"):
        cfg = run_env(run_dir, cfg, overrides, apf=cfg.controller == "apf")
    pilots_for(cfg, cfg.controller, run_dir, cfg.ensemble)  # builds no simulator: fails early on a bad run dir
    return cfg, run_dir


def precheck_run(cfg: Config) -> None:
    """Before Hydra starts: :func:`checked_task` on the composed config (its env.* keys, not yet the run's)."""
    checked_task(cfg, [])


if __name__ == "__main__":
    common.main("evaluate", task, extra_check=precheck_run)
