"""The turntable pipeline: a recorded multi-view run in, metric clouds, a mesh and traits out.

``process_turntable_run(run_dir)`` reads ``frames.jsonl`` (colour frames with intrinsics, the camera's
pose at table angle 0 and the commanded table angle), then:

1. masks: the light box is removed (object + turntable feed SfM, the object alone feeds the hull);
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.cloud import fit_plane_ransac, write_ply
from host.dense import hull_bounds_from_points, refine_top_by_photoconsistency, visual_hull
from host.masks import MaskConfig, object_mask, save_mask_overlay
from host.runs import load_run, write_json_atomic
from host.scale import (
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

# what the SfM sees (object and turntable, not the static light box) and what the hull is built from
SCENE_MASK = MaskConfig(
    rules=("not_background",), background_delta_e=12.0, keep_fraction=0.0, fill_holes=True
)
TUBER_OBJECT = MaskConfig(rules=("yellow",), min_b_star=15.0)
# leaves seen edge-on are a pixel or two wide: no opening, or they vanish from the silhouettes
PLANT_OBJECT = MaskConfig(
    rules=("green",),
    open_radius=0,
    close_radius=1,
    keep_fraction=0.0,
    min_area_fraction=0.0001,
    fill_holes=False,
)
POT_OBJECT = MaskConfig(rules=("yellow",), min_b_star=15.0)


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
    tuber_mask: MaskConfig = TUBER_OBJECT
    plant_mask: MaskConfig = PLANT_OBJECT
    pot_mask: MaskConfig = POT_OBJECT
    scene_mask: MaskConfig = SCENE_MASK
    # runs without a camera pose take their scale from this (pot size and/or printed markers)
    scale_prior: ScalePrior = field(default_factory=ScalePrior)
    max_scale_disagreement: float = 0.03  # pot x/y vs z factor, or marker spread: above it, flagged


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
    options = options or TurntableOptions()
    products = Path(products)
    products.mkdir(parents=True, exist_ok=True)
    kind = _detect_kind(views, options)
    quality: list[str] = []
    times: dict[str, float] = {}
    bound = log.bind(pipeline="turntable", kind=kind, views=len(views))

    gap, intrinsics = _check_coverage_and_camera(views, options, quality)

    start = time.perf_counter()
    scene_masks, object_masks = _turntable_masks(views, kind, options, products)
    times["masks"] = time.perf_counter() - start

    posed, prior_poses = _prior_poses(views, options)
    start = time.perf_counter()
    sfm, scale_summary = _turntable_sfm(
        image_root,
        views,
        intrinsics,
        scene_masks,
        object_masks,
        posed,
        prior_poses,
        kind,
        options,
        gap,
        quality,
    )
    times["sfm"] = time.perf_counter() - start
    quality += [f"sfm/{q}" for q in sfm.quality]
    save_sfm_products(sfm, products, "sparse")

    start = time.perf_counter()
    floor = _check_level(sfm.points, options, quality)
    times["levelling"] = time.perf_counter() - start

    start = time.perf_counter()
    hull, inflate = _turntable_hull(sfm, views, object_masks, intrinsics, kind, options, posed, floor)
    times["dense"] = time.perf_counter() - start

    start = time.perf_counter()
    summary: dict[str, Any] = {"kind": kind, "views": len(views), "largest_gap_deg": gap}
    traits = _turntable_traits_and_clouds(
        hull, views, sfm, intrinsics, kind, options, floor, inflate, quality, products
    )
    times["traits"] = time.perf_counter() - start

    _fill_summary(summary, traits, sfm, scale_summary, quality, times, views, kind)
    write_traits({"kind": kind, **traits, "quality": quality}, products)
    write_json_atomic(products / "turntable_summary.json", summary)
    summary["products"] = sorted(str(p.relative_to(products)) for p in products.iterdir())
    bound.info(
        "turntable products",
        quality=len(quality),
        **{k: v for k, v in traits.items() if isinstance(v, float)},
    )
    return summary


def _check_coverage_and_camera(views: list[TurntableView], options: TurntableOptions, quality: list[str]):
    """Largest ring gap (flagged if too wide) and the one camera's intrinsics shared by all views."""
    gap = largest_angle_gap([v.angle_deg for v in views])
    if gap > options.max_angle_gap_deg:
        quality.append(
            f"coverage: {gap:.0f} deg of the ring has no view (> {options.max_angle_gap_deg:.0f}); "
            f"the hull is loose there, volumes and widths are overestimated"
        )
    intrinsics = views[0].intrinsics
    if any(v.intrinsics != intrinsics for v in views):
        raise ReconstructionError("turntable/input: views have different intrinsics (one camera expected)")
    return gap, intrinsics


