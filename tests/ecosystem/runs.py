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
