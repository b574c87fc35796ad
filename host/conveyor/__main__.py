"""``python -m host conveyor FOLDER [--out DIR] [--fps 30] [--intrinsics FILE]``: the conveyor pipeline on a
plain folder (``color/*.png``, ``depth/*.png`` 16-bit, ``intrinsic.json``). Errors reach the host CLI's one
error boundary (``error: conveyor: why``, exit 2)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path


def _fps(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or not 0 < value <= 1000:
        raise argparse.ArgumentTypeError(f"fps must be in (0, 1000], got {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m host conveyor", description=__doc__)
    parser.add_argument("folder", type=Path)
    parser.add_argument(
        "--out", type=Path, default=None, help="products folder (default FOLDER/products/conveyor)"
    )
    parser.add_argument("--fps", type=_fps, default=30.0, help="frame rate of the sequence (default 30)")
    parser.add_argument("--intrinsics", type=Path, default=None, help="intrinsics JSON (ours or Open3D's)")
    args = parser.parse_args(argv)
    from host.conveyor import process_folder

    summary = process_folder(args.folder, args.out, args.fps, args.intrinsics)
    print(
        f"{summary['tuber_count']} tubers ({summary['trustworthy_count']} trustworthy), belt "
        f"{summary['belt']['speed_mps']} m/s; products in {summary['files']['csv']} ..."
    )
    return 0


if __name__ == "__main__":
    from host.__main__ import main as host_main

    sys.exit(host_main(["conveyor", *sys.argv[1:]]))