def _turntable_masks(views: list[TurntableView], kind: str, options: TurntableOptions, products: Path):
    """Scene and object masks of every view; the first view's object mask is saved as an overlay."""
    object_config = options.tuber_mask if kind == "tuber" else options.plant_mask
    scene_masks, object_masks = {}, {}
    for view in views:
        try:
            object_masks[view.name] = object_mask(view.image, object_config)
            scene_masks[view.name] = object_mask(view.image, options.scene_mask) | object_masks[view.name]
        except ReconstructionError as error:
            raise ReconstructionError(f"turntable/masks: {view.name}: {error}") from None
    save_mask_overlay(views[0].image, object_masks[views[0].name], products / "mask_first_view.png")
    return scene_masks, object_masks


def _prior_poses(views: list[TurntableView], options: TurntableOptions):
    """Whether every view carries a camera pose, and the per-view prior poses if so (else a scale prior is required)."""
    posed = all(v.cam_from_world_at_zero is not None for v in views)
    prior = options.scale_prior
    if not posed and not (prior.has_pot or prior.has_markers):
        raise ReconstructionError(
            "turntable/scale: frames carry no camera_pose and no scale prior was given (neither a pot "
            "diameter and height nor a printed marker size): neither metric scale nor the turntable frame "
            "can be recovered from the table angles alone"
        )
    prior_poses = (
        {v.name: turntable_cam_from_table(v.cam_from_world_at_zero, v.angle_deg) for v in views}
        if posed
        else None
    )
    return posed, prior_poses


def _turntable_sfm(
    image_root, views, intrinsics, scene_masks, object_masks, posed, prior_poses, kind, options, gap, quality
):
    """Structure from motion on the views; pose-less runs get their rig refined and are made metric."""
    try:
        sfm = run_sfm(
            image_root,
            [v.name for v in views],
            intrinsics,
            masks=scene_masks,
            prior_poses=prior_poses,
            options=_turntable_sfm_options(options.sfm, views),
            turntable_angles_deg=None if posed else {v.name: v.angle_deg for v in views},
        )
    except ReconstructionError as error:
        if gap > options.max_angle_gap_deg:  # say so: the gap is the likely cause
            raise ReconstructionError(f"{error} [{quality[0]}]") from None
        raise
    scale_summary = None
    if not posed and sfm.turntable_rig.source == "matches":
        # the cameras sit on a rig fitted to few matches (the free model was incomplete)
        _refine_rig(sfm, views, object_masks, kind)
    if not posed:
        scale_summary = _make_metric(sfm, views, options, quality)
    return sfm, scale_summary


def _turntable_hull(sfm, views, object_masks, intrinsics, kind, options, posed, floor):
    """The coloured visual hull of the object (top refined by photo-consistency for tubers), and its inflation."""
    images = {v.name: v.image for v in views}
    # ring order matters to the photo-consistency pairs
    poses = {v.name: sfm.cam_from_world[v.name] for v in views if v.name in sfm.cam_from_world}
    masks_used = {n: object_masks[n] for n in poses}
    voxel = options.tuber_voxel_m if kind == "tuber" else options.plant_voxel_m
    # a freely mapped pose-less model also holds the textured table (markers): its points would blow the
    # box up and the coarse hull pass would miss thin leaves
    bounds = _object_bounds(sfm.points, 0.002 if posed else 0.01)
    inflate = 0.0 if kind == "tuber" else voxel
    misses = 0 if kind == "tuber" else options.plant_tolerated_misses
    hull = visual_hull(
        masks_used,
        poses,
        intrinsics.matrix,
        bounds,
        voxel,
        floor_plane=floor,
        inflate=inflate,
        tolerated_misses=misses,
    )
    if options.refine_top and kind == "tuber":  # thin leaves are no height field
        hull = refine_top_by_photoconsistency(hull, images, poses, intrinsics.matrix)
    hull.colors = _colours(hull, images, poses, intrinsics.matrix)
    return hull, inflate


