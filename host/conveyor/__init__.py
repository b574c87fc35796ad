"""The conveyor RGB-D pipeline: tubers on a belt under a depth camera, counted once each and measured.

``analyse_stream(frames)`` on :class:`~host.conveyor.frames.RGBDFrame`s; ``process_conveyor_run(run_dir)``
for a recorded run (``python -m host process``); ``python -m host conveyor FOLDER`` for a plain folder of
colour + depth PNGs with intrinsics. Modules: frames (input), belt (plane, frame, heights), segment (tubers
per frame), track (belt motion, one track per tuber), measure (fusion, traits, checks), products (CSV,
PLY, JSON, PNG), simstream (the simulated belt as a stream, matching to its truth).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from host.conveyor.pipeline import ConveyorOptions, ConveyorResult, ConveyorRun, analyse_stream

__all__ = [
    "ConveyorOptions",
    "ConveyorResult",
    "ConveyorRun",
    "analyse_stream",
    "process_conveyor_run",
    "process_folder",
]


def _progress(total: int | None, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", leave=False, disable=None)


def process_conveyor_run(run_dir: Path, options: ConveyorOptions | None = None) -> dict[str, Any]:
    """Products of a recorded conveyor run under ``products/conveyor/``; returns the summary."""
    from host.conveyor.frames import run_frames
    from host.conveyor.products import write_products
    from host.conveyor.simstream import attach_truth

    frames, count, _manifest = run_frames(Path(run_dir))
    metas: dict[int, dict[str, Any]] = {}

    def keep_truth(stream):
        for frame in stream:
            if "ground_truth" in frame.meta:
                metas[frame.index] = {
                    k: frame.meta[k] for k in ("ground_truth", "camera_pose") if k in frame.meta
                }
            yield frame

    with _progress(count, "conveyor") as bar:
        result = analyse_stream(keep_truth(frames), options or ConveyorOptions(), bar)
    if metas:  # a simulated run: its truth, matched tuber by tuber
        attach_truth(metas, result.tubers, result.belt)
    return write_products(result, Path(run_dir) / "products" / "conveyor")


def process_folder(
    folder: Path,
    out: Path | None = None,
    fps: float = 30.0,
    intrinsics: Path | None = None,
    options: ConveyorOptions | None = None,
) -> dict[str, Any]:
    from host.conveyor.frames import folder_frames
    from host.conveyor.products import write_products

    folder = Path(folder)
    with _progress(None, "conveyor") as bar:
        result = analyse_stream(folder_frames(folder, fps, intrinsics), options or ConveyorOptions(), bar)
    return write_products(result, Path(out) if out else folder / "products" / "conveyor")
