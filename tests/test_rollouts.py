"""Rollout logs: the MCAP contract, figures recomputed from the per-step messages, the .rrd's entities,
no complete-looking file after a killed writer, the replay command's errors."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from mcap.reader import make_reader

from formation.config import MCAP_COMPRESSIONS
from formation.kernels import CAUSES
from formation.rollouts import (
    MCAP_NAME,
    PART,
    RRD_GRID,
    RRD_NAME,
    SERIES,
    TOPICS,
    TRAIL_EVERY,
    ZSTD_SETTINGS,
    _fixed_float,
    read_mcap,
    rrd_entities,
    series_component,
)
from runners import common
from runners.evaluate import pilots_for, run_logged

ROOT = Path(__file__).resolve().parent.parent
EPISODES = 4


def tiny_cfg(*extra: str):
    common.register_configs()
    return common.check_config(common.compose("evaluate", [
        f"eval.episodes={EPISODES}", "eval.batch_size=3", "env.max_steps=60", "eval.progress=false",
        "sim.compile=off", "sim.threads=1", "eval.seed=3", *extra]))


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """Four APF episodes (two batches: 3 + 1) with both logs; returns (dir, rows)."""
    out = tmp_path_factory.mktemp("rollouts")
    cfg = tiny_cfg()
    rows = run_logged(cfg, pilots_for(cfg, "apf"), out, "eval:\n  episodes: 4\n")
    return out, rows


def messages(path: Path) -> dict[str, list[dict]]:
    with open(path, "rb") as f:
        out: dict[str, list[dict]] = {t: [] for t in TOPICS}
        for _, channel, message in make_reader(f, validate_crcs=True).iter_messages(log_time_order=True):
            out[channel.topic].append(json.loads(message.data))
    return out


def test_both_files_and_no_part_left(logged):
    out, _ = logged
    assert (out / MCAP_NAME).stat().st_size > 0 and (out / RRD_NAME).stat().st_size > 0
    assert not list(out.glob(f"*{PART}"))


def test_message_counts_equal_the_statistics(logged):
    out, rows = logged
    with open(out / MCAP_NAME, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        stats, channels = summary.statistics, summary.channels
        counted: dict[int, int] = {}
        for _, channel, _ in reader.iter_messages():
            counted[channel.id] = counted.get(channel.id, 0) + 1
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert counted == dict(stats.channel_message_counts)
    assert sum(counted.values()) == stats.message_count
    by_topic = {channels[c].topic: n for c, n in counted.items()}
    assert by_topic["/episode/start"] == by_topic["/episode/end"] == EPISODES
    assert by_topic["/uav/state"] == sum(r["steps"] + 1 for r in rows)
    assert by_topic["/scene"] == by_topic["/uav/state"] + 0  # one per step, the first also draws the forest
    assert {s.name for s in summary.schemas.values()} >= {"foxglove.SceneUpdate"}
    # every chunk carries a message index per channel in it: indexed readers (Foxglove's) find messages through them
    indexed = {c for ci in summary.chunk_indexes for c in ci.message_index_offsets}
    assert summary.chunk_indexes and all(ci.message_index_offsets for ci in summary.chunk_indexes)
    assert indexed == set(counted)
    assert set(meta["run"]) >= {"config", "git_commit", "packages", "command"}
    assert "episodes: 4" in meta["run"]["config"]


def _is_vec3_list(x, n):
    return len(x) == n and all(len(v) == 3 and all(isinstance(c, float | int) for c in v) for v in x)


def test_every_field_present_and_typed(logged):
    out, _ = logged
    msgs = messages(out / MCAP_NAME)
    n = 9
    for s in msgs["/episode/start"]:
        for key in ("seed", "num_trees", "episode"):
            assert isinstance(s[key], int)
        for key in ("dt", "uav_radius", "tree_radius", "reach_radius", "tree_height", "leader_speed"):
            assert isinstance(s[key], float)
        assert len(s["trees"]) == s["num_trees"] and all(len(t) == 2 for t in s["trees"])
        for key in ("starts", "targets", "offsets"):
            assert _is_vec3_list(s[key], n)
        assert len(s["leader_start"]) == len(s["leader_target"]) == len(s["action_limit"]) == 3
        assert s["controllers"] == ["apf"] * n
    assert len({s["episode"] for s in msgs["/episode/start"]}) == EPISODES
    for m in msgs["/uav/state"]:
        assert isinstance(m["episode"], int) and isinstance(m["step"], int) and isinstance(m["time"], float)
        for key in ("position", "velocity", "desired"):
            assert _is_vec3_list(m[key], n)
        assert len(m["collided"]) == n and all(isinstance(c, bool) for c in m["collided"])
        assert all(c in CAUSES for c in m["cause"])
        if m["step"] == 0:
            assert m["reward"] is None and m["velocity"] == [[0.0] * 3] * n
        else:
            assert len(m["reward"]) == n and all(isinstance(r, float) for r in m["reward"])
            assert abs(m["time"] - m["step"] * 0.1) < 1e-9
    for e in msgs["/episode/end"]:
        assert isinstance(e["steps"], int) and isinstance(e["success"], bool)
        assert e["collision"] in CAUSES and len(e["reached"]) == n
        assert isinstance(e["path_cost"], float) and isinstance(e["stability"], float)
    scene = msgs["/scene"]
    assert {ent["id"] for ent in scene[0]["entities"]} == {"trees", "targets", "uavs"}
    assert len(scene[1]["entities"][0]["spheres"]) == n


def test_figures_recomputed_from_states_equal_episode_end_and_jsonl(logged):
    out, rows = logged
    msgs = messages(out / MCAP_NAME)
    starts = {s["episode"]: s for s in msgs["/episode/start"]}
    ends = {e["episode"]: e for e in msgs["/episode/end"]}
    for row in rows:
        k, end = row["episode"], ends[row["episode"]]
        for key in ("steps", "success", "collision", "path_cost", "stability", "min_clearance", "timeout"):
            assert end[key] == row[key], key  # exactly metrics.json's figures
        assert sum(end["reached"]) == row["reached"]
        states = sorted((m for m in msgs["/uav/state"] if m["episode"] == k), key=lambda m: m["step"])
        assert [m["step"] for m in states] == list(range(end["steps"] + 1))
        vel = np.array([m["velocity"] for m in states[1:]])
        path = float(np.linalg.norm(vel, axis=-1).sum() * starts[k]["dt"])
        assert path == pytest.approx(end["path_cost"], rel=2e-3, abs=2e-3)
        pos, des = np.array([m["position"] for m in states[1:]]), np.array([m["desired"] for m in states[1:]])
        stability = float((1.0 / (1.0 + np.linalg.norm(pos - des, axis=-1))).mean())
        assert stability == pytest.approx(end["stability"], abs=2e-3)
        last = np.array(states[-1]["position"])
        within = np.linalg.norm(last - np.array(starts[k]["targets"]), axis=-1) < starts[k]["reach_radius"]
        collided = any(any(m["collided"]) for m in states)
        assert (bool(within.all()) and not collided) == end["success"]
        assert np.array_equal(np.array(states[0]["position"]), np.array(starts[k]["starts"]))


def test_rrd_holds_every_episode(logged):
    out, rows = logged
    found = rrd_entities(out / RRD_NAME)
    for row in rows:
        root = f"/episodes/{row['episode']:04d}"
        for leaf in ("uavs", "trees", "targets", "trail", "formation"):
            assert f"{root}/{leaf}" in found, f"{root}/{leaf}"
    from rerun.chunk import RrdReader

    steps = {f"/episodes/{r['episode']:04d}/uavs": r["steps"] for r in rows}
    seen = set()
    for chunk in RrdReader(str(out / RRD_NAME)).stream():
        path = str(chunk.entity_path)
        if path in steps:  # one chunk: positions at steps 0 .. S, the five series from step 1, colours at step 0
            batch = chunk.to_record_batch()
            assert path not in seen and not chunk.is_static
            seen.add(path)
            assert batch.num_rows == steps[path] + 1 and batch.column("step").to_pylist()[0] == 0
            assert {series_component(name) for name in SERIES} <= set(batch.schema.names)
            assert batch.schema.field(series_component("R_obs")).type.value_type == pa.float16()
            stability = batch.column(series_component("stability")).to_pylist()
            assert stability[0] is None and all(len(v) == 9 for v in stability[1:])
            colors = batch.column("Points3D:colors").to_pylist()
            assert len(colors[0]) == 9 and all(c is None for c in colors[1:])
            assert all(len(p) == 9 for p in batch.column("Points3D:positions").to_pylist())
    assert seen == set(steps)


def test_rrd_positions_are_the_mcaps_on_a_sub_millimetre_grid(logged):
    """The .rrd's UAV positions and trails lie on the 1/1024 m grid and within 1 mm of the MCAP's (3 decimals)."""
    from rerun.chunk import RrdReader

    out, _ = logged
    _, episodes = read_mcap(out / MCAP_NAME)
    mcap = {f"/episodes/{ep.episode:04d}": ep.position for ep in episodes}
    compared = set()
    for chunk in RrdReader(str(out / RRD_NAME)).stream():
        root, _, leaf = str(chunk.entity_path).rpartition("/")
        if leaf not in ("uavs", "trail"):
            continue
        column = "Points3D:positions" if leaf == "uavs" else "LineStrips3D:strips"
        rows = chunk.to_record_batch().column(column).to_pylist()
        values, expected = np.array(rows), mcap[root]
        if leaf == "trail":  # one row, one strip per UAV: every TRAIL_EVERY-th step and the last
            values = values[0].transpose(1, 0, 2)
            expected = expected[np.unique(np.r_[np.arange(0, len(expected), TRAIL_EVERY), len(expected) - 1])]
        assert values.shape == expected.shape, (root, leaf)
        assert np.array_equal(values / RRD_GRID, np.round(values / RRD_GRID)), (root, leaf)
        assert np.abs(values - expected).max() <= 1e-3 + 1e-6, (root, leaf)
        compared.add((root, leaf))
    assert compared == {(root, leaf) for root in mcap for leaf in ("uavs", "trail")}


def test_small_mcap_compression_keeps_every_message_in_fewer_bytes(logged, tmp_path):
    assert tuple(ZSTD_SETTINGS) == MCAP_COMPRESSIONS  # what eval.mcap_compression accepts is what the writer has
    out, _ = logged
    cfg = tiny_cfg("eval.mcap_compression=small")
    run_logged(cfg, pilots_for(cfg, "apf"), tmp_path, "eval:\n  episodes: 4\n")
    assert messages(tmp_path / MCAP_NAME) == messages(out / MCAP_NAME)
    assert (tmp_path / MCAP_NAME).stat().st_size < (out / MCAP_NAME).stat().st_size


def test_read_mcap_rebuilds_the_episodes(logged):
    out, rows = logged
    world, episodes = read_mcap(out / MCAP_NAME)
    assert world.dt == pytest.approx(0.1) and [e.episode for e in episodes] == [r["episode"] for r in rows]
    for ep, row in zip(episodes, rows, strict=True):
        assert ep.steps == row["steps"] and ep.position.shape == (row["steps"] + 1, 9, 3)
        assert ep.row["path_cost"] == row["path_cost"]


def test_fixed_width_numbers_read_back_as_rounded_values():
    rng = np.random.default_rng(0)
    values = np.concatenate([rng.normal(0, 30, (50, 7)), [[-0.00049, -0.0005, 0.0, -0.0, 999.9994, -999.9994, 5]]])
    text, bad = _fixed_float(values, 3)
    assert not bad.any()
    width = 8
    for row, raw in zip(values, text.reshape(len(values), -1, width), strict=True):
        for v, chars in zip(row, raw, strict=True):
            assert json.loads(chars.tobytes().decode()) == pytest.approx(float(v), abs=0.0005 + 1e-9)  # to 1e-3
    _, bad = _fixed_float(np.array([[1.0, np.nan], [1.0, 2.0], [1000.0, 0.0], [np.inf, 0.0]]), 3)
    assert bad.tolist() == [True, False, True, True]


KILLED = textwrap.dedent("""
    import os, signal, sys
    sys.path.insert(0, {root!r})
    from pathlib import Path
    from formation.evaluate import run_episodes
    from formation.rollouts import RolloutRecorder, RolloutWriter, World
    from runners.evaluate import pilots_for
    from tests.test_rollouts import tiny_cfg

    cfg = tiny_cfg()
    class Killer(RolloutRecorder):
        def end_batch(self, sim, rows):
            super().end_batch(sim, rows)
            os.kill(os.getpid(), signal.SIGKILL)  # mid-run: after the first batch was written
    writer = RolloutWriter(Path({out!r}), World.from_env(cfg.env), {{"config": ""}})
    run_episodes(cfg, pilots_for(cfg, "apf"), Killer(writer, 0, "eval"))