def _turntable_traits_and_clouds(
    hull, views, sfm, intrinsics, kind, options, floor, inflate, quality, products
):
    """Tuber or plant traits of the hull; writes the mesh (tubers), dense cloud and its three-side plot."""
    if kind == "tuber":
        traits = tuber_traits(hull.vertices, hull.faces)
        _write_mesh(products / "tuber_mesh.ply", hull.vertices, hull.faces, hull.colors)
        cloud_points, cloud_colors = hull.vertices, hull.colors
    else:
        keep = clean_cloud(hull.vertices, None, k=12, std_ratio=3.0, min_cluster_fraction=0.02)
        cloud_points, cloud_colors = hull.vertices[keep], hull.colors[keep]
        traits = plant_traits(cloud_points, base_z=0.0, inflation=inflate)
        traits["height_above_turntable_m"] = traits.pop("height_m")
        rim = _pot_rim(views, sfm, intrinsics, options, floor, quality)
        if rim is not None:
            traits["pot_rim_z_m"] = rim["rim_z_m"]
            traits["pot_top_diameter_m"] = rim["top_diameter_m"]
            traits["height_above_rim_m"] = traits["height_above_turntable_m"] - rim["rim_z_m"]
    write_ply(products / "dense.ply", cloud_points, cloud_colors)
    plot_three_sides(
        cloud_points,
        cloud_colors,
        products / "dense.png",
        title=f"{kind}: visual hull, {len(cloud_points)} points",
    )
    return traits


def _fill_summary(summary, traits, sfm, scale_summary, quality, times, views, kind) -> None:
    """Add traits, SfM, scale, quality, stage times and the truth check (if any) to the run summary."""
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


def _refine_rig(sfm, views, object_masks, kind: str) -> None:
    """Pose-less runs: the rig found from the matches, refined on the object's outlines (few matches
    on weak texture leave its axis degrees off), becomes every view's pose."""
    angles = {v.name: v.angle_deg for v in views if v.name in sfm.cam_from_world}
    masks = {n: object_masks[n] for n in angles}
    if kind == "plant":  # the pot's outline is the cleanest edge there is
        pots = {}
        for view in views:
            if view.name in masks:
                try:
                    pots[view.name] = object_mask(view.image, POT_OBJECT)
                except ReconstructionError:
                    pots[view.name] = np.zeros_like(masks[view.name])
        masks = {n: masks[n] | pots[n] for n in masks}
    rig = refine_rig_by_silhouettes(sfm.turntable_rig, masks, angles, sfm.intrinsics.matrix)
    sfm.turntable_rig = rig
    for name, angle in angles.items():
        sfm.cam_from_world[name] = turntable_cam_from_table(rig.cam_from_table_at_zero, angle)


def _make_metric(sfm, views, options: TurntableOptions, quality: list[str]) -> dict:
    """Scale a pose-less model (turntable frame up to scale, origin at the camera's height) into
    metres with the table top at z = 0, in place: from printed markers when they are seen, else from
    the pot's prior size."""
    prior = options.scale_prior
    matrix = sfm.intrinsics.matrix
    images = {v.name: v.image for v in views}
    axis = turntable_axis_from_centres(
        np.array([camera_centre(sfm.cam_from_world[n]) for n in sfm.registered_names])
    )
    estimate, table_z, problems = None, None, []
    if prior.has_markers:
        try:
            estimate = scale_from_markers(
                images, sfm.cam_from_world, matrix, prior.marker_length_m, prior.marker_dictionary
            )
            corners = np.concatenate(list(estimate.details.pop("corners_model").values()))
            table_z = float(np.median(corners[:, 2]))  # markers lie on the table top
        except ReconstructionError as error:
            problems.append(str(error))
    if estimate is None and prior.has_pot:
        try:
            pot_surface = _pot_hull_unscaled(sfm, views, options)
            estimate = scale_from_object_prior(pot_surface, prior.pot_diameter_m, prior.pot_height_m)
            table_z = estimate.details["table_z_model"]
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
    return {
        **estimate.summary(),
        "table_z_model": table_z,
        "axis_rms_off_circle_rel": axis["rms_off_circle_rel"],
        "problems": problems,
    }


