"""Learnt turntable masks against the simulator's true silhouettes: figures and overlay pictures.

    python bench/mask_overlays.py                        # the default plant (24 views, half size)
    python bench/mask_overlays.py --seeds 3004,3005      # varied plants (16 views, full size)
    python bench/mask_overlays.py --out /tmp/overlays --every 4

Runs ``process_turntable_run`` on a simulated potted plant and keeps the masks the pipeline learnt
(``host.turntable.learnt_object_masks`` is wrapped, nothing else changes), renders the scene's object
ids at every view and prints, over all views: true plant pixels the masks miss, mask pixels off the
plant, the sparse points' projections outside the mask and outside the true silhouette, the points
refuted by the light box, and the mask report and quality of the run; with the width and height
against the truth. Every ``--every``-th view is saved as a PNG: the image beside an overlay (green:
mask and truth, magenta: truth the mask misses, yellow: mask off the truth; dots: sparse points, red
when outside the mask, cyan inside).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import host.turntable as turntable  # noqa: E402
from agent.drivers.sim.scene import default_camera_for, make_scene, varied_camera_for  # noqa: E402
from host.turntable_masks import light_box_pixels, project, refuted_points  # noqa: E402
from host.turntable_sim import _scaled_sim_camera, write_simulated_run  # noqa: E402

PLANT_ROLES = ("leaf", "stem", "pot", "soil")


def _outside(mask: np.ndarray, uv: np.ndarray, tolerance_px: float = 1.5) -> np.ndarray:
    distance = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    seen = (u >= 0) & (v >= 0) & (u < mask.shape[1]) & (v < mask.shape[0])
    far = ~seen
    far[seen] = distance[v[seen], u[seen]] > tolerance_px
    return far


def _run_keeping_masks(run: Path) -> tuple[dict, dict]:
    """(summary, what learnt_object_masks was given and returned)."""
    kept: dict = {}
    learn = turntable.learnt_object_masks

    def keeping(images, scene_masks, poses, matrix, points, **options):
        masks, report = learn(images, scene_masks, poses, matrix, points, **options)
        kept.update(images=images, scene_masks=scene_masks, poses=poses, matrix=matrix, points=points)
        kept.update(masks={name: mask.copy() for name, mask in masks.items()}, report=report)
        return masks, report

    turntable.learnt_object_masks = keeping
    try:
        summary = turntable.process_turntable_run(run)
    finally:
        turntable.learnt_object_masks = learn
    return summary, kept


def _overlay(image, mask, truth, uv, outside) -> np.ndarray:
    shown = (np.asarray(image) * 0.5).astype(np.uint8)
    shown[truth & mask] = (0, 160, 0)
    shown[truth & ~mask] = (255, 0, 255)
    shown[mask & ~truth] = (255, 255, 0)
    for (u, v), off in zip(np.round(uv).astype(int), outside, strict=True):
        cv2.circle(shown, (int(u), int(v)), 1, (255, 0, 0) if off else (0, 255, 255), -1)
    return np.concatenate([np.asarray(image), shown], axis=1)


def measure(seed: int, out: Path, every: int) -> dict:
    varied = seed != 0
    views, scale = (16, 1.0) if varied else (24, 0.5)
    with tempfile.TemporaryDirectory(prefix=f"mask-overlays-{seed}-") as tmp:
        run = write_simulated_run(
            Path(tmp), "potted_plant", seed=seed, views=views, image_scale=scale, varied=varied
        )
        truth = json.loads((run / "frames.jsonl").read_text().splitlines()[0])["ground_truth"]["plant"]
        summary, kept = _run_keeping_masks(run)
    scene = make_scene("potted_plant", seed=seed, varied=True) if varied else make_scene("potted_plant")
    camera, world_to_cam = (
        varied_camera_for("potted_plant", seed) if varied else default_camera_for("potted_plant")
    )
    camera = _scaled_sim_camera(camera, scale) if scale != 1.0 else camera
    sparse = np.asarray(kept["points"])
    points = sparse[sparse[:, 2] > 0.004]  # above the table (posed: z = 0), as the masks take them
    backdrops = {n: light_box_pixels(kept["images"][n], kept["scene_masks"][n]) for n in kept["poses"]}
    figures = dict.fromkeys(("true_px", "missed_px", "false_px", "outside_mask", "outside_truth", "both"), 0)
    for index, name in enumerate(sorted(kept["poses"])):
        step = int(Path(name).stem.split("_")[-1])
        ids = scene.render(camera, world_to_cam, turntable_deg=step * 360.0 / views, outputs=("object_id",))
        true_mask, mask = scene.mask(ids.object_id, *PLANT_ROLES), kept["masks"][name]
        uv = project(points, kept["poses"][name], kept["matrix"])[0]
        off_mask, off_truth = _outside(mask, uv), _outside(true_mask, uv)
        figures["true_px"] += int(true_mask.sum())
        figures["missed_px"] += int((true_mask & ~mask).sum())
        figures["false_px"] += int((mask & ~true_mask).sum())
        figures["outside_mask"] += int(off_mask.sum())
        figures["outside_truth"] += int(off_truth.sum())
        figures["both"] += int((off_mask & off_truth).sum())
        if index % every == 0:
            picture = _overlay(kept["images"][name], mask, true_mask, uv, off_mask)
            out.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(
                str(out / f"plant{seed}_view{step:02d}.png"), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)
            )
    refuted = refuted_points(points, backdrops, kept["poses"], kept["matrix"])
    traits = summary.get("traits", {})
    return {
        "seed": seed,
        "points_above_table": len(points),
        "refuted_by_light_box": int(refuted.sum()),
        **figures,
        "width_error_mm": round((traits.get("width_m", np.nan) - truth["width_m"]) * 1e3, 2),
        "height_error_mm": round(
            (traits["height_above_turntable_m"] - truth["height_above_turntable_m"]) * 1e3, 2
        ),
        "mask_report": kept["report"].summary(),
        "trustworthy": summary["trustworthy"],
        "quality": summary["quality"],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="0", help="comma-separated; 0 is the default plant")
    parser.add_argument("--out", type=Path, default=Path("mask_overlays"), help="folder for the PNGs")
    parser.add_argument("--every", type=int, default=6, help="save every n-th view")
    args = parser.parse_args(argv)
    for seed in (int(s) for s in args.seeds.split(",")):
        print(json.dumps(measure(seed, args.out, max(1, args.every)), default=str))
    return 0


if __name__ == "__main__":
    import logging

    import structlog

    logging.disable(logging.WARNING)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    raise SystemExit(main())
