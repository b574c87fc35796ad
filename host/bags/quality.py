"""How far an imported run can be trusted (complete frame sets, intrinsics), and a picture of its
timing: every image stamp per stream, the frame sets as bands, so a user sees the sync at a glance."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def import_quality(steps: list[dict], uncalibrated: list[str], posed: int, frames: int) -> dict[str, Any]:
    incomplete = [s["index"] for s in steps if s["missing"]]
    checks = [
        {
            "check": "every frame set has every stream",
            "passed": not incomplete,
            "incomplete_sets": len(incomplete),
            "first_incomplete": incomplete[:10],
        },
        {
            "check": "every image topic has a camera_info",
            "passed": not uncalibrated,
            "without_camera_info": uncalibrated,
        },
    ]
    failed = [c["check"] for c in checks if not c["passed"]]
    return {
        "trustworthy": not failed,
        "reason": "; ".join(f"failed: {f}" for f in failed) or None,
        "checks": checks,
        "frames_with_camera_pose": f"{posed} of {frames}",
    }


def save_sync_picture(path: Path, records: list, sets: list[list]) -> Path:
    """Stamps of every image (dots, one row per camera stream) over the frame sets (grey bands)."""
    from host.pictures import _pyplot

    plt = _pyplot()
    t0 = min(r.t_ns for r in records)
    rows = sorted({(r.image.camera, r.image.stream) for r in records})
    fig, ax = plt.subplots(figsize=(10, 1.2 + 0.45 * len(rows)))
    for members in sets[:2000]:  # a long bag: the first 2000 sets say enough
        start = (min(r.t_ns for r in members) - t0) / 1e9
        end = (max(r.t_ns for r in members) - t0) / 1e9
        ax.axvspan(start - 1e-4, end + 1e-4, color="0.85", lw=0)
    for y, key in enumerate(rows):
        xs = [(r.t_ns - t0) / 1e9 for r in records if (r.image.camera, r.image.stream) == key]
        ax.plot(xs, [y] * len(xs), "|", ms=14, mew=1.5)
    ax.set_yticks(range(len(rows)), [f"{c}/{s}" for c, s in rows])
    ax.set_xlabel("seconds from the first image")
    worst = max(abs(r.skew_ns) for r in records) / 1e6
    ax.set_title(f"{len(sets)} frame sets from {len(records)} images; worst skew {worst:.3f} ms")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
