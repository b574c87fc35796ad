"""``run_sfm``: the stages from images to an aligned, checked sparse model."""

from __future__ import annotations

import math
import shutil
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2  # noqa: F401  (must be imported before pycolmap, see host.sfm)
import numpy as np
import pycolmap
import structlog
from tqdm import tqdm

from agent.errors import ReconstructionError
from host.sfm.checks import check_image_sizes
from host.sfm.colmap import (
    _colmap_warnings_only,
    _extract,
    _features_per_image,
    _map,
    _match,
    _prepared_copies,
    _robust_bundle_adjust,
    _write_masks,
    _write_position_priors,
    verified_pairs,
)
from host.sfm.geometry import camera_centre, similarity_fit, turntable_cam_from_table
from host.sfm.held_focal import HeldPoseFocal, held_pose_focal, held_pose_focal_of_model
from host.sfm.known_poses import drop_poorly_fitting_points, known_pose_model, prior_model
from host.sfm.model import Intrinsics, SfmOptions, SfmResult, Similarity
from host.sfm.rig_adjust import model_on_adjusted_rig, rig_adjustment_problems

log = structlog.get_logger()


def run_sfm(
    image_dir: Path,
    image_names: Sequence[str],
    intrinsics: Intrinsics,
    *,
    masks: Mapping[str, np.ndarray] | None = None,
    prior_poses: Mapping[str, np.ndarray] | None = None,
    options: SfmOptions | None = None,
    work_dir: Path | None = None,
    turntable_angles_deg: Mapping[str, float] | None = None,
    pair_angles_deg: Mapping[str, float] | None = None,
) -> SfmResult:
    """Reconstruct cameras and sparse points from ``image_names`` (files in ``image_dir``).

    ``image_names`` should be in capture (angle) order when ring matching is used. ``masks`` maps an
    image name to a boolean/uint8 mask (non-zero = object). ``prior_poses`` maps names to the
    ``cam_from_world`` poses expected in the target frame (e.g. from turntable angles and the camera's
    pose at angle 0): their centres become position priors of the mapping and the model is aligned to
    them. When free mapping does not fit the priors (weak texture lets it drift round the ring), the
    model is rebuilt from the priors: points triangulated with the prior poses, then a robust bundle
    adjustment of poses and points, checked against the priors again.

    ``turntable_angles_deg`` (without ``prior_poses``): the table angle of every view of a turntable
    sweep whose camera pose is unknown. The camera's pose relative to the axis is then fitted to the
    verified matches (host.scale.turntable_rig_from_matches) and serves as the pose prior: the model
    comes out in the turntable frame (z = axis, origin on the axis at the camera's height) in nominal
    units (camera 0.5 from the axis), to be scaled by the caller.

    ``pair_angles_deg``: the angle of every view around the object (a ring or sweep whose poses are
    not otherwise used), only to choose the pairs to match: views up to ``options.angle_window_deg``
    apart (``matching="auto"`` or ``"angles"``). ``turntable_angles_deg`` serve for that too.

    Raises ``ReconstructionError`` (naming the stage) when the model cannot be trusted; softer problems
    are listed in ``result.quality``.
    """
    options = options or SfmOptions()
    if turntable_angles_deg is not None and not prior_poses and options.poseless_num_threads:
        options = replace(options, num_threads=options.poseless_num_threads)
    names = list(image_names)
    _check_inputs(Path(image_dir), names, intrinsics)
    pair_angles = _pair_angles(names, pair_angles_deg or turntable_angles_deg)
    if options.matching == "angles" and pair_angles is None:
        raise ReconstructionError('sfm/input: matching "angles" needs the angle of every view')
    owns_work_dir = work_dir is None
    work_dir = Path(tempfile.mkdtemp(prefix="phenorig-sfm-")) if work_dir is None else Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    state = _Run(
        image_dir=Path(image_dir),
        names=names,
        intrinsics=intrinsics,
        options=options,
        work_dir=work_dir,
        angles=turntable_angles_deg,
        prior_poses=dict(prior_poses) if prior_poses else None,
        pair_angles=pair_angles,
        log=log.bind(stage="sfm", images=len(names)),
    )
    try:
        with _colmap_warnings_only(), tqdm(total=4, desc="sfm", unit="stage", leave=False) as progress:
            for name, stage in (
                ("features", lambda: _stage_features(state, masks)),
                ("matching", lambda: _stage_matching(state)),
                ("mapping", lambda: _stage_mapping(state)),
                ("alignment", lambda: _stage_alignment(state)),
            ):
                progress.set_postfix_str(name)
                start, cpu = time.perf_counter(), time.process_time()
                stage()
                state.times[name] = time.perf_counter() - start
                state.cpu_times[name] = time.process_time() - cpu
                progress.update()
        if state.image_dir != Path(image_dir):  # points coloured from the views as shot, not as prepared
            state.model.extract_colors_for_all_images(str(image_dir))
        result = _result(
            state.model,
            intrinsics,
            names,
            state.features,
            state.alignment,
            state.quality,
            state.times,
        )
        result.turntable_rig = state.rig
        result.rig_adjustment = state.rig_adjustment
        result.held_pose_focal = state.held_pose_focal
        result.notes = state.notes
        result.stage_cpu_seconds = state.cpu_times
        return result
    finally:
        if owns_work_dir:
            shutil.rmtree(work_dir, ignore_errors=True)


