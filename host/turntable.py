"""The turntable pipeline: a recorded multi-view run in, metric clouds, a mesh and traits out.

``process_turntable_run(run_dir)`` reads ``frames.jsonl`` (colour frames with intrinsics, the camera's
pose at table angle 0 and the commanded table angle), then:

1. masks: the light box is removed (object + turntable feed SfM); after SfM the object's masks are
   learnt from the run itself (host.turntable_masks: the object's sparse points and box, then colour
   mixtures seeded by them; no palette constants), checked against the sparse points and grown when
   too tight;
2. SfM (host.sfm) with the intrinsics fixed and the model similarity-aligned to the camera centres the
   commanded angles predict, which makes it metric and puts it in the turntable frame (z up, table top
   at z = 0);
3. levelling check: a RANSAC plane through the sparse turntable points must be z = 0;
4. dense: the visual hull of the object masks (host.dense), clipped at the table plane, refined on top
   by photo-consistency; coloured dense cloud and, for tubers, a watertight mesh;
5. traits (host.traits) with CSV, JSON and pictures, plus errors against the simulator's ground truth
   when the frames carry it.

Runs without a camera pose (rigs with no pose calibration) need a scale prior (``TurntableOptions.
scale_prior``: the pot's rim diameter and height, or printed ArUco markers of known size): the camera's
pose relative to the table axis is fitted to the matches and refined on the outlines (host.scale), which
gives the turntable frame up to scale; markers (triangulated) or the pot's visual hull then give the
scale and the table plane. Without a pose and without a prior the run is refused ("turntable/scale").

Problems that make the result untrustworthy raise ``ReconstructionError`` naming the stage; weaker
ones are listed under ``quality`` in the returned summary (and in ``traits.json``).
"""

from __future__ import annotations

import json
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.cloud import fit_plane_ransac, write_ply
from host.dense import HullMesh, hull_bounds_from_points, refine_top_by_photoconsistency, visual_hull
from host.masks import MaskConfig, object_mask, save_mask_overlay
from host.pot import PotFit, find_pot, pot_surface
from host.runs import load_run, write_json_atomic
from host.scale import (
    ScaleEstimate,
    ScalePrior,
    refine_rig_by_silhouettes,
    scale_from_markers,
    scale_from_object_prior,
    turntable_axis_from_centres,
)
from host.sfm import (
    Intrinsics,
    SfmOptions,
    camera_centre,
    run_sfm,
    save_sfm_products,
    turntable_cam_from_table,
)
from host.traits import clean_cloud, plant_traits, plot_three_sides, tuber_traits, write_traits
from host.turntable_checks import (
    check_outline_edges,
    check_silhouettes,
    check_underside,
    check_underside_support,
)
from host.turntable_masks import TableTop, find_table, learnt_object_masks
from host.turntable_table import fit_rim, fit_table_with_rig, static_region

__all__ = [
    "TurntableOptions",
    "TurntableView",
    "load_turntable_views",
    "process_turntable_run",
    "process_turntable_views",
    "write_simulated_run",
    "largest_angle_gap",
]

log = structlog.get_logger()

# what the SfM sees (object and turntable, not the static light box); no opening: leaves seen edge-on
# are a pixel or two wide
# pose-less table fit (host.turntable_table): the share of its circles' points on the outline and their
# rms distance; the default plant's fit: 71 % and 0.64 px
MIN_TABLE_SUPPORT = 0.5
MAX_TABLE_RMS_PX = 1.2
SCENE_MASK = MaskConfig(
    rules=("not_background",), background_delta_e=12.0, open_radius=0, keep_fraction=0.0, fill_holes=True
)


