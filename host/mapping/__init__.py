"""UGV RGB-D mapping of a greenhouse row: odometry + IMU, loop closure, TSDF map, OctoMap, plants, fruit.

``map_frames`` runs the pipeline on any RGB-D(+IMU) frame sequence (:mod:`host.mapping.frames`);
``process_mapping_run`` on a recorded run and ``process_folder`` on a plain folder write the products
(:mod:`host.mapping.products`). See docs/mapping.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from host.mapping.pipeline import MappingOptions, MappingResult, map_frames

__all__ = [
    "MappingOptions",
    "MappingResult",
    "map_frames",
    "process_folder",
    "process_mapping_run",
    "sim_truth",
]


def sim_truth(ground_truth: dict[str, Any] | None) -> dict[str, Any] | None:
    """The simulated greenhouse's full truth, rebuilt from a frame's ground truth (scene seed + params)."""
    if not ground_truth or ground_truth.get("scene") != "greenhouse":
        return None
    from agent.drivers.sim.greenhouse import GreenhouseScene

    params = dict(ground_truth.get("params") or {})
    return GreenhouseScene(int(ground_truth["seed"]), **params).truth()


def _run(frames, count: int, out: Path, run: str, options: MappingOptions | None) -> dict[str, Any]:
    from host.mapping.products import write_products

    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        from agent.errors import ReconstructionError

        raise ReconstructionError(f"{run}: no frames")
    truth = sim_truth(first.meta.get("ground_truth"))

    def chained():
        yield first
        yield from frames

    result = map_frames(chained(), count, options, run=run, truth=truth)
    write_products(out, result)
    return result.summary


def process_mapping_run(
    run_dir: Path, out: Path | None = None, options: MappingOptions | None = None
) -> dict:
    """Map a recorded UGV run; products in ``RUN/products/mapping``."""
    from host.mapping.frames import mapping_run_frames

    frames, count, _manifest = mapping_run_frames(Path(run_dir))
    return _run(frames, count, Path(out or Path(run_dir) / "products" / "mapping"), str(run_dir), options)


def process_folder(
    folder: Path, out: Path | None = None, fps: float = 15.0, intrinsics: Path | None = None,
    options: MappingOptions | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Map a plain folder (colour + depth PNGs, intrinsics, optional timestamps.txt and imu.csv)."""
    from host.mapping.frames import mapping_folder_frames

    frames, count = mapping_folder_frames(Path(folder), fps, intrinsics)
    return _run(frames, count, Path(out or Path(folder) / "products" / "mapping"), str(folder), options)