@dataclass
class _Run:
    """What the stages of one ``run_sfm`` share and hand on."""

    image_dir: Path
    names: list[str]
    intrinsics: Intrinsics
    options: SfmOptions
    work_dir: Path
    angles: Mapping[str, float] | None
    prior_poses: dict[str, np.ndarray] | None
    log: Any
    pair_angles: dict[str, float] | None = None
    times: dict[str, float] = field(default_factory=dict)
    cpu_times: dict[str, float] = field(default_factory=dict)
    quality: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    features: dict[str, int] = field(default_factory=dict)
    mode: str = ""
    rig: Any = None
    model: pycolmap.Reconstruction | None = None
    registered: dict[str, int] = field(default_factory=dict)
    alignment: Similarity | None = None
    rig_adjustment: dict = field(default_factory=dict)
    held_pose_focal: dict = field(default_factory=dict)

    @property
    def database(self) -> Path:
        return self.work_dir / "database.db"

    @property
    def prior_centres(self) -> dict[str, np.ndarray] | None:
        if not self.prior_poses:
            return None
        return {n: camera_centre(np.asarray(p)) for n, p in self.prior_poses.items()}

    def use_rig(self, rig) -> None:
        self.rig = rig
        self.prior_poses = _rig_poses(rig, self.angles, self.names)


def _check_inputs(image_dir: Path, names: list[str], intrinsics: Intrinsics) -> None:
    if len(names) < 3:
        raise ReconstructionError(f"sfm/input: need at least 3 images, got {len(names)}")
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise ReconstructionError(f"sfm/input: images not found in {image_dir}: {missing[:5]}")
    check_image_sizes(image_dir, names, intrinsics)


def _pair_angles(names: list[str], angles: Mapping[str, float] | None) -> dict[str, float] | None:
    if angles is None:
        return None
    missing = [n for n in names if n not in angles]
    if missing:
        raise ReconstructionError(f"sfm/input: no angle for {len(missing)} view(s): {missing[:5]}")
    values = {n: float(angles[n]) for n in names}
    bad = [n for n, a in values.items() if not math.isfinite(a)]
    if bad:
        raise ReconstructionError(f"sfm/input: the angle of {bad[:5]} is not a finite number")
    return values


def _stage_features(state: _Run, masks: Mapping[str, np.ndarray] | None) -> None:
    options, names = state.options, state.names
    if state.database.exists():
        state.database.unlink()
    if options.pre_blur_sigma_px > 0 or options.normalise_contrast:
        state.image_dir = _prepared_copies(
            state.image_dir,
            names,
            state.work_dir / "images",
            options.pre_blur_sigma_px,
            options.normalise_contrast,
            masks,
        )
    mask_dir = None
    if masks:
        mask_dir = state.work_dir / "masks"
        _write_masks(masks, mask_dir)
    _extract(state.database, state.image_dir, names, state.intrinsics, mask_dir, options)
    state.features = _features_per_image(state.database)
    if state.prior_centres and options.use_prior_positions:
        _write_position_priors(state.database, state.prior_centres, options.prior_sigma_m)
    weak = sorted(n for n in names if state.features.get(n, 0) < options.min_features_per_image)
    if weak:
        state.quality.append(
            f"features: {len(weak)} image(s) with < {options.min_features_per_image} "
            f"features (blur or empty mask?): {weak[:6]}"
        )
    if len(weak) > len(names) * (1.0 - options.min_registered_fraction):
        raise ReconstructionError(
            f"sfm/features: {len(weak)} of {len(names)} images have fewer than "
            f"{options.min_features_per_image} SIFT features (blurred, dark or masked out)"
        )


