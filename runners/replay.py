"""Replay the rollouts of an evaluation in the Rerun viewer, or render one episode to a PNG headless.

    python runners/replay.py outputs/evaluate/<time>                  # rollouts.rrd in the viewer
    python runners/replay.py outputs/evaluate/<time> --episode 7      # only episode 7
    python runners/replay.py RUN_DIR --episode 7 --screenshot out.png # a still, no window (needs Vulkan)
    python runners/replay.py RUN_DIR --from-mcap                      # rebuild the .rrd from rollouts.mcap alone

A run dir, an .rrd or an .mcap file may be given. ``--episode K`` (and ``--screenshot``, which takes the
first episode of the file without it) writes a temporary one-episode recording with a blueprint showing
that episode. Headless screenshots use the viewer binary of the rerun wheel with the Vulkan software
renderer (``apt-get install mesa-vulkan-drivers``). Errors are one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import glob
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation.rollouts import (  # noqa: E402
    APP_ID,
    MCAP_NAME,
    PART,
    RRD_NAME,
    RolloutError,
    RrdWriter,
    blueprint,
    episode_path,
    read_mcap,
)

EXIT_BAD_INPUT = 2
VULKAN_ICDS = ("/usr/share/vulkan/icd.d/*.json", "/etc/vulkan/icd.d/*.json")


def fail(message: str) -> None:
    """One line on stderr, exit code 2 (the convention of runners/common.py, without its Hydra imports)."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(EXIT_BAD_INPUT)


def viewer_binary() -> str:
    """The ``rerun`` viewer: next to this Python (the wheel's entry point), else on PATH."""
    here = Path(sys.executable).parent / "rerun"
    found = str(here) if here.exists() else shutil.which("rerun")
    if not found:
        fail("no rerun viewer found: pip install rerun-sdk")
    return found


def locate(target: Path, name: str) -> Path:
    """``target`` itself if it is a file, else ``target/name``; fails on a missing or unfinished file."""
    path = target / name if target.is_dir() else target
    if not path.exists():
        part = path.with_name(path.name + PART)
        if part.exists():
            fail(f"{path} was never finished (only {part.name} exists: the run was killed while writing it)")
        fail(f"{path}: no such file")
    return path


def check_rrd(path: Path) -> None:
    """Fail unless ``rerun rrd verify`` accepts the file (a truncated .rrd has no footer)."""
    out = subprocess.run([viewer_binary(), "rrd", "verify", str(path)], capture_output=True, text=True)
    if out.returncode != 0:
        last = (out.stderr.strip() or out.stdout.strip() or "unknown error").splitlines()[-1]
        fail(f"{path} is not a complete .rrd ({last}); `rerun rrd optimize` can rescue what was flushed")


def episode_entities(path: Path) -> list[int]:
    """Episode indices that have entities in an .rrd, sorted."""
    from rerun.chunk import RrdReader

    found = set()
    for chunk in RrdReader(str(path)).stream():
        parts = str(chunk.entity_path).strip("/").split("/")
        if len(parts) >= 2 and parts[0] == "episodes" and parts[1].isdigit():
            found.add(int(parts[1]))
    return sorted(found)


def extract_episode(rrd: Path, episode: int, out: Path) -> None:
    """A one-episode copy of ``rrd`` (its chunks under the episode's path) with a blueprint showing it."""
    import rerun as rr
    from rerun.chunk import RrdReader

    prefix = episode_path(episode)
    rec = rr.RecordingStream(APP_ID)
    rec.save(str(out), default_blueprint=blueprint(episode))
    chunks = [c for c in RrdReader(str(rrd)).stream()
              if str(c.entity_path) == "/" or str(c.entity_path).startswith(prefix + "/")]
    rec.send_chunks(chunks)
    rec.flush()
    rec.disconnect()


def from_mcap(mcap: Path, out: Path, episode: int | None) -> list[int]:
    """Rebuild an .rrd from an MCAP file alone; returns the episodes written."""
    try:
        world, episodes = read_mcap(mcap, None if episode is None else {episode})
    except RolloutError as err:
        fail(str(err))
    writer = RrdWriter(out, world, episodes[0].episode)
    writer.write(episodes)
    writer.close()
    return [ep.episode for ep in episodes]


def screenshot(rrd: Path, png: Path, size: str) -> None:
    if not any(glob.glob(p) for p in VULKAN_ICDS):
        fail("--screenshot needs a Vulkan driver: apt-get install mesa-vulkan-drivers")
    cmd = [viewer_binary(), str(rrd), "--headless", "--renderer", "vulkan", "--screenshot-to", str(png),
           "--window-size", size]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if out.returncode != 0 or not png.exists():
        lines = [ln for ln in (out.stderr + out.stdout).splitlines() if "ERROR" in ln or "rror" in ln]
        fail(f"the headless viewer made no screenshot ({(lines or ['exit code ' + str(out.returncode)])[-1]}); "
             "is mesa-vulkan-drivers installed?")
    print(f"screenshot: {png}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("target", type=Path, help="a run dir (with rollouts.rrd / rollouts.mcap) or one such file")
    parser.add_argument("--episode", type=int, default=None, help="show only this episode index")
    parser.add_argument("--screenshot", type=Path, default=None, help="render a still to this PNG, headless")
    parser.add_argument("--window-size", default="1600x900", help="screenshot size, WIDTHxHEIGHT (logical points)")
    parser.add_argument("--from-mcap", action="store_true", help="rebuild the .rrd from rollouts.mcap alone")
    parser.add_argument("--out", type=Path, default=None,
                        help="with --from-mcap: where the rebuilt .rrd goes (default: next to the .mcap)")
    args = parser.parse_args(argv)
    if not args.target.exists():
        fail(f"{args.target}: no such file or directory")
    tmp = Path(tempfile.mkdtemp(prefix="replay-"))
    try:
        if args.from_mcap:
            mcap = locate(args.target, MCAP_NAME)
            rrd = args.out or mcap.with_name(mcap.stem + ".from-mcap.rrd")
            written = from_mcap(mcap, rrd, args.episode)
            print(f"rebuilt {rrd} from {mcap} ({len(written)} episodes)")
        else:
            rrd = locate(args.target, RRD_NAME)
        check_rrd(rrd)
        shown = rrd
        if args.episode is not None or args.screenshot is not None:
            available = episode_entities(rrd)
            if not available:
                fail(f"{rrd} holds no episode")
            episode = available[0] if args.episode is None else args.episode
            if episode not in available:
                fail(f"episode {episode} is not in {rrd} (it holds {available[0]} .. {available[-1]})")
            shown = tmp / f"episode{episode}.rrd"
            extract_episode(rrd, episode, shown)
        if args.screenshot is not None:
            screenshot(shown, args.screenshot, args.window_size)
        else:
            subprocess.run([viewer_binary(), str(shown)], check=False)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
