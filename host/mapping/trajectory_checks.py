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
    min_span: float = 0.75  # a stem's column spans this share of the band's 1 cm levels
    mismatch_m: float = 0.015  # least residual from the passes' smooth disagreement that is a mismatch
    max_mismatched: float = 1 / 3  # more stems off the smooth disagreement than this: no verdict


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


def locate_stem(
    pts: np.ndarray, x_peak: float, window_m: float = 0.08, cell_m: float = 0.012
) -> tuple[np.ndarray, int]:  # fmt: skip
    """(x, y) of the stem near a density peak along the row, and how many 1 cm levels of the band its
    column spans: the vertical column (``cell_m`` square) within ``window_m`` that spans the most levels,
    then the median of its points. A stem is a thin line through the whole band; a low fruit (a 5 cm ball)
    or a drooping leaf tip in the band spans a few levels only, however many points it has. The peak of
    a pass's density is often a leaf or fruit a few cm beside the stem (seed 21: 4 of 14 peaks 4-8 cm
    off), so the window reaches 8 cm, a sixth of the least stem spacing."""
    near = pts[np.abs(pts[:, 0] - x_peak) < window_m]
    if len(near) < 5:
        return np.array([x_peak, float(np.median(near[:, 1])) if len(near) else 0.0]), 0
    cells = np.floor(near[:, :2] / (cell_m / 2)).astype(int)  # half-cell grid: columns overlap by half
    levels = np.floor(near[:, 2] / 0.01).astype(int)
    best, best_score = None, (-1, -1)
    for c in np.unique(cells, axis=0):
        inside = np.all((cells >= c) & (cells <= c + 1), axis=1)
        score = (len(np.unique(levels[inside])), int(inside.sum()))
        if score > best_score:
            best, best_score = inside, score
    return np.median(near[best, :2], axis=0), best_score[0]


def pass_stems(pts: np.ndarray, options: PassCheckOptions) -> list[np.ndarray]:
    """The stems of one pass's band points: density peaks whose column spans ``min_span`` of the band's
    levels (a stem stands through the band; a leaf tip or a low fruit does not), one per location."""
    levels = round(1000 * (options.band_m[1] - options.band_m[0])) // 10
    out: list[np.ndarray] = []
    for xy in find_stems(pts):
        at, span = locate_stem(pts, xy[0])
        if span >= options.min_span * levels and all(abs(at[0] - o[0]) > 0.02 for o in out):
            out.append(at)
    return out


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


