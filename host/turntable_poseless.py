"""Pose-less turntable runs (no camera pose in the frames): the rig from the matches refined on the
outlines of what turns, fitted with the table to its outline (host.turntable_table), then the model
made metric by printed markers or the pot's prior size (host.turntable's module doc)."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.dense import HullMesh, visual_hull
from host.pot import PotFit, find_pot, pot_surface
from host.pot_rim import fit_rim_anywhere, rim_targets
from host.scale import (
    ScaleEstimate,
    refine_rig_by_silhouettes,
    scale_from_markers,
    scale_from_object_prior,
    silhouette_misses,
    turntable_axis_from_centres,
)
from host.sfm import camera_centre, turntable_cam_from_table
from host.turntable_masks import (
    TYPICAL_CAMERA_DISTANCE_M,
    TableTop,
    find_table,
    light_box_pixels,
    refuted_points,
)
from host.turntable_table import fit_rim, fit_table_with_rig, static_region

__all__ = ["drop_refuted_points", "fit_table", "make_metric", "refine_rig", "scale_doubt_problems"]

log = structlog.get_logger()


def refine_rig(sfm, views, scene_masks, moving_only: bool = True) -> None:
    """Pose-less runs: the rig found from the matches, refined on the outlines of what turns (few
    matches on weak texture leave its axis degrees off), becomes every view's pose. The scene masks
    hold the table too, whose outline is the same in every view (it says little about the axis and
    would outweigh the object's): the rays start on the outline away from what never moves. The
    sparse points, triangulated on the old rig, move with it as the first camera sees them."""
    angles = {v.name: v.angle_deg for v in views if v.name in sfm.cam_from_world and v.name in scene_masks}
    masks = {n: scene_masks[n] for n in angles}
    static = np.mean([m for m in masks.values()], axis=0) >= 0.9
    moving = cv2.dilate(static.astype(np.uint8), np.ones((7, 7), np.uint8)) == 0
    rig = refine_rig_by_silhouettes(
        sfm.turntable_rig,
        masks,
        angles,
        sfm.intrinsics.matrix,
        ray_masks={n: moving for n in masks} if moving_only and moving.sum() > 0 else None,
    )
    _set_rig(sfm, rig, angles)


def _set_rig(sfm, rig, angles: dict[str, float]) -> None:
    """A new rig becomes every view's pose; the sparse points, triangulated on the old one, move
    with it as the first camera sees them."""
    moved = np.linalg.inv(rig.cam_from_table_at_zero) @ sfm.turntable_rig.cam_from_table_at_zero
    sfm.points = sfm.points @ moved[:3, :3].T + moved[:3, 3]
    sfm.turntable_rig = rig
    for name, angle in angles.items():
        sfm.cam_from_world[name] = turntable_cam_from_table(rig.cam_from_table_at_zero, angle)


def fit_table(sfm, views, scene_masks) -> TableTop | None:
    """Pose-less runs: the table top found by its far edge on the current rig, then fitted together
    with the rig to the table's outline and the edge between its lit top and its side (the median
    of the views: what turns with the table averages away, the round table stays); the fitted rig
    becomes every view's pose. None (rig kept) when no table edge is found. The sparse points that
    judge and start the fits (a fit with many points below it took the pot's rim) are those the
    light box does not refute: wrong matches lie anywhere, below the table too, where they would
    refuse the true table for the points under it and start the lower fits beneath it (the pot's rim
    taken for the table on seed 3068 still has 32 % of the points the light box leaves below it)."""
    angles = {v.name: v.angle_deg for v in views if v.name in sfm.cam_from_world and v.name in scene_masks}
    poses = {n: sfm.cam_from_world[n] for n in angles}
    matrix = sfm.intrinsics.matrix
    grey = np.median(
        np.stack([cv2.cvtColor(v.image, cv2.COLOR_RGB2GRAY) for v in views if v.name in angles]), axis=0
    ).astype(np.uint8)
    edges = cv2.Canny(cv2.GaussianBlur(grey, (0, 0), 1.0), 10, 30) > 0
    static = static_region({n: scene_masks[n] for n in angles})
    points = sfm.points[~_refuted(sfm, views, scene_masks)]
    start = find_table(scene_masks, poses, matrix, posed=False)
    if start is None:
        fit = _table_without_far_edge(points, sfm.turntable_rig, static, matrix, edges)
        if fit is None:
            log.info("pose-less table not found by its far edge nor under the object; rig kept")
            return None
        fit, misses = _judged_by_silhouettes(sfm, fit, points, static, edges, scene_masks, angles, None)
        below = _share_below(points, fit, sfm.turntable_rig)
        _set_rig(sfm, fit.rig, angles)
        summary = {
            **fit.summary(),
            "points_below_share": round(below, 4),
            "start": "under the object",
            **misses,
        }
        unit = sfm.turntable_rig.distance / TYPICAL_CAMERA_DISTANCE_M
        return TableTop(fit.z, fit.radius, unit, bounds=True, margin=0.012, fit_summary=summary)
    fit = fit_table_with_rig(static, sfm.turntable_rig, matrix, start.z, start.radius, edges=edges)
    below = _share_below(points, fit, sfm.turntable_rig)
    if below > MAX_POINTS_BELOW_TABLE or fit.degenerate:
        # a pot centred on the axis has a rim that turns into itself like the table: the fit took
        # it (seeds 3007, 3010: "table" 59 mm wide at the rim's height, half the points below it).
        # Again from below the object's lowest points, as wide as the static region there
        retry = _fit_lower_table(points, sfm.turntable_rig, static, matrix, edges)
        usable = retry is not None and retry.degenerate is None
        retry_below = _share_below(points, retry, sfm.turntable_rig) if usable else 1.0
        log.info("table fit above the object's points; refitted lower", below=below, retry_below=retry_below)
        if usable and (retry_below < below or fit.degenerate):
            fit, below = retry, retry_below
    if fit.degenerate:
        log.info("pose-less table fit is no table; rig kept", reason=fit.degenerate)
        return None
    fit, misses = _judged_by_silhouettes(sfm, fit, points, static, edges, scene_masks, angles, start)
    below = _share_below(points, fit, sfm.turntable_rig)
    _set_rig(sfm, fit.rig, angles)
    # the fit holds the table's height to a few millimetres: it bounds the object with a margin
    summary = {**fit.summary(), "points_below_share": round(below, 4), "points_judged": len(points), **misses}
    return TableTop(fit.z, fit.radius, start.unit, bounds=True, margin=0.012, fit_summary=summary)


MAX_POINTS_BELOW_TABLE = 0.1  # share of the sparse points over the table below its fitted top

# The table fit turns the rig the silhouettes of what turns were refined on (by 0.15-0.8 deg where
# it found the table); a fit that took another circle for the table turns it further, and the
# turning outlines then miss their own hull. Misses on the fit's rig over the refined rig's: good
# tables 1.001-1.019 (seeds 3081, 3144, 3148, 3157, 3190), the default plant 1.06; wrong ones 1.79
# (3005: 4.0 deg off, the table at 0.713 of the distance against 0.600) and 2.21 (3068: top and side
# one grey, 4.1 deg off, 0.742 against 0.623)
MAX_TABLE_SILHOUETTE_MISS_RATIO = 1.5


def _silhouette_miss_ratio(sfm, fit, scene_masks, angles) -> float | None:
    """The silhouettes' miss on the table fit's rig over their miss on the current rig (the one
    refined on them, or a free sweep's): rays from the outline away from what never moves, as the
    refinement's. None without such an outline."""
    masks = {n: scene_masks[n] for n in angles}
    if len(masks) < 3:
        return None
    static = np.mean([m for m in masks.values()], axis=0) >= 0.9
    moving = cv2.dilate(static.astype(np.uint8), np.ones((7, 7), np.uint8)) == 0
    if moving.sum() == 0:
        return None
    ray_masks = {n: moving for n in masks}
    current, fitted = silhouette_misses(
        [sfm.turntable_rig, fit.rig], masks, angles, sfm.intrinsics.matrix, ray_masks=ray_masks
    )
    ratio = fitted / max(current, 1e-12)
    log.info("table fit's rig against the silhouettes", miss_current=current, miss_table=fitted, ratio=ratio)
    return ratio


def _judged_by_silhouettes(sfm, fit, points, static, edges, scene_masks, angles, start):
    """(table fit, figures): a fit whose rig the silhouettes refute (``_silhouette_miss_ratio`` over
    MAX_TABLE_SILHOUETTE_MISS_RATIO) gives way to the table refitted on the current rig held
    (``_held_rig_table``) when that fit passes the table check's bounds (a note); otherwise it stays,
    flagged. Seed 3005: the fit from under the object 4.0 deg off the truth (0.713 of the distance
    against 0.600, cost 2.12 px^2, 1.79x the misses); held, 0.597 at 0.96 px^2, support 89 %."""
    from host.turntable import MAX_TABLE_RMS_PX, MIN_TABLE_SUPPORT

    ratio = _silhouette_miss_ratio(sfm, fit, scene_masks, angles)
    figures = {} if ratio is None else {"silhouette_miss_ratio": round(ratio, 4)}
    if ratio is None or ratio <= MAX_TABLE_SILHOUETTE_MISS_RATIO:
        return fit, figures
    refuted = (
        f"the silhouettes of what turns miss {ratio:.2f}x as much on the rig fitted with the table as on "
        f"the rig refined on them (> {MAX_TABLE_SILHOUETTE_MISS_RATIO}x)"
    )
    held = _held_rig_table(points, sfm.turntable_rig, static, sfm.intrinsics.matrix, edges, start)
    if held is not None and held.support >= MIN_TABLE_SUPPORT and held.rms_px <= MAX_TABLE_RMS_PX:
        sfm.notes.append(
            f"pose-less table: {refuted}; refitted on that rig held (support {held.support:.0%}, rms "
            f"{held.rms_px:.2f} px)"
        )
        log.info("table fit refuted by the silhouettes; refitted on the rig held", **held.summary())
        return held, {**figures, "rig_held": True}
    sfm.quality.append(
        f"table: {refuted}, and the table refitted on the rig held fits its outline poorly: the table fit "
        f"took another circle for the table; its height and the scale are uncertain"
    )
    return fit, figures


def _held_rig_table(points: np.ndarray, rig, static: np.ndarray, matrix: np.ndarray, edges, start):
    """The table refitted with ``rig`` held, from the far edge's start (``start``, a TableTop or
    None) and the starts under the object's lowest points; ranked as ``_fit_lower_table`` ranks."""
    if len(points) < 10:
        return None
    lowest = float(np.percentile(points[:, 2], 2))
    radius = 0.5 * float(static.sum(axis=1).max()) * rig.distance / float(matrix[0, 0])
    starts = [(lowest - step * rig.distance, radius) for step in (0.0, 0.06, 0.12)]
    if start is not None:
        starts.insert(0, (start.z, start.radius))
    fits = [fit_table_with_rig(static, rig, matrix, z, r, edges=edges, hold_rig=True) for z, r in starts]
    return _best_table_fit(fits, points, rig)


def _share_below(points: np.ndarray, fit, old_rig) -> float:
    """Share of the sparse points within 1.5 table radii of the axis that lie more than 1 % of the
    camera's distance below the fitted top (points in the frame of ``old_rig``, moved to the fit's)."""
    moved = np.linalg.inv(fit.rig.cam_from_table_at_zero) @ old_rig.cam_from_table_at_zero
    p = points @ moved[:3, :3].T + moved[:3, 3]
    near = np.hypot(p[:, 0], p[:, 1]) < 1.5 * fit.radius
    if near.sum() < 10:
        return 0.0
    return float(np.mean(p[near, 2] < fit.z - 0.01 * fit.rig.distance))


def _table_without_far_edge(points: np.ndarray, rig, static: np.ndarray, matrix: np.ndarray, edges):
    """The table when no circle runs along its far edge (varied seeds 3005, 3006, 3009: refused for
    "no pot" in the unclipped hull): fitted from starts under the object's lowest sparse points
    (``_fit_lower_table``), kept only when its outline supports it as the table check asks
    (``MIN_TABLE_SUPPORT``) with few points below it; None otherwise."""
    from host.turntable import MAX_TABLE_RMS_PX, MIN_TABLE_SUPPORT

    fit = _fit_lower_table(points, rig, static, matrix, edges)
    if fit is None:
        return None
    below = _share_below(points, fit, rig)
    good = (
        fit.degenerate is None
        and fit.support >= MIN_TABLE_SUPPORT
        and fit.rms_px <= MAX_TABLE_RMS_PX
        and below <= MAX_POINTS_BELOW_TABLE
    )
    log.info("pose-less table from under the object", kept=good, below=round(below, 4), **fit.summary())
    return fit if good else None


def _fit_lower_table(points: np.ndarray, rig, static: np.ndarray, matrix: np.ndarray, edges):
    """The table fitted again from starts at and below the object's lowest sparse points (``points``
    in the frame of ``rig``; the table's own top has few), its radius the half-width of the static
    region's widest row (at the camera's distance); of the fits with few points below, the one whose
    circles lie closest to the outline and edges (the fit's own cost). The share of circle points
    within 2 px rewards a loose fit: on fresh seed 3081 a rig turned 3.8 deg reached 92 % at 1.10 px
    rms (cost 1.79 px^2; scale -2.37 %) against the true table's 86 % at 0.55 px (1.48 px^2; +0.08 %).
    None without points."""
    if len(points) < 10:
        return None
    lowest = float(np.percentile(points[:, 2], 2))
    radius = 0.5 * float(static.sum(axis=1).max()) * rig.distance / float(matrix[0, 0])
    fits = [
        fit_table_with_rig(static, rig, matrix, lowest - step * rig.distance, radius, edges=edges)
        for step in (0.0, 0.06, 0.12)
    ]
    return _best_table_fit(fits, points, rig)


# A pose-less sweep's sparse points are triangulated on the rig from its own matches, wrong ones too
# (a weak plant's round outlines match along themselves): on varied seeds 3004-3023 36-55 % of them
# project onto the empty light box where the scale came right (3009, scale +25 %: 86 %). The rig's
# Cauchy fit stands on the rest; when the images refute more than this share, too few are left
MAX_POSELESS_REFUTED_SHARE = 0.7


def _refuted(sfm, views, scene_masks) -> np.ndarray:
    """Per sparse point, whether the light box refutes it on the current poses (refuted_points)."""
    poses = {v.name: sfm.cam_from_world[v.name] for v in views if v.name in sfm.cam_from_world}
    poses = {n: p for n, p in poses.items() if n in scene_masks}
    images = {v.name: v.image for v in views}
    backdrops = {n: light_box_pixels(images[n], scene_masks[n]) for n in poses}
    return refuted_points(sfm.points, backdrops, poses, sfm.intrinsics.matrix)


def drop_refuted_points(sfm, views, scene_masks) -> dict:
    """Pose-less runs, once the rig is final: the sparse points the images refute (on the empty light
    box in two or more views, host.turntable_masks.refuted_points: wrong matches that fitted their own
    two rays) leave the model, so they bound, seed and level nothing. Their count goes to the model's
    notes, and to its quality when they were most of the points. Returns the figures."""
    refuted = _refuted(sfm, views, scene_masks)
    total = len(refuted)
    share = float(refuted.mean()) if total else 0.0
    figures = {"refuted_points": int(refuted.sum()), "sparse_points": total, "refuted_share": round(share, 4)}
    if total:
        sfm.points = sfm.points[~refuted]
        if len(sfm.colors) == total:
            sfm.colors = sfm.colors[~refuted]
    sfm.notes.append(
        f"pose-less: {figures['refuted_points']} of {total} sparse points ({share:.0%}) project onto the "
        f"empty light box in 2 or more views (wrong matches): dropped"
    )
    if share > MAX_POSELESS_REFUTED_SHARE:
        sfm.quality.append(
            f"mapping: {share:.0%} of the sparse points ({figures['refuted_points']} of {total}) project "
            f"onto the empty light box in 2 or more views (> {MAX_POSELESS_REFUTED_SHARE:.0%}): the rig "
            f"rests on matches the images mostly refute (or the scene mask took the object for the light box)"
        )
    sfm.refuted_dropped = figures
    log.info("pose-less sparse points refuted by the light box dropped", **figures)
    return figures


def make_metric(
    sfm,
    views,
    object_masks,
    options,
    quality: list[str],
    table: TableTop | None = None,
    scene_masks: dict | None = None,
) -> tuple[dict, PotFit | None]:
    """Scale a pose-less model (turntable frame up to scale, origin at the camera's height) into
    metres with the table top at z = 0, in place: from printed markers when they are seen, else from
    the pot's prior size. Returns the scale's summary and, when the pot's rim was fitted with the
    table (host.turntable_table), that rim in metres (the pot of the height above the rim)."""
    prior = options.scale_prior
    axis = turntable_axis_from_centres(
        np.array([camera_centre(sfm.cam_from_world[n]) for n in sfm.registered_names])
    )
    estimate, table_z, problems, rim = None, None, [], None
    if prior.has_markers:
        try:
            estimate = scale_from_markers(
                {v.name: v.image for v in views},
                sfm.cam_from_world,
                sfm.intrinsics.matrix,
                prior.marker_length_m,
                prior.marker_dictionary,
            )
            corners = np.concatenate(list(estimate.details.pop("corners_model").values()))
            table_z = float(np.median(corners[:, 2]))  # markers lie on the table top
        except ReconstructionError as error:
            problems.append(str(error))
    if estimate is None and prior.has_pot:
        try:
            if table is not None and table.bounds and scene_masks is not None:
                estimate, table_z, rim = _scale_from_pot_on_table(
                    sfm, object_masks, scene_masks, table, options, quality, {v.name: v.image for v in views}
                )
            else:
                estimate, table_z = _scale_from_pot_hull(sfm, object_masks, options, quality)
        except ReconstructionError as error:
            problems.append(str(error))
    if estimate is None:
        raise ReconstructionError(
            f"turntable/scale: no camera_pose and the scale prior gave no scale: {'; '.join(problems)}"
        )
    bound = options.max_pot_scale_spread if estimate.source == "pot_prior" else options.max_scale_disagreement
    if estimate.spread > bound:
        quality.append(
            f"scale: {estimate.source} spread {estimate.spread:.1%} > {bound:.0%} (scale uncertain)"
        )
    _scale_model(sfm, estimate.scale, table_z)
    log.info(
        "pose-less model made metric",
        source=estimate.source,
        scale=round(estimate.scale, 5),
        table_z_model=round(table_z, 5),
        spread=round(estimate.spread, 4),
    )
    summary = {
        **estimate.summary(),
        "table_z_model": table_z,
        "axis_rms_off_circle_rel": axis["rms_off_circle_rel"],
        "problems": problems,
    }
    return summary, rim


def _scale_from_pot_hull(sfm, object_masks, options, quality: list[str]):
    """(scale estimate, table height in the model) from the pot found by its shape in the hull."""
    prior = options.scale_prior
    pot_hull = _pot_hull_unscaled(sfm, object_masks)
    pot = find_pot(pot_hull)
    estimate = scale_from_object_prior(pot_surface(pot_hull, pot), prior.pot_diameter_m, prior.pot_height_m)
    table_z = estimate.details["table_z_model"]
    quality += [f"scale/{problem}" for problem in pot.problems]
    # the hull's own foot (a pot stands on the table) against the prior's height
    foot_gap = (pot.foot_z - table_z) * estimate.scale
    estimate.details["pot_foot_gap_m"] = foot_gap
    if abs(foot_gap) > options.max_pot_foot_gap_m:
        quality.append(
            f"scale: the pot's foot in the hull is {foot_gap * 1e3:+.1f} mm from where the prior "
            f"height puts the table (> {options.max_pot_foot_gap_m * 1e3:.0f} mm): wrong prior or pot"
        )
    return estimate, table_z


def _scale_from_pot_on_table(
    sfm, object_masks, scene_masks, table: TableTop, options, quality: list[str], images=None
):
    """(scale estimate, table height, pot in metres) on a table fitted with the rig: the pot found by
    its shape (host.pot) in the hull clipped at that table. Two independent figures: the rim's
    diameter against the prior's (the scale) and the rim's height above the fitted table against the
    prior's height; their disagreement is the spread. A pot the hull does not show falls back to the
    rim circle (``_scale_from_rim``), on the axis or off it."""
    prior = options.scale_prior
    try:
        pot_hull = _pot_hull_unscaled(sfm, object_masks, table.z)
        pot = find_pot(pot_hull)
    except ReconstructionError as error:
        log.info("pot not found in the hull; trying the rim on the static outline", problem=str(error))
        estimate, table_z, rim = _scale_from_rim(sfm, scene_masks, table, options, images, quality)
        # the rim's own two figures (its diameter, its height above the fitted table) judge it as
        # they judge the hull's pot (the spread), with its support in the views: the path is a note
        estimate.details["path"] = f"the rim circle in the views ({error})"
        sfm.notes.append(f"scale: from the pot's rim circle in the views; the hull showed no pot ({error})")
        return estimate, table_z, rim
    rim_height = pot.rim_z - table.z
    if rim_height <= 0:
        raise ReconstructionError("scale/pot: the rim found is not above the fitted table")
    by_diameter = prior.pot_diameter_m / pot.top_diameter
    by_height = prior.pot_height_m / rim_height
    spread = abs(by_diameter / by_height - 1.0)
    if spread > MAX_HULL_POT_SPREAD:
        return _rim_instead_of_hull_pot(sfm, scene_masks, table, options, images, quality, spread)
    quality += [f"scale/{problem}" for problem in pot.problems]
    foot_gap = (pot.foot_z - table.z) * by_diameter
    estimate = ScaleEstimate(
        by_diameter,
        spread,
        "pot_prior",
        pot.slices,
        {
            "by_diameter": by_diameter,
            "by_height": by_height,
            "pot": pot.summary(),
            "pot_foot_gap_m": foot_gap,
            "table_z_model": table.z,
        },
    )
    if abs(foot_gap) > options.max_pot_foot_gap_m:
        quality.append(
            f"scale: the pot's wall starts {foot_gap * 1e3:+.1f} mm above the fitted table "
            f"(> {options.max_pot_foot_gap_m * 1e3:.0f} mm): the pot's foot is not seen, or not a pot"
        )
    metric = replace(  # in metres above the table; the figures are ratios and stay
        pot,
        rim_z=rim_height * by_diameter,
        foot_z=foot_gap,
        top_diameter=pot.top_diameter * by_diameter,
        centre_xy=tuple(float(c) * by_diameter for c in pot.centre_xy),
    )
    return estimate, table.z, metric


# the rim circle's two figures (diameter, height above the fitted table) this far apart: no rim of
# a pot (seeds 3009 and fresh 3028, pots 15 and 23 mm off the axis, taken on it: 45 % and 78 % apart,
# scales +25 % and +52 %; where the scale came right the two agree within 0.4 %)
MAX_RIM_SPREAD = 0.1


def _scale_from_rim(
    sfm, scene_masks, table: TableTop, options, images=None, quality: list[str] | None = None
):
    """(scale estimate, table height, rim in metres) from the pot's rim circle over the table fitted
    with the rig: first the circle on the axis whose far half follows the static outline; when its
    diameter and height above the table disagree (a pot off the axis: that circle is the disc every
    view covers, ``r - d``), the circle fixed in the table frame wherever it stands (host.pot_rim),
    kept when its two figures agree better. The scale from the rim's diameter, its spread the
    disagreement with the prior's height."""
    prior = options.scale_prior
    names = [n for n in sfm.cam_from_world if n in scene_masks]
    static = static_region({n: scene_masks[n] for n in names})
    rim = fit_rim(static, sfm.turntable_rig, sfm.intrinsics.matrix, table.z, table.radius)
    if rim is None:
        raise ReconstructionError("scale/pot: no round rim above the table follows the static outline")
    diameter, height = 2 * rim.radius, rim.z - table.z
    spread, by_diameter, by_height = _rim_scales(prior, diameter, height)
    centre, support, details = (0.0, 0.0), rim.support, {"rim": rim.summary()}
    if spread > options.max_pot_scale_spread:
        anywhere = _rim_anywhere(sfm, scene_masks, table, rim, images, names)
        if anywhere is not None:
            moved = _rim_scales(prior, 2 * anywhere.radius, anywhere.z - table.z)
            details["rim_anywhere"] = {**anywhere.summary(), "spread": moved[0]}
            log.info("pot rim off the axis", on_axis_spread=round(spread, 4), spread=round(moved[0], 4))
            if moved[0] < spread:
                spread, by_diameter, by_height = moved
                diameter, height = 2 * anywhere.radius, anywhere.z - table.z
                centre, support = anywhere.centre_xy, anywhere.support
                quality = [] if quality is None else quality
                quality += _anywhere_problems(anywhere)
    if spread > MAX_RIM_SPREAD:
        raise ReconstructionError(
            f"scale/pot: the pot is not in the hull and no rim circle fits it: the best circle's diameter "
            f"and its height above the table give scales {spread:.0%} apart (> {MAX_RIM_SPREAD:.0%})"
        )
    estimate = ScaleEstimate(
        by_diameter,
        spread,
        "pot_prior",
        1,
        {"by_diameter": by_diameter, "by_height": by_height, **details, "table_z_model": table.z},
    )
    pot = PotFit(
        rim_z=height * by_diameter,
        foot_z=0.0,
        top_diameter=diameter * by_diameter,
        centre_xy=(centre[0] * by_diameter, centre[1] * by_diameter),
        roundness=support,
        line_rms_rel=0.0,
        slices=0,
        problems=(),
        confidence=support,  # the share of the rim's far half on the outline (or the views' edges)
    )
    return estimate, table.z, pot


# the hull's pot's two figures this far apart: no pot of the prior's shape (fresh seed 3148: a 20 mm
# round slice low in the hull, 52 %; 3068 on its table refitted on the held rig: 92 %); a prior typed
# 15 % off shows as 15 % and stays a flagged scale
MAX_HULL_POT_SPREAD = 0.25


def _rim_instead_of_hull_pot(sfm, scene_masks, table: TableTop, options, images, quality, hull_spread: float):
    """The rim circle in the views (``_scale_from_rim``) when the hull's pot gave scales by its
    diameter and its height above the table more than MAX_HULL_POT_SPREAD apart: that is no pot of the
    prior's shape (fresh seed 3148: a 20 mm round slice low in the hull, 52 % apart, scale +380 %;
    its hull then grew to 185 blocks and took 12 min to be refused by the clustering). Refused when
    the rim's figures do not agree better."""
    problem = (
        f"the pot found in the hull gives scales by its diameter and its height above the table "
        f"{hull_spread:.0%} apart (> {MAX_HULL_POT_SPREAD:.0%}: a wrong prior, or no pot of its shape)"
    )
    try:
        rim_quality: list[str] = []
        estimate, table_z, rim = _scale_from_rim(sfm, scene_masks, table, options, images, rim_quality)
    except ReconstructionError as error:
        raise ReconstructionError(f"scale/pot: {problem}, and no rim circle replaces it ({error})") from None
    if estimate.spread >= hull_spread:
        raise ReconstructionError(f"scale/pot: {problem}, the rim circle's {estimate.spread:.0%}")
    quality += rim_quality
    estimate.details["path"] = f"the rim circle in the views ({problem})"
    sfm.notes.append(f"scale: from the pot's rim circle in the views; {problem}")
    log.info("hull's pot refused by its spread; the rim circle instead", hull_spread=round(hull_spread, 4))
    return estimate, table_z, rim


def _rim_scales(prior, diameter: float, height: float) -> tuple[float, float, float]:
    """(spread, scale by the diameter, scale by the height above the table) of one rim circle."""
    by_diameter = prior.pot_diameter_m / max(diameter, 1e-12)
    by_height = prior.pot_height_m / max(height, 1e-9)
    return abs(by_diameter / by_height - 1.0), by_diameter, by_height


def _rim_anywhere(sfm, scene_masks, table: TableTop, rim, images, names):
    """The rim fitted in the table frame from the static rim's height and radius (host.pot_rim)."""
    if not images:
        return None
    targets = rim_targets({n: images[n] for n in names if n in images}, scene_masks)
    poses = {n: sfm.cam_from_world[n] for n in targets}
    return fit_rim_anywhere(targets, poses, sfm.intrinsics.matrix, rim.z, rim.radius, table.z, table.radius)


MIN_RIM_VIEWS_SUPPORTED = 0.6  # share of views with most of the far half of the rim on an edge


def _anywhere_problems(anywhere) -> list[str]:
    if anywhere.views_supported >= MIN_RIM_VIEWS_SUPPORTED:
        return []
    return [
        f"scale: the rim off the axis is on the edges of only {anywhere.views_supported:.0%} of the views "
        f"(< {MIN_RIM_VIEWS_SUPPORTED:.0%}): the rim is not clearly seen"
    ]


def _pot_hull_unscaled(sfm, object_masks, table_z: float | None = None) -> HullMesh:
    """Visual hull of everything on the table in the model's own units, clipped at the table top when
    its height ``table_z`` is known."""
    masks = {n: object_masks[n] for n in sfm.cam_from_world if n in object_masks}
    if len(masks) < 3:
        raise ReconstructionError(f"scale/pot: object masks in only {len(masks)} registered views")
    distance = float(np.mean([np.linalg.norm(camera_centre(p)[:2]) for p in sfm.cam_from_world.values()]))
    height = float(np.mean([camera_centre(p)[2] for p in sfm.cam_from_world.values()]))
    # the pot stands on the axis below the cameras: start from a box there, the hull grows it
    bounds = (
        np.array([-0.3, -0.3, -1.2]) * distance + [0, 0, height],
        np.array([0.3, 0.3, 0.0]) * distance + [0, 0, height],
    )
    floor = None
    if table_z is not None:
        bounds[0][2] = max(bounds[0][2], table_z - 0.01 * distance)
        floor = (np.array([0.0, 0.0, 1.0]), -table_z)
    poses = {n: sfm.cam_from_world[n] for n in masks}
    return visual_hull(
        masks, poses, sfm.intrinsics.matrix, bounds, distance / 400.0, floor_plane=floor, max_grow=4
    )


def _scale_model(sfm, scale: float, table_z: float) -> None:
    """``X' = scale * (X - table_z e_z)`` applied to the sparse points and the cameras (kept rigid)."""
    shift = np.array([0.0, 0.0, table_z])
    sfm.points = scale * (sfm.points - shift)
    for name, pose in sfm.cam_from_world.items():
        scaled = pose.copy()
        scaled[:3, 3] = scale * (pose[:3, :3] @ shift + pose[:3, 3])
        sfm.cam_from_world[name] = scaled


# the scale's spread (its two figures' disagreement) is how far it may be off, and a length that
# many metres long may be off by its share: within the 2 % goal, a scale can still move a tall
# plant's height past the heights' 3 mm (fresh seed 3110: spread 1.7 % on 0.30 m, scale +1.63 %,
# height +3.7 mm; the other 19 fresh seeds 0.1-2.0 mm)
MAX_SCALED_HEIGHT_DOUBT_M = 0.003


def scale_doubt_problems(traits: dict, scale_summary: dict | None) -> list[str]:
    """The plant's height times the scale's spread, flagged above ``MAX_SCALED_HEIGHT_DOUBT_M``."""
    height = traits.get("height_above_turntable_m")
    if not scale_summary or height is None:
        return []
    spread = float(scale_summary.get("relative_spread", 0.0))
    doubt = abs(height) * spread
    if doubt <= MAX_SCALED_HEIGHT_DOUBT_M:
        return []
    return [
        f"scale: its spread {spread:.1%} leaves the plant's height {height * 1e3:.0f} mm uncertain by "
        f"{doubt * 1e3:.1f} mm (> {MAX_SCALED_HEIGHT_DOUBT_M * 1e3:.0f} mm)"
    ]


def _best_table_fit(fits: list, points: np.ndarray, rig):
    """Of the table fits from several starts: a proper fit before a degenerate one, one with few
    sparse points below it before one with many, then the lowest cost."""
    return min(
        fits,
        key=lambda fit: (
            fit.degenerate is not None,
            _share_below(points, fit, rig) > MAX_POINTS_BELOW_TABLE,
            fit.cost,
        ),
    )
