"""Hydra at the edge: schemas in the ConfigStore, a pre-flight check of every job, clear errors.

Every runner calls :func:`main` with its config name and task. Before Hydra starts any job, the
overrides on the command line are composed (each value of a sweep in turn) and validated, so a bad
value stops the whole command with one line naming the key and exit code 2, not a traceback.
"""

from __future__ import annotations

import difflib
import os
import re
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from formation.config import (
    APFConfig,
    ChainConfig,
    Config,
    ConfigError,
    EnvConfig,
    EvalConfig,
    HeuristicConfig,
    PPOConfig,
    RewardConfig,
    SimConfig,
    TrainConfig,
    validate,
)

ROOT = Path(__file__).resolve().parent.parent
CONF_DIR = str(ROOT / "conf")
EXIT_BAD_INPUT = 2
CONTROLLERS = ("apf", "ppo", "hover")


@dataclass
class EvaluateConfig(Config):
    """Schema of ``conf/evaluate.yaml``: the groups of :class:`formation.config.Config` and the controller."""

    controller: str = "apf"
    """Who flies every UAV: apf, ppo (a trained run's policies, needs ``run``) or hover."""
    run: str | None = None
    """A finished training run dir, for controller=ppo."""
    ensemble: list[str] = field(default_factory=list)
    """More finished training runs of run's task, for controller=ppo: every UAV flies the mean of the mean actions
    of run's policy and theirs (ours; empty: run's policies alone)."""
    overwrite: bool = False
    """Allow writing into a run dir that already holds results (they are replaced)."""


SCHEMAS = {"env": EnvConfig, "reward": RewardConfig, "heuristic": HeuristicConfig, "apf": APFConfig,
           "eval": EvalConfig, "sim": SimConfig, "chain": ChainConfig, "ppo": PPOConfig}


def register_configs() -> None:
    """Register every schema: groups as ``<group>/<group>_schema``, runners as ``<name>_schema``."""
    cs = ConfigStore.instance()
    for group, schema in SCHEMAS.items():
        cs.store(group=group, name=f"{group}_schema", node=schema)
    cs.store(name="evaluate_schema", node=EvaluateConfig)
    cs.store(name="run_schema", node=TrainConfig)