def _pot_hull_unscaled(sfm, views, options: TurntableOptions) -> np.ndarray:
    """Vertices of the pot's visual hull in the model's own units (no table plane to clip it at)."""
    masks = {}
    for view in views:
        if view.name in sfm.cam_from_world:
            try:
                masks[view.name] = _convex_fill(object_mask(view.image, options.pot_mask))
            except ReconstructionError:
                continue
    if len(masks) < 3:
        raise ReconstructionError(f"scale/pot: the pot is found in only {len(masks)} registered views")
    distance = float(np.mean([np.linalg.norm(camera_centre(p)[:2]) for p in sfm.cam_from_world.values()]))
    height = float(np.mean([camera_centre(p)[2] for p in sfm.cam_from_world.values()]))
    # the pot stands on the axis below the cameras: start from a box there, the hull grows it
    bounds = (
        np.array([-0.3, -0.3, -1.2]) * distance + [0, 0, height],
        np.array([0.3, 0.3, 0.0]) * distance + [0, 0, height],
    )
    hull = visual_hull(masks, sfm.cam_from_world, sfm.intrinsics.matrix, bounds, distance / 500.0, max_grow=4)
    return hull.vertices


def _convex_fill(mask: np.ndarray) -> np.ndarray:
    """A pot's outline is convex: its convex hull restores what leaves in front of the rim cut away."""
    mask = np.asarray(mask) > 0
    points = cv2.findNonZero(mask.astype(np.uint8))
    if points is None:
        return mask
    filled = np.zeros(mask.shape, np.uint8)
    cv2.fillConvexPoly(filled, cv2.convexHull(points), 1)
    return filled > 0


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


def _pot_rim(views, sfm, intrinsics, options, floor, quality) -> dict | None:
    """Rim height and diameter of the pot from its visual hull: the rim is where the hull's horizontal
    cross-section is widest (above it the hull narrows into the cone no camera can carve)."""
    masks = {}
    for view in views:
        if view.name not in sfm.cam_from_world:
            continue
        try:
            masks[view.name] = object_mask(view.image, options.pot_mask)
        except ReconstructionError:
            continue
    if len(masks) < 3:
        quality.append("pot: not found in the images (no rim height, plant height is above the table only)")
        return None
    bounds = (np.array([-0.12, -0.12, -0.002]), np.array([0.12, 0.12, 0.2]))
    hull = visual_hull(masks, sfm.cam_from_world, intrinsics.matrix, bounds, 0.002, floor_plane=floor)
    grid = hull.grid
    inside = grid.field > 0
    z = grid.origin[2] + grid.spacing * np.arange(inside.shape[2])
    xy = grid.node_positions().reshape(inside.shape + (3,))[:, :, 0, :2]
    distance = np.linalg.norm(xy, axis=-1)
    radius = np.array(
        [distance[inside[:, :, k]].max() if inside[:, :, k].any() else 0.0 for k in range(len(z))]
    )
    widest = int(np.argmax(radius))
    # sub-node position of the widest slice from the vertices near it
    near = hull.vertices[np.abs(hull.vertices[:, 2] - z[widest]) < 2 * grid.spacing]
    rim_z = float(z[widest])
    if len(near):
        top = near[np.linalg.norm(near[:, :2], axis=1) > 0.97 * radius[widest]]
        if len(top):
            rim_z = float(top[:, 2].max())
    return {"rim_z_m": rim_z, "top_diameter_m": float(2 * radius[widest])}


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
) -> Path:
    """Render a turntable run of a simulated scene into the recorded-run layout (for tests, benchmarks and
    demos). ``skip_deg`` leaves out views in [a, b); ``blur_sigma_px`` blurs every frame;
    ``intrinsics_factor`` scales the focal lengths written to the metadata (a wrong calibration);
    ``camera_pose=False`` leaves the camera's pose out of the metadata (a rig without pose calibration)."""
    from agent.drivers.sim.scene import default_camera_for, make_scene

    scene = make_scene(scene_name, seed=seed)
    camera, world_to_cam = default_camera_for(scene_name)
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
