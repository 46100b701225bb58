"""Where the bytes of the rollout files go: the same APF episodes written whole, then with one field held
constant (MCAP) or one entity left out (.rrd), and the difference in size.

    python benchmarks/rollout_sizes.py                    # 300 episodes (about 2 minutes)
    python benchmarks/rollout_sizes.py --episodes 1000

A field held constant still takes its characters, so the difference is what compression could not remove: the
information in that field. A per-step topic, an entity or the .rrd's footer left out are whole costs. Sizes in MB
for the episodes asked for; the full files scale about linearly.
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
from pathlib import Path
from unittest import mock

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation.rollouts import SERIES, McapWriter, RrdWriter, World, series_component  # noqa: E402
from runners import common  # noqa: E402
from runners.evaluate import pilots_for, run_episodes  # noqa: E402


class _Keep:
    """A writer that keeps the episodes."""

    def __init__(self):
        self.episodes = []

    def write(self, episodes):
        self.episodes += episodes


def _constant(episodes, field: str):
    out = copy.deepcopy(episodes)
    for ep in out:
        values = getattr(ep, field)
        values[1:] = 0.0 if field == "terms" else values[0]
    return out


def _size(path: Path) -> float:
    return path.stat().st_size / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=300)
    args = parser.parse_args()
    common.register_configs()
    cfg = common.check_config(common.compose("evaluate", [
        f"eval.episodes={args.episodes}", f"eval.batch_size={args.episodes}", "eval.progress=false"]))
    from formation.rollouts import RolloutRecorder

    keep = _Keep()
    run_episodes(cfg, pilots_for(cfg, "apf"), RolloutRecorder(keep, cfg.eval.seed, cfg.eval.split))
    world, episodes = World.from_env(cfg.env), keep.episodes
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "x.mcap"

        rows = McapWriter._rows

        def mcap(eps, leave_out: str = "") -> float:
            """Size, with the per-step messages of one topic (``leave_out``) not written."""
            def keep_rows(self, topic, *a):
                return None if topic == leave_out else rows(self, topic, *a)

            with mock.patch.object(McapWriter, "_rows", keep_rows):
                writer = McapWriter(path, world, {"config": ""})
                writer.write(eps)
                writer.close()
            return _size(path)

        whole = mcap(episodes)
        print(f"{len(episodes)} episodes, {sum(ep.steps for ep in episodes)} steps")
        print(f"rollouts.mcap            {whole:7.2f} MB")
        for field, what in (("position", "positions (/uav/state and /scene)"), ("terms", "reward terms and rewards"),
                            ("velocity", "velocities"), ("leader", "the leader (desired)")):
            print(f"  {what:<36} {whole - mcap(_constant(episodes, field)):6.2f} MB")
        for topic in ("/uav/state", "/scene"):
            print(f"  {'per-step ' + topic + ' (whole messages)':<36} {whole - mcap(episodes, topic):6.2f} MB")
        rrd_path = Path(tmp) / "x.rrd"
        import rerun

        stream = rerun.RecordingStream
        send, log, save = stream.send_columns, stream.log, stream.save

        def rrd(leave_out: str, footer: bool = True) -> float:
            """Size with one entity left out, or (``series``) the five scalar series of the ``uavs`` entity; or
            without the file's footer (its manifest of every chunk)."""
            series = {series_component(name) for name in SERIES}

            def keep_send(self, entity, *a, columns=(), **kw):
                if leave_out == "series":
                    columns = [c for c in columns if str(c.component_descriptor()) not in series]
                return None if entity.endswith(leave_out) else send(self, entity, *a, columns=columns, **kw)

            def keep_log(self, entity, *a, **kw):
                return None if entity.endswith(leave_out) else log(self, entity, *a, **kw)

            def keep_save(self, path, **kw):
                return save(self, path, write_footer=footer, **kw)

            with (mock.patch.object(stream, "send_columns", keep_send), mock.patch.object(stream, "log", keep_log),
                  mock.patch.object(stream, "save", keep_save)):
                writer = RrdWriter(rrd_path, world)
                writer.write(episodes)
                writer.close()
            return _size(rrd_path)

        whole = rrd("/nothing")
        print(f"rollouts.rrd             {whole:7.2f} MB")
        for entity in ("/uavs", "series", "/formation", "/trail", "/trees", "/targets"):
            what = "the five series (in uavs)" if entity == "series" else f"/episodes/*{entity}"
            print(f"  {what:<36} {whole - rrd(entity):6.2f} MB")
        print(f"  {'the footer (manifest of every chunk)':<36} {whole - rrd('/nothing', footer=False):6.2f} MB")
        constants = RrdWriter._constants

        def bare(self, n, offsets):
            """The constants of every episode (colours, radii, tree lengths) left out: all but the slots."""
            out = dict(constants(self, n, offsets))
            out.update(trees=rerun.Cylinders3D.from_fields(), targets=rerun.Points3D.from_fields(),
                       trail=rerun.LineStrips3D.from_fields(), uavs=[],
                       formation=[c for c in out["formation"] if str(c[0]).endswith("positions")])
            return out

        with mock.patch.object(RrdWriter, "_constants", bare):
            print(f"  {'colours, radii, lengths (11 comps.)':<36} {whole - rrd('/nothing'):6.2f} MB")

if __name__ == "__main__":
    main()
