"""A simulated gantry run end to end on the host side: the sim stereo and thermal cameras grab on one
trigger, the frames go through the agent's codec and the recorder's run writer, then
``python -m host thermal run`` and ``host.process`` fuse them."""

from __future__ import annotations

import json
import time

import numpy as np

from agent import codec
from agent.drivers.base import Trigger
from agent.drivers.registry import DeviceContext, driver_class
from host.recorder import RunWriter
from host.thermal import main_thermal, process_thermal_run


class FakeGantry:
    role = "stage"

    def __init__(self):
        self.xyz = (0.0, 0.0, 0.0)

    def pose(self):
        return {"x_mm": self.xyz[0], "y_mm": self.xyz[1], "z_mm": self.xyz[2], "confirmed": True}


def _record(tmp_path, positions):
    gantry = FakeGantry()
    ctx = DeviceContext(rig_id="sim-gantry", devices={"gantry": gantry})
    stereo_cls, thermal_cls = driver_class("sim.stereo"), driver_class("sim.thermal")
    stereo = stereo_cls(
        "stereo", stereo_cls.Options(scene="canopy", seed=3, stage="gantry", width=640, height=360), ctx
    )
    thermal = thermal_cls("ir", thermal_cls.Options(scene="canopy", seed=3, stage="gantry"), ctx)
    stereo.open()
    thermal.open()
    writer = RunWriter(tmp_path, "sim-gantry", "run1")
    for step, xyz in enumerate(positions):
        gantry.xyz = xyz
        trigger = Trigger(f"run1-{step}", time.time_ns())
        for frameset in (stereo.grab(trigger, 30.0), thermal.grab(trigger, 30.0)):
            for stream, frame in frameset.frames.items():
                if stream == "preview":
                    continue
                encoding = codec.choose_encoding(frame.image, "png")
                payload = codec.encode(frame.image, encoding)
                meta = {
                    "frame_id": f"run1:{step}:{frameset.camera}:{stream}",
                    "run_id": "run1",
                    "rig": "sim-gantry",
                    "step": step,
                    "steps": len(positions),
                    "camera": frameset.camera,
                    "stream": stream,
                    "trigger_id": frameset.trigger_id,
                    # a rig's hardware trigger exposes both cameras at once; the two sim cameras
                    # render one after the other (hundreds of ms apart on a loaded machine), which
                    # the fusion's trigger-skew check would rightly refuse: stamp the trigger time
                    "capture_ns": trigger.requested_ns,
                    "pose": gantry.pose(),
                    "width": int(frame.image.shape[1]),
                    "height": int(frame.image.shape[0]),
                    "dtype": str(frame.image.dtype),
                    "shape": list(frame.image.shape),
                    "encoding": encoding,
                    "intrinsics": frameset.intrinsics,
                    **frameset.extra,
                    **frame.extra,
                    "ground_truth": frameset.ground_truth,
                    "checksum": codec.checksum(payload),
                }
                writer.store(json.loads(json.dumps(meta, default=str)), payload)
    writer.manifest["status"] = "complete"
    writer.save()
    writer.close()
    return writer.path, thermal


def test_recorded_sim_gantry_run_gives_cwsi_close_to_truth(tmp_path):
    run_dir, thermal = _record(tmp_path, [(0.0, 0.0, 0.0), (30.0, -20.0, 0.0)])
    summary = process_thermal_run(run_dir)
    truth = thermal._scene.ground_truth()["canopy"]
    assert summary["processed"] == 2 and summary["ok"], summary
    for row in summary["captures"]:
        print(
            f"\nstep {row['step']}: CWSI {row['canopy_cwsi']:.4f} vs truth {truth['canopy_cwsi']:.4f}, "
            f"offset ({row['registration_offset_x_px']:+.2f}, {row['registration_offset_y_px']:+.2f}) px"
        )
        assert abs(row["canopy_cwsi"] - truth["canopy_cwsi"]) <= 0.02
        assert abs(row["t_wet_c"] - truth["wet_ref_temp_c"]) < 0.15
        # the true geometry came with the frames: nothing to correct beyond SSIM's own resolution
        assert np.hypot(row["registration_offset_x_px"], row["registration_offset_y_px"]) <= 0.6
    assert summary["geometry"] == "simulated ground truth in the frame metadata"
    assert main_thermal(["run", str(run_dir), "--air-temp", str(truth["air_temp_c"])]) == 0