@dataclass
class TurntableOptions:
    kind: str | None = None  # "tuber" or "plant"; None: from the ground truth, else from colours
    tuber_voxel_m: float = 0.001
    plant_voxel_m: float = 0.002
    refine_top: bool = True
    plant_tolerated_misses: int = 2  # flat leaves vanish from views that see them edge-on
    max_angle_gap_deg: float = 60.0  # a bigger hole in the ring leaves the hull loose: flagged
    max_level_tilt_deg: float = 2.0
    max_level_offset_m: float = 0.003
    sfm: SfmOptions = field(default_factory=lambda: SfmOptions(pre_blur_sigma_px=1.0))
    scene_mask: MaskConfig = SCENE_MASK
    # runs without a camera pose take their scale from this (pot size and/or printed markers)
    scale_prior: ScalePrior = field(default_factory=ScalePrior)
    max_scale_disagreement: float = 0.03  # pot x/y vs z factor, or marker spread: above it, flagged
    max_pot_foot_gap_m: float = 0.004  # pose-less: the pot's foot vs the table the prior height implies
    pot_voxel_m: float = 0.002
    max_filtered_share: float = 0.10  # plant cloud: more removed as outliers than this, flagged
    min_silhouette_iou_tuber: float = 0.93
    max_underside_gap_m: float = 0.006  # tuber: hull bottom below the lowest sparse point
    max_underside_gap_rel: float = 0.15  # ... or this share of its thickness, whichever is larger
    # resting tuber: an axis that the unsupported underside (the uncarved lip under its belly) may
    # lengthen by more than this is flagged (with the hull's other errors it may miss the 1.5 mm goal)
    max_underside_axis_doubt_m: float = 0.0006
    # tuber: edge energy 2-4 px outside the mask's lower outline over that on it (a cut-away underside)
    max_outline_edge_ratio: float = 0.3
    min_silhouette_iou_plant: float = 0.6


@dataclass
class TurntableView:
    name: str  # image path relative to the run folder (what COLMAP calls the image)
    angle_deg: float
    image: np.ndarray  # RGB uint8
    intrinsics: Intrinsics
    cam_from_world_at_zero: np.ndarray | None
    ground_truth: dict | None


def load_turntable_views(run_dir: Path) -> list[TurntableView]:
    """The colour frames of a run, in table-angle order."""
    run = load_run(run_dir)
    frames = [f for f in run.frames_of("color") if "turntable_deg" in (f.get("pose") or {})]
    if not frames:
        raise ReconstructionError(f"turntable/input: {run_dir} has no colour frames with a turntable angle")
    cameras = {f["camera"] for f in frames}
    if len(cameras) > 1:
        # one camera per reconstruction: take the one with most frames
        best = max(cameras, key=lambda c: sum(f["camera"] == c for f in frames))
        log.warning("several cameras in a turntable run; using one", cameras=sorted(cameras), used=best)
        frames = [f for f in frames if f["camera"] == best]
    views = []
    for frame in frames:
        intrinsics = frame.get("intrinsics")
        if not intrinsics:
            raise ReconstructionError(f"turntable/input: frame {frame['file']} has no intrinsics")
        intr = Intrinsics.from_dict(
            {"width": frame.get("width"), "height": frame.get("height"), **intrinsics}
        )
        pose = (frame.get("camera_pose") or {}).get("world_to_cam")
        views.append(
            TurntableView(
                name=frame["file"],
                angle_deg=float(frame["pose"]["turntable_deg"]) % 360.0,
                image=run.image(frame),
                intrinsics=intr,
                cam_from_world_at_zero=None if pose is None else np.asarray(pose, dtype=np.float64),
                ground_truth=frame.get("ground_truth"),
            )
        )
    views.sort(key=lambda v: v.angle_deg)
    return views


def largest_angle_gap(angles_deg: list[float]) -> float:
    angles = np.sort(np.mod(angles_deg, 360.0))
    if len(angles) < 2:
        return 360.0
    gaps = np.diff(np.concatenate([angles, [angles[0] + 360.0]]))
    return float(gaps.max())


def _detect_kind(views: list[TurntableView], options: TurntableOptions) -> str:
    if options.kind:
        return options.kind
    truth = views[0].ground_truth or {}
    if truth.get("scene") in ("tuber", "potted_plant"):
        return "tuber" if truth["scene"] == "tuber" else "plant"
    hsv = cv2.cvtColor(views[0].image, cv2.COLOR_RGB2HSV)
    green = ((hsv[..., 0] >= 35) & (hsv[..., 0] <= 100) & (hsv[..., 1] >= 40)).mean()
    return "plant" if green > 0.002 else "tuber"


def process_turntable_run(run_dir: Path, options: TurntableOptions | None = None) -> dict[str, Any]:
    """Products of one recorded turntable run (written under ``<run>/products/``); returns a summary."""
    run_dir = Path(run_dir)
    views = load_turntable_views(run_dir)
    return process_turntable_views(run_dir, views, run_dir / "products", options)


