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
from host.registration import evidence as ev
from host.registration import geometry as g
from host.registration.checks import self_check, surface_noise_m
from host.registration.pin import Pin, find_pin

log = structlog.get_logger("phenorig.registration")


@dataclass(frozen=True)
class RegistrationOptions:
    step_deg: float = 10.0
    icp_distance_m: float = 0.003
    colour_icp: bool = True
    lambda_geometric: float = 0.1  # the finishing coloured ICP on the skin signals (the published 10 %)
    judge_lambda_geometric: float = 0.1  # the finalists' coloured ICP: the published 10 % geometry
    belt_frame: bool = False  # the partial cloud is in the conveyor's belt frame (z up, belt at z = 0)
    finalists: int = 4  # distinct rotations refined fully and judged by the combined residual
    colour_weight: float = 0.9  # of the combined residual (the published coloured-ICP weighting)
    max_below_belt_mm: float = 3.0  # the twin may reach this far through the belt (tilt, noise) ...
    max_over_bare_belt: float = 0.08  # ... and cover this share of its seen plan view over bare belt
    max_above_seen: float = 0.1  # ... and stand 3 mm above the seen surface on this share of cells
    voxel_m: float = 0.001
    pin_cluster_m: float = 0.008
    max_rmse_m: float = 0.0015
    min_fitness: float = 0.8
    min_margin: float = 0.1
    noise_factor: float = 2.0  # a right fit leaves residuals near the clouds' own noise
    noise_slack_m: float = 0.00025
    max_pin_gap_m: float = 0.0045  # after ICP the pins still coincide (a partial view sees the cap only)
    max_pin_tilt_deg: float = 25.0
    max_rotation_spread_deg: float = 1.5  # rotation_settled: restarts 4 deg off land this close
    max_rotation_leave_out_deg: float = 2.0  # rotation_stable: an eighth of the view left out moves it less
    max_shape_skin_deg: float = 2.0  # shape_skin_agreement: the skin's finish moved the shape's optimum less
    min_skin_agreement: float = 0.25  # skin_agreement: the chosen rotation's skin signals correlate this well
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
    finalists: list[dict[str, Any]] = field(default_factory=list)  # refined rivals, best first

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: a figure without evidence (no inlier at all: RMSE inf) is null, never Infinity."""
        return _json_safe(self._fields())

    def _fields(self) -> dict[str, Any]:
        return {
            "transform": self.transform.round(9).tolist(),
            "rmse_mm": round(self.rmse_m * 1000, 4),
            "chamfer_one_way_mm": round(self.chamfer_m * 1000, 4),
            "fitness": round(self.fitness, 4),
            "pin_used": self.pin_used,
            "certainty": self.certainty,
            "chosen_candidate": self.chosen,
            "candidates": self.candidates,
            "finalists": self.finalists,
            "trustworthy": self.trustworthy,
            "reasons": self.reasons,
            "quality": self.quality,
        }

    def write(self, path: Path) -> Path:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, allow_nan=False))
        return Path(path)


def _json_safe(value: Any) -> Any:
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


@dataclass
class _Scene:
    """The two clouds as the steps need them."""

    src: Any
    dst: Any
    coarse_src: Any
    coarse_dst: Any
    src_sig: np.ndarray  # skin signal per point of src (evidence.skin_signal)
    dst_sig: np.ndarray
    dst_tree: cKDTree
    dst_points: np.ndarray
    noise_m: float  # the two clouds' surface noise together
    sig_src: Any = None  # src and dst coloured by their skin signals (geometry.signal_cloud)
    sig_dst: Any = None


def _prepare(src_points, src_colors, dst_points, dst_colors, o: RegistrationOptions) -> _Scene:
    for name, pts in (("partial cloud", src_points), ("twin", dst_points)):
        pts = np.asarray(pts, float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 100 or not np.isfinite(pts).all():
            raise ReconstructionError(
                f"registration: the {name} needs >= 100 finite 3-D points, has {len(pts)}"
            )
    src = g.cloud(src_points, src_colors, o.voxel_m)
    dst = g.cloud(dst_points, dst_colors, o.voxel_m)
    src_pts, dst_pts = np.asarray(src.points), np.asarray(dst.points)
    src_sig = ev.skin_signal(src_pts, np.asarray(src.colors))
    dst_sig = ev.skin_signal(dst_pts, np.asarray(dst.colors))
    return _Scene(
        src,
        dst,
        src.voxel_down_sample(2 * o.voxel_m),
        dst.voxel_down_sample(2 * o.voxel_m),
        src_sig,
        dst_sig,
        cKDTree(dst_pts),
        np.asarray(dst_points, float),
        float(np.hypot(surface_noise_m(src_pts), surface_noise_m(np.asarray(dst_points, float)))),
        g.signal_cloud(src, src_sig),
        g.signal_cloud(dst, dst_sig),
    )


def _colour(s: _Scene, t: np.ndarray) -> float:
    """Agreement of the skin signals of the partial cloud and the twin under a transform."""
    i, j, _ = ev.correspondences(np.asarray(s.src.points), s.dst_tree, t, 0.002)
    return ev.colour_agreement(s.src_sig, s.dst_sig, (i, j))


def _evidence(s: _Scene, name: str, t: np.ndarray, fitness: float, rmse: float, o) -> dict[str, Any]:
    row = {
        "name": name,
        "fitness": round(fitness, 4),
        "rmse_mm": round(rmse * 1000, 4),
        "texture": round(_colour(s, t), 4),
        "transform": t,
    }
    if o.belt_frame:
        row["belt"] = ev.belt_evidence(
            np.asarray(s.coarse_src.points), np.asarray(s.coarse_dst.points), t
        ).as_dict()
    return row


def score_candidates(s: _Scene, cands, o: RegistrationOptions) -> list[dict[str, Any]]:
    """Each candidate after a short coarse-to-fine ICP: its fit (overlap, RMSE), its skin-colour
    agreement and (in the belt frame) how the twin rests on the belt under the view."""
    scored = []
    for name, init in cands:
        t, fitness, rmse = g.refine(
            s.coarse_src, s.coarse_dst, init, o.icp_distance_m, iterations=10, scales=(4.0, 1.5)
        )
        scored.append(_evidence(s, name, t, fitness, rmse, o))
    return scored


def rests_on_belt(c: dict[str, Any], o: RegistrationOptions) -> bool:
    """The candidate's twin stands on the belt under the view (always true outside the belt frame)."""
    b = c.get("belt")
    return b is None or (
        b["below_belt_mm"] <= o.max_below_belt_mm
        and b["over_bare_belt"] <= o.max_over_bare_belt
        and b["above_seen"] <= o.max_above_seen
    )


