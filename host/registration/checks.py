"""The self-check of a registration: a wrong alignment must not be marked trustworthy.

Every check is computed from the two clouds and the candidates themselves, none from a truth:

- ``rmse_mm`` / ``fitness``: the fit against the full-density twin (absolute limits);
- ``rmse_vs_noise``: a right alignment leaves residuals near the clouds' own surface noise (local
  plane-fit scatter of each cloud); a wrong one that still overlaps leaves the shape mismatch on top;
- ``candidate_margin``: the skin texture of the chosen rotation agrees clearly better than that of any
  other rotation fitting the shape about as well (a symmetric tuber with a plain skin is ambiguous: said
  so, not hidden);
- ``pin``: a pin in both clouds (else global registration on geometry only, less certain);
- ``pin_agreement``: after the free ICP the two pins still coincide (position and normal): a false pin
  (a clod taken for a head) pins the wrong places together and ICP pulls them apart;
- ``pin_colour``: both heads have the same hue;
- ``rotation_settled`` / ``rotation_stable``: the finish restarted 4 deg either way lands back on the
  result, and redone with each eighth of the view left out lands within 2 deg of it (a rotation one
  region decides is uncertain); ``shape_skin_agreement`` (added by ``core.register``): the shape's and
  the skin's optima within 2 deg;
- ``geometry_agreement``: the geometry-only choice (FPFH + RANSAC, principal axes) either agrees with the
  pin-guided one or fits worse; a better-fitting geometric alignment elsewhere means the pin misled.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from host.registration import geometry as g


def surface_noise_m(points: np.ndarray, k: int = 16, sample: int = 3000, seed: int = 0) -> float:
    """Median RMS distance of a point's k nearest neighbours from their own plane (the cloud's surface
    scatter at the scale of a few mm, where a tuber's skin is flat)."""
    points = np.asarray(points, float)
    if len(points) < k + 1:
        return 0.0
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(points), min(sample, len(points)), replace=False)
    _, idx = cKDTree(points).query(points[pick], k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    # smallest eigenvalue of each neighbourhood's covariance = mean squared distance from its plane
    w = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nb, nb) / k)
    return float(np.median(np.sqrt(np.clip(w[:, 0], 0, None))))


def _check(ok: bool, value: Any, limit: str) -> dict[str, Any]:
    return {"ok": bool(ok), "value": value, "limit": limit}


def _pin_checks(t: np.ndarray, pins, o) -> dict[str, Any]:
    src_pin, dst_pin = pins
    if src_pin is None or dst_pin is None:
        return {}
    gap = float(np.linalg.norm(t[:3, :3] @ src_pin.centre + t[:3, 3] - dst_pin.centre))
    tilt = float(np.degrees(np.arccos(np.clip((t[:3, :3] @ src_pin.normal) @ dst_pin.normal, -1, 1))))
    hue = abs(src_pin.hue_deg() - dst_pin.hue_deg()) % 360.0
    hue = min(hue, 360.0 - hue)
    return {
        "pin_agreement": _check(
            gap <= o.max_pin_gap_m and tilt <= o.max_pin_tilt_deg,
            {"gap_mm": round(gap * 1000, 2), "tilt_deg": round(tilt, 1)},
            f"pins still together after ICP: gap <= {o.max_pin_gap_m * 1000:g} mm, normals within "
            f"{o.max_pin_tilt_deg:g} deg",
        ),
        "pin_colour": _check(hue <= 30.0, round(hue, 1), "hue of the two heads within 30 deg"),
    }


