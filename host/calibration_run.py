"""Calibrate from a recorded calibration run (``kind = "calibration"`` plan; ``python -m host process``).

The agent kept only frame sets with the board in every camera; here the host's own calibration
(``host.calibration``: sub-pixel corners, outlier views dropped) runs on the full-resolution frames:

- a stereo pair: a camera with ``left`` and ``right`` streams, or the plan's ``stereo_pair`` cameras
  (the stereo record holds both cameras' mono calibrations);
- every other 8-bit image stream of every camera: a mono calibration.

Products: ``products/calibration.json`` + ``calibration.png`` when the run has one thing to calibrate,
else ``calibration_<camera>[_<stream>].json`` + PNG each.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import structlog

from agent.errors import ReconstructionError
from host.calibration import BoardSpec, calibrate_camera, calibrate_stereo, save_calibration
from host.runs import file_safe, load_run

log = structlog.get_logger("phenorig.calibration")

_NON_IMAGE_STREAMS = {"depth", "thermal"}


def board_from_plan(plan: dict[str, Any]) -> BoardSpec:
    """The host's board spec from the plan's ``board`` (millimetres there, metres here)."""
    board = plan.get("board") or {}
    marker = board.get("marker_mm")
    return BoardSpec(
        kind=board.get("kind", "chessboard"),
        columns=int(board.get("columns", 9)),
        rows=int(board.get("rows", 6)),
        square_m=float(board.get("square_mm", 25.0)) / 1000.0,
        marker_m=None if marker is None else float(marker) / 1000.0,
        dictionary=board.get("dictionary", "DICT_5X5_100"),
    )


def _image_frames(frames: list[dict[str, Any]]) -> dict[tuple[str, str], dict[int, dict[str, Any]]]:
    """{(camera, stream): {step: frame}} of the 8-bit image streams whose board the agent found."""
    out: dict[tuple[str, str], dict[int, dict[str, Any]]] = {}
    for f in frames:
        if f["stream"] in _NON_IMAGE_STREAMS or f.get("dtype", "uint8") != "uint8":
            continue
        if not (f.get("calibration") or {}).get("found", True):
            continue
        out.setdefault((f["camera"], f["stream"]), {})[int(f["step"])] = f
    return out


def calibration_targets(
    frames: list[dict[str, Any]], stereo_pair: list[str] | None = None
) -> list[tuple[str, Any, Any]]:
    """What to calibrate: ("stereo", (camera, stream) left, right) and ("mono", (camera, stream), None)."""
    sources = _image_frames(frames)
    targets: list[tuple[str, Any, Any]] = []
    used: set[tuple[str, str]] = set()
    if stereo_pair:
        sides = []
        for camera in stereo_pair:
            streams = sorted(s for c, s in sources if c == camera)
            if len(streams) != 1:
                raise ReconstructionError(
                    f"stereo_pair camera {camera!r} has image streams {streams}; need exactly one"
                )
            sides.append((camera, streams[0]))
        targets.append(("stereo", sides[0], sides[1]))
        used.update(sides)
    for camera in sorted({c for c, _ in sources}):
        if (camera, "left") in sources and (camera, "right") in sources:
            targets.append(("stereo", (camera, "left"), (camera, "right")))
            used.update({(camera, "left"), (camera, "right")})
    targets += [("mono", key, None) for key in sorted(sources) if key not in used]
    return targets


def process_calibration_run(run_dir: str | Path, *, progress: bool = True) -> dict[str, Any]:
    """Calibrate every camera (and stereo pair) of a recorded calibration run; write the products."""
    from host.pictures import save_calibration_picture

    run = load_run(run_dir)
    plan = run.manifest.get("plan") or {}
    spec = board_from_plan(plan)
    targets = calibration_targets(run.frames, plan.get("stereo_pair"))
    if not targets:
        raise ReconstructionError(f"{run_dir}: no image frames with the board to calibrate from")
    sources = _image_frames(run.frames)
    summary: dict[str, Any] = {"board": spec.kind, "calibrations": []}
    for kind, first, second in targets:
        if kind == "mono":
            name = f"{first[0]}_{first[1]}"
        else:
            name = first[0] if first[0] == second[0] else f"{first[0]}_{second[0]}"
        stem = "calibration" if len(targets) == 1 else f"calibration_{file_safe(name)}"
        if kind == "stereo":
            steps = sorted(set(sources[first]) & set(sources[second]))
            pairs = [
                (f"step{s:04d}", run.path / sources[first][s]["file"], run.path / sources[second][s]["file"])
                for s in steps
            ]
            log.info("stereo calibration", left="/".join(first), right="/".join(second), pairs=len(pairs))
            calibration = calibrate_stereo(pairs, spec, progress=progress)
            sample = (cv2.imread(str(pairs[0][1])), cv2.imread(str(pairs[0][2])))
        else:
            views = [(f"step{s:04d}", run.path / f["file"]) for s, f in sorted(sources[first].items())]
            log.info("camera calibration", source="/".join(first), views=len(views))
            calibration = calibrate_camera(views, spec, progress=progress)
            sample = None
        path = save_calibration(calibration, run.products / f"{stem}.json")
        picture = save_calibration_picture(calibration, path.with_suffix(".png"), sample)
        entry = {
            "kind": kind,
            "source": ["/".join(first)] + (["/".join(second)] if second else []),
            "json": str(path),
            "png": str(picture),
            "rms_px": round(calibration["rms_px"], 4),
            "views_used": calibration["views_used"],
            "rejected_views": len(calibration["rejected_views"]),
        }
        if kind == "stereo":
            entry["baseline_mm"] = round(calibration["baseline_m"] * 1000.0, 3)
        summary["calibrations"].append(entry)
    return summary