def process_turntable_views(
    image_root: Path, views: list[TurntableView], products: Path, options: TurntableOptions | None = None
) -> dict[str, Any]:
    """The pipeline of the module doc on views already loaded; products are written to ``products``."""
    options = options or TurntableOptions()
    products = Path(products)
    products.mkdir(parents=True, exist_ok=True)
    kind = _detect_kind(views, options)
    quality: list[str] = []
    times: dict[str, float] = {}
    bound = log.bind(pipeline="turntable", kind=kind, views=len(views))
    gap = _check_coverage(views, options, quality)
    intrinsics = views[0].intrinsics
    with _timed(times, "masks"):
        scene_masks = _scene_masks(views, options)
    posed = _posed_or_prior(views, options)
    with _timed(times, "sfm"):
        sfm = _sparse_model(image_root, views, scene_masks, posed, options, quality)
    with _timed(times, "masks"):
        object_masks, mask_report, table = _masks_on_final_poses(views, scene_masks, sfm, kind, posed)
        quality += mask_report.problems
        first = next(v for v in views if v.name in object_masks)
        save_mask_overlay(first.image, object_masks[first.name], products / "mask_first_view.png")
    with _timed(times, "sfm"):
        scale_summary, rim = (
            (None, None)
            if posed
            else _make_metric(sfm, views, object_masks, options, quality, table, scene_masks)
        )
    quality += [f"sfm/{q}" for q in sfm.quality]
    save_sfm_products(sfm, products, "sparse")
    with _timed(times, "levelling"):
        floor = _check_level(sfm.points, options, quality)
    # ring order matters to the photo-consistency pairs
    poses = {v.name: sfm.cam_from_world[v.name] for v in views if v.name in sfm.cam_from_world}
    masks_used = {n: object_masks[n] for n in poses}
    images = {v.name: v.image for v in views}
    with _timed(times, "dense"):
        hull = _dense_hull(images, masks_used, poses, sfm, floor, kind, posed, options)
    with _timed(times, "traits"):
        summary: dict[str, Any] = {"kind": kind, "views": len(views), "largest_gap_deg": gap}
        traits = _results(
            hull,
            sfm,
            masks_used,
            scene_masks,
            poses,
            images,
            kind,
            options,
            floor,
            products,
            summary,
            quality,
            rim,
        )
        summary["masks"] = {**mask_report.summary(), **summary.get("masks", {})}
        summary["silhouettes"] = check_silhouettes(
            hull, masks_used, poses, intrinsics, kind, options, quality
        )
    summary["traits"] = traits
    summary["sfm"] = sfm.summary()
    if scale_summary is not None:
        summary["scale"] = scale_summary
    summary["quality"] = quality
    summary["trustworthy"] = not quality
    summary["stage_seconds"] = {k: round(v, 3) for k, v in times.items()}
    truth = views[0].ground_truth
    if truth:
        summary["truth_check"] = compare_with_truth(kind, traits, truth)
    write_traits({"kind": kind, **traits, "quality": quality}, products)
    write_json_atomic(products / "turntable_summary.json", summary)
    summary["products"] = sorted(str(p.relative_to(products)) for p in products.iterdir())
    bound.info(
        "turntable products",
        quality=len(quality),
        **{k: v for k, v in traits.items() if isinstance(v, float)},
    )
    return summary


def _masks_on_final_poses(views, scene_masks, sfm, kind: str, posed: bool):
    """Object masks on the final poses. Pose-less runs: the rig fitted to few matches is refined on
    the outlines of what turns, then fitted together with the table top to the table's outline
    (host.turntable_table); that table bounds the object and seeds the masks' colours (its ring and
    side are not the object)."""
    table = None
    if not posed and sfm.turntable_rig.source == "matches":
        _refine_rig(sfm, views, scene_masks)
        table = _fit_table(sfm, views, scene_masks)
    masks, report = _object_masks(views, scene_masks, sfm, kind, posed, table)
    if table is not None:
        report.table_fit = table.fit_summary
        if table.fit_summary["support"] < MIN_TABLE_SUPPORT or table.fit_summary["rms_px"] > MAX_TABLE_RMS_PX:
            report.problems.append(
                f"pose-less table: its outline fits the rig poorly (support {table.fit_summary['support']:.0%}, "
                f"rms {table.fit_summary['rms_px']:.2f} px; want >= {MIN_TABLE_SUPPORT:.0%}, <= "
                f"{MAX_TABLE_RMS_PX} px): rig and scale uncertain"
            )
    return masks, report, table


