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
    from host.registration.core import _final, choose

    geo = [c for c in scored if not c["name"].startswith("pin")]
    if not geo or len(geo) == len(scored):
        return {}
    alt = _final(s, geo[choose(geo)]["transform"], o)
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


def _margin(scored, best: int, t: np.ndarray, o) -> tuple[float, int]:
    """(texture margin of the chosen rotation over its best distinct rival that fits the shape about as
    well, how many such rivals)."""
    chosen = scored[best]
    rivals = [
        c["texture"]
        for k, c in enumerate(scored)
        if k != best
        and g.rotation_deg(c["transform"], t) > 2 * o.step_deg
        and c["fitness"] > 0.9 * chosen["fitness"]
        and c["rmse_mm"] <= 1.3 * chosen["rmse_mm"]
    ]
    return ((chosen["texture"] - max(rivals)) if rivals else 1.0), len(rivals)


def self_check(s, t: np.ndarray, scored, best: int, pins, o) -> dict[str, Any]:
    """The quality record of a registration (see the module docstring)."""
    fitness, rmse = g.dense_fit(np.asarray(s.src.points), s.dst_points, t, o.icp_distance_m)
    noise = float(np.hypot(surface_noise_m(np.asarray(s.src.points)), surface_noise_m(s.dst_points)))
    noise_limit = o.noise_factor * noise + o.noise_slack_m
    margin, rivals = _margin(scored, best, t, o)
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
            f"skin texture agrees >= {o.min_margin} better than any other rotation fitting the shape",
        ),
        "pin": _check(
            pins[0] is not None and pins[1] is not None,
            {"partial": pins[0] is not None, "twin": pins[1] is not None},
            "a pin in both clouds (else global registration, less certain)",
        ),
    }
    quality.update(_pin_checks(t, pins, o))
    quality.update(_geometry_agreement(t, (fitness, rmse), scored, s, o))
    return quality
