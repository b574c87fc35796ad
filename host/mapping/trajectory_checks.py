"""Does the trajectory hold? The two passes along the row mapped separately and compared.

The vehicle drives round the row: out along one side, back along the other, the camera always looking at
the row. The two passes see the same stems from opposite sides, each through its own stretch of the
trajectory. A stem's position in the map is where its pass's poses put it, so the offset between the
outbound map's stem and the return map's stem is the relative error of the two passes there (plus the
stem's own thickness: each side sees its near surface). Loop closure cannot hide this: it makes the ends of
the loop agree, not the middles of the two passes, and a drifted pass bends away from the other one.

The figure is half the RMS offset over the matched stems (``half_offset_m``: each pass off by half, if
the truth lies between them). It understates the camera's own error, about 3x in the simulator's runs:
a heading error moves the camera sideways while the map it builds stays nearly put (the lever arm from
the camera to the row), and the passes share some of their error. Its limit is calibrated on tuning
seed 1 against the true RMSE (see docs/mapping.md): above it the trajectory, and every map figure built on
it, is not trusted.

Only geometry is used: keyframe depth back-projected into the row frame, the low band under the leaves
(where little but stems stands) and :func:`host.mapping.plants.find_stems` on each pass's points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from host.mapping.odometry import Keyframe
from host.mapping.plants import find_stems


@dataclass(frozen=True)
class PassCheckOptions:
    limit_m: float = 0.02  # half the passes' RMS stem offset above which the trajectory is not trusted
    pixel_stride: int = 2  # back-project every n-th depth pixel (the band is dense; speed)
    depth_max_m: float = 1.6  # the TSDF's range: what the map itself is built from
    band_m: tuple[float, float] = (0.04, 0.16)  # stem band above the floor, under the leaves
    across_min: float = 0.8  # |view direction . row normal|: keyframes looking across the row
    match_m: float = 0.12  # stems of the two passes within this along the row are the same stem
    min_stems: int = 4  # fewer matched stems than this: the check cannot judge
    min_pass_keyframes: int = 5  # fewer on one side: the run did not come back along the row


def _side_of(keyframes: list[Keyframe], to_row: np.ndarray, across_min: float) -> np.ndarray:
    """Per keyframe: -1 / +1 for the side of the row its camera is on while looking across it, 0 else."""
    poses = np.array([to_row @ k.pose for k in keyframes])
    y = poses[:, 1, 3]
    view_y = poses[:, 1, 2]  # the optical axis (camera z) in the row frame, across-row part
    looks_across = np.abs(view_y) >= across_min
    towards_row = np.sign(view_y) == -np.sign(y)
    return np.where(looks_across & towards_row, np.sign(y), 0).astype(int)


def band_points(
    keyframes: list[Keyframe], K: np.ndarray, to_row: np.ndarray, options: PassCheckOptions
) -> np.ndarray:
    """(N, 3) row-frame points of the keyframes' depth in the stem band near the row's centre line."""
    s = options.pixel_stride
    if not keyframes:
        return np.zeros((0, 3))
    h, w = keyframes[0].depth_mm.shape
    v, u = np.mgrid[s // 2 : h : s, s // 2 : w : s]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], axis=-1)
    out = []
    for kf in keyframes:
        z = kf.depth_mm[s // 2 :: s, s // 2 :: s][: rays.shape[0], : rays.shape[1]] / 1000.0
        ok = (z > 0) & (z <= options.depth_max_m)
        cam = rays[ok] * z[ok, None]
        t = to_row @ kf.pose
        pts = cam @ t[:3, :3].T + t[:3, 3]
        keep = (pts[:, 2] > options.band_m[0]) & (pts[:, 2] < options.band_m[1]) & (np.abs(pts[:, 1]) < 0.12)
        out.append(pts[keep])
    return np.concatenate(out)


def locate_stem(pts: np.ndarray, x_peak: float, window_m: float = 0.04, cell_m: float = 0.012) -> np.ndarray:
    """(x, y) of the stem at a density peak along the row: the vertical column (``cell_m`` square) that
    spans the most 1 cm levels of the band, then the median of its points. A stem is a thin line through
    the whole band; a low fruit (a 5 cm ball) or a drooping leaf tip in the band spans a few levels only,
    however many points it has, so the window's plain median would be pulled towards it."""
    near = pts[np.abs(pts[:, 0] - x_peak) < window_m]
    if len(near) < 5:
        return np.array([x_peak, float(np.median(near[:, 1])) if len(near) else 0.0])
    cells = np.floor(near[:, :2] / (cell_m / 2)).astype(int)  # half-cell grid: columns overlap by half
    levels = np.floor(near[:, 2] / 0.01).astype(int)
    best, best_score = None, (-1, -1)
    for c in np.unique(cells, axis=0):
        inside = np.all((cells >= c) & (cells <= c + 1), axis=1)
        score = (len(np.unique(levels[inside])), int(inside.sum()))
        if score > best_score:
            best, best_score = inside, score
    return np.median(near[best, :2], axis=0)


