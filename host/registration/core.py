"""``register``: the partial RGB-D cloud onto its twin, in steps (pins, candidates, scoring, choice,
refinement, self-check); see the package docstring."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog
from scipy.spatial import cKDTree

from agent.errors import ReconstructionError
from host.registration import geometry as g
from host.registration.checks import self_check
from host.registration.pin import Pin, find_pin

log = structlog.get_logger("phenorig.registration")


@dataclass(frozen=True)
class RegistrationOptions:
    step_deg: float = 10.0
    icp_distance_m: float = 0.003
    colour_icp: bool = True
    lambda_geometric: float = 0.5
    voxel_m: float = 0.001
    pin_cluster_m: float = 0.008
    max_rmse_m: float = 0.0015
    min_fitness: float = 0.8
    min_margin: float = 0.1
    noise_factor: float = 2.0  # a right fit leaves residuals near the clouds' own noise
    noise_slack_m: float = 0.00025
    max_pin_gap_m: float = 0.0045  # after ICP the pins still coincide (a partial view sees the cap only)
    max_pin_tilt_deg: float = 25.0
    agree_deg: float = 10.0  # pin-guided and geometry-only choices agreeing within this


@dataclass
class RegistrationResult:
    transform: np.ndarray
    rmse_m: float
    chamfer_m: float
    fitness: float
    pin_used: bool
    certainty: str
    candidates: list[dict[str, Any]]
    chosen: int
    trustworthy: bool
    quality: dict[str, Any] = field(default_factory=dict)
    reasons: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "transform": self.transform.round(9).tolist(),
            "rmse_mm": round(self.rmse_m * 1000, 4),
            "chamfer_one_way_mm": round(self.chamfer_m * 1000, 4),
            "fitness": round(self.fitness, 4),
            "pin_used": self.pin_used,
            "certainty": self.certainty,
            "chosen_candidate": self.chosen,
            "candidates": self.candidates,
            "trustworthy": self.trustworthy,
            "reasons": self.reasons,
            "quality": self.quality,
        }

    def write(self, path: Path) -> Path:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))
        return Path(path)


def _texture(pc) -> np.ndarray:
    """Skin texture per point: grey level minus its 3 mm neighbourhood's mean (a high-pass that keeps the
    lenticels and blotches, drops the shading, which differs between a lit belt view and a twin)."""
    grey = np.asarray(pc.colors) @ np.array([0.299, 0.587, 0.114])
    pts = np.asarray(pc.points)
    _, idx = cKDTree(pts).query(pts, k=min(24, len(pts)))
    hp = grey - grey[idx].mean(axis=1)
    return (hp - hp.mean()) / (hp.std() + 1e-9)


@dataclass
class _Scene:
    """The two clouds as the steps need them."""

    src: Any
    dst: Any
    coarse_src: Any
    coarse_dst: Any
    src_tex: np.ndarray
    dst_tex: np.ndarray
    dst_tree: cKDTree
    dst_points: np.ndarray


def _prepare(src_points, src_colors, dst_points, dst_colors, o: RegistrationOptions) -> _Scene:
    for name, pts in (("partial cloud", src_points), ("twin", dst_points)):
        pts = np.asarray(pts, float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 100 or not np.isfinite(pts).all():
            raise ReconstructionError(
                f"registration: the {name} needs >= 100 finite 3-D points, has {len(pts)}"
            )
    src = g.cloud(src_points, src_colors, o.voxel_m)
    dst = g.cloud(dst_points, dst_colors, o.voxel_m)
    return _Scene(
        src,
        dst,
        src.voxel_down_sample(2 * o.voxel_m),
        dst.voxel_down_sample(2 * o.voxel_m),
        _texture(src),
        _texture(dst),
        cKDTree(np.asarray(dst.points)),
        np.asarray(dst_points, float),
    )


def _texture_agreement(s: _Scene, t: np.ndarray) -> float:
    """Correlation of the skin texture of the partial cloud with the twin's under a transform."""
    pts = np.asarray(s.src.points) @ t[:3, :3].T + t[:3, 3]
    d, idx = s.dst_tree.query(pts, distance_upper_bound=0.002)
    ok = np.isfinite(d)
    if ok.sum() < 50:
        return -1.0
    return float(np.corrcoef(s.src_tex[ok], s.dst_tex[idx[ok]])[0, 1])


