"""Rollout logs: every evaluation episode to an MCAP file (Foxglove) and a Rerun recording (.rrd).

The field-by-field contract of both files is ``docs/rollout-format.md``. Pieces:

- :class:`World` (the constants of the task) and :class:`Episode` (one episode as numpy arrays, steps 0 .. S);
- :class:`McapWriter` and :class:`RrdWriter` turn episodes into the two files; :class:`RolloutWriter` holds
  both, writes under temporary names and renames them when finished (a killed run leaves only ``*.part``);
- :class:`RolloutRecorder` is the :class:`formation.evaluate.EpisodeHook` that buffers the steps of a batch
  as tensors and hands whole episodes to the writer at the end of the batch;
- :class:`TrainingRecorder` follows env 0's episodes in training (``chain.rollout_every``) for the same writers;
- :func:`read_mcap` rebuilds episodes from an MCAP file alone (``runners/replay.py --from-mcap``).

Speed: an evaluation of 1000 episodes writes about 275 k steps. The ``/uav/state`` and per-step ``/scene``
JSON messages are rendered in bulk with numpy: every number gets a fixed-width field padded with spaces
(valid JSON whitespace), so all messages of a kind share one byte template whose holes are filled at once, and
the MCAP record headers are written into the same arrays. Messages holding a value that does not fit its field
(or a NaN) fall back to :func:`json.dumps`. Chunks are compressed in a worker thread (zstd releases the GIL).
"""

from __future__ import annotations

import json
import os
import sys
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np
import torch
import zstandard

from formation.config import EnvConfig
from formation.kernels import CAUSES

TOPICS = ("/episode/start", "/uav/state", "/episode/end", "/scene")
"""MCAP topics, the contract of docs/rollout-format.md."""
TERMS = ("R_obs", "R_pc", "R_fc", "R_vs")
"""Reward terms per UAV, in the order of ``kernels.Outcome.terms``."""
MCAP_NAME, RRD_NAME = "rollouts.mcap", "rollouts.rrd"
PART = ".part"
"""Suffix of a file being written; renamed away when the file is complete."""
APP_ID = "formation-rollouts"
"""Rerun application id of every recording (blueprints are matched to it)."""
EPISODE_GAP_S = 1.0
"""Pause, s, between two episodes on the MCAP log-time axis (Foxglove plays one file as one timeline)."""
TRAIL_EVERY = 3
"""The .rrd trails keep every third step (and the last): at most 0.21 m apart, a third of the points."""
RRD_GRID = 2.0**-10
"""The .rrd's UAV positions and trails are rounded to multiples of this, m (under 1 mm, the MCAP's 3 decimals): the
zero low mantissa bits of such float32 values let the file's LZ4 take 10% off the .rrd."""
PALETTE = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                    [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]], np.uint8)
"""UAV colours (RGB), UAV i takes ``PALETTE[i % 10]`` in both files."""


def uav_colors(num_uavs: int) -> np.ndarray:
    """Fixed colour per UAV, (N, 3) uint8."""
    return PALETTE[np.arange(num_uavs) % len(PALETTE)]


def episode_path(episode: int) -> str:
    """Rerun entity path of an episode's root, e.g. ``/episodes/0042``."""
    return f"/episodes/{episode:04d}"


# ---------------------------------------------------------------------------------------------- data
@dataclass
class World:
    """Constants shared by every episode of a run (copied into each ``/episode/start``)."""

    dt: float
    """Time step, s."""
    uav_radius: float
    """UAV sphere radius, m."""
    tree_radius: float
    """Tree cylinder radius, m."""
    tree_height: float
    """Tree height, m (trees stand on z = 0)."""
    reach_radius: float
    """Arrival radius around a target, m."""
    leader_speed: float
    """Virtual leader speed, m/s."""
    max_speed: float
    """Action bound, m/s (per axis for ``box``, on the norm for ``ball``)."""
    action_limit: str
    """``box`` or ``ball``."""

    @classmethod
    def from_env(cls, env: EnvConfig) -> World:
        return cls(dt=env.dt, uav_radius=env.uav_radius, tree_radius=env.tree_radius, tree_height=env.tree_height,
                   reach_radius=env.reach_radius, leader_speed=env.leader_speed, max_speed=env.max_speed,
                   action_limit=env.action_limit)


@dataclass
class Episode:
    """One episode, steps 0 .. S (S = ``row["steps"]``, the last step). N UAVs, T real trees."""

    episode: int
    """Episode index (unique within a file)."""
    seed: int
    """Seed of the episode stream."""
    split: str
    """``eval`` or ``train``."""
    trees: np.ndarray
    """Tree axes (x, y), m. Shape: (T, 2)."""
    targets: np.ndarray
    """UAV targets, m. Shape: (N, 3)."""
    offsets: np.ndarray
    """Formation offsets from the centre (the virtual leader), m. Shape: (N, 3)."""
    leader_target: np.ndarray
    """Virtual leader target, m. Shape: (3,)."""
    controllers: list[str]
    """What flew each UAV (``apf``, ``policy``, ``hover``, ``external``; ``policy+apf`` and ``external+apf`` for
    residual policies on the APF). Length N."""
    position: np.ndarray
    """UAV positions, m; row 0 is the start. Shape: (S + 1, N, 3)."""
    velocity: np.ndarray
    """Executed velocity that produced each row's position, m/s; row 0 is zero. Shape: (S + 1, N, 3)."""
    leader: np.ndarray
    """Virtual leader position, m; row 0 is its start. Shape: (S + 1, 3)."""
    terms: np.ndarray
    """Reward terms R_obs, R_pc, R_fc, R_vs per UAV; row 0 is NaN (no step taken). Shape: (S + 1, N, 4)."""
    cause: np.ndarray
    """Collision cause code per UAV at each step (``kernels.CAUSES``); row 0 is 0. Shape: (S + 1, N) int."""
    row: dict = field(default_factory=dict)
    """The episode's row of episodes.jsonl (success, collision, path_cost, stability, steps, ...)."""
    reached: np.ndarray | None = None
    """UAVs within reach_radius of their targets at the last step. Shape: (N,) bool."""

    @property
    def steps(self) -> int:
        """The last step index S."""
        return len(self.position) - 1

    @property
    def desired(self) -> np.ndarray:
        """Formation slots p_des = leader + offsets, m. Shape: (S + 1, N, 3)."""
        return self.leader[:, None, :] + self.offsets[None]

    @property
    def stability(self) -> np.ndarray:
        """Per-UAV stability 1 / (1 + |p - p_des|) at each step. Shape: (S + 1, N)."""
        return 1.0 / (1.0 + np.linalg.norm(self.position - self.desired, axis=-1))


def run_metadata(config_yaml: str, git_commit: str, command: list[str] | None = None) -> dict[str, str]:
    """The ``run`` metadata record: resolved config (YAML), git commit, package versions, command line."""
    versions = {}
    for name in ("formation-ppo", "torch", "numpy", "mcap", "rerun-sdk", "rsl-rl-lib", "hydra-core"):
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return {"config": config_yaml, "git_commit": git_commit, "command": json.dumps(command or sys.argv),
            "python": sys.version.split()[0], "packages": json.dumps(versions)}


# ---------------------------------------------------------------------------------------------- fixed-width JSON
_SPACE, _HOLE = 32, ord("#")


_INT_DIGITS = 3
"""Integer digits of a fixed-width number: |x| < 1000 (larger values take the slow path)."""


def _tables(decimals: int) -> tuple[np.ndarray, np.ndarray]:
    """Lookup tables of fixed-width number pieces: sign and integer part, right-aligned, (2 * 1000, 4) for the
    index ``neg * 1000 + int_part``; the point and zero-padded decimals, (10**decimals, 1 + decimals)."""
    limit = 10**_INT_DIGITS
    ints = [f"{'-' if neg else ''}{i}".rjust(_INT_DIGITS + 1) for neg in (0, 1) for i in range(limit)]
    fracs = ["." + str(i).zfill(decimals) for i in range(10**decimals)]
    return (np.frombuffer("".join(ints).encode(), np.uint8).reshape(2 * limit, -1),
            np.frombuffer("".join(fracs).encode(), np.uint8).reshape(10**decimals, decimals + 1))