def _match(a: list[np.ndarray], b: list[np.ndarray], gate: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """One-to-one pairs of stems (x, y) nearest along the row first, within ``gate``."""
    if not a or not b:
        return []
    xa, xb = np.array([p[0] for p in a]), np.array([p[0] for p in b])
    d = np.abs(xa[:, None] - xb[None, :])
    pairs, used_a, used_b = [], set(), set()
    for flat in np.argsort(d, axis=None):
        i, j = np.unravel_index(flat, d.shape)
        if d[i, j] > gate:
            break
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((a[i], b[j]))
    return sorted(pairs, key=lambda p: p[0][0])


def pass_consistency(
    keyframes: list[Keyframe], K: np.ndarray, to_row: np.ndarray, options: PassCheckOptions | None = None
) -> dict[str, Any]:
    """The ``trajectory_passes`` check: the two passes' stems against each other (see the module doc)."""
    o = options or PassCheckOptions()
    side = _side_of(keyframes, to_row, o.across_min)
    check: dict[str, Any] = {"check": "trajectory_passes", "limit_m": o.limit_m}
    first = int(side[np.flatnonzero(side)[0]]) if np.any(side) else -1  # the side the run starts on
    stems = {}
    for name, sign in (("outbound", first), ("return", -first)):
        kfs = [k for k, s in zip(keyframes, side, strict=True) if s == sign]
        pts = band_points(kfs, K, to_row, o)
        stems[name] = [locate_stem(pts, xy[0]) for xy in find_stems(pts)] if kfs else []
        check[f"{name}_keyframes"] = len(kfs)
        check[f"{name}_stems"] = len(stems[name])
    if min(check["outbound_keyframes"], check["return_keyframes"]) < o.min_pass_keyframes:
        return check | {"passed": True, "applicable": False, "note": "one pass along the row only: no "
                        "second view of the stems to check the trajectory against"}  # fmt: skip
    pairs = _match(stems["outbound"], stems["return"], o.match_m)
    check["matched_stems"] = len(pairs)
    if len(pairs) < o.min_stems:
        return check | {
            "passed": False,
            "why": f"only {len(pairs)} stems seen from both passes (need {o.min_stems}): the trajectory "
            "cannot be checked against itself",
        }
    d = np.array([a - b for a, b in pairs])  # outbound - return, (x along, y across)
    half = float(np.sqrt(np.mean(np.sum(d**2, axis=1)))) / 2
    check |= {
        "passed": half <= o.limit_m,
        "half_offset_m": round(half, 4),
        "offset_along_m": {"median": round(float(np.median(d[:, 0])), 4), "rms": _rms(d[:, 0])},
        "offset_across_m": {"median": round(float(np.median(d[:, 1])), 4), "rms": _rms(d[:, 1])},
        "max_offset_m": round(float(np.max(np.linalg.norm(d, axis=1))), 4),
        "offsets": [[round(float(a[0]), 3), *np.round(a - b, 4).tolist()] for a, b in pairs],
    }
    if not check["passed"]:
        check["why"] = (
            f"the two passes put the same {len(pairs)} stems {2 * half:.3f} m apart (RMS; half of it "
            f"{half:.3f} m > {o.limit_m} m): the trajectory is not consistent with itself"
        )
    return check


def _rms(v: np.ndarray) -> float:
    return round(float(np.sqrt(np.mean(v**2))), 4)