def plausible(scored: list[dict[str, Any]], o: RegistrationOptions | None = None) -> list[int]:
    """Candidates that fit the shape (overlap within 5 % and RMSE within 30 % of the best) and, in the
    belt frame, rest on the belt under the view; if none rests on the belt, the shape alone decides
    (the belt evidence is then reported by the self-check, not used to pick)."""
    best_fit = max(c["fitness"] for c in scored)
    fitting = [k for k, c in enumerate(scored) if c["fitness"] >= best_fit - 0.05]
    best_rmse = min(scored[k]["rmse_mm"] for k in fitting)
    fitting = [k for k in fitting if scored[k]["rmse_mm"] <= 1.3 * best_rmse]
    if o is None:
        return fitting
    resting = [k for k in fitting if rests_on_belt(scored[k], o)]
    return resting or fitting


def choose(scored: list[dict[str, Any]], o: RegistrationOptions | None = None) -> int:
    """Among the plausible candidates (:func:`plausible`), the one whose skin colour agrees best: on a
    near-ellipsoid several rotations fit the shape alike, and it is the skin that tells them apart
    (what a person picks in the published workflow)."""
    return max(plausible(scored, o), key=lambda k: scored[k]["texture"])


def _distinct(scored, order: list[int], apart_deg: float, count: int) -> list[int]:
    """The first ``count`` of ``order`` whose rotations lie ``apart_deg`` from every one taken before."""
    taken: list[int] = []
    for k in order:
        if all(g.rotation_deg(scored[k]["transform"], scored[j]["transform"]) > apart_deg for j in taken):
            taken.append(k)
        if len(taken) == count:
            break
    return taken


