"""Simulated recorded runs for the facility's tests and benchmark: gantry runs (a rectified colour pair
and a thermal image per plant position) laid out as host.recorder writes them, with the plant ids the
agent's position map gives and the capture time a day of runs would have."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from agent.fsutil import atomic_write


def write_gantry_run(
    root: Path,
    rig: str,
    run_id: str,
    *,
    seed: int,
    started_ns: int,
    plants: list[str],
    width: int = 320,
    height: int = 180,
    fx: float = 250.0,
) -> Path:
    """One run of ``len(plants)`` gantry positions (one capture each) under ``root/<rig>/<run_id>``;
    each scene is randomised by ``seed`` and the position (colours, light, placement, noise)."""
    from agent.drivers.sim.thermal import render_gantry_capture

    run_dir = Path(root) / rig / run_id
    (run_dir / "frames").mkdir(parents=True, exist_ok=True)
    lines = []
    for step, _plant in enumerate(plants):
        capture = render_gantry_capture(seed * 100 + step, width=width, height=height, fx=fx)
        lines += _capture_lines(run_dir, rig, run_id, step, capture, started_ns + step * 20_000_000_000)
    atomic_write(run_dir / "frames.jsonl", "".join(json.dumps(line, default=str) + "\n" for line in lines))
    manifest = {
        "rig": rig,
        "run_id": run_id,
        "plan": {"name": "gantry_thermal", "kind": "gantry_raster", "targets": len(plants)},
        "status": "complete",
        "agent_state": "completed",
        "expected_frames": len(lines),
        "received_frames": len(lines),
        "started_ns": started_ns,
        "plant_ids": {str(step): plant for step, plant in enumerate(plants)},
    }
    atomic_write(run_dir / "manifest.json", json.dumps(manifest, indent=2))
    return run_dir


def _capture_lines(
    run_dir: Path, rig: str, run_id: str, step: int, capture: dict, capture_ns: int
) -> list[dict]:
    cc, tc = capture["colour_camera"], capture["thermal_camera"]
    truth = dict(capture["ground_truth"])
    truth["thermal_geometry"] = {"thermal_from_colour": np.asarray(capture["thermal_from_left"]).tolist()}
    lines = []
    for stream in ("left", "right", "thermal"):
        if stream == "thermal":
            name = f"{step:05d}_ir_thermal.tiff"
            cv2.imwrite(str(run_dir / "frames" / name), capture["thermal"].astype(np.float32))
            meta = {"camera": "ir", "intrinsics": tc, "ground_truth": truth, "dtype": "float32"}
        else:
            name = f"{step:05d}_stereo_{stream}.png"
            cv2.imwrite(str(run_dir / "frames" / name), cv2.cvtColor(capture[stream], cv2.COLOR_RGB2BGR))
            stereo = {"baseline_m": capture["baseline_m"], "rectified": True}
            meta = {"camera": "stereo", "intrinsics": cc, "stereo": stereo, "dtype": "uint8"}
        lines.append(
            {
                **meta,
                "rig": rig,
                "run_id": run_id,
                "stream": stream,
                "step": step,
                "trigger_id": f"{run_id}-s{step}",
                "capture_ns": capture_ns,
                "file": f"frames/{name}",
                "pose": {"x_mm": 100.0 * step, "y_mm": 0.0, "z_mm": 0.0},
            }
        )
    return lines
