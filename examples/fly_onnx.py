"""Fly a formation with a training run's exported ONNX policies alone: onnxruntime, no torch policy code.

    python examples/fly_onnx.py RUN_DIR [--episodes 10] [--seed 0]

Reads ``RUN_DIR/export/uav<i>.onnx`` (input ``obs``: (B, 33) float32; output ``actions``: (B, 3) m/s, the
policy's mean action; a recurrent policy, ``ppo.rnn_hidden_dim > 0``, also takes ``h_in`` (1, 1, H) and
returns ``h_out``, zeros at each episode's start) and the run's world settings (the ``env`` section of
``RUN_DIR/config.yaml``), flies
``episodes`` episodes of the evaluation split in the PettingZoo env (:mod:`formation.pettingzoo`), every UAV
by its own ONNX policy, and prints each episode's outcome and the success rate. The episodes are those of
``runners/evaluate.py controller=ppo run=RUN_DIR eval.seed=SEED``, so the two agree episode for episode.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation.pettingzoo import parallel_env  # noqa: E402


def fly(run_dir: str | Path, episodes: int = 10, seed: int = 0) -> list[dict]:
    """Fly ``episodes`` evaluation episodes of ``seed`` with the ONNX policies of ``run_dir``; one row each."""
    run_dir = Path(run_dir)
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    if config.get("ppo", {}).get("residual", "none") != "none":
        raise SystemExit(f"error: {run_dir} trained residual policies (ppo.residual={config['ppo']['residual']}): "
                         "their ONNX files are corrections to the APF's action, which this example does not fly")
    if config.get("ppo", {}).get("observe_escape", False):
        raise SystemExit(f"error: {run_dir} trained policies that observe the APF's escape state "
                         "(ppo.observe_escape=true): their inputs are 33 + 3, which this example does not build")
    env_options = config["env"]  # the run's world
    zoo = parallel_env(env=env_options, split="eval")
    pilots = {agent: ort.InferenceSession(str(run_dir / "export" / f"uav{i}.onnx"))
              for i, agent in enumerate(zoo.possible_agents)}
    memory = {a: next((i.shape for i in p.get_inputs() if i.name == "h_in"), None) for a, p in pilots.items()}
    rows = []
    for k in range(episodes):
        obs, _ = zoo.reset(seed=seed, options={"episode": k})
        hidden = {a: np.zeros(shape, np.float32) for a, shape in memory.items() if shape is not None}
        steps = 0
        while zoo.agents:
            actions = {}
            for a in zoo.agents:
                feed = {"obs": obs[a][None].astype(np.float32)}
                if a in hidden:
                    feed["h_in"] = hidden[a]
                actions[a], *state = pilots[a].run(None, feed)  # every output: actions (and h_out)
                actions[a] = actions[a][0]
                if a in hidden:
                    hidden[a] = state[0]
            obs, rewards, terminations, truncations, infos = zoo.step(actions)
            steps += 1
        info = next(iter(infos.values()))
        crashed = [a for a, i in infos.items() if i["cause"] != "none"]
        rows.append({"episode": k, "success": info["success"], "steps": steps, "timeout": any(truncations.values()),
                     "collided": crashed})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", help="a finished training run (outputs/run/<time>)")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed (split eval)")
    args = parser.parse_args()
    run_dir = Path(args.run_dir)
    missing = [name for name in ("config.yaml", "export") if not (run_dir / name).exists()]
    if missing:
        parser.error(f"{run_dir} is not a finished training run: it has no {' and no '.join(missing)} "
                     "(runners/run.py writes both, the ONNX policies under export/)")
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    rows = fly(run_dir, args.episodes, args.seed)
    for row in rows:
        print(json.dumps(row))
    print(f"success: {sum(r['success'] for r in rows)}/{len(rows)}")


if __name__ == "__main__":
    main()