def finalists(s: _Scene, scored, pool: list[int], o: RegistrationOptions) -> list[dict[str, Any]]:
    """The best distinct plausible rotations, each refined fully (multi-scale point-to-plane ICP on the
    full clouds, then coloured ICP with the published 10 % geometry / 90 % colour weighting) and judged
    by the combined residual; sorted best first."""
    cands = [scored[k] for k in pool]
    order = [pool[k] for k in sorted(range(len(cands)), key=lambda k: -cands[k]["texture"])]
    picked = _distinct(scored, order, 2 * o.step_deg, o.finalists)
    out = []
    for k in picked:
        refined, _, _ = g.refine(s.src, s.dst, scored[k]["transform"], o.icp_distance_m)
        t = refined
        if o.colour_icp:  # on the 2 mm clouds: a rival is judged, not yet finished
            t = g.colour_icp(s.coarse_src, s.coarse_dst, t, o.icp_distance_m, o.judge_lambda_geometric, 15)
        fitness, rmse = g.dense_fit(np.asarray(s.src.points), s.dst_points, t, o.icp_distance_m)
        colour = _colour(s, t)
        row = _evidence(s, scored[k]["name"], t, fitness, rmse, o)
        row["candidate"] = k
        row["refined"] = refined  # the winner is finished from here (its geometric optimum)
        row["residual"] = round(ev.combined_residual(rmse, colour, s.noise_m, o.colour_weight), 4)
        out.append(row)
    return sorted(out, key=lambda r: (not rests_on_belt(r, o), r["residual"]))


def finish_parts(s: _Scene, shape: np.ndarray, o: RegistrationOptions) -> tuple[np.ndarray, float]:
    """(finished transform, degrees between the shape's and the skin's optima) from the shape's optimum.

    The skin's optimum is coloured ICP (10 % geometry, 90 % colour) on the skin signals, its
    translation refitted on the surface. On a near-round tuber a turn about its cap's centre barely
    changes the seen shape, and a few tenths of a mm of fusion error on a flank moved the point-to-plane
    optimum 2.6-3.5 deg off (bench seeds 7001, 5151), where the lenticels and blotches still fix the
    turn; on a firm shape the skin alone was up to 2 deg off where the shape was right. Neither cue wins
    everywhere and their errors were of one size (median 0.9 and 0.8 deg on seed 7001), so the two are
    averaged (geodesic midpoint of the rotations, translation refitted) when they agree within
    ``max_shape_skin_deg``; further apart one of them is wrong, the skin's is returned and the
    self-check flags it."""
    if not o.colour_icp:
        return shape, 0.0
    skin = g.colour_icp(s.sig_src, s.sig_dst, shape, o.icp_distance_m, o.lambda_geometric, refit=True)
    parting = g.rotation_deg(shape, skin)
    if parting > o.max_shape_skin_deg:
        return skin, parting
    return g.refit_translation(s.src, s.dst, g.midpoint(shape, skin), o.icp_distance_m), parting


def finish(s: _Scene, shape: np.ndarray, o: RegistrationOptions) -> np.ndarray:
    """The finished transform from the shape's optimum (:func:`finish_parts`)."""
    return finish_parts(s, shape, o)[0]


def shape_skin_agreement(angle: float, o: RegistrationOptions) -> dict[str, Any]:
    """The shape's optimum (point-to-plane) and the skin's within ``max_shape_skin_deg``: where the two
    cues part by more, one of them is wrong and the evidence cannot say which (the skin was right on the
    near-round tubers of issue 17, and pulled firm shapes 2 deg off on others)."""
    return {
        "ok": bool(angle <= o.max_shape_skin_deg),
        "value": round(angle, 2),
        "limit": f"the skin's finish turns the shape's optimum by <= {o.max_shape_skin_deg:g} deg",
    }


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
    final = finalists(s, scored, [pool[k] for k in plausible([scored[k] for k in pool], o)], o)
    best = final[0]["candidate"]
    t, parting = finish_parts(s, final[0]["refined"], o)
    quality = self_check(s, t, scored, final, (src_pin, dst_pin), o)
    quality["shape_skin_agreement"] = shape_skin_agreement(parting, o)
    reasons = [f"{k} = {q['value']} ({q['limit']})" for k, q in quality.items() if not q["ok"]]
    fitness, rmse = quality["fitness"]["value"], quality["rmse_mm"]["value"] / 1000
    chamfer = g.one_way_chamfer(np.asarray(s.src.points), s.dst_points, t)
    for c in scored + final:
        c.pop("transform")
        c.pop("refined", None)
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
        final,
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
