"""The two passes along the row tied together where they saw the same stems (issue 18d).

Loop closure registers keyframes that look at the same place from the same side; on the loop round the row
that is only where the run starts and ends (the passes see the row from opposite sides, images between
them hardly match). Nothing then holds the middles of the two passes to each other: a heading error
picked up on the turn at the row's far end bends one pass away from the other, and the same stems land
centimetres apart in the map (seed 41: 11 to 1 cm along the row, a 1 deg wedge).

The stems are the evidence that does tie them: thin, near-vertical cylinders standing through the band
under the leaves, seen by both passes (:func:`host.mapping.trajectory_checks.pass_pairs` finds and matches
them). For each matched stem, the pass-1 and pass-2 keyframes nearest to it get an edge in the pose graph
saying "move the return keyframe by the stems' offset", with information only along and across the row
(the stem fixes neither height nor rotation; heading follows from many stems along the row and the gyro
edges), weighted by how closely the offsets follow the passes' smooth disagreement. The graph is then
optimised again and the map re-integrated by the caller.

Each pass sees the near face of a stem, so even true poses leave the passes' stems apart across the row by
the stem's visible depth: about 0.87 of its radius on each side (the median depth of a cylinder's front
half sampled evenly across its width). That share of a typical greenhouse tomato stem (10-15 mm across at
the base, ``stem_diameter_m``) is taken out before the offsets are used; its uncertainty widens the across
sigma.

Evidence first, never forced: too few matched stems, too many off the smooth disagreement, or offsets
scattered about it more than a trajectory error can be (a bend is smooth along a pass) and the edges are not
added. After the optimisation the stems are found again; if the passes disagree no less than before, the
poses are put back. Either way the figures go into ``quality`` (check ``cross_pass``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from host.mapping.odometry import Keyframe, Trajectory, optimise
from host.mapping.trajectory_checks import PassCheckOptions, pass_pairs, smooth_inliers

NEAR_FACE = 0.87  # median depth of a cylinder's visible half, in radii (sampled evenly across its width)


@dataclass(frozen=True)
class CrossPassOptions:
    enabled: bool = True
    min_pairs: int = 6  # stems on the smooth disagreement needed to tie the passes
    max_mismatched: float = 1 / 3  # more pairs off the smooth disagreement than this: no edges
    max_scatter_m: float = 0.012  # robust SD about the smooth disagreement above which it is no bend
    stem_diameter_m: float = 0.012  # a greenhouse tomato stem near its base (10-15 mm)
    thickness_sigma_m: float = 0.003  # how well that is known (stems differ, depth noise at the edge)
    sigma_floor_m: float = 0.003  # the least offset uncertainty a stem is given
    keyframes_per_stem: int = 2  # per pass: the keyframes nearest the stem along the row
    reach_m: float = 0.3  # ... and no farther from it along the row than this (it is in their view's middle)
    limit_m: float = 0.02  # half the RMS offset left after the tie (thickness out) above which it failed


def thickness_offset(first_side: int, o: CrossPassOptions) -> float:
    """Outbound - return across-row offset of a stem's near faces at true poses: the outbound camera (on
    row-frame side ``first_side``) sees the face towards it, the return camera the other one."""
    return 2.0 * first_side * NEAR_FACE * o.stem_diameter_m / 2


def stem_offsets(pairs: list[tuple[np.ndarray, np.ndarray]], first_side: int, o: CrossPassOptions):
    """(x along the row, (N, 2) outbound - return offsets with the stems' thickness taken out)."""
    x = np.array([a[0] for a, _b in pairs], float)
    d = np.array([a - b for a, b in pairs], float).reshape(-1, 2)
    d[:, 1] -= thickness_offset(first_side, o)
    return x, d


def evidence(x: np.ndarray, d: np.ndarray, o: CrossPassOptions, mismatch_m: float) -> dict[str, Any]:
    """Do the stem pairs describe one smooth disagreement of the passes? Figures and the verdict."""
    out: dict[str, Any] = {"pairs": len(x)}
    if len(x) < o.min_pairs:
        return out | {
            "usable": False,
            "why": f"only {len(x)} stems seen from both passes (need {o.min_pairs})",
        }
    ok = smooth_inliers(x, d, mismatch_m)
    deg = 2 if ok.sum() >= 8 else 1
    res = np.zeros_like(d)
    for k in range(2):
        res[:, k] = d[:, k] - np.polyval(np.polyfit(x[ok], d[ok, k], deg), x)
    scatter = 1.4826 * np.median(np.abs(res[ok]), axis=0)
    out |= {
        "pairs_used": int(ok.sum()),
        "mismatched": int((~ok).sum()),
        "scatter_m": np.round(scatter, 4).tolist(),
        "half_offset_before_m": _half_rms(d[ok]),
        "inliers": ok,
    }
    if ok.sum() < o.min_pairs or (~ok).sum() > o.max_mismatched * len(x):
        why = f"{int((~ok).sum())} of {len(x)} stem pairs off the passes' smooth disagreement"
        return out | {"usable": False, "why": why + ": the pairs disagree, the passes are not tied"}
    if scatter.max() > o.max_scatter_m:
        why = f"the stem offsets scatter {scatter.max():.3f} m about the passes' smooth disagreement"
        return out | {"usable": False, "why": why + f" (> {o.max_scatter_m} m): not one trajectory error"}
    return out | {"usable": True}


def stem_edges(
    keyframes: list[Keyframe], pass_of: np.ndarray, to_row: np.ndarray, x: np.ndarray, d: np.ndarray,
    sigma_xy: np.ndarray, o: CrossPassOptions,
) -> list[tuple]:  # fmt: skip
    """Pose-graph edges (return kf -> outbound kf) moving the return keyframes near each stem by its offset,
    with information along and across the row only (1 / sigma^2, shared among the stem's edges)."""
    cam_x = np.array([(to_row @ k.pose)[0, 3] for k in keyframes])
    row_to_map = to_row[:3, :3].T
    n = o.keyframes_per_stem
    edges = []
    for xs, ds in zip(x, d, strict=True):
        near = {}
        for p in (1, -1):
            idx = np.flatnonzero((pass_of == p) & (np.abs(cam_x - xs) <= o.reach_m))
            near[p] = idx[np.argsort(np.abs(cam_x[idx] - xs))[:n]]
        if not len(near[1]) or not len(near[-1]):
            continue
        shift = np.eye(4)
        shift[:3, 3] = row_to_map @ np.array([ds[0], ds[1], 0.0])
        share = len(near[1]) * len(near[-1])
        for a in near[1]:
            for b in near[-1]:
                pa, pb = keyframes[a].pose, keyframes[b].pose
                t = np.linalg.inv(pa) @ shift @ pb  # b -> a once b is moved onto the outbound stem
                axes = pb[:3, :3].T @ row_to_map[:, :2]  # row x, y in b's camera frame (the residual's)
                info = np.zeros((6, 6))
                info[:3, :3] = np.eye(3) * 1e-6  # the stem says nothing about rotation
                info[3:, 3:] = axes @ np.diag(1.0 / sigma_xy**2) @ axes.T / share
                edges.append((int(b), int(a), t, info, False))
    return edges


def tie_passes(
    traj: Trajectory, K: np.ndarray, to_row: np.ndarray, passes: PassCheckOptions,
    options: CrossPassOptions | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Add the stems' cross-pass edges to ``traj`` and re-optimise when the evidence holds (poses updated
    in place, put back if the passes end up no closer); the ``cross_pass`` check either way."""
    o = options or CrossPassOptions()
    check: dict[str, Any] = {"check": "cross_pass", "passed": True, "applied": False, "limit_m": o.limit_m}
    if not o.enabled:
        return check | {"note": "disabled"}
    counts, pairs, pass_of = pass_pairs(traj.keyframes, K, to_row, passes)
    first = _first_side(traj.keyframes, pass_of, to_row)
    x, d = stem_offsets(pairs, first, o)
    ev = evidence(x, d, o, passes.mismatch_m)
    ok = ev.pop("inliers", None)
    check |= {"stems": {k: counts[k] for k in ("outbound_stems", "return_stems")}, **ev}
    if ok is not None:  # per stem: x, outbound - return along and across (thickness out), used
        check["offsets_before"] = [[round(float(a), 3), *np.round(b, 4).tolist(), bool(u)]
                                   for a, b, u in zip(x, d, ok, strict=True)]  # fmt: skip
    if not ev["usable"]:
        return check | {"note": "passes not tied: " + ev["why"]}
    scatter = np.asarray(ev["scatter_m"])
    sigma = np.hypot(np.maximum(scatter, o.sigma_floor_m), [0.0, o.thickness_sigma_m])
    edges = stem_edges(traj.keyframes, pass_of, to_row, x[ok], d[ok], sigma, o)
    before = [k.pose.copy() for k in traj.keyframes]
    n_edges = len(traj.edges)
    traj.edges.extend(edges)
    graph = optimise(traj)
    after = _offsets_after(traj, K, to_row, passes, o, x[ok])
    check |= {"edges": len(edges), "sigma_m": np.round(sigma, 4).tolist(), **after,
              "max_keyframe_shift_m": graph.get("max_keyframe_shift_m")}  # fmt: skip
    if after["half_offset_after_m"] is None or after["half_offset_after_m"] >= ev["half_offset_before_m"]:
        for k, pose in zip(traj.keyframes, before, strict=True):
            k.pose = pose
        del traj.edges[n_edges:]
        return check | {"note": "the tie left the passes no closer: poses put back"}
    passed = after["half_offset_after_m"] <= o.limit_m
    check |= {"applied": True, "passed": passed}
    if not passed:
        check["why"] = (f"after the tie the passes' stems are still {2 * after['half_offset_after_m']:.3f} m "
                        f"apart (RMS, thickness out; half > {o.limit_m} m)")  # fmt: skip
    return check


def _offsets_after(traj, K, to_row, passes, o: CrossPassOptions, used_x: np.ndarray) -> dict[str, Any]:
    """The stems found again on the optimised poses; the offsets of those near the ones the tie used."""
    _counts, pairs, pass_of = pass_pairs(traj.keyframes, K, to_row, passes)
    x, d = stem_offsets(pairs, _first_side(traj.keyframes, pass_of, to_row), o)
    same = np.array([np.min(np.abs(used_x - xi)) <= passes.match_m for xi in x], bool).reshape(-1)
    if not same.any():
        return {"half_offset_after_m": None, "pairs_after": 0}
    return {"half_offset_after_m": _half_rms(d[same]), "pairs_after": int(same.sum()),
            "offsets_after": [[round(float(a), 3), *np.round(b, 4).tolist()] for a, b in zip(x, d, strict=True)]}  # fmt: skip


def _first_side(keyframes: list[Keyframe], pass_of: np.ndarray, to_row: np.ndarray) -> int:
    """The row-frame side (sign of y) the outbound pass drives on."""
    idx = np.flatnonzero(pass_of == 1)
    return int(np.sign((to_row @ keyframes[idx[0]].pose)[1, 3])) if len(idx) else -1


def _half_rms(d: np.ndarray) -> float:
    return round(float(np.sqrt(np.mean(np.sum(d**2, axis=1)))) / 2, 4) if len(d) else 0.0