def _stage_matching(state: _Run) -> None:
    state.mode = _match(state.database, state.names, state.work_dir, state.options, state.pair_angles)
    if state.angles and not state.prior_poses:
        # no position priors in the mapping: a rig a degree off would bend the model towards it
        state.use_rig(_rig_from_database(state.database, state.angles, state.intrinsics, state.options))


def _stage_mapping(state: _Run) -> None:
    if state.prior_poses and state.angles is None and state.options.triangulate_known_poses:
        state.model = known_pose_model(
            state.database, state.image_dir, state.work_dir, state.prior_poses, state.options
        )
        _check_registration(state)
        return
    _stage_free_mapping(state)


def _stage_free_mapping(state: _Run) -> None:
    options, names = state.options, state.names
    with_priors = bool(state.prior_centres) and options.use_prior_positions and state.rig is None
    model = _map(state.database, state.image_dir, state.work_dir, options, with_priors=with_priors)
    if model is not None and options.robust_final_ba:
        model = _final_bundle_adjust(state, model, with_priors)
    match_rig = state.rig
    if (
        state.rig is not None
        and model is not None
        and model.num_reg_images() >= options.min_registered_fraction * len(names)
    ):
        # pose-less sweep mapped freely: its own cameras tell the rig better than the matches
        state.use_rig(_rig_from_model(model, state.angles, state.rig))
    free_problem, contradicts = _model_problem(model, names, state.prior_centres, options)
    if contradicts and state.rig is not match_rig:
        # a free model that is no turntable sweep (bent round the ring): back to the rig from the
        # matches, the points triangulated with its poses
        state.log.warning(
            "free model is no turntable sweep; using the rig from the matches", problem=free_problem
        )
        state.use_rig(match_rig)
        contradicts = False
    if contradicts and not _posed(state):
        # a complete model that disagrees with the priors: the images and the metadata cannot
        # both be right (two-view checks cannot tell a wrong focal length on a turntable)
        raise ReconstructionError(
            f"sfm/alignment: {free_problem}: wrong intrinsics, wrong camera "
            f"pose, wrong table angles, or a model bent by a gap in the ring"
        )
    held_checked = False
    if free_problem and state.prior_poses:
        # posed and contradicted: a weakly textured ring the free model bent (tuber 3464: 84-218
        # features a view, most pairs explained by a homography, 24 cameras 38-52 mm rms off the
        # priors) or a calibration or pose that is wrong, which the matches on the commanded poses tell
        model = _rebuild_from_priors(state, free_problem, contradicted=contradicts)
        held_checked = _posed(state)
    elif free_problem:
        raise ReconstructionError(f"sfm/mapping: {free_problem}")
    if model is None or model.num_reg_images() == 0:
        raise ReconstructionError("sfm/mapping: no model was built (too few matches between views?)")
    if _posed(state) and state.options.check_held_pose_focal and not held_checked:
        _check_held_pose_focal(state)
    state.model = model
    _check_registration(state)


def _final_bundle_adjust(
    state: _Run, model: pycolmap.Reconstruction, with_priors: bool
) -> pycolmap.Reconstruction:
    """The robust bundle adjustment of the mapped model; when the priors were in the mapping and the
    adjusted model has left them, the mapped model adjusted again with them kept: a weakly textured
    ring (varied tuber 3019, ~550 points) relaxes into a saddle without them (5.8 mm rms off the
    priors, refused), and stays on them with them (1.25 mm). Whether the calibration belongs to the
    views is checked on the commanded poses afterwards (``_check_held_pose_focal``)."""
    mapped = pycolmap.Reconstruction(model) if with_priors else None
    _robust_bundle_adjust(model, state.options)
    if mapped is None:
        return model
    problem, contradicts = _model_problem(model, state.names, state.prior_centres, state.options)
    if not contradicts:
        return model
    state.log.warning("adjusted model left the pose priors; adjusting with them kept", problem=problem)
    _robust_bundle_adjust(mapped, state.options, state.database)
    return mapped


def _posed(state: _Run) -> bool:
    """Whether the run's poses are commanded (posed turntable or ring), not fitted to the matches."""
    return bool(state.prior_poses) and state.angles is None and state.rig is None