def _results(
    hull, sfm, masks, scene_masks, poses, images, kind, options, floor, products: Path, summary, quality, rim
) -> dict:
    """Traits of the hull and the checks of its kind; writes the dense cloud and its picture."""
    intrinsics = sfm.intrinsics
    if kind == "tuber":
        traits, cloud_points, cloud_colors = _tuber_results(
            hull, sfm, masks, poses, options, products, summary, quality
        )
        summary["masks"] = {
            "outline_edges": check_outline_edges(images, masks, scene_masks, options, quality)
        }
    else:
        traits, cloud_points, cloud_colors = _plant_results(
            hull, masks, poses, intrinsics, options, floor, summary, quality, rim
        )
    write_ply(products / "dense.ply", cloud_points, cloud_colors)
    plot_three_sides(
        cloud_points,
        cloud_colors,
        products / "dense.png",
        title=f"{kind}: visual hull, {len(cloud_points)} points",
    )
    return traits


@contextmanager
def _timed(times: dict[str, float], stage: str):
    """Adds the block's wall time to ``times[stage]``."""
    start = time.perf_counter()
    try:
        yield
    finally:
        times[stage] = times.get(stage, 0.0) + time.perf_counter() - start


def _check_coverage(views: list[TurntableView], options: TurntableOptions, quality: list[str]) -> float:
    """The largest hole in the ring of views (flagged when the hull is loose there); one camera only."""
    gap = largest_angle_gap([v.angle_deg for v in views])
    if gap > options.max_angle_gap_deg:
        quality.append(
            f"coverage: {gap:.0f} deg of the ring has no view (> {options.max_angle_gap_deg:.0f}); "
            f"the hull is loose there, volumes and widths are overestimated"
        )
    if any(v.intrinsics != views[0].intrinsics for v in views):
        raise ReconstructionError("turntable/input: views have different intrinsics (one camera expected)")
    return gap


def _scene_masks(views: list[TurntableView], options: TurntableOptions) -> dict[str, np.ndarray]:
    """What differs from the empty light box (object and table), per view."""
    scene_masks = {}
    for view in views:
        try:
            scene_masks[view.name] = object_mask(view.image, options.scene_mask)
        except ReconstructionError as error:
            raise ReconstructionError(f"turntable/masks: {view.name}: {error}") from None
    return scene_masks


def _posed_or_prior(views: list[TurntableView], options: TurntableOptions) -> bool:
    """Whether every frame carries the camera's pose; a pose-less run without a scale prior is refused."""
    posed = all(v.cam_from_world_at_zero is not None for v in views)
    prior = options.scale_prior
    if not posed and not (prior.has_pot or prior.has_markers):
        raise ReconstructionError(
            "turntable/scale: frames carry no camera_pose and no scale prior was given (neither a pot "
            "diameter and height nor a printed marker size): neither metric scale nor the turntable frame "
            "can be recovered from the table angles alone"
        )
    return posed


def _sparse_model(image_root, views, scene_masks, posed: bool, options, quality: list[str]):
    """SfM on the scene masks: posed runs on the commanded angles' poses, pose-less ones on a rig
    fitted to the matches."""
    prior_poses = (
        {v.name: turntable_cam_from_table(v.cam_from_world_at_zero, v.angle_deg) for v in views}
        if posed
        else None
    )
    try:
        sfm = run_sfm(
            image_root,
            [v.name for v in views],
            views[0].intrinsics,
            masks=scene_masks,
            prior_poses=prior_poses,
            options=_turntable_sfm_options(options.sfm, views),
            turntable_angles_deg=None if posed else {v.name: v.angle_deg for v in views},
        )
    except ReconstructionError as error:
        coverage = [q for q in quality if q.startswith("coverage:")]
        if coverage:  # say so: the gap is the likely cause
            raise ReconstructionError(f"{error} [{coverage[0]}]") from None
        raise
    return sfm


def _dense_hull(images, masks, poses, sfm, floor, kind: str, posed: bool, options) -> HullMesh:
    """The visual hull of the object masks (plants: inflated by a voxel, thin leaves may vanish from a
    few views), the tuber's top refined by photo-consistency, coloured from the views."""
    matrix = sfm.intrinsics.matrix
    voxel = options.tuber_voxel_m if kind == "tuber" else options.plant_voxel_m
    # a freely mapped pose-less model also holds the textured table (markers): its points would blow the
    # box up and the coarse hull pass would miss thin leaves
    bounds = _object_bounds(sfm.points, 0.002 if posed else 0.01)
    hull = visual_hull(
        masks,
        poses,
        matrix,
        bounds,
        voxel,
        floor_plane=floor,
        inflate=0.0 if kind == "tuber" else voxel,
        tolerated_misses=0 if kind == "tuber" else options.plant_tolerated_misses,
    )
    if options.refine_top and kind == "tuber":  # thin leaves are no height field
        hull = refine_top_by_photoconsistency(hull, images, poses, matrix)
    hull.colors = _colours(hull, images, poses, matrix)
    return hull


