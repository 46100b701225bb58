"""``python -m formation``: the project's commands, config groups and presets.

    python -m formation --help              # this overview: commands, every config group and its options
    python -m formation run [overrides]     # = python runners/run.py [overrides]
    python -m formation evaluate [...]      # = python runners/evaluate.py [...]

The groups and presets are read from ``conf/`` (one YAML per option; the first comment line of each file is
its description), so the list is always the one Hydra composes from.
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONF = ROOT / "conf"
RUNNERS = {"run": ROOT / "runners" / "run.py", "evaluate": ROOT / "runners" / "evaluate.py"}

COMMANDS = [
    ("python -m formation run [overrides]", "train a chain (runners/run.py), then evaluate it against the APF"),
    ("python -m formation evaluate controller=apf|ppo [run=DIR]", "evaluate a controller (runners/evaluate.py)"),
    ("python runners/run.py experiment=PRESET [key=value ...]", "the same, called directly"),
    ("python runners/run.py --help", "Hydra's help: the composed config with every key"),
    ("tensorboard --logdir RUN_DIR/stages", "training curves of a run (rsl-rl's TensorBoard events)"),
    ("python examples/fly_onnx.py RUN_DIR", "fly a formation with a run's exported ONNX policies alone"),
]


def _description(path: Path) -> str:
    """First comment line of a YAML file that is not a Hydra directive."""
    for line in path.read_text().splitlines():
        text = line.strip()
        if not text.startswith("#"):
            break
        text = text.lstrip("#").strip()
        if text and not text.startswith("@package"):
            return text
    return ""


def overview() -> str:
    """The help text: commands, config groups with their options, experiment presets."""
    lines = ["formation: chained PPO for a 9-UAV formation through a forest (Hydra configs in conf/)", "",
             "Commands:"]
    width = max(len(c) for c, _ in COMMANDS)
    lines += [f"  {c:<{width}}  {d}" for c, d in COMMANDS]
    if not CONF.is_dir():
        lines += ["", f"(no conf/ next to the package at {ROOT}: config groups are listed from a source checkout)"]
        return "\n".join(lines)
    roots = sorted(CONF.glob("*.yaml"))
    lines += ["", "Runner configs (conf/*.yaml):"]
    lines += [f"  {p.stem:<10}  {_description(p)}" for p in roots]
    groups = sorted(d for d in CONF.iterdir() if d.is_dir() and d.name not in ("experiment", "hydra"))
    lines += ["", "Config groups (choose with group=option; any key with group.key=value):"]
    for group in groups:
        options = sorted(p.stem for p in group.glob("*.yaml"))
        lines.append(f"  {group.name:<10}  {', '.join(options)}")
        for p in sorted(group.glob("*.yaml")):
            lines.append(f"      {group.name}={p.stem}: {_description(p)}")
    presets = sorted((CONF / "experiment").glob("*.yaml"))
    if presets:
        lines += ["", "  experiment  presets that set several groups together:"]
        width = max(len(p.stem) for p in presets) + len("experiment=")
        lines += [f"      {'experiment=' + p.stem:<{width}}  {_description(p)}" for p in presets]
    lines += ["", "Example: python -m formation run experiment=quick seed=1 ppo.num_envs=512"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(overview())
        return 0
    command, rest = argv[0], argv[1:]
    if command not in RUNNERS:
        print(f"error: unknown command {command!r}; choose one of {', '.join(RUNNERS)} (or --help)", file=sys.stderr)
        return 2
    sys.argv = [str(RUNNERS[command]), *rest]
    runpy.run_path(str(RUNNERS[command]), run_name="__main__")
    return 0


if __name__ == "__main__":
    sys.exit(main())