def _geometry_agreement(t: np.ndarray, fit: tuple[float, float], scored, s, o) -> dict[str, Any]:
    """The best geometry-only candidate, fully refined like the chosen one, against the chosen one."""
    from host.registration.core import choose

    geo = [c for c in scored if not c["name"].startswith("pin")]
    if not geo or len(geo) == len(scored):
        return {}
    # refined on geometry alone: this check asks whether the shape fits better elsewhere
    alt, _, _ = g.refine(s.src, s.dst, geo[choose(geo, o)]["transform"], o.icp_distance_m)
    angle = g.rotation_deg(alt, t)
    alt_fit = g.dense_fit(np.asarray(s.src.points), s.dst_points, alt, o.icp_distance_m)
    better = alt_fit[0] > fit[0] + 0.03 or alt_fit[1] < 0.85 * fit[1]
    return {
        "geometry_agreement": _check(
            angle <= o.agree_deg or not better,
            {
                "angle_deg": round(angle, 1),
                "geometry_fitness": round(alt_fit[0], 4),
                "geometry_rmse_mm": round(alt_fit[1] * 1000, 4),
            },
            f"the geometry-only alignment agrees (<= {o.agree_deg:g} deg) or fits worse",
        )
    }


def _margin(final, t: np.ndarray, o) -> tuple[float, int]:
    """(combined-residual margin of the chosen rotation over its best distinct rival that rests on the
    belt like it, how many such rivals); 1.0 without a rival."""
    from host.registration.core import rests_on_belt

    rivals = [
        c["residual"]
        for c in final[1:]
        if g.rotation_deg(c["transform"], t) > 2 * o.step_deg and rests_on_belt(c, o)
    ]
    return ((min(rivals) - final[0]["residual"]) if rivals else 1.0), len(rivals)


def _belt_check(final, o) -> dict[str, Any]:
    from host.registration.core import rests_on_belt

    if "belt" not in final[0]:
        return {}
    return {
        "belt_contact": _check(
            rests_on_belt(final[0], o),
            final[0]["belt"],
            f"the twin rests on the belt under the view: <= {o.max_below_belt_mm:g} mm below it, <= "
            f"{o.max_over_bare_belt:g} of its plan view over belt seen bare, <= {o.max_above_seen:g} of the "
            "view's cells with the twin 3 mm above the seen surface",
        )
    }


def rotation_spread_deg(s, t: np.ndarray, o, nudge_deg: float = 4.0) -> float:
    """How far the finishing step (:func:`host.registration.core.finish`) lands from ``t`` when started
    ``nudge_deg`` either way about the view axis (the partial cloud's direction of least spread, through
    its centroid): a well-determined rotation pulls both starts back onto it; a flat minimum (a plain
    skin on a smooth tuber, whose top alone hardly fixes the turn about the view axis) leaves them apart
    by about the rotation's own uncertainty."""
    from host.registration.core import finish

    centre, axes = g.principal(np.asarray(s.coarse_src.points))
    worst = 0.0
    for sign in (-1.0, 1.0):
        turn = g.rotation_about(axes[2], sign * nudge_deg)
        landed = finish(s, t @ g.rigid(turn, centre - turn @ centre), o)
        worst = max(worst, g.rotation_deg(landed, t))
    return worst


def _sectors(points: np.ndarray, blocks: int) -> np.ndarray:
    """Sector index per point: the plan view (the cloud's two largest principal axes) cut into
    ``blocks`` equal angles about its centroid."""
    centre, axes = g.principal(points)
    uv = (points - centre) @ axes[:2].T
    turn = (np.arctan2(uv[:, 1], uv[:, 0]) + np.pi) / (2 * np.pi)
    return np.minimum((turn * blocks).astype(int), blocks - 1)