def score_candidates(s: _Scene, cands, o: RegistrationOptions) -> list[dict[str, Any]]:
    """Each candidate after a short coarse ICP: its fit (overlap, RMSE) and its skin-texture agreement."""
    scored = []
    for name, init in cands:
        t, fitness, rmse = g.refine(
            s.coarse_src, s.coarse_dst, init, o.icp_distance_m, iterations=10, scales=(4.0, 1.5)
        )
        scored.append(
            {
                "name": name,
                "fitness": round(fitness, 4),
                "rmse_mm": round(rmse * 1000, 4),
                "texture": round(_texture_agreement(s, t), 4),
                "transform": t,
            }
        )
    return scored


def choose(scored: list[dict[str, Any]]) -> int:
    """Among the candidates that fit the shape (overlap within 5 % and RMSE within 30 % of the best),
    the one whose skin texture agrees best: on a near-ellipsoid several rotations fit the shape alike,
    and it is the skin that tells them apart (what a person picks in the published workflow)."""
    best_fit = max(c["fitness"] for c in scored)
    fitting = [k for k, c in enumerate(scored) if c["fitness"] >= best_fit - 0.05]
    best_rmse = min(scored[k]["rmse_mm"] for k in fitting)
    fitting = [k for k in fitting if scored[k]["rmse_mm"] <= 1.3 * best_rmse]
    return max(fitting, key=lambda k: scored[k]["texture"])


def _final(s: _Scene, t: np.ndarray, o: RegistrationOptions) -> np.ndarray:
    t, _, _ = g.refine(s.src, s.dst, t, o.icp_distance_m)
    if o.colour_icp:
        t = g.colour_icp(s.src, s.dst, t, o.icp_distance_m, o.lambda_geometric)
    return t


def register(
    src_points: np.ndarray,
    src_colors: np.ndarray,
    dst_points: np.ndarray,
    dst_colors: np.ndarray,
    options: RegistrationOptions = RegistrationOptions(),
) -> RegistrationResult:
    """Register the partial cloud (src) onto the twin (dst); see the package docstring."""
    o = options
    s = _prepare(src_points, src_colors, dst_points, dst_colors, o)
    src_pin = find_pin(src_points, src_colors, o.pin_cluster_m)
    dst_pin = find_pin(dst_points, dst_colors, o.pin_cluster_m)
    pin_used = src_pin is not None and dst_pin is not None
    geometric = score_candidates(s, g.geometric_candidates(s.src, s.dst, o.voxel_m), o)
    scored = score_candidates(s, g.pin_candidates(src_pin, dst_pin, o.step_deg), o) if pin_used else []
    scored += geometric
    pool = [k for k, c in enumerate(scored) if c["name"].startswith("pin")] or list(range(len(scored)))
    best = pool[choose([scored[k] for k in pool])]
    t = _final(s, scored[best]["transform"], o)
    quality = self_check(s, t, scored, best, (src_pin, dst_pin), o)
    reasons = [f"{k} = {q['value']} ({q['limit']})" for k, q in quality.items() if not q["ok"]]
    fitness, rmse = quality["fitness"]["value"], quality["rmse_mm"]["value"] / 1000
    chamfer = g.one_way_chamfer(np.asarray(s.src.points), s.dst_points, t)
    for c in scored:
        c.pop("transform")
    result = RegistrationResult(
        t,
        rmse,
        chamfer,
        fitness,
        pin_used,
        "high" if pin_used else "low",
        scored,
        best,
        not reasons,
        quality,
        reasons,
    )
    log.info(
        "registered",
        step="registration",
        pin=pin_used,
        rmse_mm=round(rmse * 1000, 3),
        chosen=scored[best]["name"],
        trustworthy=result.trustworthy,
        reasons=reasons,
    )
    return result


__all__ = ["Pin", "RegistrationOptions", "RegistrationResult", "register"]