def _fixed_float(values: np.ndarray, decimals: int) -> tuple[np.ndarray, np.ndarray]:
    """Numbers as fixed-width ASCII: ``values`` (M, K) -> bytes (M, K * (5 + decimals)), each number its sign
    and integer part right-aligned in 4 characters, the point, its decimals; and the rows (M,) bool where some
    value is not finite or not below 1000 in magnitude (those messages are rendered otherwise).

    Every number is one lookup in a table of all the values the width holds (2 M rows of 8 bytes for 3
    decimals, read as one uint64 each); at most 3 decimals."""
    if decimals > 3:
        raise ValueError(f"fixed-width numbers take at most 3 decimals, got {decimals}")
    scale = 10**decimals
    q = np.rint(np.asarray(values, np.float64) * scale)
    fits = np.abs(q) < 10**_INT_DIGITS * scale  # False for NaN and infinities too
    bad = ~fits.all(axis=1)
    if bad.any():
        q = np.where(fits, q, 0.0)
    m, k = q.shape
    width = _INT_DIGITS + 2 + decimals
    words = _full_table(decimals)[(q + 10**_INT_DIGITS * scale).astype(np.int64)].view(np.uint8).reshape(m, k, 8)
    return (words.reshape(m, -1) if width == 8 else words[..., :width].reshape(m, -1)), bad


_FULL: dict[int, np.ndarray] = {}


def _full_table(decimals: int) -> np.ndarray:
    """Every fixed-width number of ``decimals`` (at most 3) decimals, -999.999 .. 999.999 for 3, as 8 bytes
    (padded with spaces after the number where it is shorter) read as one uint64: (2 * 1000 * 10**decimals,)."""
    if decimals not in _FULL:
        ints, fracs = _tables(decimals)
        limit = 10**_INT_DIGITS * 10**decimals
        q = np.arange(-limit, limit, dtype=np.int64)  # row 0 (-1000.000) is never looked up
        ip, fr = np.divmod(np.minimum(np.abs(q), limit - 1), 10**decimals)
        rows = np.full((len(q), 8), _SPACE, np.uint8)
        rows[:, : _INT_DIGITS + 1] = ints[ip + (q < 0) * 10**_INT_DIGITS]
        rows[:, _INT_DIGITS + 1: _INT_DIGITS + 2 + decimals] = fracs[fr]
        _FULL[decimals] = rows.view("<u8").ravel()
    return _FULL[decimals]