def pass_pairs(
    keyframes: list[Keyframe], K: np.ndarray, to_row: np.ndarray, options: PassCheckOptions | None = None
) -> tuple[dict[str, Any], list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """The stems each pass saw, matched: (the check's counts, (outbound, return) row-frame (x, y) pairs,
    per keyframe its pass: +1 outbound, -1 return, 0 neither). No pairs when one pass is missing."""
    o = options or PassCheckOptions()
    side = _side_of(keyframes, to_row, o.across_min)
    check: dict[str, Any] = {"check": "trajectory_passes", "limit_m": o.limit_m}
    first = int(side[np.flatnonzero(side)[0]]) if np.any(side) else -1  # the side the run starts on
    stems = {}
    for name, sign in (("outbound", first), ("return", -first)):
        kfs = [k for k, s in zip(keyframes, side, strict=True) if s == sign]
        pts = band_points(kfs, K, to_row, o)
        stems[name] = pass_stems(pts, o) if kfs else []
        check[f"{name}_keyframes"] = len(kfs)
        check[f"{name}_stems"] = len(stems[name])
    pass_of = side * first
    if min(check["outbound_keyframes"], check["return_keyframes"]) < o.min_pass_keyframes:
        return check, [], pass_of
    return check, _match(stems["outbound"], stems["return"], o.match_m), pass_of


def pass_consistency(
    keyframes: list[Keyframe], K: np.ndarray, to_row: np.ndarray, options: PassCheckOptions | None = None
) -> dict[str, Any]:
    """The ``trajectory_passes`` check: the two passes' stems against each other (see the module doc)."""
    o = options or PassCheckOptions()
    check, pairs, _pass_of = pass_pairs(keyframes, K, to_row, o)
    if min(check["outbound_keyframes"], check["return_keyframes"]) < o.min_pass_keyframes:
        return check | {"passed": True, "applicable": False, "note": "one pass along the row only: no "
                        "second view of the stems to check the trajectory against"}  # fmt: skip
    check["matched_stems"] = len(pairs)
    if len(pairs) < o.min_stems:
        return check | {
            "passed": False,
            "why": f"only {len(pairs)} stems seen from both passes (need {o.min_stems}): the trajectory "
            "cannot be checked against itself",
        }
    return check | _offset_verdict(pairs, o)


def smooth_inliers(x: np.ndarray, d: np.ndarray, floor_m: float) -> np.ndarray:
    """Pairs whose offset follows the passes' smooth disagreement along the row. A trajectory error is
    smooth along a pass (a heading drift grows linearly, a bias walk bends slowly); two different things
    taken for one stem are a jump. The line through two pairs that most others follow within ``floor_m``
    starts it (so a few jumps cannot pull the first fit); then each component is fitted by a polynomial
    in x (quadratic from 8 pairs, else a line) and a pair more than max(3 robust SD, ``floor_m``) off it
    in either component is a mismatch, refitted without, three times."""
    keep = _line_consensus(x, d, floor_m)
    deg = 2 if len(x) >= 8 else 1
    for _ in range(3):
        if keep.sum() <= deg + 1:
            break
        res = np.zeros_like(d)
        for k in range(d.shape[1]):
            coef = np.polyfit(x[keep], d[keep, k], deg)
            res[:, k] = d[:, k] - np.polyval(coef, x)
        sd = 1.4826 * np.median(np.abs(res[keep]), axis=0)
        new = np.all(np.abs(res) <= np.maximum(3 * sd, floor_m), axis=1)
        if np.array_equal(new, keep):
            break
        keep = new
    return keep


def _line_consensus(x: np.ndarray, d: np.ndarray, tol_m: float) -> np.ndarray:
    """Pairs within ``tol_m`` (both components) of the line through two pairs that the most follow."""
    best = np.ones(len(x), bool)
    best_n = 0
    for i in range(len(x)):
        for j in range(i + 1, len(x)):
            if abs(x[j] - x[i]) < 1e-6:
                continue
            slope = (d[j] - d[i]) / (x[j] - x[i])
            res = d - (d[i] + np.outer(x - x[i], slope))
            ok = np.all(np.abs(res) <= tol_m, axis=1)
            if ok.sum() > best_n:
                best, best_n = ok, int(ok.sum())
    return best


def _offset_verdict(pairs: list[tuple[np.ndarray, np.ndarray]], o: PassCheckOptions) -> dict[str, Any]:
    """The figure (half the RMS offset of the stems on the passes' smooth disagreement) and the verdict."""
    d = np.array([a - b for a, b in pairs])  # outbound - return, (x along, y across)
    x = np.array([a[0] for a, _b in pairs])
    ok = smooth_inliers(x, d, o.mismatch_m)
    half = float(np.sqrt(np.mean(np.sum(d[ok] ** 2, axis=1)))) / 2
    mismatched = int((~ok).sum())
    out = {
        "passed": half <= o.limit_m and mismatched <= o.max_mismatched * len(pairs),
        "half_offset_m": round(half, 4),
        "mismatched_stems": mismatched,
        "half_offset_all_m": round(float(np.sqrt(np.mean(np.sum(d**2, axis=1)))) / 2, 4),
        "offset_along_m": {"median": round(float(np.median(d[ok, 0])), 4), "rms": _rms(d[ok, 0])},
        "offset_across_m": {"median": round(float(np.median(d[ok, 1])), 4), "rms": _rms(d[ok, 1])},
        "max_offset_m": round(float(np.max(np.linalg.norm(d[ok], axis=1))), 4),
        "offsets": [[round(float(a[0]), 3), *np.round(a - b, 4).tolist(), bool(k)]
                    for (a, b), k in zip(pairs, ok, strict=True)],
    }  # fmt: skip
    if half > o.limit_m:
        out["why"] = (
            f"the two passes put the same {int(ok.sum())} stems {2 * half:.3f} m apart (RMS; half of it "
            f"{half:.3f} m > {o.limit_m} m): the trajectory is not consistent with itself"
        )
    elif not out["passed"]:
        out["why"] = (
            f"{mismatched} of {len(pairs)} stems seen from both passes are off the passes' smooth "
            "disagreement: the passes disagree unevenly (a jump in the trajectory?), it cannot be vouched for"
        )
    return out


def with_heading_drift(keyframes: list[Keyframe], rate_deg_s: float, up: np.ndarray | None = None,
                       ) -> list[Keyframe]:  # fmt: skip
    """For studies (tests, bench/trajectory_drift.py): the keyframes re-integrated with a constant heading-
    rate error about ``up`` (row frame z by default; a gyro offset the tracker did not learn): each step
    between keyframes turned by the heading error accumulated so far."""
    from host.mapping.odometry import _so3_exp

    axis = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float) / np.linalg.norm(up)
    out = [keyframes[0]]
    for prev, k in zip(keyframes, keyframes[1:], strict=False):
        rot = _so3_exp(axis * np.radians(rate_deg_s) * (k.t_s - keyframes[0].t_s))
        pose = np.eye(4)
        pose[:3, :3] = rot @ k.pose[:3, :3]
        pose[:3, 3] = out[-1].pose[:3, 3] + rot @ (k.pose[:3, 3] - prev.pose[:3, 3])
        out.append(Keyframe(k.index, k.t_s, pose, k.color, k.depth_mm, k.path_m))
    return out


def _rms(v: np.ndarray) -> float:
    return round(float(np.sqrt(np.mean(v**2))), 4)
