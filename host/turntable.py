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
pose relative to the table axis is fitted to the matches, refined on the outlines (host.scale) and
fitted together with the table top to the table's outline (host.turntable_table), which gives the
turntable frame up to scale; markers (triangulated) or the pot's rim circle (its visual hull when no
table was fitted) then give the scale (host.turntable_poseless). Without a pose and without a prior the
run is refused ("turntable/scale"). Simulated runs: host.turntable_sim.

Problems that make the result untrustworthy raise ``ReconstructionError`` naming the stage; weaker
ones are listed under ``quality`` in the returned summary (and in ``traits.json``).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.cloud import write_ply
from host.dense import (
    HullMesh,
    field_volume,
    hull_bounds_from_points,
    refine_top_by_photoconsistency,
    visual_hull,
)
from host.masks import MaskConfig, object_mask, save_mask_overlay
from host.pot import PotFit, find_pot
from host.runs import load_run, write_json_atomic
from host.scale import (
    ScalePrior,
)
from host.sfm import (
    Intrinsics,
    SfmOptions,
    run_sfm,
    save_sfm_products,
    turntable_cam_from_table,
)
from host.traits import clean_cloud, plant_traits, plot_three_sides, tuber_traits, write_traits
from host.turntable_checks import (
    check_carved_silhouettes,
    check_outline_edges,
    check_outline_off_edge,
    check_silhouettes,
    check_top_support,
    check_underside,
    check_underside_support,
)
from host.turntable_level import level_or_flag
from host.turntable_masks import learnt_object_masks
from host.turntable_plant_checks import (
    check_sparse_outside_hull,
    check_table_in_hull,
    check_top_in_masks,
    check_wall_above_rim,
)
from host.turntable_poseless import (
    drop_refuted_points,
    fit_table,
    make_metric,
    refine_rig,
    scale_doubt_problems,
)
from host.turntable_sim import write_simulated_run
from host.turntable_top import TopOptions, plant_top
from host.turntable_trait_trust import plant_scopes, trait_trust, width_rim_free
from host.turntable_width import WidthOptions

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
    # the tuber's volume from its hull's field, not its mesh, whose chords cut the hull's ridges
    # (host.dense.field_volume; seed 0, exact masks: -0.60 % -> -0.47 %)
    tuber_field_volume: bool = True
    plant_voxel_m: float = 0.002
    # posed tubers: the hull on the rig's commanded poses where they reproject the free model's tracks
    # as well as its own poses do (host.tuber_poses; seed 3005: volume -0.76 % -> +0.01 %)
    tuber_commanded_poses: bool = True
    refine_top: bool = True
    plant_tolerated_misses: int = 2  # flat leaves vanish from views that see them edge-on
    # the plant's width: its leaf tips placed by the silhouettes the hull carved them from, checked
    width: WidthOptions = field(default_factory=WidthOptions)
    # the posed plant's top where the hull carved a leaf several views lost (host.turntable_top)
    top: TopOptions = field(default_factory=TopOptions)
    max_angle_gap_deg: float = 60.0  # a bigger hole in the ring leaves the hull loose: flagged
    max_level_tilt_deg: float = 2.0
    max_level_offset_m: float = 0.003
    sfm: SfmOptions = field(default_factory=lambda: SfmOptions(pre_blur_sigma_px=1.0))
    scene_mask: MaskConfig = SCENE_MASK
    # runs without a camera pose take their scale from this (pot size and/or printed markers)
    scale_prior: ScalePrior = field(default_factory=ScalePrior)
    max_scale_disagreement: float = 0.03  # pot x/y vs z factor, or marker spread: above it, flagged
    max_pot_foot_gap_m: float = 0.004  # pose-less: the pot's foot vs the table the prior height implies
    # pose-less pot prior: rim diameter vs rim height above the fitted table; 0.1-0.6 % where the scale
    # came within 0.5 % (default plant, seeds 3010, 3011), so a scale off by the 2 % goal shows
    max_pot_scale_spread: float = 0.02
    pot_voxel_m: float = 0.002
    max_filtered_share: float = 0.10  # plant cloud: more removed as outliers than this, flagged
    min_silhouette_iou_tuber: float = 0.93
    # tuber: the band of each view's mask the other views carved away, median view (host.turntable_checks.
    # check_carved_silhouettes; consistent masks 0.000-0.011 px, seed 3256's cut soil patches 0.81 px)
    max_carved_band_px: float = 0.2
    max_underside_gap_m: float = 0.006  # tuber: hull bottom below the lowest sparse point
    max_underside_gap_rel: float = 0.15  # ... or this share of its thickness, whichever is larger
    # resting tuber: an axis that the unsupported underside (the uncarved lip under its belly) may
    # lengthen by more than this is flagged: with the hull's other axis errors (p90 0.3-0.4 mm on the
    # report seeds) it may miss the 1.5 mm goal. 1.0 mm since main's marching-cubes hull: the default
    # tuber (seed 0) reads 0.89 mm of doubt against a true +0.79 mm on that axis (0.6 mm flagged it)
    max_underside_axis_doubt_m: float = 0.0010
    max_top_gap_m: float = 0.001  # hull top above the cap's sparse points (tuning seeds: good <= 0.8 mm)
    top_cap_radius_rel: float = 0.15  # of the object's mean horizontal extent
    min_top_cap_points: int = 10
    # held above the table: the unseen bottom closed by the tuber's own ellipsoid (host.hull_underside);
    # flagged when that removed a deeper cone than this (the deepest closure checked: 15.5 mm on
    # tuning seed 3018, thickness +0.09 mm) or when a second fit puts its lowest point further away
    # than this
    close_underside: bool = True
    max_underside_closure_depth_m: float = 0.016
    # resting: the lip between the belly and the table (the cone the table top clipped) closed the same
    # way, the ellipsoid lowered to touch the table (seeds 3006, 3017: +2 mm of thickness from the lip)
    close_resting_underside: bool = True
    max_underside_closure_doubt_m: float = 0.0010
    # tuber: edge energy 2-4 px outside the mask's lower outline over that on it (a cut-away underside)
    max_outline_edge_ratio: float = 0.3
    # tuber: share of the outline (median view) on flat colour with a strong edge up to 16 px inside
    # it (host.tuber_masks.off_edge_share): the silhouettes, and so the hull, too wide there (seed
    # 3200 before the outline was peeled to the edge: 0.28, +1.7 / +2.0 mm on the long axes)
    max_outline_off_edge_share: float = 0.1
    min_silhouette_iou_plant: float = 0.6
    # runs of these kinds have their views' contrast stretched before SIFT (SfmOptions.
    # normalise_contrast) and, when posed, take their sparse model from the known poses (host.sfm.
    # known_poses): free mapping refused the varied plant seeds (thin leaves, dim light). Tubers keep
    # free mapping aligned to the poses, as before: it maps their texture reliably and is what proves
    # the intrinsics (a 0.7x focal length still triangulates at sub-pixel error with the poses held).
    # Pose-less plants are stretched too: their rig comes from the matches, and a dim scene left too
    # few (fresh seed 3144: 1 view pair, refused; stretched 25 pairs, +0.08 %; the default plant at
    # half size 5 pairs and 6 views under 100 features, flagged; stretched 17 pairs, +0.44 %, trusted)
    known_pose_kinds: tuple[str, ...] = ("plant",)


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
    """The pipeline of the module doc on views already loaded; products are written to ``products``.

    Long on purpose: one straight pass over the stages, each a call into its own module; cut in two,
    each half would take a dozen of the values the stages hand on."""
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
        sfm = _sparse_model(image_root, views, scene_masks, posed, options, quality, kind)
        hull_poses = (
            _tuber_hull_poses(sfm, views)
            if kind == "tuber" and posed and options.tuber_commanded_poses
            else None
        )
    with _timed(times, "masks"):
        object_masks, mask_report, table = _masks_on_final_poses(views, scene_masks, sfm, kind, posed)
        quality += mask_report.problems
        first = next(v for v in views if v.name in object_masks)
        save_mask_overlay(first.image, object_masks[first.name], products / "mask_first_view.png")
    with _timed(times, "sfm"):
        scale_summary, rim = (
            (None, None)
            if posed
            else make_metric(sfm, views, object_masks, options, quality, table, scene_masks)
        )
    quality += [f"sfm/{q}" for q in sfm.quality]
    save_sfm_products(sfm, products, "sparse")
    with _timed(times, "levelling"):
        # pose-less: z = 0 is the table fitted to its outline, which the outline check measures again
        floor = level_or_flag(sfm.points, object_masks, sfm, options, quality, scene_masks)
    # ring order matters to the photo-consistency pairs
    poses = {v.name: sfm.cam_from_world[v.name] for v in views if v.name in sfm.cam_from_world}
    masks_used = {n: object_masks[n] for n in poses}
    images = {v.name: v.image for v in views}
    with _timed(times, "dense"):
        hull = _dense_hull(images, masks_used, poses, sfm, floor, kind, posed, options)
    with _timed(times, "traits"):
        summary: dict[str, Any] = {"kind": kind, "views": len(views), "largest_gap_deg": gap}
        if hull_poses is not None:
            summary["hull_poses"] = hull_poses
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
        if hasattr(mask_report, "snapped_px"):  # tubers (_snap_tuber_outlines)
            summary["masks"]["snapped_px"] = mask_report.snapped_px
            summary["masks"]["peeled_px"] = mask_report.peeled_px
            summary["masks"]["bites"] = getattr(mask_report, "bites", None)
        summary["silhouettes"] = check_silhouettes(
            hull, masks_used, poses, intrinsics, kind, options, quality
        )
        if kind == "plant":
            summary["sparse_outside_hull"] = check_sparse_outside_hull(
                hull, sfm.points, getattr(mask_report, "refuted", None), quality
            )
            if posed:  # the table at z = 0 (pose-less: its own table fit, host.turntable_table)
                summary["table_footprint"] = _check_table_footprint(hull, scene_masks, poses, sfm, quality)
                summary |= plant_top(hull, masks_used, poses, intrinsics.matrix, options, traits, quality)
            else:  # pose-less: the check only (fresh seed 3107: scale +0.01 %, the hull's top 15 mm low,
                # trusted); restoring the top (plant_top) has been measured on posed runs only
                summary["top_in_masks"] = check_top_in_masks(
                    hull.vertices, masks_used, poses, intrinsics.matrix, quality, options.plant_voxel_m
                )
    summary["traits"] = traits
    if scale_summary is not None:  # pose-less: the scale's own doubt carried to the heights
        quality += scale_doubt_problems(traits, scale_summary)
    summary["sfm"] = sfm.summary()
    if scale_summary is not None:
        summary["scale"] = scale_summary
    summary["quality"] = quality
    summary["trustworthy"] = not quality
    # per trait: a flag of one trait leaves the others (host.turntable_trait_trust); pose-less runs keep
    # every flag run-wide (their pot is their scale)
    summary["trait_trust"] = trait_trust(
        traits, quality, plant_scopes(summary) if kind == "plant" and posed else ()
    )
    summary["stage_seconds"] = {k: round(v, 3) for k, v in times.items()}
    truth = views[0].ground_truth
    if truth:
        summary["truth_check"] = compare_with_truth(kind, traits, truth)
    trusted = {name: trust["trustworthy"] for name, trust in summary["trait_trust"].items()}
    write_traits({"kind": kind, **traits, "quality": quality, "trustworthy_traits": trusted}, products)
    write_json_atomic(products / "turntable_summary.json", summary)
    summary["products"] = sorted(str(p.relative_to(products)) for p in products.iterdir())
    bound.info(
        "turntable products",
        quality=len(quality),
        **{k: v for k, v in traits.items() if isinstance(v, float)},
    )
    return summary