def rotation_jackknife_deg(s, t: np.ndarray, o, blocks: int = 8) -> tuple[float, float]:
    """(jackknife standard error of the finished rotation, largest single deviation), in degrees.

    The finishing step (:func:`host.registration.core.finish`) is repeated on the partial view with one
    sector of it left out at a time. A rotation the whole view fixes (curvature and skin pattern all
    round) hardly moves; one that rests on a single region (a flank with a fusion error, a near-round
    cap whose turn only one patch of skin pins down) moves by about its own uncertainty. Restarting ICP
    on the full view cannot see this: it lands back on the same biased optimum."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    from host.registration.core import finish

    sector = _sectors(np.asarray(s.sig_src.points), blocks)
    turns = []
    for k in range(blocks):
        keep = np.flatnonzero(sector != k).tolist()
        # the fine steps as register runs them: the shape's optimum of the rest, then the skin's (a
        # finish refused for want of skin leaves the rest's own geometric optimum, not the start)
        shape, _, _ = g.refine(s.src.select_by_index(keep), s.dst, t, o.icp_distance_m, scales=(1.0,))
        moved = finish(replace(s, sig_src=s.sig_src.select_by_index(keep)), shape, o)
        turns.append(Rotation.from_matrix(moved[:3, :3] @ t[:3, :3].T).as_rotvec(degrees=True))
    turns = np.asarray(turns)
    spread = turns - turns.mean(axis=0)
    se = float(np.sqrt((blocks - 1) / blocks * np.sum(spread**2)))
    return se, float(np.linalg.norm(turns, axis=1).max())


def _rotation_stable(s, t: np.ndarray, o) -> dict[str, Any]:
    """Gated on the largest leave-one-out deviation, calibrated on bench seed 7001 (skin-only finish):
    it exceeded 2 deg on 3 of the 5 rotations more than 2 deg off (the other two were firm here and
    are what ``shape_skin_agreement`` is for) and on 3 of 30 within 2 deg. The jackknife standard error,
    reported beside it, also grew with a single dominant feature such as the pin head and flagged right
    results."""
    se, worst = rotation_jackknife_deg(s, t, o)
    return _check(
        worst <= o.max_rotation_leave_out_deg,
        {"largest_deviation_deg": round(worst, 3), "jackknife_deg": round(se, 3)},
        f"the fine steps redone with each eighth of the view left out land within "
        f"{o.max_rotation_leave_out_deg:g} deg of the result",
    )


def self_check(s, t: np.ndarray, scored, final, pins, o) -> dict[str, Any]:
    """The quality record of a registration (see the module docstring)."""
    fitness, rmse = g.dense_fit(np.asarray(s.src.points), s.dst_points, t, o.icp_distance_m)
    noise = s.noise_m
    noise_limit = o.noise_factor * noise + o.noise_slack_m
    margin, rivals = _margin(final, t, o)
    quality = {
        "rmse_mm": _check(rmse <= o.max_rmse_m, round(rmse * 1000, 4), f"<= {o.max_rmse_m * 1000:g} mm"),
        "fitness": _check(fitness >= o.min_fitness, round(fitness, 4), f">= {o.min_fitness}"),
        "rmse_vs_noise": _check(
            rmse <= noise_limit,
            {"rmse_mm": round(rmse * 1000, 4), "noise_mm": round(noise * 1000, 4)},
            f"RMSE <= {o.noise_factor:g} x the clouds' surface noise + {o.noise_slack_m * 1000:g} mm "
            f"(= {noise_limit * 1000:.3f} mm)",
        ),
        "candidate_margin": _check(
            margin >= o.min_margin,
            {"margin": round(margin, 3), "rivals_fitting_the_shape": rivals},
            f"combined residual ({o.colour_weight:g} colour, {1 - o.colour_weight:g} geometry) >= "
            f"{o.min_margin} below that of any other rotation fitting the shape (and resting on the belt)",
        ),
        "skin_agreement": _check(
            final[0]["texture"] >= o.min_skin_agreement,
            final[0]["texture"],
            f"the skin signals of view and twin correlate >= {o.min_skin_agreement:g} under the chosen rotation "
            "(a lower agreement leaves the turn about the view axis to the shape alone: a few degrees)",
        ),
        "rotation_settled": _check(
            (spread := rotation_spread_deg(s, t, o)) <= o.max_rotation_spread_deg,
            round(spread, 2),
            f"the finishing coloured ICP started 4 deg either way about the view axis lands within "
            f"{o.max_rotation_spread_deg:g} deg of the result",
        ),
        "rotation_stable": _rotation_stable(s, t, o),
        "pin": _check(
            pins[0] is not None and pins[1] is not None,
            {"partial": pins[0] is not None, "twin": pins[1] is not None},
            "a pin in both clouds (else global registration, less certain)",
        ),
    }
    quality.update(_belt_check(final, o))
    quality.update(_pin_checks(t, pins, o))
    quality.update(_geometry_agreement(t, (fitness, rmse), scored, s, o))
    return quality
