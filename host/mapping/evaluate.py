"""Comparison with the simulator's truth: trajectory error (``evo``), plants and fruit matched and scored.

The trajectory is aligned to the truth by evo's Umeyama alignment (SE(3), no scale) and scored by APE on
the translation (RMSE and mean, metres). The same alignment (composed with the row frame) carries the map's
plants and fruit into the world frame of the truth, where they are matched: plants by stem position along
the row (within 15 cm), fruit by centre within 2 cm after removing the local map offset (median over the fruit within 1 m along
the row, each to its nearest truth within 6 cm), one to one, nearest first.

A true fruit counts as *visible* if some frame within the map's depth range (``depth_max_m``, the TSDF's:
a farther view adds nothing to the map) showed at least ``VISIBLE_FRACTION`` of its disc and at least
``VISIBLE_MIN_PX`` pixels of it (the simulator's per-frame fruit pixel counts against the disc's projected
area); the count error is measured against the visible fruit. (Without the range, a fruit seen as one
pixel from the far end of the row, 6 m away, counted as visible.)
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

VISIBLE_FRACTION = 0.3
VISIBLE_MIN_PX = 12


def trajectory_error(times: np.ndarray, poses: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    """APE (translation) of camera-to-map ``poses`` against camera-to-world ``truth``, after SE(3)
    alignment; also the alignment map -> world."""
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    est = PoseTrajectory3D(poses_se3=list(poses), timestamps=np.asarray(times, float))
    ref = PoseTrajectory3D(poses_se3=list(truth), timestamps=np.asarray(times, float))
    r, t, _s = est.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    align = np.eye(4)
    align[:3, :3], align[:3, 3] = r, t
    path = float(np.sum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1)))
    stats = {k: round(float(v), 4) for k, v in ape.get_all_statistics().items()}
    return {"ape_m": stats, "rmse_m": stats["rmse"], "path_m": round(path, 2), "map_to_world": align}


def visible_fruit(
    truth: dict[str, Any], frames_meta: list[dict[str, Any]], fx: float, depth_max_m: float = 1.6
) -> set[int]:
    """Ids of the true fruit some frame within ``depth_max_m`` showed enough of (see the module doc)."""
    by_id = {f["id"]: f for f in truth["fruits"]}
    best: dict[int, float] = {}
    for meta in frames_meta:
        gt = meta.get("ground_truth") or {}
        pix = gt.get("fruit_pixels") or {}
        if not pix:
            continue
        w2c = np.linalg.inv(np.asarray(gt["cam_to_world"]))
        for key, count in pix.items():
            f = by_id.get(int(key))
            if f is None:
                continue
            z = float(w2c[2, :3] @ np.asarray(f["centre_m"]) + w2c[2, 3])
            if not 0.05 < z <= depth_max_m or count < VISIBLE_MIN_PX:
                continue
            disc = math.pi * (fx * f["radius_m"] / z) ** 2
            best[f["id"]] = max(best.get(f["id"], 0.0), count / disc)
    return {i for i, v in best.items() if v >= VISIBLE_FRACTION}


def _match(est: np.ndarray, ref: np.ndarray, gate: float) -> list[tuple[int, int, float]]:
    if not len(est) or not len(ref):
        return []
    d = np.linalg.norm(est[:, None, :] - ref[None, :, :], axis=2)
    pairs, used_e, used_r = [], set(), set()
    for flat in np.argsort(d, axis=None):
        i, j = np.unravel_index(flat, d.shape)
        if d[i, j] > gate:
            break
        if i in used_e or j in used_r:
            continue
        used_e.add(i)
        used_r.add(j)
        pairs.append((int(i), int(j), float(d[i, j])))
    return pairs


def _local_shift(est: np.ndarray, ref: np.ndarray, window_m: float = 1.0, gate_m: float = 0.06) -> np.ndarray:
    """Per estimate, the median offset to the nearest truth of the estimates within ``window_m`` along the
    row: the global (trajectory) alignment leaves a few cm of local map error over a 20 m loop, more than
    the 2 cm matching gate; this takes it out without letting any estimate pick its own partner."""
    shift = np.zeros_like(est)
    if not len(est) or not len(ref):
        return shift
    d = np.linalg.norm(est[:, None, :] - ref[None, :, :], axis=2)
    nearest = np.argmin(d, axis=1)
    offset = ref[nearest] - est
    ok = d[np.arange(len(est)), nearest] < gate_m
    idx = np.flatnonzero(ok)
    if len(idx) < 3:
        return shift
    for i in range(len(est)):
        along = np.abs(est[idx, 0] - est[i, 0])
        near = idx[along < window_m / 2]
        if len(near) < 3:  # sparse fruit there: its three nearest along the row
            near = idx[np.argsort(along)[:3]]
        shift[i] = np.median(offset[near], axis=0)
    return shift


def _rel(est: float | None, true: float) -> float | None:
    return None if est is None or true == 0 else abs(est - true) / true


def score_plants(plants: list, row_to_world: np.ndarray, truth: dict[str, Any]) -> dict[str, Any]:
    stems = np.array([row_to_world[:2, :2] @ p.stem_xy + row_to_world[:2, 3] for p in plants]).reshape(-1, 2)
    true = truth["plants"]
    ref = np.array([t["base_xy_m"] for t in true]).reshape(-1, 2)
    errs: dict[str, list[float]] = {"height": [], "canopy_width": [], "volume": []}
    for i, j, _d in _match(stems, ref, 0.15):
        p, t = plants[i], true[j]
        p.truth = t
        if not p.trustworthy:
            continue
        for key, est, tv in (
            ("height", p.height_m, t["height_m"]),
            ("canopy_width", p.canopy_width_m, t["canopy_width_m"]),
            ("volume", p.volume_m3, t["volume_m3"]),
        ):
            e = _rel(est, tv)
            if e is not None:
                errs[key].append(e)
    out = {f"{k}_error_pct": round(100 * float(np.mean(v)), 2) if v else None for k, v in errs.items()}
    out.update({"plants_true": len(true), "plants_found": len(plants), "plants_scored": len(errs["height"])})
    return out


def score_fruit(
    fruits: list, row_to_world: np.ndarray, truth: dict[str, Any], visible: set[int]
) -> dict[str, Any]:
    centres = np.array([row_to_world[:3, :3] @ f.centre + row_to_world[:3, 3] for f in fruits]).reshape(-1, 3)
    true = truth["fruits"]
    ref = np.array([t["centre_m"] for t in true]).reshape(-1, 3)
    pairs = _match(centres + _local_shift(centres, ref), ref, 0.02)
    vol_err, rad_err, trusted = [], [], []
    for i, j, _d in pairs:
        fruits[i].truth = true[j]
        vol_err.append(abs(fruits[i].volume_m3 - true[j]["volume_m3"]) / true[j]["volume_m3"])
        rad_err.append(abs(fruits[i].radius_m - true[j]["radius_m"]) * 1000)
        trusted.append(bool(fruits[i].trustworthy))
    ok = np.array(trusted, bool)
    vol = np.array(vol_err)
    matched_true = {true[j]["id"] for _i, j, _d in pairs}
    n_vis = len(visible)
    return {
        "fruit_true": len(true),
        "fruit_visible": n_vis,
        "fruit_found": len(fruits),
        "fruit_matched": len(pairs),
        "fruit_false": len(fruits) - len(pairs),
        "fruit_missed_visible": len(visible - matched_true),
        "count_error_pct": round(100 * abs(len(fruits) - n_vis) / n_vis, 2) if n_vis else None,
        "volume_error_pct": round(100 * float(np.mean(vol_err)), 2) if vol_err else None,
        "radius_error_mm": round(float(np.mean(rad_err)), 2) if rad_err else None,
        # the volumes the run vouches for (fruit flagged for their fit left out) and those it flagged
        "fruit_matched_trustworthy": int(ok.sum()),
        "volume_error_trustworthy_pct": round(100 * float(vol[ok].mean()), 2) if ok.any() else None,
        "volume_error_flagged_pct": round(100 * float(vol[~ok].mean()), 2) if (~ok).any() else None,
    }
