"""How zstd settings compress a run's MCAP chunks: the chunks of ``rollouts.mcap`` decompressed and compressed
again with zstd levels 3 and 9 and with the writer's two settings (``eval.mcap_compression``: ``fast`` is level 1,
``small``; ``formation.rollouts.ZSTD_SETTINGS``).

    python runners/evaluate.py controller=apf eval.episodes=300 hydra.run.dir=/tmp/apf300
    python benchmarks/mcap_compression.py /tmp/apf300

Prints, per setting, the compressed size of all chunks and the time to compress them on one thread (the
writer compresses in one worker thread beside the rendering).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import zstandard
from mcap.records import Chunk
from mcap.stream_reader import StreamReader

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation.rollouts import MCAP_NAME, ZSTD_SETTINGS, zstd_compressor  # noqa: E402


def chunks(path: Path) -> list[bytes]:
    """The uncompressed contents of every chunk of an MCAP file."""
    out = []
    with open(path, "rb") as f:
        for record in StreamReader(f, skip_magic=False, emit_chunks=True).records:
            if isinstance(record, Chunk):
                if record.compression != "zstd":
                    sys.exit(f"error: {path}: chunk compression {record.compression!r}, expected zstd")
                out.append(zstandard.ZstdDecompressor().decompress(record.data,
                                                                   max_output_size=record.uncompressed_size))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help=f"a run dir holding {MCAP_NAME}, or the file")
    args = parser.parse_args()
    path = args.run / MCAP_NAME if args.run.is_dir() else args.run
    if not path.is_file():
        parser.error(f"{path}: no such file")
    raw = chunks(path)
    print(f"{path}: {len(raw)} chunks, {sum(map(len, raw)) / 1e6:.1f} MB uncompressed")
    settings = {f"{name} ({'level' if 'level' in p else 'strategy'} {p.get('level', p.get('strategy'))})":
                zstd_compressor(name) for name, p in ZSTD_SETTINGS.items()}
    settings.update({f"level {k}": zstandard.ZstdCompressor(level=k) for k in (3, 9)})
    for name, compressor in settings.items():
        start = time.perf_counter()
        size = sum(len(compressor.compress(r)) for r in raw)
        print(f"  {name:<24} {size / 1e6:7.2f} MB  {time.perf_counter() - start:6.2f} s")


if __name__ == "__main__":
    main()
