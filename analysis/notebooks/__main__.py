"""``python -m analysis.notebooks NAME DIR [--out FILE]``: execute a notebook headless on a run or multirun dir."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import NOTEBOOKS, execute


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m analysis.notebooks", description=__doc__.split(":", 1)[1])
    parser.add_argument("name", choices=NOTEBOOKS)
    parser.add_argument("dir", type=Path, help="a run dir, an evaluation dir or a multirun dir")
    parser.add_argument("--out", type=Path, default=None, help="executed notebook (default: DIR/NAME.ipynb)")
    args = parser.parse_args(argv)
    if not args.dir.is_dir():
        print(f"error: {args.dir}: not a directory", file=sys.stderr)
        return 2
    out = args.out or args.dir / f"{args.name}.ipynb"
    execute(args.name, args.dir, out)
    print(f"executed: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