def _fixed_int(values: np.ndarray, digits: int) -> np.ndarray:
    """Non-negative integers (M, K) as right-aligned ASCII of ``digits`` characters: bytes (M, K * digits)."""
    a = np.asarray(values, np.int64)
    d = (a[..., None] // (10 ** np.arange(digits - 1, -1, -1, dtype=np.int64))) % 10
    lead = np.cumsum(d != 0, axis=-1) == 0
    lead[..., -1] = False
    return np.where(lead, _SPACE, d + 48).astype(np.uint8).reshape(len(a), -1)


def _table(words: list[str]) -> np.ndarray:
    """Right-aligned fixed-width JSON literals as a lookup table, (len(words), W) uint8."""
    width = max(len(w) for w in words)
    return np.frombuffer("".join(w.rjust(width) for w in words).encode(), np.uint8).reshape(len(words), width)


_BOOL = _table(["false", "true"])
_CAUSE = _table([json.dumps(c) for c in CAUSES])


class _Template:
    """A JSON message with fixed-width holes (runs of ``#``), filled for M messages at once.

    ``blocks`` lists the holes in text order as (outer, inner, width): a grid of outer x inner numbers of
    ``width`` characters at regular spacing (e.g. N UAVs x 3 axes). Each block is filled through one strided
    view, which is much faster than scattering single bytes.
    """

    def __init__(self, text: str, blocks: list[tuple[int, int, int]]):
        self.bytes = np.frombuffer(text.encode(), np.uint8)
        hole = np.concatenate([[False], self.bytes == _HOLE, [False]])
        starts = np.flatnonzero(~hole[:-1] & hole[1:])
        ends = np.flatnonzero(hole[:-1] & ~hole[1:])
        self.blocks: list[tuple[int, int, int, int, int, int]] = []
        at = 0
        for outer, inner, width in blocks:
            run = starts[at:at + outer * inner].reshape(outer, inner)
            if not (ends[at:at + outer * inner] - starts[at:at + outer * inner] == width).all():
                raise ValueError("template holes do not match their blocks")
            si = int(run[0, 1] - run[0, 0]) if inner > 1 else 0
            so = int(run[1, 0] - run[0, 0]) if outer > 1 else 0
            if not (run == run[0, 0] + so * np.arange(outer)[:, None] + si * np.arange(inner)).all():
                raise ValueError("template holes are not evenly spaced")
            self.blocks.append((int(run[0, 0]), outer, inner, width, so, si))
            at += outer * inner
        if at != len(starts):
            raise ValueError("template has holes outside its blocks")

    def fill(self, pieces: list[np.ndarray], head: int = 0) -> np.ndarray:
        """``pieces[b]`` (M, outer * inner * width) uint8 for block b -> M messages, (M, head + size) uint8; the
        first ``head`` columns are left for the caller (an MCAP record header)."""
        m, size = len(pieces[0]), len(self.bytes)
        out = np.empty((m, head + size), np.uint8)
        out[:, head:] = self.bytes
        for (base, outer, inner, width, so, si), piece in zip(self.blocks, pieces, strict=True):
            view = np.lib.stride_tricks.as_strided(out[:, head + base:], shape=(m, outer, inner, width),
                                                   strides=(head + size, so, si, 1))
            view[...] = piece.reshape(m, outer, inner, width)
        return out


def _h(width: int) -> str:
    return "#" * width


def _vecs(count: int, dim: int, number: str) -> str:
    inner = "[" + ",".join([number] * dim) + "]"
    return "[" + ",".join([inner] * count) + "]"


# decimals of the numbers of /uav/state: positions and velocities to 1 mm (/s), rewards to 1e-3, time to 1 ms;
# the spheres of the per-step /scene (display only) to 1 cm
_POS, _VEL, _REW, _TIME, _SCENE_POS = 3, 3, 3, 3, 2
_EP_DIGITS, _STEP_DIGITS, _NS_DIGITS = 9, 6, 9


def _w(decimals: int) -> str:
    """The template of one fixed-width number (sign and integer part, point, decimals)."""
    return "#" * (_INT_DIGITS + 2 + decimals)


def _nw(decimals: int) -> int:
    return _INT_DIGITS + 2 + decimals


def _state_template(n: int) -> _Template:
    p, v, r = _w(_POS), _w(_VEL), _w(_REW)
    pw, vw, rw = _nw(_POS), _nw(_VEL), _nw(_REW)
    return _Template(
        f'{{"episode":{_h(_EP_DIGITS)},"step":{_h(_STEP_DIGITS)},"time":{_w(_TIME)},'
        f'"position":{_vecs(n, 3, p)},"velocity":{_vecs(n, 3, v)},"desired":{_vecs(n, 3, p)},'
        f'"reward":[{",".join([r] * n)}],"terms":{_vecs(n, 4, r)},'
        f'"collided":[{",".join([_h(_BOOL.shape[1])] * n)}],"cause":[{",".join([_h(_CAUSE.shape[1])] * n)}]}}',
        [(1, 1, _EP_DIGITS), (1, 1, _STEP_DIGITS), (1, 1, _nw(_TIME)), (n, 3, pw), (n, 3, vw), (n, 3, pw),
         (1, n, rw), (n, 4, rw), (1, n, _BOOL.shape[1]), (1, n, _CAUSE.shape[1])])


def _pose(x: str, y: str, z: str) -> str:
    return f'{{"position":{{"x":{x},"y":{y},"z":{z}}},"orientation":{{"x":0,"y":0,"z":0,"w":1}}}}'


def _color(rgb: np.ndarray, alpha: float = 1.0) -> str:
    r, g, b = (float(c) / 255.0 for c in rgb)  # fixed width, so that every sphere has the same length
    return f'{{"r":{r:.3f},"g":{g:.3f},"b":{b:.3f},"a":{alpha:.3f}}}'


def _entity(stamp: str, ident: str, spheres: str = "", cylinders: str = "") -> str:
    return (f'{{"timestamp":{stamp},"frame_id":"world","id":"{ident}","lifetime":{{"sec":0,"nsec":0}},'
            f'"frame_locked":false,"metadata":[],"arrows":[],"cubes":[],"spheres":[{spheres}],'
            f'"cylinders":[{cylinders}],"lines":[],"triangles":[],"texts":[],"models":[]}}')


def _scene_template(n: int, uav_radius: float) -> _Template:
    p, size = _w(_SCENE_POS), 2 * uav_radius
    spheres = ",".join(f'{{"pose":{_pose(p, p, p)},"size":{{"x":{size},"y":{size},"z":{size}}},'
                       f'"color":{_color(c)}}}' for c in uav_colors(n))
    stamp = f'{{"sec":{_h(_NS_DIGITS + 1)},"nsec":{_h(_NS_DIGITS)}}}'
    return _Template(f'{{"deletions":[],"entities":[{_entity(stamp, "uavs", spheres=spheres)}]}}',
                     [(1, 1, _NS_DIGITS + 1), (1, 1, _NS_DIGITS), (n, 3, _nw(_SCENE_POS))])


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _round(x: np.ndarray, decimals: int = 3) -> list:
    """Rounded nested lists for json.dumps; NaN and infinities become None (null)."""
    a = np.round(np.asarray(x, np.float64), decimals)
    return a.tolist() if np.isfinite(a).all() else _nan_to_none(a.tolist())


def _nan_to_none(x):
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    return x if x == x and x not in (float("inf"), float("-inf")) else None


# ---------------------------------------------------------------------------------------------- MCAP
def _schema(title: str, properties: dict, required: list[str] | None = None) -> bytes:
    return json.dumps({"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
                       "properties": properties, "required": required or list(properties)}).encode()


_NUM, _INT, _BOOLT, _STR = {"type": "number"}, {"type": "integer"}, {"type": "boolean"}, {"type": "string"}
_NUMN = {"type": ["number", "null"]}


def _arr(item: dict, length: int | None = None) -> dict:
    out: dict = {"type": "array", "items": item}
    if length is not None:
        out.update(minItems=length, maxItems=length)
    return out


_VEC3 = _arr(_NUMN, 3)
START_SCHEMA = _schema("formation.EpisodeStart", {
    "episode": _INT, "seed": _INT, "split": _STR, "dt": _NUM, "uav_radius": _NUM, "tree_radius": _NUM,
    "reach_radius": _NUM, "num_trees": _INT, "trees": _arr(_arr(_NUM, 2)), "tree_height": _NUM,
    "starts": _arr(_VEC3), "targets": _arr(_VEC3), "offsets": _arr(_VEC3), "leader_start": _VEC3,
    "leader_target": _VEC3, "leader_speed": _NUM, "action_limit": _arr(_NUM, 3), "action_limit_kind": _STR,
    "controllers": _arr(_STR)})
STATE_SCHEMA = _schema("formation.UavState", {
    "episode": _INT, "step": _INT, "time": _NUM, "position": _arr(_VEC3), "velocity": _arr(_VEC3),
    "desired": _arr(_VEC3), "reward": {"type": ["array", "null"], "items": _NUMN},
    "terms": {"type": ["array", "null"], "items": _arr(_NUMN, 4)}, "collided": _arr(_BOOLT),
    "cause": _arr({"enum": list(CAUSES)})})
END_SCHEMA = _schema("formation.EpisodeEnd", {
    "episode": _INT, "steps": _INT, "success": _BOOLT, "collision": {"enum": list(CAUSES)}, "timeout": _BOOLT,
    "path_cost": _NUMN, "stability": _NUMN, "min_clearance": _NUMN, "reached": _arr(_BOOLT),
    "reached_count": _INT, "seed": _INT, "split": _STR})
_TIME_T = {"type": "object", "properties": {"sec": _INT, "nsec": _INT}}
_XYZ = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_POSE = {"type": "object", "properties": {"position": _XYZ, "orientation": {
    "type": "object", "properties": {k: _NUM for k in "xyzw"}}}}
_RGBA = {"type": "object", "properties": {k: _NUM for k in "rgba"}}
SCENE_SCHEMA = _schema("foxglove.SceneUpdate", {
    "deletions": _arr({"type": "object", "properties": {"timestamp": _TIME_T, "type": _INT, "id": _STR}}),
    "entities": _arr({"type": "object", "properties": {
        "timestamp": _TIME_T, "frame_id": _STR, "id": _STR, "lifetime": _TIME_T, "frame_locked": _BOOLT,
        "metadata": _arr({"type": "object"}), "arrows": _arr({"type": "object"}), "cubes": _arr({"type": "object"}),
        "spheres": _arr({"type": "object", "properties": {"pose": _POSE, "size": _XYZ, "color": _RGBA}}),
        "cylinders": _arr({"type": "object", "properties": {"pose": _POSE, "size": _XYZ, "bottom_scale": _NUM,
                                                            "top_scale": _NUM, "color": _RGBA}}),
        "lines": _arr({"type": "object"}), "triangles": _arr({"type": "object"}), "texts": _arr({"type": "object"}),
        "models": _arr({"type": "object"})}})})


ZSTD_SETTINGS = {
    "fast": {"level": 1},
    "small": {"strategy": 5, "window_log": 22, "hash_log": 17, "chain_log": 16, "search_log": 1, "min_match": 4}}
"""zstd settings of the MCAP chunks, by ``eval.mcap_compression`` (keys: :data:`formation.config.MCAP_COMPRESSIONS`):
``fast`` is level 1, which on these fixed-width messages compresses better than the default level 3; ``small`` is the
lazy2 strategy (5) with a short search, whose chunks come out about 17% smaller than level 1's at 4-5x its time (in
the writer's worker thread; ``python benchmarks/mcap_compression.py RUN_DIR`` compares them). Its window (4 MiB)
holds a whole chunk."""


def zstd_compressor(setting: str):
    """The zstd compressor of one of :data:`ZSTD_SETTINGS`."""
    if setting not in ZSTD_SETTINGS:
        raise ValueError(f"unknown MCAP compression {setting!r}; choose one of {', '.join(ZSTD_SETTINGS)}")
    params = ZSTD_SETTINGS[setting]
    if set(params) == {"level"}:
        return zstandard.ZstdCompressor(level=params["level"])
    return zstandard.ZstdCompressor(compression_params=zstandard.ZstdCompressionParameters(**params))
CHUNK_BYTES = 4 << 20
"""Uncompressed size of an MCAP chunk, bytes, reached at an episode's end (larger chunks compress a little
better)."""
_HEADER = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
                    ("log_time", "<u8"), ("publish_time", "<u8")])
"""An MCAP message record's header (31 bytes, packed): opcode, record length, channel id, sequence, times."""


def _headers(out: np.ndarray, channel: int, ns: np.ndarray) -> None:
    """Write the record headers of M messages of one channel into ``out[:, :31]`` (out: (M, 31 + size) uint8,
    the message bytes after the header). ``sequence`` is 0, the value of an optional field left unset (a
    per-channel counter, when non-zero): the messages carry their episode and step, and a counter that differs in
    every message cost 2.6 MB of the MCAP of 1000 episodes in ``benchmarks/logging_overhead.py`` after zstd."""
    from mcap.opcode import Opcode

    head = np.empty(len(out), _HEADER)
    head["opcode"], head["length"], head["channel"] = Opcode.MESSAGE, out.shape[1] - 9, channel
    head["sequence"], head["log_time"], head["publish_time"] = 0, ns, ns
    out[:, : _HEADER.itemsize] = head.view(np.uint8).reshape(len(out), _HEADER.itemsize)