def _tuber_hull_poses(sfm, views) -> dict:
    """A posed tuber's poses and points for the masks, the hull and its checks: the commanded ones
    where they explain the free model's tracks as well as its own (host.tuber_poses), in place on
    ``sfm``; returns the summary of the choice."""
    from host.tuber_poses import choose_hull_poses, model_observations

    commanded = {v.name: turntable_cam_from_table(v.cam_from_world_at_zero, v.angle_deg) for v in views}
    choice = choose_hull_poses(
        model_observations(sfm.reconstruction),
        sfm.cam_from_world,
        commanded,
        sfm.intrinsics.matrix,
        sfm.points,
    )
    sfm.cam_from_world, sfm.points = choice.poses, choice.points
    log.info("tuber hull poses", step="sfm", **{k: v for k, v in choice.summary().items() if v is not None})
    return choice.summary()


def _masks_on_final_poses(views, scene_masks, sfm, kind: str, posed: bool):
    """Object masks on the final poses. Pose-less runs: the rig fitted to few matches is refined on
    the outlines of what turns, then fitted together with the table top to the table's outline
    (host.turntable_table); that table bounds the object and seeds the masks' colours (its ring and
    side are not the object)."""
    table = None
    if not posed:
        if sfm.turntable_rig.source in ("matches", "tracks"):  # not a complete free sweep
            refine_rig(sfm, views, scene_masks)
        table = fit_table(sfm, views, scene_masks)
        drop_refuted_points(sfm, views, scene_masks)  # wrong matches the images refute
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
            "outline_edges": check_outline_edges(images, masks, scene_masks, options, quality),
            "outline_off_edge": check_outline_off_edge(images, masks, options, quality),
        }
    else:
        traits, cloud_points, cloud_colors = _plant_results(
            hull, masks, poses, intrinsics, options, floor, summary, quality, rim, products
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


def _sparse_model(image_root, views, scene_masks, posed: bool, options, quality: list[str], kind: str):
    """SfM on the scene masks: posed runs on the commanded angles' poses (triangulated with them for
    ``options.known_pose_kinds``), pose-less ones on a rig fitted to the matches."""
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
            options=_turntable_sfm_options(options.sfm, views, posed, kind in options.known_pose_kinds),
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
    if options.close_underside and kind == "tuber":
        hull = _closed_underside(hull, poses, floor, options.close_resting_underside)
    hull.colors = _colours(hull, images, poses, matrix)
    return hull


def _closed_underside(hull: HullMesh, poses, floor, close_resting: bool = False) -> HullMesh:
    """A tuber held above the table: its unseen bottom (an uncarved cone) closed by the ellipsoid of
    its seen lower half (host.hull_underside); what was done goes to ``hull.notes``."""
    from host.hull_underside import close_unseen_underside

    normal, offset = floor
    closed, report = close_unseen_underside(
        hull, poses, floor_z=float(-offset / normal[2]), close_resting=close_resting
    )
    closed.notes["underside_closure"] = report.summary()
    return closed


def _tuber_results(hull, sfm, masks, poses, options, products: Path, summary: dict, quality: list[str]):
    """(traits, cloud points, cloud colours) of a tuber: its watertight mesh and the checks of its
    bottom and lower outline (host.turntable_checks)."""
    # the mesh cuts the chords of the hull's ridges: the volume from its field (host.dense.field_volume)
    volume = field_volume(hull.grid) if options.tuber_field_volume else None
    traits = tuber_traits(hull.vertices, hull.faces, volume=volume)
    summary["underside"] = check_underside(hull, sfm.points, traits, options, quality)
    summary["underside_closure"] = hull.notes.get("underside_closure")
    summary["underside_support"] = check_underside_support(hull, summary["underside"], options, quality)
    summary["top_support"] = check_top_support(hull, sfm.points, options, quality)
    summary["carved_silhouettes"] = check_carved_silhouettes(
        hull, masks, poses, sfm.intrinsics.matrix, options, quality
    )
    _write_mesh(products / "tuber_mesh.ply", hull.vertices, hull.faces, hull.colors)
    return traits, hull.vertices, hull.colors


def _plant_results(
    hull,
    masks,
    poses,
    intrinsics,
    options,
    floor,
    summary: dict,
    quality: list[str],
    rim: PotFit | None,
    products: Path | None = None,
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
    width_points = cloud_points
    if pot is not None:
        summary["pot"] = pot.summary()
        traits["pot_rim_z_m"] = pot.rim_z
        traits["pot_top_diameter_m"] = pot.top_diameter
        traits["height_above_rim_m"] = traits["height_above_turntable_m"] - pot.rim_z
        above_rim = cloud_points[cloud_points[:, 2] > pot.rim_z + 2 * voxel]
        if len(above_rim) >= 4:  # the plant's width, not the pot's
            width_points = above_rim
    traits["width_m"] = _supported_width(
        width_points, hull, masks, poses, intrinsics, options, summary, quality, products
    )
    if pot is not None:  # whether a wrong rim could move the width (host.turntable_trait_trust)
        summary["width"]["rim_free"] = width_rim_free(cloud_points, width_points)
    return traits, cloud_points, cloud_colors


def _supported_width(
    points, hull, masks, poses, intrinsics, options, summary: dict, quality: list[str], products=None
):
    """The width with its leaf tips placed by the silhouettes, and its own check (host.turntable_width);
    its picture from above in ``products/width.png``."""
    from dataclasses import replace

    from host.turntable_width import plot_width, supported_width

    width_options = replace(options.width, tolerated_misses=options.plant_tolerated_misses)
    report = supported_width(
        points,
        hull.vertices,
        hull.faces,
        options.plant_voxel_m,
        masks,
        poses,
        intrinsics.matrix,
        width_options,
    )
    summary["width"] = report.summary()
    quality += report.problems
    if products is not None:
        plot_width(points, report, Path(products) / "width.png")
    return report.width_m


def _object_masks(views, scene_masks, sfm, kind: str, posed: bool, table=None):
    """Object masks of the registered views, learnt from the run's own geometry and colours
    (host.turntable_masks): for plants everything on the table (pot, soil, plant), for tubers the tuber."""
    poses = {v.name: sfm.cam_from_world[v.name] for v in views if v.name in sfm.cam_from_world}
    try:
        masks, report = learnt_object_masks(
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
    if kind == "tuber":
        _snap_tuber_outlines(views, masks, scene_masks, report, (sfm.points, poses, sfm.intrinsics.matrix))
        if posed:  # bites the other views refute (host.tuber_bites; the posed frame's table at z = 0)
            from host.tuber_bites import judge_deep_growth, mend_bitten_masks

            images = {v.name: v.image for v in views}
            report.bites = mend_bitten_masks(
                images, masks, scene_masks, poses, sfm.intrinsics.matrix, sfm.points
            )
            report.bites["deep_growth_held_share"] = judge_deep_growth(
                report, masks, poses, sfm.intrinsics.matrix, sfm.points
            )
    return masks, report


def _snap_tuber_outlines(views, masks: dict, scene_masks: dict, report, sparse=None) -> None:
    """The tuber's outline peeled in to the image's edge where it lies on flat table a few pixels
    outside it (host.tuber_masks.peel_to_edge: seed 3200), then its lower outline moved out to the
    edge where a shaded underside of the table's colour was left out
    (host.turntable_masks.snap_lower_outline); in place, counted in the report (``report.peeled_px``,
    ``report.snapped_px``: pixels removed and added over all views). ``sparse`` (points, poses,
    camera matrix): the object's points, which keep a soil patch at the outline from being peeled."""
    from host.tuber_masks import object_points_uv, peel_to_edge
    from host.turntable_masks import snap_lower_outline

    images = {v.name: v.image for v in views}
    points_uv = {}
    if sparse is not None:
        points, poses, matrix = sparse
        points_uv = object_points_uv(points, {n: masks[n] for n in poses}, poses, matrix)
    added = peeled = 0
    for name in masks:
        masks[name], removed = peel_to_edge(images[name], masks[name], points_uv=points_uv.get(name))
        masks[name], pixels = snap_lower_outline(images[name], masks[name], scene_masks[name])
        added += pixels
        peeled += removed
    report.snapped_px = added
    report.peeled_px = peeled


def _turntable_sfm_options(
    base: SfmOptions, views: list[TurntableView], posed: bool = False, known_pose_kind: bool = False
) -> SfmOptions:
    """Ring matching (views up to ~45 deg apart) unless set otherwise: far-apart views of a turntable
    share no surface, and their matches come from repeated texture on round objects. A
    ``known_pose_kind`` has its contrast stretched, and a posed run of it is triangulated with its
    poses (host.sfm.known_poses)."""
    from dataclasses import replace

    if known_pose_kind:
        base = replace(base, normalise_contrast=True)
        if posed:
            base = replace(base, triangulate_known_poses=True)
    if base.matching != "auto":
        return base
    step = 360.0 / max(len(views), 1)
    return replace(base, matching="ring", ring_neighbours=max(2, round(45.0 / step)))


def _check_table_footprint(hull, scene_masks, poses, sfm, quality: list[str]) -> dict:
    """Whether the masks hold the table top (host.turntable_plant_checks.check_table_in_hull), the
    table's radius measured on the scene masks at z = 0."""
    from host.turntable_masks import table_radius

    radius = table_radius(scene_masks, poses, sfm.intrinsics.matrix)
    return check_table_in_hull(hull, radius, quality)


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
    quality += check_wall_above_rim(hull, pot)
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
