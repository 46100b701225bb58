"""Where the soak's memory growth comes from: 25 short evaluations (100 APF episodes of at most 150 steps each)
with no rollout files, the MCAP only, the .rrd only or both (the default); prints the current RSS after the 5th
and the 25th and the growth per evaluation.

    python benchmarks/soak_writers.py none|mcap|rrd|both
"""

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
torch.set_num_threads(1)
from soak import current_rss_mib  # noqa: E402  (benchmarks/soak.py, beside this script)

from formation.config import Config  # noqa: E402
from formation.evaluate import run_episodes  # noqa: E402
from formation.rollouts import RolloutRecorder, RolloutWriter, World, run_metadata  # noqa: E402
from runners.evaluate import pilots_for  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("mode", nargs="?", default="both", choices=("none", "mcap", "rrd", "both"),
                    help="which rollout files each evaluation writes (default: both)")
mode = parser.parse_args().mode
cfg = Config()
cfg.env.max_steps, cfg.eval.batch_size, cfg.eval.progress, cfg.eval.episodes = 150, 100, False, 100
apf = pilots_for(cfg, "apf")


rss = []
for k in range(25):
    cfg.eval.seed = k
    if mode == "none":
        run_episodes(cfg, apf)
    else:
        out = tempfile.mkdtemp()
        with RolloutWriter(Path(out), World.from_env(cfg.env), run_metadata("", "soak"),
                           mcap=mode in ("mcap", "both"), rrd=mode in ("rrd", "both")) as w:
            run_episodes(cfg, apf, RolloutRecorder(w, cfg.eval.seed, cfg.eval.split))
        shutil.rmtree(out)
    rss.append(current_rss_mib())
print(f"{mode}: current RSS after evaluation 5 / 25: {rss[4]:.0f} / {rss[-1]:.0f} MiB, "
      f"growth per evaluation {(rss[-1] - rss[4]) / 20:.2f} MiB")