class _BulkIndex:
    """An MCAP MessageIndex record whose entries are written as one numpy buffer."""

    def __init__(self, channel_id: int, records: np.ndarray):
        self.channel_id, self.records = channel_id, records

    def write(self, stream) -> None:
        from mcap.opcode import Opcode

        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(self.records) * 16)
        stream.write(np.ascontiguousarray(self.records, dtype="<u8").tobytes())
        stream.finish_record()


class _Stream:
    """The pending records of one run of chunks: parts of whole records (uint8 arrays) with, per record, its
    channel, log time and length. Each topic of many messages has its own stream, so that a chunk holds messages
    of one kind: zstd finds more in a chunk of /uav/state alone than in one that alternates it with /scene."""

    def __init__(self):
        self.parts: list[np.ndarray] = []
        self.channel: list[np.ndarray] = []
        self.ns: list[np.ndarray] = []
        self.length: list[np.ndarray] = []
        self.bytes = 0

    def add(self, records: np.ndarray, channel: int, ns: np.ndarray) -> None:
        """M records of one channel and one length, (M, L) uint8, at log times ``ns`` (M,)."""
        if not len(records):
            return
        self.parts.append(records.reshape(-1))
        self.channel.append(np.full(len(records), channel, np.uint16))
        self.ns.append(np.asarray(ns, np.uint64))
        self.length.append(np.full(len(records), records.shape[1], np.int64))
        self.bytes += records.size


