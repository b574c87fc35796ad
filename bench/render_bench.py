"""Render speed of the simulated rig, per scene and output set (one core).

Prints the median CPU milliseconds per render at each scene's default camera (1280x720), the render with a
cache hit, and, as the baseline measured in the same run, the same renderer without screen-space
bounding boxes (every primitive tested against every pixel). Budget: colour+depth of the tuber and
potted-plant scenes well under 200 ms (aim ~100 ms).

    python bench/render_bench.py [--repeat 5] [--scenes tuber potted_plant]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

# one core, as on the rig's board: set before numpy/cv2 load their thread pools
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402

cv2.setNumThreads(1)

from agent.drivers.sim import texture  # noqa: E402
from agent.drivers.sim.render import PinholeCamera, render_primitives  # noqa: E402
from agent.drivers.sim.scene import SCENE_NAMES, default_camera_for, make_scene  # noqa: E402

OUTPUT_SETS = {
    "color+depth": ("color", "depth"),
    "depth": ("depth",),
    "all": ("color", "depth", "temperature", "object_id"),
}
BUDGET_MS = 200.0


_angle = [0.0]


def _median_ms(fn, repeat: int) -> float:
    """Median CPU milliseconds per call (CPU time: the machine may be shared). Each call gets a fresh
    turntable angle so that the render cache cannot answer."""
    times = []
    for _ in range(repeat):
        _angle[0] += 1.0
        start = time.process_time()
        fn(_angle[0])
        times.append((time.process_time() - start) * 1000.0)
    return statistics.median(times)


def _time_outputs(scene, camera, pose, outputs, repeat):
    """(renderer, no-bbox baseline, cache hit) median CPU ms for one output set."""

    def render(angle):
        scene.render(camera, pose, turntable_deg=angle, outputs=outputs)

    def render_without_bbox(angle):
        render_primitives(
            scene.primitives,
            camera,
            pose,
            turntable_deg=angle,
            outputs=outputs,
            background_rgb=scene.background_rgb,
            lighting=scene.lighting,
            use_bbox=False,
        )

    def still(_angle):  # a depth stream of a still scene: same inputs every time
        scene.render(camera, pose, turntable_deg=0.5, outputs=outputs)

    ms = _median_ms(render, repeat)
    baseline = _median_ms(render_without_bbox, max(2, repeat // 2))
    still(0.0)
    return ms, baseline, _median_ms(still, repeat)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--scenes", nargs="*", default=list(SCENE_NAMES), choices=SCENE_NAMES)
    args = parser.parse_args()

    start = time.perf_counter()
    texture.atlas()
    print(f"texture atlas (once per process): {(time.perf_counter() - start) * 1000:.0f} ms")
    print(
        f"{'scene':<13} {'outputs':<12} {'ms/render':>9} {'no-bbox ms':>10} {'speed-up':>8} {'cache hit ms':>12}"
    )
    for name in args.scenes:
        scene = make_scene(name, seed=0)
        camera, pose = default_camera_for(name)
        for label, outputs in OUTPUT_SETS.items():
            ms, baseline, hit = _time_outputs(scene, camera, pose, outputs, args.repeat)
            flag = "" if ms < BUDGET_MS or name not in ("tuber", "potted_plant") else "  OVER BUDGET"
            print(
                f"{name:<13} {label:<12} {ms:9.1f} {baseline:10.1f} {baseline / ms:7.1f}x {hit:12.3f}{flag}"
            )
    thermal = PinholeCamera.from_hfov_deg(384, 288, 50.0)
    scene = make_scene("canopy", seed=0)
    _, pose = default_camera_for("canopy")
    ms = _median_ms(
        lambda angle: scene.render(thermal, pose, turntable_deg=angle, outputs=("temperature",)), args.repeat
    )
    print(f"canopy thermal 384x288 temperature: {ms:.1f} ms/render")
    print(f"budget: tuber and potted_plant colour+depth < {BUDGET_MS:.0f} ms (aim ~100 ms)")


if __name__ == "__main__":
    main()
