"""The libraries we declare against the code we wrote, side by side on the same inputs (issue 14).

    python bench/library_bench.py            # full sizes
    python bench/library_bench.py --quick    # smaller inputs, fewer repeats

Each row: our time, the library's, the ratio (ours / library: > 1 means the library is faster) and
whether the results agree. What the product uses is printed in the last column; where ours stays,
the module says why in a comment.

1. iso-surface: host.dense.marching_tetrahedra vs scikit-image marching cubes (host.mesh) on an
   ellipsoid field at hull resolution: time, faces, volume error against the closed form;
2. FLIR raw PNG: the pure-Python decoder (bench/png_reference.py) vs cv2.imdecode
   (agent.drivers.flir.decode_png_gray16) on the shared data's FLIR files and a 640x512 frame;
3. point clouds (host.cloud) vs Open3D (and scikit-learn's DBSCAN for clustering) on a canopy-like
   cloud with floor, leaves and 2 % outliers: statistical outlier removal, voxel downsample, RANSAC
   plane, euclidean clusters.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "2")

import cv2  # noqa: E402  (before open3d / pycolmap: see host.sfm)
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from agent.drivers import flir  # noqa: E402
from bench.png_reference import decode_png_gray16_zlib  # noqa: E402
from host import cloud  # noqa: E402
from host.dense import marching_tetrahedra, mesh_volume  # noqa: E402
from host.mesh import marching_cubes  # noqa: E402

ROWS: list[tuple] = []


def timed(fn, repeats: int):
    """(best seconds of ``repeats`` runs, the last result): best-of, the machine is shared."""
    best, result = math.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


def row(task: str, ours: float, theirs: float, agree: str, used: str) -> None:
    ROWS.append((task, ours, theirs, ours / max(theirs, 1e-9), agree, used))


def bench_isosurface(quick: bool, repeats: int) -> None:
    a, b, c = 0.045, 0.03, 0.025
    spacing = 0.0015 if quick else 0.0008
    half = 1.2 * a
    axis = np.arange(-half, half + spacing, spacing)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    field = (min(a, b, c) * (1 - np.sqrt((x / a) ** 2 + (y / b) ** 2 + (z / c) ** 2))).astype(np.float32)
    origin, truth = np.array([axis[0]] * 3), 4 / 3 * math.pi * a * b * c
    t_ours, (v1, f1) = timed(lambda: marching_tetrahedra(field, origin, spacing), repeats)
    t_lib, (v2, f2) = timed(lambda: marching_cubes(field, origin, spacing), repeats)
    e1, e2 = mesh_volume(v1, f1) / truth - 1, mesh_volume(v2, f2) / truth - 1
    agree = f"vol err {e1:+.2%} vs {e2:+.2%}; faces {len(f1)} vs {len(f2)}"
    row(f"iso-surface {field.shape[0]}^3", t_ours, t_lib, agree, "skimage (host.mesh)")


def _flir_pngs(shared: Path) -> list[bytes]:
    out = []
    for path in sorted((shared / "flir_thermal_leaves").rglob("*.jpg")):
        try:
            records = flir._records(flir._jpeg_flir_blob(path.read_bytes(), path.name), path.name)
        except Exception:  # noqa: BLE001  (a plain JPEG)
            continue
        body = records.get(flir.RECORD_RAW_DATA, b"")[32:]
        if body[:4] == b"\x89PNG":
            out.append(body)
    return out


def bench_png(repeats: int) -> None:
    rng = np.random.default_rng(0)
    frame = (
        np.add.outer(np.arange(512) * 40, np.arange(640) * 25) + rng.integers(0, 400, (512, 640))
    ).astype(np.uint16)
    ok, encoded = cv2.imencode(".png", frame)
    cases = [("FLIR PNG 640x512 (synthetic)", encoded.tobytes())]
    shared = REPO.parent / "shared" / "data"
    cases += [(f"FLIR PNG shared file {i}", png) for i, png in enumerate(_flir_pngs(shared))]
    for name, png in cases:
        t_ours, ref = timed(lambda png=png: decode_png_gray16_zlib(png), repeats)
        t_lib, got = timed(lambda png=png: flir.decode_png_gray16(png), repeats * 5)
        same = "identical" if np.array_equal(ref, got) else "DIFFERENT"
        row(f"{name} {got.shape[1]}x{got.shape[0]}", t_ours, t_lib, same, "OpenCV")


def canopy_cloud(n: int, seed: int = 0) -> np.ndarray:
    """A floor plane (60 %), leaf blobs above it (38 %) and 2 % uniform outliers, in metres."""
    rng = np.random.default_rng(seed)
    floor = np.column_stack([rng.uniform(-0.4, 0.4, (int(0.6 * n), 2)), rng.normal(0, 0.002, int(0.6 * n))])
    centres = rng.uniform([-0.3, -0.3, 0.05], [0.3, 0.3, 0.3], (12, 3))
    leaves = centres[rng.integers(0, 12, int(0.38 * n))] + rng.normal(0, 0.02, (int(0.38 * n), 3))
    outliers = rng.uniform([-0.4, -0.4, -0.1], [0.4, 0.4, 0.5], (n - len(floor) - len(leaves), 3))
    return np.vstack([floor, leaves, outliers])


def bench_cloud(quick: bool, repeats: int) -> None:
    import open3d as o3d
    from sklearn.cluster import DBSCAN

    points = canopy_cloud(60_000 if quick else 200_000)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))

    t_ours, keep = timed(lambda: cloud.statistical_outlier_removal(points, 50, 0.5), repeats)
    t_lib, (_, index) = timed(lambda: pcd.remove_statistical_outlier(50, 0.5), repeats)
    theirs = np.zeros(len(points), bool)
    theirs[np.asarray(index)] = True
    row("outlier removal k=50", t_ours, t_lib, f"same decision {np.mean(keep == theirs):.2%}", "ours")

    t_ours, down = timed(lambda: cloud.voxel_downsample(points, 0.005), repeats)
    t_lib, lib_down = timed(lambda: pcd.voxel_down_sample(0.005), repeats)
    row(
        "voxel downsample 5 mm",
        t_ours,
        t_lib,
        f"points {len(down.points)} vs {len(lib_down.points)} (grids differ by half a voxel)",
        "ours",
    )

    t_ours, (normal, d, inliers) = timed(lambda: cloud.fit_plane_ransac(points, 0.01, 200, seed=0), repeats)
    o3d.utility.random.seed(0)
    t_lib, (model, index) = timed(lambda: pcd.segment_plane(0.01, 3, 200), repeats)
    lib_normal = np.asarray(model[:3]) / np.linalg.norm(model[:3])
    angle = math.degrees(math.acos(min(1.0, abs(float(normal @ lib_normal)))))
    lib_in = np.zeros(len(points), bool)
    lib_in[np.asarray(index)] = True
    row(
        "RANSAC plane 200 it",
        t_ours,
        t_lib,
        f"normals {angle:.2f} deg apart, inliers agree {np.mean(inliers == lib_in):.2%}",
        "ours",
    )

    sample = points[:: 4 if quick else 8]
    spcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sample))
    t_ours, labels = timed(lambda: cloud.euclidean_clusters(sample, 0.01, 1), repeats)
    t_lib, lib_labels = timed(lambda: np.asarray(spcd.cluster_dbscan(0.01, 1)), repeats)
    t_skl, skl_labels = timed(lambda: DBSCAN(eps=0.01, min_samples=1).fit_predict(sample), repeats)
    same = _same_partition(labels, lib_labels)
    row(f"clusters r=1 cm ({len(sample)} pts)", t_ours, t_lib, f"same partition: {same}", "ours")
    row(
        "  ... vs scikit-learn DBSCAN",
        t_ours,
        t_skl,
        f"same partition: {_same_partition(labels, skl_labels)}",
        "ours",
    )


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two labellings group the points alike (label names aside)."""
    pairs = np.unique(np.column_stack([a, b]), axis=0)
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="smaller inputs, fewer repeats")
    args = parser.parse_args()
    repeats = 1 if args.quick else 3
    bench_isosurface(args.quick, repeats)
    bench_png(repeats)
    bench_cloud(args.quick, repeats)
    print(f"\n{'task':44s} {'ours s':>9s} {'library s':>10s} {'ours/lib':>9s}  agreement  -> used")
    for task, ours, theirs, ratio, agree, used in ROWS:
        print(f"{task:44s} {ours:9.4f} {theirs:10.4f} {ratio:8.1f}x  {agree}  -> {used}")


if __name__ == "__main__":
    main()