class McapWriter:
    """Writes episodes to one MCAP file (zstd chunks, JSON messages with JSON schemas).

    Log times: episode k's step t is at ``t0_k + t * dt``, where ``t0_k`` follows the end of the previous
    episode written by ``EPISODE_GAP_S``, so the episodes play one after the other in Foxglove. Chunks hold one
    of three streams each (``/uav/state``; ``/scene``; ``/episode/start`` with ``/episode/end``), so chunks of
    different streams overlap in time; indexed readers (Foxglove, ``iter_messages(log_time_order=True)``) merge
    them by log time.
    """

    def __init__(self, path: Path, world: World, metadata: dict[str, str] | None = None, compression: str = "fast"):
        from mcap.well_known import MessageEncoding, SchemaEncoding
        from mcap.writer import CompressionType, Writer

        self.path, self.world = Path(path), world
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="formation-ppo rollouts")
        self._channels = {}
        for topic, name, schema in (("/episode/start", "formation.EpisodeStart", START_SCHEMA),
                                    ("/uav/state", "formation.UavState", STATE_SCHEMA),
                                    ("/episode/end", "formation.EpisodeEnd", END_SCHEMA),
                                    ("/scene", "foxglove.SceneUpdate", SCENE_SCHEMA)):
            sid = self._writer.register_schema(name, SchemaEncoding.JSONSchema, schema)
            self._channels[topic] = self._writer.register_channel(topic, MessageEncoding.JSON, sid)
        if metadata:
            self._writer.add_metadata("run", metadata)
        self._dt_ns = round(world.dt * 1e9)
        self._streams = {"/uav/state": _Stream(), "/scene": _Stream(), "/episode/start": _Stream()}
        self._stream_of = {"/uav/state": "/uav/state", "/scene": "/scene", "/episode/start": "/episode/start",
                           "/episode/end": "/episode/start"}
        self._zstd = zstd_compressor(compression)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="mcap-chunks")
        self._closed: list = []
        self._clock = 0
        self._templates: dict[int, tuple[_Template, _Template]] = {}
        self.episodes: list[int] = []

    def _one(self, topic: str, ns: int, data: bytes) -> None:
        """One message rendered by json.dumps."""
        channel = self._channels[topic]
        out = np.empty((1, _HEADER.itemsize + len(data)), np.uint8)
        out[0, _HEADER.itemsize:] = np.frombuffer(data, np.uint8)
        _headers(out, channel, np.array([ns]))
        self._streams[self._stream_of[topic]].add(out, channel, np.array([ns]))

    def _rows(self, topic: str, records: np.ndarray, ns: np.ndarray) -> None:
        """Messages of one topic rendered from a template, (M, 31 + size) uint8 with room for the header."""
        channel = self._channels[topic]
        _headers(records, channel, ns)
        self._streams[topic].add(records, channel, ns)

    def _flush(self, name: str, at_least: int = 0) -> None:
        """Close a stream's pending records into one chunk, if they hold at least ``at_least`` bytes.

        The records and their message indexes were built as numpy bytes. The chunk is compressed (zstd, one of
        :data:`ZSTD_SETTINGS`) and checksummed in a worker thread,
        which releases the GIL, so that it overlaps with rendering the next episodes; chunks are written to the
        file in the order they were closed (:meth:`_write_chunks`).
        """
        pending = self._streams[name]
        if not pending.parts or pending.bytes < at_least:
            return
        raw = b"".join(pending.parts)
        channel, ns, length = (np.concatenate(x) for x in (pending.channel, pending.ns, pending.length))
        offset = (np.cumsum(length) - length).astype(np.uint64)
        job = self._pool.submit(lambda raw=raw: (self._zstd.compress(raw), zlib.crc32(raw)))
        self._closed.append((job, len(raw), channel, ns, offset))
        self._streams[name] = _Stream()
        self._write_chunks(wait=False)

    def _write_chunks(self, wait: bool) -> None:
        """Write the closed chunks whose compression finished (all of them with ``wait``), in order, with their
        message indexes; the chunk, its indexes and the statistics go through the Writer's private record
        builder, stream and summary lists (mcap 1.6.x, pinned in pyproject.toml), so ``finish()`` writes a
        normal summary. The tests read every file back with CRC checks."""
        from mcap.records import Chunk, ChunkIndex

        w = self._writer
        stats, builder, stream = w._Writer__statistics, w._Writer__record_builder, w._Writer__stream
        while self._closed and (wait or self._closed[0][0].done()):
            job, size, channel, ns, offset = self._closed.pop(0)
            packed, crc = job.result()
            first, last = int(ns.min()), int(ns.max())
            chunk = Chunk(compression="zstd", data=packed, message_start_time=first, message_end_time=last,
                          uncompressed_crc=crc, uncompressed_size=size)
            w._Writer__flush()
            start = stream.tell()
            chunk.write(builder)
            length = builder.count
            entry = ChunkIndex(message_start_time=first, message_end_time=last, chunk_start_offset=start,
                               chunk_length=length, message_index_offsets={}, message_index_length=0,
                               compression="zstd", compressed_size=len(packed), uncompressed_size=size)
            for c in np.unique(channel).tolist():
                mine = channel == c
                entry.message_index_offsets[c] = start + builder.count
                _BulkIndex(c, np.stack([ns[mine], offset[mine]], axis=1)).write(builder)
                stats.channel_message_counts[c] += int(mine.sum())
            entry.message_index_length = builder.count - length
            w._Writer__flush()
            w._Writer__chunk_indices.append(entry)
            stats.message_start_time = first if stats.message_count == 0 else min(stats.message_start_time, first)
            stats.message_end_time = max(stats.message_end_time, last)
            stats.message_count += len(ns)
            stats.chunk_count += 1

    def write(self, episodes: list[Episode]) -> None:
        """Append episodes (in the given order) to the file."""
        for group in _groups(episodes, 4096):
            self._write_group(group)

    def _write_group(self, episodes: list[Episode]) -> None:
        n = episodes[0].position.shape[1]
        if n not in self._templates:
            self._templates[n] = (_state_template(n), _scene_template(n, self.world.uav_radius))
        state_t, scene_t = self._templates[n]
        t0 = []
        for ep in episodes:
            t0.append(self._clock)
            self._clock += (ep.steps + 1) * self._dt_ns + round(EPISODE_GAP_S * 1e9)
        states, scenes, ns, bad = self._render_steps(episodes, t0, state_t, scene_t)
        at = 0
        for ep, start in zip(episodes, t0, strict=True):
            self._one("/episode/start", start, json.dumps(self._start_message(ep)).encode())
            self._one("/scene", start, self._static_scene(ep, start).encode())
            self._one("/uav/state", start, json.dumps(_state_dict(ep, 0, self.world.dt)).encode())
            # steps 1 .. S from the templates, in runs between the rare messages that did not fit them
            cut = [at, *(at + t - 1 for t in bad.get(ep.episode, ())), at + ep.steps]
            for i, (a, b) in enumerate(zip(cut[:-1], cut[1:], strict=True)):
                first = a if i == 0 else a + 1
                self._rows("/uav/state", states[first:b], ns[first:b])
                self._rows("/scene", scenes[first:b], ns[first:b])
                if b < at + ep.steps:
                    t, when = b - at + 1, int(ns[b])
                    self._one("/uav/state", when, json.dumps(_state_dict(ep, t, self.world.dt)).encode())
                    self._one("/scene", when, json.dumps(self._uav_scene(ep, t, when)).encode())
            at += ep.steps
            self._one("/episode/end", start + ep.steps * self._dt_ns, json.dumps(_end_message(ep)).encode())
            self.episodes.append(ep.episode)
            for name in self._streams:
                self._flush(name, at_least=CHUNK_BYTES)

    def _render_steps(self, episodes: list[Episode], t0: list[int], state_t: _Template, scene_t: _Template
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[int, list[int]]]:
        """The /uav/state and /scene records of steps 1 .. S of every episode, in order, each (M, 31 + size)
        uint8 with room for the record header; their log times (M,); and per episode the steps whose values do
        not fit the fixed widths (those rows are rendered by :func:`json.dumps` instead)."""
        counts = [ep.steps for ep in episodes]
        m = sum(counts)
        head = _HEADER.itemsize
        if m == 0:
            return (np.empty((0, head + len(state_t.bytes)), np.uint8),
                    np.empty((0, head + len(scene_t.bytes)), np.uint8), np.empty(0, np.int64), {})
        ep_idx = np.repeat(np.array([ep.episode for ep in episodes], np.int64), counts)
        step = np.concatenate([np.arange(1, c + 1) for c in counts])
        start = np.repeat(np.array(t0, np.int64), counts)
        pos = np.concatenate([ep.position[1:] for ep in episodes]).reshape(m, -1)
        vel = np.concatenate([ep.velocity[1:] for ep in episodes]).reshape(m, -1)
        des = np.concatenate([ep.desired[1:] for ep in episodes]).reshape(m, -1)
        terms = np.concatenate([ep.terms[1:] for ep in episodes])
        cause = np.concatenate([ep.cause[1:] for ep in episodes])
        f_time, b0 = _fixed_float((step * self.world.dt)[:, None], _TIME)
        f_pos, b1 = _fixed_float(pos, _POS)
        f_vel, b2 = _fixed_float(vel, _VEL)
        f_des, b3 = _fixed_float(des, _POS)
        f_rew, b5 = _fixed_float(terms.sum(-1), _REW)
        f_terms, b6 = _fixed_float(terms.reshape(m, -1), _REW)
        states = state_t.fill([_fixed_int(ep_idx[:, None], _EP_DIGITS), _fixed_int(step[:, None], _STEP_DIGITS),
                               f_time, f_pos, f_vel, f_des, f_rew, f_terms,
                               _BOOL[(cause != 0).astype(np.int64)].reshape(m, -1), _CAUSE[cause].reshape(m, -1)],
                              head)
        ns = start + step * self._dt_ns
        f_spos, b7 = _fixed_float(pos, _SCENE_POS)
        scenes = scene_t.fill([_fixed_int((ns // 1_000_000_000)[:, None], _NS_DIGITS + 1),
                               _fixed_int((ns % 1_000_000_000)[:, None], _NS_DIGITS), f_spos], head)
        bad: dict[int, list[int]] = {}
        for i in np.flatnonzero(b0 | b1 | b2 | b3 | b5 | b6 | b7 | (ep_idx >= 10**_EP_DIGITS)).tolist():
            bad.setdefault(int(ep_idx[i]), []).append(int(step[i]))
        return states, scenes, ns, bad

    def _start_message(self, ep: Episode) -> dict:
        w = self.world
        return {"episode": ep.episode, "seed": ep.seed, "split": ep.split, "dt": w.dt, "uav_radius": w.uav_radius,
                "tree_radius": w.tree_radius, "reach_radius": w.reach_radius, "num_trees": len(ep.trees),
                "trees": _round(ep.trees, 5), "tree_height": w.tree_height, "starts": _round(ep.position[0], 5),
                "targets": _round(ep.targets, 5), "offsets": _round(ep.offsets, 5),
                "leader_start": _round(ep.leader[0], 5), "leader_target": _round(ep.leader_target, 5),
                "leader_speed": w.leader_speed, "action_limit": [w.max_speed] * 3, "action_limit_kind": w.action_limit,
                "controllers": list(ep.controllers)}

    def _static_scene(self, ep: Episode, ns: int) -> str:
        """Episode start: delete every entity of the previous episode, then draw trees and targets (JSON text;
        the T trees are formatted from one template, which is several times faster than json.dumps of dicts)."""
        w, stamp = self.world, _stamp(ns)
        h, d = w.tree_height, 2 * w.tree_radius
        tree = ('"pose":' + _pose("%r", "%r", repr(h / 2)) + f',"size":{{"x":{d!r},"y":{d!r},"z":{h!r}}},'
                '"bottom_scale":1,"top_scale":1,"color":{"r":0.45,"g":0.3,"b":0.15,"a":1}')
        trees = ",".join(f"{{{tree}}}" % (x, y) for x, y in _round(ep.trees))
        colors = uav_colors(len(ep.targets)) / 255.0
        r = 2 * w.reach_radius
        targets = [{"pose": _pose_dict(*p), "size": {"x": r, "y": r, "z": r},
                    "color": {"r": round(c[0], 3), "g": round(c[1], 3), "b": round(c[2], 3), "a": 0.35}}
                   for p, c in zip(_round(ep.targets), colors.tolist(), strict=True)]
        stamp_text = json.dumps(stamp, separators=(",", ":"))
        return (f'{{"deletions":[{{"timestamp":{stamp_text},"type":1,"id":""}}],"entities":['
                f'{_entity(stamp_text, "trees", cylinders=trees)},'
                f'{json.dumps(_entity_dict(stamp, "targets", targets))},'
                f'{json.dumps(self._uav_scene(ep, 0, ns)["entities"][0])}]}}')

    def _uav_scene(self, ep: Episode, t: int, ns: int) -> dict:
        size = 2 * self.world.uav_radius
        spheres = [{"pose": _pose_dict(*p), "size": {"x": size, "y": size, "z": size},
                    "color": {"r": round(c[0], 3), "g": round(c[1], 3), "b": round(c[2], 3), "a": 1}}
                   for p, c in zip(_round(ep.position[t], _SCENE_POS),
                                   (uav_colors(ep.position.shape[1]) / 255.0).tolist(), strict=True)]
        return {"deletions": [], "entities": [_entity_dict(_stamp(ns), "uavs", spheres)]}

    def close(self) -> None:
        for name in self._streams:
            self._flush(name)
        self._write_chunks(wait=True)
        self._pool.shutdown()
        self._writer.finish()
        self._file.close()


def _pose_dict(x, y, z) -> dict:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}


def _entity_dict(stamp: dict, ident: str, spheres: list | None = None, cylinders: list | None = None) -> dict:
    return {"timestamp": stamp, "frame_id": "world", "id": ident, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": spheres or [],
            "cylinders": cylinders or [], "lines": [], "triangles": [], "texts": [], "models": []}


def _state_dict(ep: Episode, t: int, dt: float) -> dict:
    """One /uav/state message as a dict (the slow path: step 0 and values the fixed widths cannot hold)."""
    cause = ep.cause[t].tolist()
    return {"episode": ep.episode, "step": t, "time": round(t * dt, 6), "position": _round(ep.position[t]),
            "velocity": _round(ep.velocity[t]), "desired": _round(ep.desired[t]),
            "reward": None if t == 0 else _round(ep.terms[t].sum(-1), _REW),
            "terms": None if t == 0 else _round(ep.terms[t], _REW),
            "collided": [c != 0 for c in cause], "cause": [CAUSES[c] for c in cause]}


def _end_message(ep: Episode) -> dict:
    """The /episode/end message: the episode's figures exactly as in its episodes.jsonl row."""
    row = ep.row
    reached = [bool(r) for r in ep.reached] if ep.reached is not None else []
    return {"episode": ep.episode, "steps": int(row.get("steps", ep.steps)), "success": bool(row.get("success")),
            "collision": row.get("collision", "none"), "timeout": bool(row.get("timeout", False)),
            "path_cost": _finite(row.get("path_cost")), "stability": _finite(row.get("stability")),
            "min_clearance": _finite(row.get("min_clearance")), "reached": reached,
            "reached_count": int(row.get("reached", sum(reached))), "seed": ep.seed, "split": ep.split}


def _finite(x):
    return x if isinstance(x, int | float) and x == x and abs(x) != float("inf") else None


def _groups(episodes: list[Episode], max_steps: int) -> list[list[Episode]]:
    """Consecutive groups of episodes with at most about ``max_steps`` steps each (bounds the render memory)."""
    groups, current, size = [], [], 0
    for ep in episodes:
        if current and size + ep.steps > max_steps:
            groups.append(current)
            current, size = [], 0
        current.append(ep)
        size += ep.steps
    if current:
        groups.append(current)
    return groups


# ---------------------------------------------------------------------------------------------- Rerun
SERIES = (*TERMS, "stability")
"""Scalar series of an episode's ``uavs`` entity in the .rrd, N instances (UAVs) per step each."""
SERIES_ARCHETYPE = "series"
"""The custom archetype of those components (float16 columns named ``series:R_obs`` ..): Rerun's own ``Scalars``
component is float64, and a time-series view reads any numeric column through a component mapping."""
SERIES_DTYPE = np.float16
"""The series' values in the .rrd (about 3 significant digits; the MCAP holds them to 1e-3)."""


def series_component(name: str) -> str:
    """The .rrd component that holds one series (``R_obs`` -> ``series:R_obs``)."""
    return f"{SERIES_ARCHETYPE}:{name}"


def blueprint(episode: int | None, num_uavs: int = 9):
    """The default Rerun blueprint: the 3D view of one episode beside its reward terms and stability.

    The five series lie on the UAVs' entity, ``<episode>/uavs``, one float16 component each; every time-series view
    maps the SeriesLines visualizer's ``Scalars:scalars`` input to its own component (a component mapping, an
    experimental Rerun feature, rerun-sdk 0.41.x pinned) and names the N lines ``uav i`` in the UAV colours.
    """
    import rerun as rr
    import rerun.blueprint as rrb
    from rerun.blueprint.encodings import ComponentSourceKind, VisualizerComponentMapping

    root = episode_path(episode) if episode is not None else "/"
    lines = rr.SeriesLines(names=[f"uav {i}" for i in range(num_uavs)], colors=uav_colors(num_uavs))
    series = []
    for name in SERIES:
        if episode is None:
            series.append(rrb.TimeSeriesView(origin=root, name=name))
            continue
        mapping = VisualizerComponentMapping("Scalars:scalars", ComponentSourceKind.SourceComponent,
                                             source_component=series_component(name))
        series.append(rrb.TimeSeriesView(origin=f"{root}/uavs", contents="$origin", name=name,
                                         overrides={f"{root}/uavs": lines.visualizer(mappings=[mapping])}))
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin=root, name=f"episode {episode}" if episode is not None else "3D"),
                       rrb.Vertical(*series), column_shares=[3, 2]),
        rrb.TimePanel(timeline="step"), collapse_panels=True)