def _tuber_results(hull, sfm, masks, poses, options, products: Path, summary: dict, quality: list[str]):
    """(traits, cloud points, cloud colours) of a tuber: its watertight mesh and the checks of its
    bottom and lower outline (host.turntable_checks)."""
    traits = tuber_traits(hull.vertices, hull.faces)
    summary["underside"] = check_underside(hull, sfm.points, traits, options, quality)
    summary["underside_support"] = check_underside_support(hull, summary["underside"], options, quality)
    _write_mesh(products / "tuber_mesh.ply", hull.vertices, hull.faces, hull.colors)
    return traits, hull.vertices, hull.colors


def _plant_results(
    hull, masks, poses, intrinsics, options, floor, summary: dict, quality: list[str], rim: PotFit | None
):
    """(traits, cloud points, cloud colours) of a potted plant: the filtered cloud, its height above
    the table and, when the pot is found by its shape (or, pose-less, its rim was fitted with the
    table: ``rim``), above the rim and the width above it."""
    voxel, inflate = options.plant_voxel_m, options.plant_voxel_m
    keep = clean_cloud(hull.vertices, None, k=12, std_ratio=3.0, min_cluster_fraction=0.02)
    removed = 1.0 - keep.mean()
    summary["filter_removed_share"] = round(float(removed), 4)
    if removed > options.max_filtered_share:
        quality.append(
            f"cloud: the outlier filter removed {removed:.1%} of the hull's points "
            f"(> {options.max_filtered_share:.0%}): the masks hold stray parts"
        )
    cloud_points, cloud_colors = hull.vertices[keep], hull.colors[keep]
    traits = plant_traits(cloud_points, base_z=0.0, inflation=inflate)
    traits["height_above_turntable_m"] = traits.pop("height_m")
    pot = rim if rim is not None else _pot_rim(masks, poses, intrinsics, options, floor, quality)
    if pot is not None:
        summary["pot"] = pot.summary()
        traits["pot_rim_z_m"] = pot.rim_z
        traits["pot_top_diameter_m"] = pot.top_diameter
        traits["height_above_rim_m"] = traits["height_above_turntable_m"] - pot.rim_z
        above_rim = cloud_points[cloud_points[:, 2] > pot.rim_z + 2 * voxel]
        if len(above_rim) >= 4:  # the plant's width, not the pot's
            traits["width_m"] = plant_traits(above_rim, base_z=0.0, inflation=inflate)["width_m"]
    return traits, cloud_points, cloud_colors


def _object_masks(views, scene_masks, sfm, kind: str, posed: bool, table=None):
    """Object masks of the registered views, learnt from the run's own geometry and colours
    (host.turntable_masks): for plants everything on the table (pot, soil, plant), for tubers the tuber."""
    poses = {v.name: sfm.cam_from_world[v.name] for v in views if v.name in sfm.cam_from_world}
    try:
        return learnt_object_masks(
            {v.name: v.image for v in views},
            scene_masks,
            poses,
            sfm.intrinsics.matrix,
            sfm.points,
            posed=posed,
            thin_parts=kind == "plant",
            table=table,
        )
    except ReconstructionError as error:
        raise ReconstructionError(f"turntable/masks: {error}") from None


def _refine_rig(sfm, views, scene_masks, moving_only: bool = True) -> None:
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


def _fit_table(sfm, views, scene_masks) -> TableTop | None:
    """Pose-less runs: the table top found by its far edge on the current rig, then fitted together
    with the rig to the table's outline and the edge between its lit top and its side (the median
    of the views: what turns with the table averages away, the round table stays); the fitted rig
    becomes every view's pose. None (rig kept) when no table edge is found."""
    angles = {v.name: v.angle_deg for v in views if v.name in sfm.cam_from_world and v.name in scene_masks}
    poses = {n: sfm.cam_from_world[n] for n in angles}
    matrix = sfm.intrinsics.matrix
    start = find_table(scene_masks, poses, matrix, posed=False)
    if start is None:
        log.info("pose-less table not found by its far edge; rig kept")
        return None
    grey = np.median(
        np.stack([cv2.cvtColor(v.image, cv2.COLOR_RGB2GRAY) for v in views if v.name in angles]), axis=0
    ).astype(np.uint8)
    edges = cv2.Canny(cv2.GaussianBlur(grey, (0, 0), 1.0), 10, 30) > 0
    static = static_region({n: scene_masks[n] for n in angles})
    fit = fit_table_with_rig(static, sfm.turntable_rig, matrix, start.z, start.radius, edges=edges)
    _set_rig(sfm, fit.rig, angles)
    # the fit holds the table's height to a few millimetres: it bounds the object with a margin
    return TableTop(fit.z, fit.radius, start.unit, bounds=True, margin=0.012, fit_summary=fit.summary())