def _check_held_pose_focal(state: _Run, on_poses: pycolmap.Reconstruction | None = None) -> HeldPoseFocal:
    """Refuses a calibration the views contradict and flags one they doubt, with every camera held at
    its commanded pose (host.sfm.held_focal: right calibrations read within 0.51 % on the tubers
    measured, wrong ones ask for the true focal length within 0.75 %). ``on_poses``: the matches
    already triangulated on those poses (else triangulated here)."""
    options = state.options
    if on_poses is None:
        held = held_pose_focal(state.database, state.image_dir, state.work_dir, state.prior_poses, options)
    else:
        held = held_pose_focal_of_model(on_poses, options)
    state.held_pose_focal = held.summary()
    error = held.ratio - 1.0
    if not math.isfinite(error):
        state.quality.append(
            f"intrinsics: only {held.points - held.dropped} points fit the commanded poses: the focal "
            f"length could not be checked on them"
        )
    elif held.least_error > options.max_focal_disagreement:
        raise ReconstructionError(
            f"sfm/intrinsics: with the cameras held at their commanded poses the views want a focal length "
            f"{held.ratio:.3f}x (+-{held.precision:.1%}) the calibrated one (more than "
            f"{options.max_focal_disagreement:.0%} off): wrong intrinsics, or a camera pose or table angles "
            f"that do not belong to these frames"
        )
    elif held.least_error > options.max_held_focal_error:
        state.quality.append(
            f"intrinsics: with the cameras held at their commanded poses the views want a focal length "
            f"{held.ratio:.4f}x (+-{held.precision:.1%}) the calibrated one (more than "
            f"{options.max_held_focal_error:.1%} off: sizes scale with it): calibration or camera pose in doubt"
        )
    elif abs(error) > options.max_held_focal_error:
        # the views leave the focal length loose (short tracks, a far small object): the ratio's own
        # two standard errors reach the calibrated one, so it is no evidence against it
        state.notes.append(
            f"intrinsics: with the cameras held at their commanded poses the views fix the focal length "
            f"only to +-{held.precision:.1%} ({held.ratio:.3f}x): the calibration is not checked to "
            f"{options.max_held_focal_error:.0%}"
        )
    return held


def _rebuild_from_priors(
    state: _Run, free_problem: str, contradicted: bool = False
) -> pycolmap.Reconstruction:
    state.log.warning("free mapping rejected; rebuilding from the pose priors", problem=free_problem)
    if state.rig is not None and state.options.adjust_rig_on_tracks:
        model = _model_on_adjusted_rig(state)
    else:  # poses stay at the priors: a pose BA on a weakly linked ring bends it again
        model = prior_model(
            state.database,
            state.image_dir,
            state.work_dir,
            state.prior_poses,
            state.options.seed,
            state.options.num_threads,
        )
    held = _check_held_pose_focal(state, model) if _posed(state) else None
    triangulated = model.num_points3D()
    error = model.compute_mean_reprojection_error() if triangulated else math.inf
    dropped = 0
    if error > state.options.max_mean_reprojection_px:
        # wrong matches cannot pull the held cameras, they only leave points that fit badly: dropped,
        # unless they are most of the points (then the priors are wrong)
        dropped = drop_poorly_fitting_points(model, state.options.known_pose_max_point_error_px)
        if triangulated and dropped <= 0.5 * triangulated:
            error = model.compute_mean_reprojection_error() if model.num_points3D() else math.inf
    if error > state.options.max_mean_reprojection_px:
        raise ReconstructionError(
            f"sfm/mapping: free SfM failed ({free_problem}) and the matches do not fit the pose "
            f"priors either ({error:.2f} px mean reprojection error, {dropped} of {triangulated} "
            f"points off by > {state.options.known_pose_max_point_error_px} px): wrong intrinsics, "
            f"camera pose or table angles"
        )
    rebuilt = f"mapping: free SfM rejected ({free_problem}); points triangulated with the cameras at their pose priors"
    if (
        state.rig_adjustment
    ):  # pose-less: the rig adjusted on the tracks is the designed path, its figures judge it
        state.notes.append(rebuilt.replace("their pose priors", "the rig adjusted on the tracks"))
        state.quality += rig_adjustment_problems(state.rig_adjustment)
    elif contradicted and held is not None and _held_pose_evidence(held, state.options):
        # posed, the free model bent but complete: the views confirm the calibration on the commanded
        # poses and nearly all their matches fit them, so the bent model is the one not to trust
        state.notes.append(rebuilt + f" (they confirm them: {held.summary()})")
    else:  # posed: the cameras were held where the plan put them, the views did not confirm it
        state.quality.append(rebuilt)
    return model