def rrd_positions(position: np.ndarray) -> np.ndarray:
    """UAV positions as the .rrd holds them: float32 on the grid :data:`RRD_GRID`. Shape: that of ``position``."""
    return (np.round(np.asarray(position, np.float64) / RRD_GRID) * RRD_GRID).astype(np.float32)


class _Column:
    """A component column with a given descriptor and arrow array (what ``send_columns`` asks of a column)."""

    def __init__(self, descriptor, array):
        self.descriptor, self.array = descriptor, array

    def component_descriptor(self):
        return self.descriptor

    def as_arrow_array(self):
        return self.array


class RrdWriter:
    """Writes episodes to one Rerun recording, one entity subtree per episode (``/episodes/0042/...``).

    Bulk data goes through ``send_columns`` on the timelines ``step`` (sequence) and ``time`` (duration, s).
    Size: every chunk costs its schema and an entry in the file's manifest, and every chunk row its row id,
    two time values and list offsets, so an episode has as few chunks and rows as its content allows:
    3 static chunks (trees, targets, trail) and 2 temporal ones: ``uavs`` (positions per step, the five scalar
    series from step 1, colours and radii in the first row) and ``formation`` (the leader's transform up to the
    step it stops, the formation points in the first row).
    """

    def __init__(self, path: Path, world: World, first_episode: int | None = 0, recording_id: str | None = None):
        import rerun as rr

        self.rr, self.path, self.world = rr, Path(path), world
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        self.rec.save(str(self.path), default_blueprint=blueprint(first_episode))
        self.rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._cache: dict = {}
        self._indexes: dict[tuple[int, int], list] = {}
        self._series = [rr.ComponentDescriptor(series_component(name), archetype=SERIES_ARCHETYPE) for name in SERIES]

    def _index(self, t_first: int, t_last: int) -> list:
        """The ``step`` and ``time`` columns of steps t_first .. t_last (built once per range)."""
        import pyarrow as pa

        key = (t_first, t_last)
        if key not in self._indexes:
            # pa.array(numpy) without an explicit type is ~1000x faster than TimeColumn's own conversion
            steps = np.arange(t_first, t_last + 1, dtype=np.int64)
            self._indexes[key] = [
                self.rr.TimeColumn("step", sequence=pa.array(steps)),
                self.rr.TimeColumn("time", duration=(steps * round(self.world.dt * 1e9)).astype("timedelta64[ns]"))]
        return self._indexes[key]

    def write(self, episodes: list[Episode]) -> None:
        for ep in episodes:
            self.write_episode(ep)

    def _constants(self, n: int, offsets: np.ndarray) -> dict:
        """The components that every episode of a run shares (colours, radii, the formation points), converted
        to Arrow once: archetype batches for the static entities, and for the temporal ones (``uavs``,
        ``formation``) each component's values as one flat Arrow array, to go in a chunk's first row."""
        key = (n, np.asarray(offsets, np.float32).tobytes())
        if key not in self._cache:
            rr, w = self.rr, self.world
            colors, black = uav_colors(n), np.zeros((1, 3), np.uint8)
            uavs = rr.Points3D.from_fields(radii=np.full(n, w.uav_radius), colors=colors)
            formation = rr.Points3D(np.concatenate([np.zeros((1, 3)), offsets]),
                                    radii=np.r_[0.05, np.full(n, 0.03)], colors=np.concatenate([black, colors]))
            self._cache[key] = {
                "trees": rr.Cylinders3D.from_fields(lengths=[w.tree_height], radii=[w.tree_radius],
                                                    colors=[115, 77, 38]),
                "targets": rr.Points3D.from_fields(radii=np.r_[np.full(n, w.reach_radius), 0.06],
                                                   colors=np.concatenate([colors, black])),
                "trail": rr.LineStrips3D.from_fields(colors=colors, radii=[0.01]),
                "uavs": [(b.component_descriptor(), b.as_arrow_array()) for b in uavs.as_component_batches()],
                "formation": [(b.component_descriptor(), b.as_arrow_array())
                              for b in formation.as_component_batches()]}
        return self._cache[key]

    @staticmethod
    def _rows(descriptor, values, sizes: np.ndarray, null: np.ndarray) -> _Column:
        """A list column of len(sizes) rows: row r holds the next sizes[r] of ``values``, or is null where ``null``
        (no data at that row: Rerun shows a component's latest non-null row)."""
        import pyarrow as pa

        offsets = pa.array(np.r_[0, np.cumsum(sizes)].astype(np.int32))
        return _Column(descriptor, pa.ListArray.from_arrays(offsets, values, mask=pa.array(null)))

    def _first_row(self, parts: list, rows: int) -> list[_Column]:
        """Columns of ``rows`` rows that hold ``parts`` (descriptor, values) in row 0 and null after, so the values
        hold for the whole episode, in the same chunk as the entity's per-step data (a static chunk of its own
        costs its schema and manifest entry)."""
        later = np.arange(rows) > 0
        return [self._rows(descriptor, values, np.where(later, 0, len(values)), later) for descriptor, values in parts]

    def write_episode(self, ep: Episode) -> None:
        import pyarrow as pa

        rr, rec, w = self.rr, self.rec, self.world
        root, n, s = episode_path(ep.episode), ep.position.shape[1], ep.steps
        const = self._constants(n, ep.offsets)
        trees = np.concatenate([ep.trees, np.full((len(ep.trees), 1), w.tree_height / 2)], axis=1)
        rec.log(f"{root}/trees", rr.Cylinders3D.from_fields(centers=trees), const["trees"], static=True)
        targets = np.concatenate([ep.targets, ep.leader_target[None]])
        rec.log(f"{root}/targets", rr.Points3D.from_fields(positions=targets), const["targets"], static=True)
        position = rrd_positions(ep.position)
        keep = np.unique(np.r_[np.arange(0, s + 1, TRAIL_EVERY), s])  # every few steps and the last
        rec.log(f"{root}/trail", rr.LineStrips3D.from_fields(strips=position[keep].transpose(1, 0, 2)),
                const["trail"], static=True)
        # the leader stops at its target: its rows end at the last step it moved (latest-at shows it there after)
        moved = np.flatnonzero(np.any(ep.leader[1:] != ep.leader[:-1], axis=-1))
        last = int(moved[-1]) + 1 if len(moved) else 0
        rec.send_columns(f"{root}/formation", indexes=self._index(0, last),
                         columns=[*rr.Transform3D.columns(translation=ep.leader[: last + 1]),
                                  *self._first_row(const["formation"], last + 1)])
        columns = [*rr.Points3D.columns(positions=position.reshape(-1, 3)).partition(np.full(s + 1, n)),
                   *self._first_row(const["uavs"], s + 1)]
        if s:
            # the five series, from step 1 (null at step 0: no reward before the first action), as float16
            values = np.concatenate([ep.terms[1:], ep.stability[1:, :, None]], axis=-1).astype(SERIES_DTYPE)
            values = np.ascontiguousarray(values.reshape(s * n, len(SERIES)).T)
            first = np.arange(s + 1) == 0
            columns += [self._rows(d, pa.array(v), np.where(first, 0, n), first)
                        for d, v in zip(self._series, values, strict=True)]
        rec.send_columns(f"{root}/uavs", indexes=self._index(0, s), columns=columns)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