""")


def test_killed_writer_leaves_no_complete_looking_file(tmp_path):
    code = KILLED.format(root=str(ROOT), out=str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr[-2000:]
    assert not (tmp_path / MCAP_NAME).exists() and not (tmp_path / RRD_NAME).exists()
    part = tmp_path / (MCAP_NAME + PART)
    assert part.exists()
    with open(part, "rb") as f, pytest.raises(Exception):  # noqa: B017 - any read error: not a complete MCAP
        make_reader(f).get_summary().statistics.message_count  # noqa: B018
    replay = subprocess.run([sys.executable, "runners/replay.py", str(tmp_path)], cwd=ROOT, capture_output=True,
                            text=True, timeout=60)
    assert replay.returncode == 2 and len(replay.stderr.strip().splitlines()) == 1
    assert "never finished" in replay.stderr


def test_replay_rejects_a_truncated_rrd_and_mcap(logged, tmp_path):
    out, _ = logged
    for name in (RRD_NAME, MCAP_NAME):
        data = (out / name).read_bytes()
        (tmp_path / name).write_bytes(data[: len(data) // 2])
    for extra in ([], ["--from-mcap"]):
        proc = subprocess.run([sys.executable, "runners/replay.py", str(tmp_path), *extra], cwd=ROOT,
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert proc.stderr.startswith("error: ")


def test_replay_from_mcap_rebuilds_an_rrd(logged, tmp_path):
    out, rows = logged
    rebuilt = tmp_path / "re.rrd"
    proc = subprocess.run([sys.executable, "runners/replay.py", str(out / MCAP_NAME), "--from-mcap", "--out",
                           str(rebuilt), "--episode", str(rows[1]["episode"]), "--screenshot", str(tmp_path / "x.png")],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert rebuilt.exists(), proc.stderr
    assert f"/episodes/{rows[1]['episode']:04d}/uavs" in rrd_entities(rebuilt)
    if proc.returncode == 0:
        assert (tmp_path / "x.png").stat().st_size > 10_000
    else:  # no Vulkan driver here: one line naming what to install
        assert proc.returncode == 2 and "mesa-vulkan-drivers" in proc.stderr


class _NaNAfter:
    """Hovers, then asks UAV 2 for a NaN velocity at step 3 (an invalid action ends the episode)."""

    name = "nan_test"

    def __init__(self):
        self.calls = 0

    def act(self, sim):
        import torch

        self.calls += 1
        out = torch.zeros(sim.num_envs, sim.num_uavs, 3)
        if self.calls == 3:
            out[:, 2] = float("nan")
        return out

    def reset(self, env_ids):
        pass


def test_invalid_action_is_logged_as_null_and_invalid_action(tmp_path):
    from formation.controllers import Pilots
    from formation.evaluate import run_episodes
    from formation.rollouts import RolloutRecorder, RolloutWriter, World

    cfg = tiny_cfg("eval.episodes=1", "eval.batch_size=1")
    with RolloutWriter(tmp_path, World.from_env(cfg.env), mcap=True, rrd=False) as writer:
        rows = run_episodes(cfg, lambda sim: Pilots(sim.num_uavs, _NaNAfter()),
                            RolloutRecorder(writer, cfg.eval.seed, cfg.eval.split))
    msgs = messages(tmp_path / MCAP_NAME)
    end = msgs["/episode/end"][0]
    assert end["collision"] == rows[0]["collision"] == "invalid_action" and not end["success"]
    last = msgs["/uav/state"][-1]
    assert last["step"] == end["steps"] and last["cause"][2] == "invalid_action" and last["collided"][2]
    assert msgs["/episode/start"][0]["controllers"] == ["nan_test"] * 9


def test_sampled_training_rollouts_only_when_enabled(tmp_path):
    """``chain.rollout_every=1`` leaves both files in every stage dir, with whole env-0 episodes whose figures
    match their per-step messages; the default (0) leaves none."""
    from formation.chain import ChainTrainer
    from formation.config import TrainConfig

    def trainer(every: int, name: str) -> ChainTrainer:
        cfg = TrainConfig()
        cfg.env.num_uavs, cfg.env.max_steps = 2, 10  # episodes of at most 10 steps: several per 32-step stage
        cfg.chain.rounds, cfg.chain.steps_per_stage, cfg.chain.stage_eval_episodes = 0, 512, 0
        cfg.chain.rollout_every = every
        cfg.ppo.num_envs, cfg.ppo.num_steps_per_env = 16, 8
        cfg.final_eval = False
        return ChainTrainer(cfg, tmp_path / name, progress=False)

    on = trainer(1, "on")
    on.run()
    for stage in on.stages:
        stage_dir = tmp_path / "on" / "stages" / stage.name
        assert (stage_dir / MCAP_NAME).exists() and (stage_dir / RRD_NAME).exists()
        assert not list(stage_dir.glob(f"*{PART}"))
        _, episodes = read_mcap(stage_dir / MCAP_NAME)
        assert len(episodes) >= 2 and all(ep.split == "train" for ep in episodes)
        assert "external" in episodes[0].controllers
        msgs = messages(stage_dir / MCAP_NAME)
        ends = {e["episode"]: e for e in msgs["/episode/end"]}
        for ep in episodes:
            end = ends[ep.episode]
            assert ep.steps == end["steps"] and len({ep.episode for ep in episodes}) == len(episodes)
            path = float(np.linalg.norm(ep.velocity[1:], axis=-1).sum() * 0.1)
            assert path == pytest.approx(end["path_cost"], rel=2e-3, abs=2e-3)
            stability = float(ep.stability[1:].mean())
            assert stability == pytest.approx(end["stability"], abs=2e-3)
        assert f"/episodes/{episodes[0].episode:04d}/uavs" in rrd_entities(stage_dir / RRD_NAME)
    off = trainer(0, "off")
    off.run()
    assert not list((tmp_path / "off").rglob("rollouts.*"))


def random_episode(rng, k: int, n: int, s: int, leader: np.ndarray | None = None):
    """Episode k of N UAVs and S steps, its arrays random (a drawn leader unless ``leader`` is given)."""
    from formation.rollouts import Episode

    return Episode(episode=k, seed=0, split="eval", trees=rng.uniform(0, 6, (5, 2)), targets=rng.normal(size=(n, 3)),
                   offsets=rng.normal(size=(n, 3)), leader_target=np.zeros(3), controllers=["apf"] * n,
                   position=rng.normal(size=(s + 1, n, 3)), velocity=rng.normal(size=(s + 1, n, 3)),
                   leader=rng.normal(size=(s + 1, 3)) if leader is None else leader,
                   terms=rng.normal(size=(s + 1, n, 4)), cause=np.zeros((s + 1, n), np.int64), row={"steps": s},
                   reached=np.zeros(n, bool))


def test_values_that_do_not_fit_mid_episode_keep_every_step_in_order(tmp_path):
    """A NaN and a value too large for the fixed width in the middle of an episode: those steps are rendered
    apart, yet every step 0 .. S is there once, in order, on both per-step channels (``sequence`` unset: 0)."""
    from formation.config import EnvConfig
    from formation.rollouts import McapWriter, World

    rng = np.random.default_rng(1)
    n, s = 3, 40
    eps = [random_episode(rng, k, n, s) for k in range(3)]
    eps[1].velocity[7, 2, 1] = np.nan
    eps[1].position[8, 0, 0] = 1234.5
    eps[2].terms[s, 1, 3] = -5000.0  # the last step
    writer = McapWriter(tmp_path / "x.mcap", World.from_env(EnvConfig()))
    writer.write(eps)
    writer.close()
    with open(tmp_path / "x.mcap", "rb") as f:
        seen = [(ch.topic, m, json.loads(m.data)) for _, ch, m in make_reader(f).iter_messages()]
    assert {m.sequence for _, m, _ in seen} == {0}
    times = {topic: [m.log_time for t, m, _ in seen if t == topic] for topic in ("/uav/state", "/scene")}
    assert times["/scene"] == times["/uav/state"] and len(times["/scene"]) == 3 * (s + 1)
    assert times["/scene"] == sorted(set(times["/scene"]))
    states = [m for t, _, m in seen if t == "/uav/state"]
    assert [(m["episode"], m["step"]) for m in states] == [(k, t) for k in range(3) for t in range(s + 1)]
    bad = states[s + 1 + 7]
    assert bad["velocity"][2][1] is None and bad["velocity"][2][0] == pytest.approx(eps[1].velocity[7, 2, 0], abs=1e-3)
    assert states[s + 1 + 8]["position"][0][0] == pytest.approx(1234.5)
    assert states[-1]["terms"][1][3] == pytest.approx(-5000.0)
    assert np.allclose(states[s + 1 + 9]["position"], eps[1].position[9], atol=6e-4)


def test_rrd_leader_rows_end_where_it_stops(tmp_path):
    """The leader's transform has one row per step up to the last step it moved, the same translations; a leader
    that moves to the end has a row at every step."""
    from rerun.chunk import RrdReader

    from formation.config import EnvConfig
    from formation.rollouts import RrdWriter, World

    rng = np.random.default_rng(2)
    n, s = 3, 40
    leaders = [np.cumsum(np.full((s + 1, 3), 0.04), axis=0) for _ in range(2)]
    leaders[0][11:] = leaders[0][10]  # stops at step 10
    eps = [random_episode(rng, k, n, s, leader) for k, leader in enumerate(leaders)]
    writer = RrdWriter(tmp_path / "x.rrd", World.from_env(EnvConfig()))
    writer.write(eps)
    writer.close()
    found = {}
    for chunk in RrdReader(str(tmp_path / "x.rrd")).stream():
        batch = chunk.to_record_batch()
        names = [c for c in batch.schema.names if c.endswith("translation")]
        if str(chunk.entity_path).endswith("/formation") and names and "step" in batch.schema.names:
            found[str(chunk.entity_path)] = (batch.column("step").to_pylist(),
                                             np.array([v[0] for v in batch.column(names[0]).to_pylist()]))
    for k, last in ((0, 10), (1, s)):
        steps, translation = found[f"/episodes/{k:04d}/formation"]
        assert steps == list(range(last + 1))
        assert np.allclose(translation, leaders[k][: last + 1], atol=1e-6)
