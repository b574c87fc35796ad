"""The pycolmap steps: features (with masks), matching (exhaustive or ring), mapping, robust bundle adjustment."""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2  # noqa: F401  (must be imported before pycolmap, see host.sfm)
import numpy as np
import pycolmap
import structlog

from agent.errors import ReconstructionError
from host.sfm.model import Intrinsics, SfmOptions

log = structlog.get_logger()


def ring_pairs(names: Sequence[str], neighbours: int) -> list[tuple[str, str]]:
    """Pairs of views up to ``neighbours`` steps apart around a closed ring (names in angle order)."""
    count = len(names)
    pairs = set()
    for i in range(count):
        for step in range(1, min(neighbours, count // 2) + 1):
            j = (i + step) % count
            pairs.add((min(i, j), max(i, j)))
    return [(names[i], names[j]) for i, j in sorted(pairs)]


def angle_pairs(
    angles_deg: Mapping[str, float], window_deg: float, min_partners: int = 2
) -> list[tuple[str, str]]:
    """Pairs of views whose angles around the object differ by at most ``window_deg`` (wrapping at
    360, so the loop closes), plus each view's ``min_partners`` nearest views whatever their distance
    (a gap in the sweep must not cut a view off). Views far apart share no surface on a turntable:
    matching them costs time and only adds matches on repeated texture."""
    names = list(angles_deg)
    angles = np.array([float(angles_deg[n]) for n in names])
    difference = np.abs((angles[:, None] - angles[None, :] + 180.0) % 360.0 - 180.0)
    np.fill_diagonal(difference, np.inf)
    chosen = set()
    for i in range(len(names)):
        nearest = np.argsort(difference[i], kind="stable")[:min_partners]
        for j in set(np.flatnonzero(difference[i] <= window_deg)) | set(nearest.tolist()):
            chosen.add((min(i, int(j)), max(i, int(j))))
    return [(names[i], names[j]) for i, j in sorted(chosen)]


@contextlib.contextmanager
def _colmap_warnings_only():
    # COLMAP logs every registration and BA step at INFO; our own log says what matters
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 1
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def _pycolmap_device() -> pycolmap.Device:
    return pycolmap.Device.cpu


def _prepared_copies(
    image_dir: Path,
    names: list[str],
    target: Path,
    sigma: float,
    stretch: bool = False,
    masks: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Copies of the views as SIFT should see them: blurred by ``sigma`` (> 0) and, with ``stretch``,
    their grey levels inside their mask (if any) stretched to 0-255 (``stretch_contrast``)."""
    for name in names:
        image = cv2.imread(str(image_dir / name), cv2.IMREAD_COLOR)
        if image is None:
            raise ReconstructionError(f"sfm/input: cannot read {image_dir / name}")
        if sigma > 0:
            image = cv2.GaussianBlur(image, (0, 0), sigma)
        if stretch:
            mask = (masks or {}).get(name)
            image = stretch_contrast(image, None if mask is None else np.asarray(mask) > 0)
        out = target / name
        out.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out), image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    return target


def stretch_contrast(image: np.ndarray, mask: np.ndarray | None, percentiles=(1.0, 99.0)) -> np.ndarray:
    """The grey image SIFT sees (COLMAP reads views as grey), its 1st-99th percentile inside ``mask``
    mapped linearly to 0-255. Grey, not colour: a colour stretch clips the dominant channel (the green
    of leaves) and flattens the very texture it should bring out. A range already wider is kept."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    usable = mask is not None and mask.shape == grey.shape and mask.any()
    low, high = np.percentile(grey[mask] if usable else grey, percentiles)
    gain = 255.0 / max(float(high - low), 8.0)  # a flat view is not blown up into noise
    if gain <= 1.0:
        return grey
    return np.clip((grey.astype(np.float32) - low) * gain, 0, 255).astype(np.uint8)


def _write_masks(masks: Mapping[str, np.ndarray], mask_dir: Path) -> None:
    # COLMAP reads <mask_path>/<image name>.png; zero pixels get no features
    for name, mask in masks.items():
        target = mask_dir / f"{name}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(target), (np.asarray(mask) > 0).astype(np.uint8) * 255):
            raise ReconstructionError(f"features: could not write mask {target}")


def _extract(
    database: Path,
    image_dir: Path,
    names: list[str],
    intrinsics: Intrinsics,
    mask_dir: Path | None,
    options: SfmOptions,
) -> None:
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    # COLMAP puts pixel centres at +0.5 (OpenCV, and our Intrinsics, at integers)
    reader.camera_params = f"{intrinsics.fx},{intrinsics.fy},{intrinsics.cx + 0.5},{intrinsics.cy + 0.5}"
    if mask_dir is not None:
        reader.mask_path = str(mask_dir)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.num_threads
    extraction.max_image_size = options.max_image_size
    extraction.sift.max_num_features = options.max_num_features
    extraction.sift.peak_threshold = options.peak_threshold
    extraction.sift.first_octave = options.first_octave
    extraction.sift.estimate_affine_shape = options.estimate_affine_shape
    pycolmap.extract_features(
        database,
        image_dir,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=_pycolmap_device(),
    )


def matching_mode(options: SfmOptions, count: int, angles_known: bool) -> str:
    """The matching mode "auto" stands for: by angles when the views' angles are known, else
    exhaustive up to ``exhaustive_up_to`` views and ring (in name order) above."""
    if options.matching != "auto":
        return options.matching
    if angles_known:
        return "angles"
    return "exhaustive" if count <= options.exhaustive_up_to else "ring"


def _match(
    database: Path,
    names: list[str],
    work_dir: Path,
    options: SfmOptions,
    angles_deg: Mapping[str, float] | None = None,
) -> str:
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = options.seed
    # on a turntable the outlines of round things (table, pot, rim) stay put in the image while the
    # object turns; matches that do not move would pull the model towards "no motion"
    verification.filter_stationary_matches = options.filter_stationary_matches
    verification.stationary_matches_max_error = options.stationary_max_px
    mode = matching_mode(options, len(names), angles_deg is not None)
    if mode == "exhaustive":
        pycolmap.match_exhaustive(
            database, matching_options=matching, verification_options=verification, device=_pycolmap_device()
        )
    elif mode in ("ring", "angles"):
        if mode == "ring":
            pairs = ring_pairs(names, options.ring_neighbours)
        elif angles_deg is None:
            raise ValueError('matching "angles" needs the angles of the views')
        else:
            pairs = angle_pairs({n: angles_deg[n] for n in names}, options.angle_window_deg)
        pairs_file = work_dir / "pairs.txt"
        pairs_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pairs_file)
        pycolmap.match_image_pairs(
            database,
            matching_options=matching,
            pairing_options=pairing,
            verification_options=verification,
            device=_pycolmap_device(),
        )
    else:
        raise ValueError(f"unknown matching mode {options.matching!r}")
    return mode


def _write_position_priors(database: Path, centres: Mapping[str, np.ndarray], sigma: float) -> None:
    with pycolmap.Database.open(database) as db:
        for image in db.read_all_images():
            if image.name not in centres:
                continue
            prior = pycolmap.PosePrior()
            prior.corr_data_id = image.data_id
            prior.position = np.asarray(centres[image.name], dtype=np.float64)
            prior.position_covariance = np.eye(3) * sigma**2
            prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            db.write_pose_prior(prior)


def _map(
    database: Path, image_dir: Path, work_dir: Path, options: SfmOptions, with_priors: bool = False
) -> pycolmap.Reconstruction | None:
    pipeline = pycolmap.IncrementalPipelineOptions()
    if with_priors:
        pipeline.use_prior_position = True
        pipeline.use_robust_loss_on_prior_position = True
    pipeline.random_seed = options.seed
    pipeline.num_threads = options.num_threads
    pipeline.ba_refine_focal_length = options.refine_intrinsics
    pipeline.ba_refine_principal_point = False
    pipeline.ba_refine_extra_params = False
    pipeline.ba_global_function_tolerance = options.ba_function_tolerance
    pipeline.ba_local_function_tolerance = options.ba_function_tolerance
    pipeline.mapper.abs_pose_refine_focal_length = False
    pipeline.mapper.abs_pose_refine_extra_params = False
    # object captures have few hundred features per view: accept smaller initial pairs and registrations
    pipeline.mapper.abs_pose_min_num_inliers = 15
    pipeline.mapper.init_min_num_inliers = 50
    pipeline.mapper.init_min_tri_angle = 8.0
    pipeline.min_model_size = 3
    pipeline.triangulation.ignore_two_view_tracks = not options.two_view_tracks
    pipeline.extract_colors = True
    models_dir = work_dir / "models"
    models_dir.mkdir(exist_ok=True)
    models = pycolmap.incremental_mapping(database, image_dir, models_dir, pipeline)
    if not models:
        return None
    return max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


def _robust_bundle_adjust(
    reconstruction: pycolmap.Reconstruction,
    options: SfmOptions,
    priors_from: Path | None = None,
    refine_focal: bool | None = None,
) -> None:
    """A Cauchy-robust bundle adjustment of the whole model. ``priors_from``: a database whose
    camera-position priors stay in the adjustment, as they were in the mapping (Cauchy-robust
    too: a wrong prior must not bend the model); ``refine_focal`` overrides the options' choice."""
    adjustment = _robust_ba_options(options)
    if refine_focal is not None:
        adjustment.refine_focal_length = refine_focal
    priors = []
    if priors_from is not None:
        with pycolmap.Database.open(priors_from) as db:
            priors = list(db.read_all_pose_priors())
    if not priors:
        pycolmap.bundle_adjustment(reconstruction, adjustment)
        return
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in reconstruction.reg_image_ids():
        config.add_image(image_id)
    prior_options = pycolmap.PosePriorBundleAdjustmentOptions()
    prior_options.ceres.prior_position_loss_function_type = pycolmap.LossFunctionType.CAUCHY
    adjuster = pycolmap.create_pose_prior_bundle_adjuster(
        adjustment, prior_options, config, priors, reconstruction
    )
    adjuster.solve()
    reconstruction.update_point_3d_errors()  # the mean reprojection error reads them


def _robust_ba_options(options: SfmOptions) -> pycolmap.BundleAdjustmentOptions:
    adjustment = pycolmap.BundleAdjustmentOptions()
    adjustment.refine_focal_length = options.refine_intrinsics
    adjustment.refine_principal_point = False
    adjustment.refine_extra_params = False
    adjustment.print_summary = False
    adjustment.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    adjustment.ceres.loss_function_scale = 1.0
    adjustment.ceres.solver_options.function_tolerance = options.ba_function_tolerance
    adjustment.ceres.solver_options.num_threads = options.num_threads
    return adjustment


def _features_per_image(database: Path) -> dict[str, int]:
    with pycolmap.Database.open(database) as db:
        return {image.name: db.num_keypoints_for_image(image.image_id) for image in db.read_all_images()}


def verified_pairs(db: pycolmap.Database, ids: Sequence[int], min_inliers: int = 1):
    """(first id, second id, (M, 2) inlier keypoint indices) for each geometrically verified pair of
    ``ids`` (in id order) with at least ``min_inliers`` inlier matches."""
    for index, first in enumerate(ids):
        for second in ids[index + 1 :]:
            if not db.exists_two_view_geometry(first, second):
                continue
            inliers = np.asarray(db.read_two_view_geometry(first, second).inlier_matches)
            if len(inliers) >= min_inliers:
                yield first, second, inliers
