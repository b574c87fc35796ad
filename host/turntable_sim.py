"""Simulated turntable runs written in the recorded-run layout (tests, benchmarks, the demo)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from host.runs import write_json_atomic

__all__ = ["write_simulated_run"]


def write_simulated_run(
    out_dir: Path,
    scene_name: str = "tuber",
    *,
    seed: int = 0,
    views: int = 24,
    step_deg: float | None = None,
    skip_deg: tuple[float, float] | None = None,
    image_scale: float = 1.0,
    blur_sigma_px: float = 0.0,
    intrinsics_factor: float = 1.0,
    rig: str = "sim-turntable",
    run_id: str | None = None,
    camera_pose: bool = True,
    varied: bool = False,
) -> Path:
    """Render a turntable run of a simulated scene into the recorded-run layout (for tests, benchmarks and
    demos). ``skip_deg`` leaves out views in [a, b); ``blur_sigma_px`` blurs every frame;
    ``intrinsics_factor`` scales the focal lengths written to the metadata (a wrong calibration);
    ``camera_pose=False`` leaves the camera's pose out of the metadata (a rig without pose calibration);
    ``varied=True`` draws the scene's look (colours, light, box, placement) and the camera's place from
    ``seed`` (the robustness bench)."""
    scene, camera, world_to_cam = _simulated_scene(scene_name, seed, varied)
    if image_scale != 1.0:
        camera = _scaled_sim_camera(camera, image_scale)
    run_id = run_id or f"{scene_name}-{seed}-{views}v"
    run_dir = Path(out_dir) / rig / run_id
    (run_dir / "frames").mkdir(parents=True, exist_ok=True)
    step_deg = 360.0 / views if step_deg is None else step_deg
    lines = []
    written = 0
    for step in range(views):
        angle = (step * step_deg) % 360.0
        if skip_deg is not None and skip_deg[0] <= angle < skip_deg[1]:
            continue
        name = _render_sim_frame(run_dir, scene, camera, world_to_cam, angle, step, seed, blur_sigma_px)
        intrinsics = camera.to_dict()
        intrinsics["fx"] *= intrinsics_factor
        intrinsics["fy"] *= intrinsics_factor
        lines.append(
            _sim_frame_record(rig, run_id, step, name, camera, intrinsics, world_to_cam, angle, scene)
        )
        if not camera_pose:
            del lines[-1]["camera_pose"]
        written += 1
    _write_sim_run_index(run_dir, lines, rig, run_id, views, step_deg, written)
    return run_dir


def _scaled_sim_camera(camera, image_scale: float):
    """The simulated camera resampled by ``image_scale`` (pixel centres kept aligned)."""
    from agent.drivers.sim.scene import PinholeCamera

    return PinholeCamera(
        round(camera.width * image_scale),
        round(camera.height * image_scale),
        camera.fx * image_scale,
        camera.fy * image_scale,
        (camera.cx + 0.5) * image_scale - 0.5,
        (camera.cy + 0.5) * image_scale - 0.5,
    )


def _render_sim_frame(
    run_dir: Path, scene, camera, world_to_cam, angle: float, step: int, seed: int, blur_sigma_px: float
) -> str:
    """Render, optionally blur and write one turntable frame; returns its run-relative file name."""
    render = scene.render(
        camera, world_to_cam, turntable_deg=angle, outputs=("color",), noise_seed=seed * 1000 + step
    )
    image = np.array(render.color)
    if blur_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur_sigma_px)
    name = f"frames/cam0_color_{step:04d}.png"
    cv2.imwrite(str(run_dir / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    return name


def _sim_frame_record(
    rig: str, run_id: str, step: int, name: str, camera, intrinsics: dict, world_to_cam, angle: float, scene
) -> dict:
    """The frames.jsonl record of one simulated frame."""
    return {
        "rig": rig,
        "run_id": run_id,
        "camera": "cam0",
        "stream": "color",
        "step": step,
        "sequence": step,
        "file": name,
        "width": camera.width,
        "height": camera.height,
        "dtype": "uint8",
        "encoding": "png",
        "intrinsics": intrinsics,
        "camera_pose": {"world_to_cam": np.asarray(world_to_cam).tolist()},
        "pose": {"turntable_deg": angle},
        "ground_truth": scene.ground_truth(turntable_deg=angle),
    }


def _write_sim_run_index(
    run_dir: Path, lines: list[dict], rig: str, run_id: str, views: int, step_deg: float, written: int
) -> None:
    """Write the simulated run's frames.jsonl and its complete manifest."""
    (run_dir / "frames.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    write_json_atomic(
        run_dir / "manifest.json",
        {
            "rig": rig,
            "run_id": run_id,
            "plan": {"name": "turntable", "views": views, "step_deg": step_deg},
            "status": "complete",
            "expected_frames": written,
            "received_frames": written,
        },
    )


def _simulated_scene(scene_name: str, seed: int, varied: bool):
    """(scene, camera, world_to_cam) of a simulated run: the default look and camera, or both drawn
    from ``seed``."""
    from agent.drivers.sim.scene import default_camera_for, make_scene, varied_camera_for

    if varied:
        return make_scene(scene_name, seed=seed, varied=True), *varied_camera_for(scene_name, seed)
    return make_scene(scene_name, seed=seed), *default_camera_for(scene_name)