def _held_pose_evidence(held: HeldPoseFocal, options: SfmOptions) -> bool:
    """Whether the matches on the commanded poses confirm them: the focal length they ask for within
    ``max_held_focal_error`` and at most ``max_held_dropped_share`` of their points fitting badly
    (tuber 3464 on its commanded poses: 2.5 %; its angles 3 % off: 9 %, shuffled in pairs: 25 %,
    the camera 5 mm sideways: 19 %)."""
    return (
        math.isfinite(held.ratio)
        and abs(held.ratio - 1.0) <= options.max_held_focal_error
        and held.dropped_share <= options.max_held_dropped_share
    )


def _model_on_adjusted_rig(state: _Run) -> pycolmap.Reconstruction:
    """A pose-less sweep's tracks triangulated on its rig, the rig adjusted on them (host.sfm.rig_adjust:
    three unknowns for all the poses, no ring to bend) and the tracks triangulated again on it."""

    def triangulate(rig) -> pycolmap.Reconstruction:
        poses = _rig_poses(rig, state.angles, state.names)
        return prior_model(
            state.database,
            state.image_dir,
            state.work_dir,
            poses,
            state.options.seed,
            state.options.num_threads,
        )

    rig, model, figures = model_on_adjusted_rig(state.rig, triangulate, state.angles)
    state.use_rig(rig)
    state.rig_adjustment = figures
    return model


def _check_registration(state: _Run) -> None:
    model, names, options = state.model, state.names, state.options
    state.registered = {model.images[i].name: i for i in model.reg_image_ids()}
    registered = state.registered
    state.log.info(
        "sfm model",
        matching=state.mode,
        registered=len(registered),
        points=model.num_points3D(),
        reprojection_px=round(model.compute_mean_reprojection_error(), 3),
    )
    if len(registered) / len(names) < options.min_registered_fraction:
        raise ReconstructionError(
            f"sfm/mapping: only {len(registered)} of {len(names)} images registered "
            f"(need {options.min_registered_fraction:.0%})"
        )
    if len(registered) < len(names):
        state.quality.append(
            f"mapping: {len(names) - len(registered)} image(s) not registered: "
            f"{[n for n in names if n not in registered][:6]}"
        )
    reprojection = model.compute_mean_reprojection_error()
    if reprojection > options.max_mean_reprojection_px:
        state.quality.append(
            f"mapping: mean reprojection error {reprojection:.2f} px > "
            f"{options.max_mean_reprojection_px} px (wrong intrinsics?)"
        )
    points = model.num_points3D()
    if points < options.min_points and state.rig_adjustment and points >= options.min_points_on_rig:
        state.quality.append(
            f"mapping: only {points} 3D points triangulated (< {options.min_points}): the rig adjusted on "
            f"their tracks holds the poses, but they bound and seed the object's masks thinly"
        )
    elif points < options.min_points:
        raise ReconstructionError(f"sfm/mapping: only {points} 3D points triangulated")


def _stage_alignment(state: _Run) -> None:
    if state.prior_centres:
        state.alignment = _align_to_priors(state.model, state.registered, state.prior_centres, state.options)


def _rig_poses(rig, angles_deg: Mapping[str, float], names: Sequence[str]) -> dict[str, np.ndarray]:
    return {n: turntable_cam_from_table(rig.cam_from_table_at_zero, angles_deg[n]) for n in names}


def _rig_from_model(model: pycolmap.Reconstruction, angles_deg: Mapping[str, float], previous):
    from host.scale import turntable_rig_from_poses

    return turntable_rig_from_poses(_registered_poses(model), angles_deg, previous.distance, previous)