# ---------------------------------------------------------------------------------------------- both files
class RolloutWriter:
    """Both rollout files of one evaluation in ``out_dir``, written as ``*.part`` and renamed by :meth:`close`.

    Args:
        out_dir: the run dir (``rollouts.mcap`` and ``rollouts.rrd`` go there).
        world: task constants.
        metadata: the MCAP ``run`` metadata (see :func:`run_metadata`).
        mcap, rrd: which files to write.
        first_episode: episode the .rrd's default blueprint shows.
        mcap_compression: the MCAP chunks' zstd setting, a key of :data:`ZSTD_SETTINGS`.
    """

    def __init__(self, out_dir: Path, world: World, metadata: dict[str, str] | None = None, mcap: bool = True,
                 rrd: bool = True, first_episode: int = 0, mcap_compression: str = "fast"):
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        self.final = {}
        self.writers: list = []
        if mcap:
            self.final["mcap"] = out_dir / MCAP_NAME
            self.writers.append(McapWriter(self._part(self.final["mcap"]), world, metadata, mcap_compression))
        if rrd:
            self.final["rrd"] = out_dir / RRD_NAME
            self.writers.append(RrdWriter(self._part(self.final["rrd"]), world, first_episode))

    @staticmethod
    def _part(path: Path) -> Path:
        path.unlink(missing_ok=True)  # an older complete file of the same name is not this run's
        return path.with_name(path.name + PART)

    def write(self, episodes: list[Episode]) -> None:
        for w in self.writers:
            w.write(episodes)

    def close(self) -> dict[str, Path]:
        """Finish both files and give them their final names; returns those names."""
        for w in self.writers:
            w.close()
        for path in self.final.values():
            os.replace(path.with_name(path.name + PART), path)
        return dict(self.final)

    def abort(self) -> None:
        """Drop the partial files (an evaluation that raised)."""
        for w in self.writers:
            try:
                w.close()
            except Exception:  # noqa: BLE001 - best effort on the way out of an error
                pass
        for path in self.final.values():
            path.with_name(path.name + PART).unlink(missing_ok=True)

    def __enter__(self) -> RolloutWriter:
        return self

    def __exit__(self, kind, value, tb) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()


# ---------------------------------------------------------------------------------------------- the hook
class RolloutRecorder:
    """An :class:`formation.evaluate.EpisodeHook` that records every episode of an evaluation.

    Per step it keeps references to tensors (positions, velocities, leader, reward terms, causes, the live
    mask); at the end of a batch it stacks them once, cuts each env's episode out and hands the batch to
    ``writer`` (anything with ``write(list[Episode])``).
    """

    def __init__(self, writer, seed: int, split: str):
        self.writer, self.seed, self.split = writer, seed, split

    def start_batch(self, sim, pilots) -> None:
        st = sim.state
        self._start = {"pos": st.pos.clone(), "leader": st.leader.clone(), "episode": st.episode.clone(),
                       "trees": st.trees[:, : sim.env_cfg.num_trees].clone(), "targets": st.targets.clone(),
                       "leader_target": st.leader_target.clone()}
        self._offsets = sim.offsets.detach().cpu().numpy()
        self._controllers = pilots.names()
        self._steps: dict[str, list[torch.Tensor]] = {k: [] for k in ("pos", "vel", "leader", "terms", "cause", "live")}
        self._reached = torch.zeros(sim.num_envs, sim.num_uavs, dtype=torch.bool, device=sim.device)

    def after_step(self, sim, result, live: torch.Tensor) -> None:
        st, buf = sim.state, self._steps
        buf["pos"].append(st.pos.clone())
        buf["vel"].append(st.vel.clone())
        buf["leader"].append(st.leader.clone())
        buf["terms"].append(result.terms)
        buf["cause"].append(result.cause.to(torch.int8))
        buf["live"].append(live)
        self._reached = torch.where(result.done.unsqueeze(-1), result.reached, self._reached)

    def end_batch(self, sim, rows: list[dict]) -> None:
        self.writer.write(self.episodes(rows))

    def episodes(self, rows: list[dict]) -> list[Episode]:
        """The batch's episodes, in env order, with their rows attached (matched by episode index)."""
        s0 = {k: v.cpu().numpy() for k, v in self._start.items()}
        cat = {k: torch.stack(v).cpu().numpy() if v else None for k, v in self._steps.items()}
        reached = self._reached.cpu().numpy()
        by_episode = {r["episode"]: r for r in rows}
        out = []
        for e, index in enumerate(s0["episode"].tolist()):
            steps = int(cat["live"][:, e].sum()) if cat["live"] is not None else 0
            n = s0["pos"].shape[1]
            terms0 = np.full((1, n, 4), np.nan, np.float32)
            if steps:
                terms = np.concatenate([terms0, cat["terms"][:steps, e]])
                pos = np.concatenate([s0["pos"][e][None], cat["pos"][:steps, e]])
                vel = np.concatenate([np.zeros((1, n, 3), np.float32), cat["vel"][:steps, e]])
                leader = np.concatenate([s0["leader"][e][None], cat["leader"][:steps, e]])
                cause = np.concatenate([np.zeros((1, n), np.int64), cat["cause"][:steps, e].astype(np.int64)])
            else:
                terms, pos, vel = terms0, s0["pos"][e][None], np.zeros((1, n, 3), np.float32)
                leader, cause = s0["leader"][e][None], np.zeros((1, n), np.int64)
            out.append(Episode(episode=index, seed=self.seed, split=self.split, trees=s0["trees"][e],
                               targets=s0["targets"][e], offsets=self._offsets, leader_target=s0["leader_target"][e],
                               controllers=list(self._controllers), position=pos, velocity=vel, leader=leader,
                               terms=terms, cause=cause, row=by_episode.get(index, {}), reached=reached[e]))
        return out


