"""The posed plant's top where the hull carved it (``top`` in the turntable summary).

Why: the plant's hull keeps a point only when at most ``tolerated_misses`` views' masks miss it. A top
leaf that several neighbouring views lose from their masks is carved away whole, and the plant's height
becomes that of the next highest part. Seed 3096: its top leaf (255-274 mm) seen nearly edge-on from
its dark underside against a dark box in views 13-15 of 16 (6 %, 0 % and 12 % of its 330-370 pixels in
those masks, 93-96 % in the others): three misses, the hull's top was the leaf below it, 7.6 mm low.

What: around the hull's top the hull field is sampled twice, as the hull does (``tolerated_misses``)
and again tolerating a quarter of the views (``relaxed_misses``). What the relaxed hull adds counts
only where it is connected to the strict hull (a leaf hangs on the plant; a loose blob where other
views' cones cross is no part of it), and only when it raises the top by more than ``min_rise_m``
(below that the strict top stands: the relaxed hull is looser at every tapered tip). The raised top
is restored only where the masks themselves reach above the hull's top (in more views than the
hull tolerates, host.turntable_plant_checks.top_rises) and no higher than they reach; it is then
checked as the strict one is (host.turntable_plant_checks.check_top_in_masks): the masks must
not reach above its outline in a quarter of the views; a restored part that reaches the sampled box's
top is no leaf tip but an open cone and is refused (flagged, the strict height kept).

Then the top is placed as the width's leaf tips are (host.turntable_width.place_tip along +z). Why:
the heights read low on every seed (fresh 3164-3183: -0.2 to -1.4 mm, median -0.83) though nothing
was lost: the hull keeps a pointed tip only as far as the third-worst view's mask holds it, and a
point-sampled mask ends short of a sub-pixel tip (seed 3172: the learnt masks equal the renderer's
object ids there, both 0.4-0.9 px short in 19 of 24 views and 1.6-4.8 px in the three that see the
leaf edge-on; the hull's zero level, sampled finely, tops out 1.4 mm under the leaf). The views that
reach beyond the hull's top triangulate the apex; the height's own check, as the width's: the top
measured by enough views and their doubt within ``max_doubt_m``, else flagged (the hull's top, maybe
carved, stands).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import structlog
from scipy import ndimage

from host.dense import hull_field

__all__ = ["TopOptions", "restored_top", "top_doubt"]

log = structlog.get_logger()


@dataclass(frozen=True)
class TopOptions:
    relaxed_share: float = 0.25  # of the views that may miss a part of the top (a run of edge-on views)
    below_m: float = 0.04  # the box reaches this far under the hull's top (a restored leaf's base)
    above_m: float = 0.04  # and this far above it (a leaf tip the hull lost)
    margin_m: float = 0.01  # beyond the hull's horizontal extent
    min_rise_m: float = 0.0015  # the relaxed top higher than the strict by less: the strict top stands
    # the top placed by the silhouettes (host.turntable_width.place_tip): its doubt over this, flagged;
    # half the heights' 3 mm goal, as each of the width's two ends shares the width's 3 mm
    max_doubt_m: float = 0.0015


def restored_top(
    vertices: np.ndarray,
    masks: dict,
    poses: dict,
    matrix,
    voxel: float,
    inflation: float,
    tolerated_misses: int,
    options: TopOptions = TopOptions(),
) -> dict:
    """The top of the plant (metres, inflation taken off) from the hull ``vertices`` (its inflated
    surface) and the masks' agreement above it: ``{"top_z", "strict_top_z", "relaxed_misses",
    "restored", "points" (surface points of the restored part, inflated as ``vertices``), "problem"}``."""
    from host.turntable_plant_checks import top_rises

    vertices = np.asarray(vertices, np.float64)
    relaxed = max(tolerated_misses + 1, int(round(options.relaxed_share * len(poses))))
    strict_top = float(vertices[:, 2].max()) - inflation
    result = {
        "strict_top_z": strict_top,
        "top_z": strict_top,
        "relaxed_misses": relaxed,
        "restored": False,
        "points": np.empty((0, 3)),
        "problem": "",
    }
    # the masks' own evidence first: no view's mask above the hull's top, nothing to restore (a
    # relaxed hull higher than that is where other parts' cones cross, no leaf)
    rises = np.array(list(top_rises(vertices, masks, poses, matrix).values()) or [0.0])
    result["beyond_views"] = int((rises > options.min_rise_m).sum())
    result["mask_rise_z"] = float(rises.max())
    if result["beyond_views"] < tolerated_misses + 1:
        return result
    nodes, shape, spacing, origin = _box(vertices, voxel, options)
    level = -inflation  # the inflated surface, as the hull's vertices
    strict = hull_field(nodes, masks, poses, matrix, tolerated_misses=tolerated_misses).reshape(shape)
    loose = hull_field(nodes, masks, poses, matrix, tolerated_misses=relaxed).reshape(shape)
    kept = _connected_to(loose > level, strict > level)
    if not kept.any():
        return result
    points = _top_surface(loose, kept, level, origin, spacing)
    top = float(points[:, 2].max()) - inflation
    result["relaxed_top_z"] = top
    if top - strict_top <= options.min_rise_m:
        return result
    if kept[:, :, -1].any():
        result["problem"] = (
            f"height: the masks of all but {relaxed} views hold the plant up to the top of the "
            f"{options.above_m * 1e3:.0f} mm searched above the hull's top: no leaf tip, the top is not "
            f"placed (height from the hull, which may be low)"
        )
        return result
    if top - strict_top > result["mask_rise_z"] + voxel:
        result["problem"] = (
            f"height: the hull of all but {relaxed} views rises {(top - strict_top) * 1e3:.1f} mm above the "
            f"hull's top, more than any mask reaches above it ({result['mask_rise_z'] * 1e3:.1f} mm): the "
            f"top is not placed (height from the hull)"
        )
        return result
    result |= {"top_z": top, "restored": True, "points": points[points[:, 2] > strict_top + inflation]}
    log.info(
        "plant top restored",
        step="traits/top",
        strict_top_mm=round(strict_top * 1e3, 2),
        top_mm=round(top * 1e3, 2),
        relaxed_misses=relaxed,
    )
    return result


def _box(vertices: np.ndarray, voxel: float, options: TopOptions):
    """Nodes (N, 3) of a grid around the hull's top, its shape, spacing and origin."""
    top = float(vertices[:, 2].max())
    low = np.array([*(vertices[:, :2].min(axis=0) - options.margin_m), top - options.below_m])
    high = np.array([*(vertices[:, :2].max(axis=0) + options.margin_m), top + options.above_m])
    counts = np.maximum(np.ceil((high - low) / voxel).astype(int) + 1, 2)
    axes = [low[i] + voxel * np.arange(counts[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    return grid.reshape(-1, 3), tuple(counts), voxel, low


def _connected_to(loose: np.ndarray, strict: np.ndarray) -> np.ndarray:
    """The parts of ``loose`` (bool grid) that touch ``strict`` (26-connected)."""
    labels, _ = ndimage.label(loose, structure=np.ones((3, 3, 3), bool))
    touching = np.unique(labels[strict & loose])
    return np.isin(labels, touching[touching > 0])


def _top_surface(field: np.ndarray, kept: np.ndarray, level: float, origin, spacing: float) -> np.ndarray:
    """Per column of the grid holding ``kept`` nodes, the point where ``field`` crosses ``level``
    above its highest kept node (linear between the two nodes)."""
    nx, ny, nz = kept.shape
    has = kept.any(axis=2)
    # the highest kept node per column (argmax of the reversed column)
    highest = nz - 1 - np.argmax(kept[:, :, ::-1], axis=2)
    i, j = np.nonzero(has)
    k = highest[i, j]
    below = field[i, j, k]
    above = np.where(k + 1 < nz, field[i, j, np.minimum(k + 1, nz - 1)], level - spacing)
    share = np.clip((below - level) / np.maximum(below - above, 1e-9), 0.0, 1.0)
    z = origin[2] + spacing * (k + share)
    return np.stack([origin[0] + spacing * i, origin[1] + spacing * j, z], axis=1)


def plant_top(hull, masks: dict, poses: dict, matrix, options, traits: dict, quality: list[str]) -> dict:
    """Restores a carved top into the plant's height traits (``options``: the TurntableOptions) and
    checks the top against the masks; returns the summary's ``top`` and ``top_in_masks``."""
    from host.turntable_plant_checks import check_top_in_masks

    voxel = options.plant_voxel_m
    top = restored_top(
        hull.vertices, masks, poses, matrix, voxel, voxel, options.plant_tolerated_misses, options.top
    )
    if top["problem"]:
        quality.append(top["problem"])
    if top["restored"] and top["top_z"] > traits["height_above_turntable_m"]:
        rise = top["top_z"] - traits["height_above_turntable_m"]
        traits["height_above_turntable_m"] = top["top_z"]
        if "height_above_rim_m" in traits:
            traits["height_above_rim_m"] += rise
    outline = np.concatenate([np.asarray(hull.vertices, np.float64), top["points"]])
    placed = _placed_top(outline, traits["height_above_turntable_m"], hull, masks, poses, matrix, options)
    if placed.apex is not None and placed.supported:
        traits["height_above_turntable_m"] += placed.extension_m
        if "height_above_rim_m" in traits:
            traits["height_above_rim_m"] += placed.extension_m
    doubt = top_doubt(placed, options.plant_tolerated_misses)
    quality += _placed_top_problems(placed, doubt, traits["height_above_turntable_m"], options.top)
    # the masks against the reported top: the hull's own (inflation off) or the placed apex
    apex = placed.apex if placed.apex is not None and placed.supported else None
    checked = check_top_in_masks(outline, masks, poses, matrix, quality, inflation=voxel, top=apex)
    summary = {
        "beyond_views": top["beyond_views"],
        "mask_rise_mm": round(top["mask_rise_z"] * 1e3, 2),
        "hull_top_mm": round(top["strict_top_z"] * 1e3, 2),
        "top_mm": round(top["top_z"] * 1e3, 2),
        "restored": top["restored"],
        "relaxed_misses": top["relaxed_misses"],
    }
    if "relaxed_top_z" in top:
        summary["relaxed_top_mm"] = round(top["relaxed_top_z"] * 1e3, 2)
    summary["placed"] = placed.summary()
    summary["doubt_mm"] = None if doubt is None else round(doubt * 1e3, 2)
    summary["placed_top_mm"] = round(traits["height_above_turntable_m"] * 1e3, 2)
    return {"top": summary, "top_in_masks": checked}


def _placed_top(outline: np.ndarray, height: float, hull, masks: dict, poses: dict, matrix, options):
    """The plant's highest point placed by the silhouettes as the width's leaf tips are
    (host.turntable_width.place_tip along +z): of ``outline`` (the hull's inflated surface and any
    restored part), the highest point at the measured ``height`` (inflation off) or under it (the
    cloud's clean-up may have dropped a stray part above it)."""
    from dataclasses import replace

    from host.turntable_width import place_tip

    voxel = options.plant_voxel_m
    candidates = outline[outline[:, 2] <= height + voxel + 1e-9]
    candidates = outline if len(candidates) == 0 else candidates
    highest = candidates[int(np.argmax(candidates[:, 2]))] - [0.0, 0.0, voxel]
    width_options = replace(options.width, tolerated_misses=options.plant_tolerated_misses)
    return place_tip(
        highest, np.array([0.0, 0.0, 1.0]), hull.vertices, hull.faces, masks, poses, matrix, width_options
    )


def top_doubt(placed, tolerated_misses: int) -> float | None:
    """The doubt (metres) the silhouettes leave on the placed top ``placed`` (a TipReach): the apex's
    own (its views' scatter and the half pixel), or, for a top the views do not pin to one apex (a
    flat or round top: each view's highest pixel is another point of it; the hull's height kept), how
    far the masks reach above the hull's top in the view that no ``tolerated_misses`` others outreach,
    plus the half pixel; None when too few views measure it or it may run out of the frame
    (host.turntable_width._check_cut_views)."""
    if placed.supported:
        return placed.doubt_m
    if placed.cut_short > tolerated_misses:
        return None
    if placed.beyond and len(placed.reaches_m) > tolerated_misses:
        reach = sorted(placed.reaches_m)[-(tolerated_misses + 1)]
        return reach + 0.5 * float(np.mean(placed.footprints_m))
    return None


def _placed_top_problems(placed, doubt: float | None, height: float, options: TopOptions) -> list[str]:
    """The height's own check, as the width's ends (host.turntable_width): the top measured by enough
    views (``doubt`` not None, see ``top_doubt``) and that doubt within ``options.max_doubt_m``."""
    if doubt is None:
        return [
            f"height: the plant's top is {placed.unsupported}: the hull's top stands, and a leaf tip "
            f"there may be carved (height {height * 1e3:.1f} mm unsupported)"
        ]
    if doubt > options.max_doubt_m:
        return [
            f"height: the silhouettes leave {doubt * 1e3:.1f} mm of doubt on the plant's top "
            f"(> {options.max_doubt_m * 1e3:.1f} mm; moved {placed.extension_m * 1e3:.1f} mm above the "
            f"hull's top by {placed.rays} views): height {height * 1e3:.1f} mm not trustworthy"
        ]
    return []