def _registered_poses(model: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """4x4 cam_from_world of every registered image, by name."""
    poses = {}
    for image_id in model.reg_image_ids():
        image = model.images[image_id]
        pose = np.eye(4)
        pose[:3, :] = image.cam_from_world().matrix()
        poses[image.name] = pose
    return poses


def _rig_from_database(
    database: Path, angles_deg: Mapping[str, float], intrinsics: Intrinsics, options: SfmOptions
):
    """The turntable rig fitted to the verified inlier matches of every matched pair."""
    from host.scale import turntable_rig_from_matches

    pairs = []
    with pycolmap.Database.open(database) as db:
        images = {image.image_id: image.name for image in db.read_all_images()}
        keypoints = {i: db.read_keypoints(i)[:, :2].astype(np.float64) for i in images}
        for first, second, inliers in verified_pairs(db, sorted(images), min_inliers=15):
            delta = float(angles_deg[images[second]]) - float(angles_deg[images[first]])
            pairs.append((delta, keypoints[first][inliers[:, 0]], keypoints[second][inliers[:, 1]]))
    # COLMAP keypoints put pixel centres at +0.5, as do the database intrinsics
    matrix = intrinsics.matrix.copy()
    matrix[0, 2] += 0.5
    matrix[1, 2] += 0.5
    return turntable_rig_from_matches(pairs, matrix, seed=options.seed)


def _model_problem(model, names, prior_centres, options) -> tuple[str | None, bool]:
    """Why a freely mapped model cannot be used (None when it can), and whether it is complete but
    contradicts the pose priors (rather than merely incomplete, which the priors can make up for)."""
    if model is None:
        return "no initial image pair found", False
    registered = {model.images[i].name: i for i in model.reg_image_ids()}
    if len(registered) < options.min_registered_fraction * len(names):
        return f"only {len(registered)} of {len(names)} images registered", False
    if not prior_centres:
        return None, False
    common = [n for n in registered if n in prior_centres]
    if len(common) < 3:
        return "fewer than 3 registered images have pose priors", False
    estimated = np.array([model.images[registered[n]].projection_center() for n in common])
    expected = np.array([prior_centres[n] for n in common])
    fit = similarity_fit(estimated, expected)
    radius = float(np.linalg.norm(expected - expected.mean(axis=0), axis=1).mean())
    if fit.rms > options.max_prior_residual_fraction * radius:
        return (
            f"the {len(common)} freely registered cameras are off the pose priors by "
            f"{fit.rms * 1e3:.1f} mm rms ({fit.rms / radius:.1%} of the ring radius)"
        ), True
    return None, False


def _align_to_priors(
    model: pycolmap.Reconstruction,
    registered: Mapping[str, int],
    prior_centres: Mapping[str, np.ndarray],
    options: SfmOptions,
) -> Similarity:
    names = [n for n in registered if n in prior_centres]
    if len(names) < 3:
        raise ReconstructionError(f"sfm/alignment: only {len(names)} registered images have pose priors")
    estimated = np.array([model.images[registered[n]].projection_center() for n in names])
    expected = np.array([np.asarray(prior_centres[n], dtype=np.float64) for n in names])
    fit = similarity_fit(estimated, expected)
    distance = float(np.linalg.norm(expected - expected.mean(axis=0), axis=1).mean())
    if distance <= 0:
        raise ReconstructionError("sfm/alignment: the prior camera centres coincide")
    log.info(
        "sfm prior alignment",
        scale=round(fit.scale, 5),
        rms_mm=round(fit.rms * 1e3, 3),
        max_mm=round(float(fit.residuals.max()) * 1e3, 3),
    )
    if fit.rms > options.max_prior_residual_fraction * distance:
        raise ReconstructionError(
            f"sfm/alignment: reconstructed cameras do not fit the turntable pose priors (rms "
            f"{fit.rms * 1e3:.1f} mm = {fit.rms / distance:.1%} of the {distance * 1e3:.0f} mm ring radius; "
            f"wrong intrinsics, wrong angles or a broken model)"
        )
    model.transform(fit.as_sim3d())
    return fit


def _result(
    model: pycolmap.Reconstruction,
    intrinsics: Intrinsics,
    names: list[str],
    features: dict[str, int],
    alignment: Similarity | None,
    quality: list[str],
    times: dict[str, float],
) -> SfmResult:
    poses = _registered_poses(model)
    ids = list(model.points3D.keys())
    points = np.array([model.points3D[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
    colors = np.array([model.points3D[i].color for i in ids], dtype=np.uint8).reshape(-1, 3)
    return SfmResult(
        reconstruction=model,
        intrinsics=intrinsics,
        image_names=names,
        cam_from_world=poses,
        points=points,
        colors=colors,
        mean_reprojection_px=float(model.compute_mean_reprojection_error()),
        mean_track_length=float(model.compute_mean_track_length()),
        features_per_image=features,
        alignment=alignment,
        quality=quality,
        stage_seconds=times,
    )