class TrainingRecorder:
    """Env 0's episodes of a training stage (``chain.rollout_every``), for the same writers as an evaluation.

    :class:`formation.learner_env.LearnerVecEnv` calls :meth:`before_step` and :meth:`after_step` around each
    simulator step while a recorder is attached (none is by default: no cost). :meth:`arm` is called at every
    sampled PPO iteration; an armed recorder starts following the next episode of env 0 that starts (at its
    step 0, in that iteration's rollout or later) and keeps every step of it to its end, whatever iteration
    that falls in. So only whole episodes are logged, at most one per sampled iteration (with K = 1 every
    episode of env 0); an episode still running when the stage ends is not logged.

    Args:
        world: task constants.
        offsets: formation offsets, m. Shape: (N, 3).
        controllers: what flies each UAV (``external`` for the learner). Length N.
        seed: seed of the stage's training episode stream (split ``train``).
    """

    def __init__(self, world: World, offsets: np.ndarray, controllers: list[str], seed: int):
        self.world, self.controllers, self.seed = world, controllers, seed
        self.offsets = np.asarray(offsets, np.float32)
        self.episodes: list[Episode] = []
        self.armed = False
        self._current: dict | None = None

    def arm(self) -> None:
        """Follow the next episode of env 0 that starts."""
        self.armed = True

    def before_step(self, sim) -> None:
        st = sim.state
        if self._current is None and self.armed and int(st.step[0]) == 0:
            self.armed = False
            self._current = {"episode": int(st.episode[0]), "trees": st.trees[0, : sim.env_cfg.num_trees].cpu().numpy(),
                             "targets": st.targets[0].cpu().numpy(), "leader_target": st.leader_target[0].cpu().numpy(),
                             "pos": [st.pos[0].cpu().numpy()], "leader": [st.leader[0].cpu().numpy()],
                             "vel": [np.zeros_like(st.pos[0].cpu().numpy())], "terms": [], "cause": []}
        if self._current is not None:
            self._before = (st.pos[0].clone(), st.leader[0].clone(), st.leader_target[0].clone())

    def after_step(self, sim, result, actions: torch.Tensor) -> None:
        """``actions``: the requested velocities of the step, (E, N, 3) m/s (clipped here as by the simulator)."""
        cur = self._current
        if cur is None:
            return
        from formation.evaluate import _rows
        from formation.kernels import clip_action, leader_advance

        prm = sim.params
        executed, _ = clip_action(actions[0], prm.max_speed, prm.ball)
        done = bool(result.done[0])
        pos, leader, leader_target = self._before
        if done:  # env 0 was reset in place: rebuild its end-of-step state as the simulator computes it
            end_pos = pos + prm.dt * executed
            end_leader, _ = leader_advance(leader, leader_target, prm.leader_speed, prm.dt)
        else:
            end_pos, end_leader = sim.state.pos[0], sim.state.leader[0]
        cur["pos"].append(end_pos.cpu().numpy())
        cur["leader"].append(end_leader.cpu().numpy())
        cur["vel"].append(executed.cpu().numpy())
        cur["terms"].append(result.terms[0].cpu().numpy())
        cur["cause"].append(result.cause[0].cpu().numpy().astype(np.int64))
        if not done:
            return
        mask = torch.zeros_like(result.done)
        mask[0] = True
        row = _rows(result, mask, self.seed, "train")[0]
        n = len(self.offsets)
        self.episodes.append(Episode(
            episode=cur["episode"], seed=self.seed, split="train", trees=cur["trees"], targets=cur["targets"],
            offsets=self.offsets, leader_target=cur["leader_target"], controllers=list(self.controllers),
            position=np.stack(cur["pos"]), velocity=np.stack(cur["vel"]), leader=np.stack(cur["leader"]),
            terms=np.concatenate([np.full((1, n, 4), np.nan, np.float32), np.stack(cur["terms"])]),
            cause=np.concatenate([np.zeros((1, n), np.int64), np.stack(cur["cause"])]), row=row,
            reached=result.reached[0].cpu().numpy()))
        self._current = None

    def write(self, out_dir: Path, metadata: dict[str, str] | None = None) -> dict[str, Path]:
        """Both rollout files of the episodes recorded so far into ``out_dir`` (atomically: ``*.part``, renamed)."""
        first = self.episodes[0].episode if self.episodes else 0
        with RolloutWriter(out_dir, self.world, metadata, first_episode=first) as writer:
            if self.episodes:
                writer.write(self.episodes)
        return dict(writer.final)


# ---------------------------------------------------------------------------------------------- reading back
class RolloutError(Exception):
    """A rollout file that cannot be read (missing, truncated, not ours)."""


def read_mcap(path: Path, episodes: set[int] | None = None) -> tuple[World, list[Episode]]:
    """Episodes rebuilt from an MCAP file alone (all, or those in ``episodes``), in file order."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    if not path.is_file():
        raise RolloutError(f"{path}: no such file")
    starts: dict[int, dict] = {}
    states: dict[int, list[dict]] = {}
    ends: dict[int, dict] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for _, channel, message in reader.iter_messages(topics=["/episode/start", "/uav/state",
                                                                          "/episode/end"]):
                msg = json.loads(message.data)
                k = msg["episode"]
                if episodes is not None and k not in episodes:
                    continue
                if channel.topic == "/episode/start":
                    starts[k] = msg
                elif channel.topic == "/uav/state":
                    states.setdefault(k, []).append(msg)
                else:
                    ends[k] = msg
    except (McapError, ValueError, KeyError, EOFError, OSError) as err:
        raise RolloutError(f"{path}: not a complete rollout MCAP ({type(err).__name__}: {err})") from err
    if not starts:
        raise RolloutError(f"{path}: holds no episode" + (f" of {sorted(episodes)}" if episodes else ""))
    first = next(iter(starts.values()))
    world = World(dt=first["dt"], uav_radius=first["uav_radius"], tree_radius=first["tree_radius"],
                  tree_height=first["tree_height"], reach_radius=first["reach_radius"],
                  leader_speed=first["leader_speed"], max_speed=first["action_limit"][0],
                  action_limit=first.get("action_limit_kind", "box"))
    out = []
    for k, start in starts.items():
        rows = sorted(states.get(k, []), key=lambda m: m["step"])
        offsets = np.array(start["offsets"], np.float32)
        end = ends.get(k, {})

        def arr(key, rows=rows):
            return np.array([_none_to_nan(m[key]) for m in rows], np.float32)

        terms = np.array([_none_to_nan(m["terms"]) if m.get("terms") is not None else
                          np.full((len(start["starts"]), 4), np.nan) for m in rows], np.float32)
        cause = np.array([[CAUSES.index(c) for c in m["cause"]] for m in rows], np.int64)
        out.append(Episode(
            episode=k, seed=start["seed"], split=start.get("split", "eval"), trees=np.array(start["trees"], np.float32),
            targets=np.array(start["targets"], np.float32), offsets=offsets,
            leader_target=np.array(start["leader_target"], np.float32), controllers=start["controllers"],
            position=arr("position"), velocity=arr("velocity"),
            leader=arr("desired")[:, 0] - offsets[0], terms=terms, cause=cause,  # desired = leader + offsets
            row={key: end[key] for key in ("success", "collision", "timeout", "path_cost", "stability", "steps",
                                           "min_clearance") if key in end},
            reached=np.array(end["reached"], bool) if "reached" in end else None))
    return world, out


def _none_to_nan(x):
    if isinstance(x, list):
        return [_none_to_nan(v) for v in x]
    return np.nan if x is None else x


def rrd_entities(path: Path) -> set[str]:
    """Entity paths present in an .rrd file (reads every chunk; for tests and checks)."""
    from rerun.chunk import RrdReader

    return {str(chunk.entity_path) for chunk in RrdReader(str(path)).stream()}
