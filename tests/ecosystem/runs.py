"""Small recorded runs for the ecosystem tests, written by the recorder's own RunWriter."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from agent import codec
from host.recorder import RunWriter


def store_frame(
    writer: RunWriter, step: int, steps: int, expected: int, camera: str, stream: str, image, **extra
):
    encoding = codec.choose_encoding(image, "png")
    payload = codec.encode(image, encoding)
    meta = {
        "version": 1,
        "frame_id": f"{writer.run_id}:{step}:{camera}:{stream}",
        "rig": writer.rig,
        "run_id": writer.run_id,
        "plan": "burst3",
        "step": step,
        "steps": steps,
        "expected_frames": expected,
        "camera": camera,
        "stream": stream,
        "sequence": step * 2 + (stream == "right"),
        "device_sequence": step,
        "trigger_id": f"{writer.run_id}:{step}",
        "publish_ns": time.time_ns(),
        "width": image.shape[1],
        "height": image.shape[0],
        "channels": 1 if image.ndim == 2 else image.shape[2],
        "dtype": str(image.dtype),
        "shape": list(image.shape),
        "encoding": encoding,
        "channel_order": "rgb" if image.ndim == 3 else None,
        "units": None,
        "checksum": codec.checksum(payload),
        **extra,
    }
    assert writer.store(meta, payload)


def stems_run(root: Path, seeds=(0,), run_id: str = "stems-run") -> Path:
    """A field stereo run (burst plan) of the simulated stems scene: one left/right pair per seed."""
    from host.stems import render_stems_pair

    writer = RunWriter(root, "field", run_id)
    steps = [
        {
            "index": i,
            "motion": None,
            "settle_s": 0.0,
            "cameras": ["stereo"],
            "strobe": None,
            "label": f"burst {i}",
        }
        for i in range(len(seeds))
    ]
    writer.set_plan(
        {
            "plan_name": "burst3",
            "plan": {"kind": "burst", "count": len(seeds)},
            "steps": steps,
            "expected_frames": 2 * len(seeds),
        }
    )
    writer.set_agent_state("running", {"time_ns": 1_700_000_000_000_000_000})
    for step, seed in enumerate(seeds):
        pair = render_stems_pair(seed=seed)
        capture = 1_700_000_000_000_000_000 + step * 500_000_000
        common = {
            "capture_ns": capture,
            "device_ts_ns": None,
            "intrinsics": pair["intrinsics"],
            "stereo": {"baseline_m": float(pair["baseline_m"]), "rectified": True},
            "ground_truth": pair["truth"],
            "camera_pose": {"world_to_cam": np.asarray(pair["world_to_cam"]).tolist()},
            "pose": {},
        }
        for stream in ("left", "right"):
            rgb = cv2.cvtColor(pair[stream], cv2.COLOR_BGR2RGB)
            store_frame(writer, step, len(seeds), 2 * len(seeds), "stereo", stream, rgb, **common)
    writer.set_agent_state("completed", {"time_ns": 1_700_000_000_000_000_000 + 10**9 * len(seeds)})
    writer.close()
    assert writer.complete
    return writer.path


def mixed_run(root: Path, steps: int = 3) -> Path:
    """A small run of every stream type on a turning table and a gantry: colour, depth (mm) and
    thermal (float32 degC) per step, posed cameras."""
    rng = np.random.default_rng(7)
    writer = RunWriter(root, "lab", "mixed-run")
    plan_steps = [
        {
            "index": i,
            "motion": {"turntable_deg": 30.0 * i},
            "settle_s": 0.1,
            "cameras": ["cam0"],
            "strobe": None,
            "label": f"view {i}",
        }
        for i in range(steps)
    ]
    writer.set_plan(
        {"plan_name": "sweep3", "plan": {"kind": "sweep"}, "steps": plan_steps, "expected_frames": 3 * steps}
    )
    world_to_cam = np.eye(4)
    world_to_cam[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # looking along +y at the table
    world_to_cam[:3, 3] = [0.0, 0.1, 0.5]
    k = {
        "width": 32,
        "height": 24,
        "fx": 40.0,
        "fy": 41.0,
        "cx": 15.5,
        "cy": 11.5,
        "dist": [0.01, -0.002, 0.0, 0.0, 0.0],
    }
    images = {
        "color": lambda: rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
        "depth": lambda: rng.integers(0, 3000, (24, 32), dtype=np.uint16),
        "thermal": lambda: rng.normal(22.0, 3.0, (24, 32)).astype(np.float32),
    }
    for step in range(steps):
        common = {
            "capture_ns": 1_700_000_000_000_000_000 + step * 700_000_000,
            "device_ts_ns": None,
            "intrinsics": k,
            "camera_pose": {"world_to_cam": world_to_cam.tolist()},
            "pose": {"turntable_deg": 30.0 * step, "x_mm": 10.0 * step, "y_mm": 5.0, "z_mm": 0.0},
        }
        for stream, make in images.items():
            units = {"depth": "mm", "thermal": "degC"}.get(stream)
            store_frame(writer, step, steps, 3 * steps, "cam0", stream, make(), units=units, **common)
    writer.set_agent_state("completed", {"time_ns": 1_700_000_000_000_000_000 + steps * 10**9})
    writer.close()
    assert writer.complete
    return writer.path