def fail(message: str) -> None:
    """Print one line to stderr and exit with the bad-input code."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(EXIT_BAD_INPUT)


def describe_error(err: BaseException) -> str:
    """One line out of a Hydra or OmegaConf composition error."""
    chain = [err]
    while chain[-1].__cause__ is not None:
        chain.append(chain[-1].__cause__)
    for e in chain:
        key = getattr(e, "full_key", None)
        if isinstance(e, OmegaConfBaseException) and key:
            first = str(e).splitlines()[0]
            missing = re.match(r"Key '(\w+)' not in '(\w+)'", first)
            if missing:
                return f"{key}: no such key{_suggest(missing.group(1), key)}"
            return f"{key}: {first}"
    text = str(err).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    found = re.match(r"In '[^']*': Could not find '([^']*)'", lines[0]) or re.match(r"Could not find '([^']*)'",
                                                                                    lines[0])
    if found:
        options = []
        for ln in lines[1:]:
            if ln.startswith("Config search path"):
                break
            if not ln.startswith("Available"):
                options.append(ln)
        return f"{found.group(1).replace('/', '=', 1)}: no such option; available: {', '.join(options)}"
    return " ".join(lines[:2])


def _suggest(name: str, full_key: str) -> str:
    parent = full_key.rsplit(".", 1)[0] if "." in full_key else ""
    schema = SCHEMAS.get(parent)
    names = list(schema.__dataclass_fields__) if schema else [*EvaluateConfig.__dataclass_fields__,
                                                               *TrainConfig.__dataclass_fields__]
    close = difflib.get_close_matches(name, names, n=1)
    return f" (did you mean {parent + '.' if parent else ''}{close[0]}?)" if close else ""


def _job_overrides(argv: list[str]) -> list[list[str]]:
    """The override lists to pre-check: one per value of each sweep (the others at their first value)."""
    plain = [a for a in argv if not a.startswith("-")]
    user = [a for a in plain if not a.lstrip("+~").startswith("hydra")]
    parsed = OverridesParser.create().parse_overrides(user)
    choices = [list(o.sweep_string_iterator()) if o.is_sweep_override() else [o.input_line.split("=", 1)[1]]
               for o in parsed]
    keys = [o.input_line.split("=", 1)[0] for o in parsed]
    base = [f"{k}={c[0]}" for k, c in zip(keys, choices, strict=True)]
    jobs = [base]
    for i, values in enumerate(choices):
        for value in values[1:]:
            jobs.append(base[:i] + [f"{keys[i]}={value}"] + base[i + 1:])
    return jobs


def compose(config_name: str, overrides: list[str]) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with overrides, outside of a Hydra run (tests, pre-checks)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return hydra_compose(config_name=config_name, overrides=overrides)


def check_config(cfg: DictConfig) -> Config:
    """Convert a composed config to dataclasses and validate it; raises ConfigError."""
    obj = OmegaConf.to_object(cfg)
    validate(obj)
    controller = getattr(obj, "controller", None)
    if controller is not None and controller not in CONTROLLERS:
        raise ConfigError("controller", f"unknown value {controller!r}; choose one of {', '.join(CONTROLLERS)}")
    return obj


def precheck(config_name: str, argv: list[str], extra_check: Callable[[Config], None] | None = None) -> None:
    """Compose and validate every job the command line describes; exit 2 with one line on the first error."""
    if any(a in ("--help", "-h", "--hydra-help", "--info", "--shell-completion") or a.startswith("--info")
           for a in argv):
        return
    try:
        jobs = _job_overrides(argv)
    except Exception as err:  # noqa: BLE001 - Hydra's parser raises its own types
        fail(f"{_unparsable(argv)}{describe_error(err)}")
    for overrides in jobs:
        try:
            cfg = compose(config_name, overrides)
            obj = check_config(cfg)
            if extra_check is not None:
                extra_check(obj)
        except ConfigError as err:
            value = _value_of(err.key, overrides)
            fail(f"{err.key}{'=' + value if value is not None else ''}: {str(err).split(': ', 1)[1]}")
        except Exception as err:  # noqa: BLE001 - composition errors come in many types
            fail(describe_error(err))


def _unparsable(argv: list[str]) -> str:
    """``'<override>: '`` for the first command-line override Hydra's grammar rejects (to name it), else ``''``."""
    for arg in argv:
        if arg.startswith("-"):
            continue
        try:
            OverridesParser.create().parse_overrides([arg])
        except Exception:  # noqa: BLE001 - Hydra's parser raises its own types
            return f"{arg}: "
    return ""


def _value_of(key: str, overrides: list[str]) -> str | None:
    for o in overrides:
        if o.lstrip("+~").split("=", 1)[0] == key:
            return o.split("=", 1)[1]
    return None


def git_commit(root: Path = ROOT) -> str:
    """HEAD of the project's checkout, with ``-dirty`` where it has changes; ``unknown`` outside git or when git
    does not answer in 30 s. ``git status`` runs with ``--no-optional-locks``: it never writes the index, so runs
    that start side by side, or one killed while it asks, cannot leave an ``index.lock`` that stops a commit."""
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=30)
        dirty = subprocess.run(["git", "--no-optional-locks", "-C", str(root), "status", "--porcelain"],
                               capture_output=True, text=True, timeout=30)
        return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


def main(config_name: str, task: Callable[[DictConfig], object],
         extra_check: Callable[[Config], None] | None = None) -> None:
    """Pre-check the command line, then hand it to Hydra (runs, sweeps, launchers)."""
    register_configs()
    precheck(config_name, sys.argv[1:], extra_check)
    os.environ.setdefault("HYDRA_FULL_ERROR", "0")
    hydra.main(config_path=CONF_DIR, config_name=config_name, version_base="1.3")(task)()