def _make_metric(
    sfm,
    views,
    object_masks,
    options: TurntableOptions,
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
                estimate, table_z, rim = _scale_from_rim(sfm, scene_masks, table, options)
            else:
                estimate, table_z = _scale_from_pot_hull(sfm, object_masks, options, quality)
        except ReconstructionError as error:
            problems.append(str(error))
    if estimate is None:
        raise ReconstructionError(
            f"turntable/scale: no camera_pose and the scale prior gave no scale: {'; '.join(problems)}"
        )
    if estimate.spread > options.max_scale_disagreement:
        quality.append(
            f"scale: {estimate.source} spread {estimate.spread:.1%} > "
            f"{options.max_scale_disagreement:.0%} (scale uncertain)"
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


def _scale_from_pot_hull(sfm, object_masks, options: TurntableOptions, quality: list[str]):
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


def _scale_from_rim(sfm, scene_masks, table: TableTop, options: TurntableOptions):
    """(scale estimate, table height, rim in metres) from the pot's rim circle fitted on the static
    outline over the table fitted with the rig: the scale from the rim's diameter, its spread the
    disagreement with the prior's height (rim above the fitted table)."""
    prior = options.scale_prior
    names = [n for n in sfm.cam_from_world if n in scene_masks]
    static = static_region({n: scene_masks[n] for n in names})
    rim = fit_rim(static, sfm.turntable_rig, sfm.intrinsics.matrix, table.z, table.radius)
    if rim is None:
        raise ReconstructionError("scale/pot: no round rim above the table follows the static outline")
    by_diameter = prior.pot_diameter_m / (2 * rim.radius)
    by_height = prior.pot_height_m / max(rim.z - table.z, 1e-9)
    estimate = ScaleEstimate(
        by_diameter,
        abs(by_diameter / by_height - 1.0),
        "pot_prior",
        1,
        {"by_diameter": by_diameter, "by_height": by_height, "rim": rim.summary(), "table_z_model": table.z},
    )
    pot = PotFit(
        rim_z=(rim.z - table.z) * by_diameter,
        foot_z=0.0,
        top_diameter=2 * rim.radius * by_diameter,
        centre_xy=(0.0, 0.0),
        roundness=rim.support,
        line_rms_rel=0.0,
        slices=0,
        problems=(),
    )
    return estimate, table.z, pot


def _pot_hull_unscaled(sfm, object_masks) -> HullMesh:
    """Visual hull of everything on the table in the model's own units (no table plane to clip at)."""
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
    poses = {n: sfm.cam_from_world[n] for n in masks}
    return visual_hull(masks, poses, sfm.intrinsics.matrix, bounds, distance / 400.0, max_grow=4)


def _scale_model(sfm, scale: float, table_z: float) -> None:
    """``X' = scale * (X - table_z e_z)`` applied to the sparse points and the cameras (kept rigid)."""
    shift = np.array([0.0, 0.0, table_z])
    sfm.points = scale * (sfm.points - shift)
    for name, pose in sfm.cam_from_world.items():
        scaled = pose.copy()
        scaled[:3, 3] = scale * (pose[:3, :3] @ shift + pose[:3, 3])
        sfm.cam_from_world[name] = scaled


def _turntable_sfm_options(base: SfmOptions, views: list[TurntableView]) -> SfmOptions:
    """Ring matching (views up to ~45 deg apart) unless set otherwise: far-apart views of a turntable
    share no surface, and their matches come from repeated texture on round objects."""
    from dataclasses import replace

    if base.matching != "auto":
        return base
    step = 360.0 / max(len(views), 1)
    return replace(base, matching="ring", ring_neighbours=max(2, round(45.0 / step)))


def _check_level(
    points: np.ndarray, options: TurntableOptions, quality: list[str]
) -> tuple[np.ndarray, float]:
    """The turntable plane from sparse points below the object; returns the floor plane used (z = 0,
    the frame the pose priors define) after checking that the fitted plane agrees with it."""
    floor = (np.array([0.0, 0.0, 1.0]), 0.0)
    low = points[np.abs(points[:, 2]) < 0.01]
    if len(low) < 30:  # a plain turntable gives few features: nothing to check against, not a fault
        log.info("table plane not checked", sparse_points_near_table=len(low))
        return floor
    normal, offset, inliers = fit_plane_ransac(low, threshold=0.001, iterations=300, seed=0)
    if normal[2] < 0:
        normal, offset = -normal, -offset
    tilt = math.degrees(math.acos(min(1.0, abs(float(normal[2])))))
    height = -offset / normal[2]
    log.info("table plane", tilt_deg=round(tilt, 3), z_mm=round(height * 1e3, 3), inliers=int(inliers.sum()))
    if tilt > options.max_level_tilt_deg or abs(height) > options.max_level_offset_m:
        raise ReconstructionError(
            f"turntable/levelling: the table plane fitted to the model is tilted {tilt:.1f} deg and at "
            f"z = {height * 1e3:.1f} mm, but the pose priors put it at z = 0 (wrong camera pose or angles?)"
        )
    return floor


def _object_bounds(points: np.ndarray, min_z: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """Starting box of the hull: around the sparse points above the table (the hull grows it if needed)."""
    above = points[points[:, 2] > min_z]
    if len(above) >= 10:
        low, high = hull_bounds_from_points(above, margin=0.3)
        low[2] = max(low[2], -0.005)
        return low, high
    # no sparse points on the object: start from a box around the table centre
    return np.array([-0.15, -0.15, -0.005]), np.array([0.15, 0.15, 0.3])


def _colours(hull, images, poses, matrix):
    from host.dense import colour_vertices, vertex_normals

    return colour_vertices(hull.vertices, vertex_normals(hull.vertices, hull.faces), images, poses, matrix)


def _write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None) -> Path:
    import trimesh

    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=colors, process=False)
    mesh.export(path)
    return path


def _pot_rim(masks, poses, intrinsics, options, floor, quality) -> PotFit | None:
    """The pot by its shape (host.pot) in a strict visual hull of everything on the table."""
    bounds = (np.array([-0.15, -0.15, -0.002]), np.array([0.15, 0.15, 0.25]))
    try:
        hull = visual_hull(masks, poses, intrinsics.matrix, bounds, options.pot_voxel_m, floor_plane=floor)
        pot = find_pot(hull)
    except ReconstructionError as error:
        quality.append(f"pot: not found ({error}); no height above the rim")
        return None
    quality += list(pot.problems)
    if pot.foot_z > 0.01:
        quality.append(f"pot: the round part starts {pot.foot_z * 1e3:.0f} mm above the table (not a pot?)")
    prior = options.scale_prior
    if prior.has_pot and abs(pot.top_diameter / prior.pot_diameter_m - 1) > options.max_scale_disagreement:
        quality.append(
            f"pot: rim diameter {pot.top_diameter * 1e3:.1f} mm against the prior's "
            f"{prior.pot_diameter_m * 1e3:.1f} mm"
        )
    return pot


def compare_with_truth(kind: str, traits: dict, truth: dict) -> dict[str, float]:
    """Measured minus true, for the traits the simulator states."""
    out: dict[str, float] = {}
    if kind == "tuber" and "tuber" in truth:
        gt = truth["tuber"]
        out["volume_rel_error"] = traits["volume_m3"] / gt["volume_m3"] - 1.0
        out["area_rel_error"] = traits["surface_area_m2"] / gt["surface_area_m2"] - 1.0
        for i, (measured, true) in enumerate(
            zip(traits["axis_lengths_m"], gt["axis_lengths_m"], strict=True)
        ):
            out[f"axis{i}_error_m"] = measured - true
    if kind == "plant" and "plant" in truth:
        gt = truth["plant"]
        out["height_above_turntable_error_m"] = (
            traits["height_above_turntable_m"] - gt["height_above_turntable_m"]
        )
        if "height_above_rim_m" in traits:
            out["height_above_rim_error_m"] = traits["height_above_rim_m"] - gt["height_above_rim_m"]
        out["width_error_m"] = traits["width_m"] - gt["width_m"]
    return out


def write_simulated_run(
    out_dir: Path,
    scene_name: str = "tuber",
    *,
    seed: int = 0,
    views: int = 24,
    step_deg: float | None = None,
    skip_deg: tuple[float, float] | None = None,
    image_scale: float = 1.0,
    blur_sigma_px: float = 0.0,
    intrinsics_factor: float = 1.0,
    rig: str = "sim-turntable",
    run_id: str | None = None,
    camera_pose: bool = True,
    varied: bool = False,
) -> Path:
    """Render a turntable run of a simulated scene into the recorded-run layout (for tests, benchmarks and
    demos). ``skip_deg`` leaves out views in [a, b); ``blur_sigma_px`` blurs every frame;
    ``intrinsics_factor`` scales the focal lengths written to the metadata (a wrong calibration);
    ``camera_pose=False`` leaves the camera's pose out of the metadata (a rig without pose calibration);
    ``varied=True`` draws the scene's look (colours, light, box, placement) and the camera's place from
    ``seed`` (the robustness bench)."""
    scene, camera, world_to_cam = _simulated_scene(scene_name, seed, varied)
    if image_scale != 1.0:
        camera = _scaled_sim_camera(camera, image_scale)
    run_id = run_id or f"{scene_name}-{seed}-{views}v"
    run_dir = Path(out_dir) / rig / run_id
    (run_dir / "frames").mkdir(parents=True, exist_ok=True)
    step_deg = 360.0 / views if step_deg is None else step_deg
    lines = []
    written = 0
    for step in range(views):
        angle = (step * step_deg) % 360.0
        if skip_deg is not None and skip_deg[0] <= angle < skip_deg[1]:
            continue
        name = _render_sim_frame(run_dir, scene, camera, world_to_cam, angle, step, seed, blur_sigma_px)
        intrinsics = camera.to_dict()
        intrinsics["fx"] *= intrinsics_factor
        intrinsics["fy"] *= intrinsics_factor
        lines.append(
            _sim_frame_record(rig, run_id, step, name, camera, intrinsics, world_to_cam, angle, scene)
        )
        if not camera_pose:
            del lines[-1]["camera_pose"]
        written += 1
    _write_sim_run_index(run_dir, lines, rig, run_id, views, step_deg, written)
    return run_dir


def _scaled_sim_camera(camera, image_scale: float):
    """The simulated camera resampled by ``image_scale`` (pixel centres kept aligned)."""
    from agent.drivers.sim.scene import PinholeCamera

    return PinholeCamera(
        round(camera.width * image_scale),
        round(camera.height * image_scale),
        camera.fx * image_scale,
        camera.fy * image_scale,
        (camera.cx + 0.5) * image_scale - 0.5,
        (camera.cy + 0.5) * image_scale - 0.5,
    )


def _render_sim_frame(
    run_dir: Path, scene, camera, world_to_cam, angle: float, step: int, seed: int, blur_sigma_px: float
) -> str:
    """Render, optionally blur and write one turntable frame; returns its run-relative file name."""
    render = scene.render(
        camera, world_to_cam, turntable_deg=angle, outputs=("color",), noise_seed=seed * 1000 + step
    )
    image = np.array(render.color)
    if blur_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur_sigma_px)
    name = f"frames/cam0_color_{step:04d}.png"
    cv2.imwrite(str(run_dir / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    return name


def _sim_frame_record(
    rig: str, run_id: str, step: int, name: str, camera, intrinsics: dict, world_to_cam, angle: float, scene
) -> dict:
    """The frames.jsonl record of one simulated frame."""
    return {
        "rig": rig,
        "run_id": run_id,
        "camera": "cam0",
        "stream": "color",
        "step": step,
        "sequence": step,
        "file": name,
        "width": camera.width,
        "height": camera.height,
        "dtype": "uint8",
        "encoding": "png",
        "intrinsics": intrinsics,
        "camera_pose": {"world_to_cam": np.asarray(world_to_cam).tolist()},
        "pose": {"turntable_deg": angle},
        "ground_truth": scene.ground_truth(turntable_deg=angle),
    }


def _write_sim_run_index(
    run_dir: Path, lines: list[dict], rig: str, run_id: str, views: int, step_deg: float, written: int
) -> None:
    """Write the simulated run's frames.jsonl and its complete manifest."""
    (run_dir / "frames.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    write_json_atomic(
        run_dir / "manifest.json",
        {
            "rig": rig,
            "run_id": run_id,
            "plan": {"name": "turntable", "views": views, "step_deg": step_deg},
            "status": "complete",
            "expected_frames": written,
            "received_frames": written,
        },
    )


def _simulated_scene(scene_name: str, seed: int, varied: bool):
    """(scene, camera, world_to_cam) of a simulated run: the default look and camera, or both drawn
    from ``seed``."""
    from agent.drivers.sim.scene import default_camera_for, make_scene, varied_camera_for

    if varied:
        return make_scene(scene_name, seed=seed, varied=True), *varied_camera_for(scene_name, seed)
    return make_scene(scene_name, seed=seed), *default_camera_for(scene_name)
