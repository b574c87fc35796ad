"""Structure from motion for turntable and ring captures, on CPU, with pycolmap 4.2.

The pipeline is COLMAP's (SIFT extraction with masks, exhaustive or ring matching, incremental
mapping), tuned for object captures where the intrinsics are known:

- the intrinsics are written into the database as a PINHOLE camera and kept fixed (on a turntable
  self-calibration is poorly constrained: focal length trades against distance to the object);
- features use affine-shape estimation (better matches across the wide baselines of a sparse ring);
- after mapping a final bundle adjustment with a Cauchy loss down-weights the few bad tracks that
  incremental mapping keeps; on the Middlebury temple ring this halves the camera-centre error;
- when the camera centres are known (turntable angles + the camera's pose at angle 0), the model is
  similarity-aligned to them, which puts it in metres and in the turntable frame, and the residual of
  that fit is a check on the whole reconstruction.

Import order matters: cv2 is imported before pycolmap (pycolmap first breaks later zlib compression).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import shutil
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2  # noqa: F401  (must be imported before pycolmap, see module docstring)
import numpy as np
import pycolmap
import structlog
from tqdm import tqdm

from agent.errors import ReconstructionError

__all__ = [
    "Intrinsics",
    "SfmOptions",
    "Similarity",
    "SfmResult",
    "run_sfm",
    "similarity_fit",
    "turntable_cam_from_table",
    "camera_centre",
    "load_middlebury_cameras",
    "centre_errors",
    "ring_pairs",
    "main_sfm",
]

log = structlog.get_logger()


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (images are assumed undistorted)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_dict(cls, values: Mapping) -> Intrinsics:
        return cls(
            float(values["fx"]),
            float(values["fy"]),
            float(values["cx"]),
            float(values["cy"]),
            int(values["width"]),
            int(values["height"]),
        )

    def scaled(self, factor: float) -> Intrinsics:
        """The intrinsics of the same camera with images resized by ``factor``."""
        return Intrinsics(
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
            round(self.width * factor),
            round(self.height * factor),
        )


@dataclass
class SfmOptions:
    """Knobs of the SfM stage; the defaults suit 16-64 views of one object."""

    matching: str = "auto"  # "exhaustive", "ring" (pairs up to ring_neighbours apart, wrapping) or "auto"
    ring_neighbours: int = 4
    exhaustive_up_to: int = 30  # "auto" matches exhaustively up to this many images, else as a ring
    max_num_features: int = 8192
    peak_threshold: float = 0.0067  # SIFT DoG peak threshold (COLMAP's default 0.02 / 3)
    max_image_size: int = -1
    estimate_affine_shape: bool = True
    refine_intrinsics: bool = False
    robust_final_ba: bool = True
    filter_stationary_matches: bool = True
    # a light Gaussian blur before SIFT: sensor noise on weak texture otherwise breeds unstable
    # keypoints (on the simulated pot, sigma 1 px gives 8x more verified matches; clean images such
    # as the Middlebury temple lose views with it, hence off by default)
    pre_blur_sigma_px: float = 0.0
    # camera-centre priors also enter COLMAP's mapping (position-prior BA), not only the final
    # alignment: weakly textured objects otherwise drift round the ring and never close the loop
    use_prior_positions: bool = True
    prior_sigma_m: float = 0.003
    stationary_max_px: float = 2.0
    num_threads: int = -1
    seed: int = 0
    # quality gates
    min_registered_fraction: float = 0.75  # below this the reconstruction is refused
    max_mean_reprojection_px: float = 1.0  # above this the model is flagged
    max_prior_residual_fraction: float = 0.01  # rms centre residual / camera distance; above: refused
    min_features_per_image: int = 100  # images with fewer are flagged (blur, empty mask)
    min_points: int = 50


@dataclass
class Similarity:
    """``target = scale * rotation @ source + translation``, with the fit's per-point residuals."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    residuals: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals**2))) if len(self.residuals) else 0.0

    def as_sim3d(self) -> pycolmap.Sim3d:
        return pycolmap.Sim3d(np.hstack([self.scale * self.rotation, self.translation[:, None]]))


@dataclass
class SfmResult:
    """A registered model. Poses are ``cam_from_world`` 4x4 matrices (world = turntable frame in metres
    when pose priors were given, else COLMAP's arbitrary frame)."""

    reconstruction: pycolmap.Reconstruction
    intrinsics: Intrinsics
    image_names: list[str]
    cam_from_world: dict[str, np.ndarray]
    points: np.ndarray
    colors: np.ndarray
    mean_reprojection_px: float
    mean_track_length: float
    features_per_image: dict[str, int]
    alignment: Similarity | None
    quality: list[str]
    stage_seconds: dict[str, float]
    # runs without a camera pose: the camera's pose relative to the table found from the matches
    turntable_rig: object | None = None

    @property
    def registered_names(self) -> list[str]:
        return [name for name in self.image_names if name in self.cam_from_world]

    def summary(self) -> dict:
        out = {
            "images": len(self.image_names),
            "registered": len(self.cam_from_world),
            "unregistered": [n for n in self.image_names if n not in self.cam_from_world],
            "points": int(len(self.points)),
            "mean_reprojection_px": round(self.mean_reprojection_px, 4),
            "mean_track_length": round(self.mean_track_length, 3),
            "quality": list(self.quality),
            "stage_seconds": {k: round(v, 3) for k, v in self.stage_seconds.items()},
        }
        if self.turntable_rig is not None:
            out["turntable_rig"] = {
                "rms_sampson_px": self.turntable_rig.rms_sampson_px,
                "matches": self.turntable_rig.matches,
                "pairs": self.turntable_rig.pairs,
                "nominal_distance": self.turntable_rig.distance,
                "source": self.turntable_rig.source,
            }
        if self.alignment is not None:
            out["prior_alignment"] = {
                "scale": self.alignment.scale,
                "rms_centre_residual_m": self.alignment.rms,
                "max_centre_residual_m": float(self.alignment.residuals.max()),
            }
        return out


def camera_centre(cam_from_world: np.ndarray) -> np.ndarray:
    """Camera centre in world coordinates: -R^T t."""
    rotation, translation = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return -rotation.T @ translation


def similarity_fit(source: np.ndarray, target: np.ndarray) -> Similarity:
    """Least-squares similarity taking ``source`` points onto ``target`` (Umeyama's closed form)."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or len(source) < 3:
        raise ReconstructionError(
            f"alignment: need >= 3 matching points, got {source.shape} / {target.shape}"
        )
    mean_s, mean_t = source.mean(axis=0), target.mean(axis=0)
    ds, dt = source - mean_s, target - mean_t
    covariance = dt.T @ ds / len(source)
    u, singular, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    variance = (ds**2).sum() / len(source)
    if variance <= 0:
        raise ReconstructionError("alignment: source camera centres coincide")
    scale = float(np.trace(np.diag(singular) @ sign) / variance)
    translation = mean_t - scale * rotation @ mean_s
    fit = Similarity(scale, rotation, translation)
    fit.residuals = np.linalg.norm(fit.apply(source) - target, axis=1)
    return fit


def turntable_cam_from_table(
    cam_from_world_at_zero: np.ndarray, angle_deg: float, axis: Sequence[float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """Pose of the fixed camera relative to the turntable after the table turned by ``angle_deg``.

    A point fixed to the table at ``X`` (table frame = world frame at angle 0) sits at ``R_axis(a) X``
    in the world after a turn by ``a`` (right-handed about ``axis``), so the camera sees it through
    ``cam_from_world_at_zero @ R_axis(a)``.
    """
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    turn = np.eye(4)
    turn[:3, :3] = cv2.Rodrigues(axis * math.radians(angle_deg))[0]
    return np.asarray(cam_from_world_at_zero, dtype=np.float64) @ turn


def load_middlebury_cameras(par_file: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Read a Middlebury ``*_par.txt``: returns ({name: K}, {name: cam_from_world 4x4})."""
    lines = Path(par_file).read_text().split("\n")
    calibrations, poses = {}, {}
    for line in lines[1:]:  # first line is the image count
        fields = line.split()
        if len(fields) != 22:
            continue
        values = np.array([float(v) for v in fields[1:]])
        pose = np.eye(4)
        pose[:3, :3] = values[9:18].reshape(3, 3)
        pose[:3, 3] = values[18:21]
        calibrations[fields[0]] = values[:9].reshape(3, 3)
        poses[fields[0]] = pose
    if not poses:
        raise ReconstructionError(f"cameras: no camera lines in {par_file}")
    return calibrations, poses


def centre_errors(result: SfmResult, truth_cam_from_world: Mapping[str, np.ndarray]) -> dict:
    """Camera-centre error of a model against ground-truth poses after a similarity alignment
    (so that the model's frame and scale do not matter)."""
    names = [n for n in result.registered_names if n in truth_cam_from_world]
    estimated = np.array([camera_centre(result.cam_from_world[n]) for n in names])
    truth = np.array([camera_centre(truth_cam_from_world[n]) for n in names])
    fit = similarity_fit(estimated, truth)
    distance = float(np.linalg.norm(truth - truth.mean(axis=0), axis=1).mean())
    return {
        "compared": len(names),
        "mean_m": float(fit.residuals.mean()),
        "median_m": float(np.median(fit.residuals)),
        "max_m": float(fit.residuals.max()),
        "per_image_m": dict(zip(names, fit.residuals.tolist(), strict=True)),
        "ring_radius_m": distance,
    }


def ring_pairs(names: Sequence[str], neighbours: int) -> list[tuple[str, str]]:
    """Pairs of views up to ``neighbours`` steps apart around a closed ring (names in angle order)."""
    count = len(names)
    pairs = set()
    for i in range(count):
        for step in range(1, min(neighbours, count // 2) + 1):
            j = (i + step) % count
            pairs.add((min(i, j), max(i, j)))
    return [(names[i], names[j]) for i, j in sorted(pairs)]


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


def _blurred_copies(image_dir: Path, names: list[str], target: Path, sigma: float) -> Path:
    for name in names:
        image = cv2.imread(str(image_dir / name), cv2.IMREAD_COLOR)
        if image is None:
            raise ReconstructionError(f"sfm/input: cannot read {image_dir / name}")
        out = target / name
        out.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out), cv2.GaussianBlur(image, (0, 0), sigma), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    return target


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


def _match(database: Path, names: list[str], work_dir: Path, options: SfmOptions) -> str:
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = options.seed
    # on a turntable the outlines of round things (table, pot, rim) stay put in the image while the
    # object turns; matches that do not move would pull the model towards "no motion"
    verification.filter_stationary_matches = options.filter_stationary_matches
    verification.stationary_matches_max_error = options.stationary_max_px
    mode = options.matching
    if mode == "auto":
        mode = "exhaustive" if len(names) <= options.exhaustive_up_to else "ring"
    if mode == "exhaustive":
        pycolmap.match_exhaustive(
            database, matching_options=matching, verification_options=verification, device=_pycolmap_device()
        )
    elif mode == "ring":
        pairs_file = work_dir / "pairs.txt"
        pairs_file.write_text("".join(f"{a} {b}\n" for a, b in ring_pairs(names, options.ring_neighbours)))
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
    pipeline.mapper.abs_pose_refine_focal_length = False
    pipeline.mapper.abs_pose_refine_extra_params = False
    # object captures have few hundred features per view: accept smaller initial pairs and registrations
    pipeline.mapper.abs_pose_min_num_inliers = 15
    pipeline.mapper.init_min_num_inliers = 50
    pipeline.mapper.init_min_tri_angle = 8.0
    pipeline.min_model_size = 3
    pipeline.triangulation.ignore_two_view_tracks = False
    pipeline.extract_colors = True
    models_dir = work_dir / "models"
    models_dir.mkdir(exist_ok=True)
    models = pycolmap.incremental_mapping(database, image_dir, models_dir, pipeline)
    if not models:
        return None
    return max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


def _robust_bundle_adjust(reconstruction: pycolmap.Reconstruction, options: SfmOptions) -> None:
    adjustment = pycolmap.BundleAdjustmentOptions()
    adjustment.refine_focal_length = options.refine_intrinsics
    adjustment.refine_principal_point = False
    adjustment.refine_extra_params = False
    adjustment.print_summary = False
    adjustment.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    adjustment.ceres.loss_function_scale = 1.0
    pycolmap.bundle_adjustment(reconstruction, adjustment)


def _features_per_image(database: Path) -> dict[str, int]:
    with pycolmap.Database.open(database) as db:
        return {image.name: db.num_keypoints_for_image(image.image_id) for image in db.read_all_images()}


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file; ``ReconstructionError`` when it cannot be read."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ReconstructionError(f"sfm/input: {path} is not a readable image")
    return int(image.shape[1]), int(image.shape[0])


def check_image_sizes(image_dir: Path, names: Sequence[str], intrinsics: Intrinsics) -> None:
    """One camera, one resolution: name the images whose size differs from the intrinsics'."""
    sizes = {n: image_size(image_dir / n) for n in names}
    expected = (intrinsics.width, intrinsics.height)
    odd = {n: size for n, size in sizes.items() if size != expected}
    if odd:
        shown = ", ".join(f"{n} is {w}x{h}" for n, (w, h) in list(odd.items())[:4])
        raise ReconstructionError(
            f"sfm/input: image sizes differ from the intrinsics' {expected[0]}x{expected[1]} "
            f"({len(odd)} of {len(names)}: {shown}); one camera at one resolution is expected "
            f"(resize the images or give the intrinsics of that size)"
        )


def focal_consistency(result: SfmResult) -> tuple[float, float]:
    """(focal the matches prefer, given focal), px: a copy of the model bundle-adjusted with the focal
    length free. Fixed wrong intrinsics still give a tidy model (focal trades against distance), but
    the free focal drifts back towards the true one (1.5x wrong on the temple ring: 29 % away)."""
    model = pycolmap.Reconstruction(result.reconstruction)
    adjustment = pycolmap.BundleAdjustmentOptions()
    adjustment.refine_focal_length = True
    adjustment.refine_principal_point = False
    adjustment.refine_extra_params = False
    adjustment.print_summary = False
    adjustment.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    with _colmap_warnings_only():
        pycolmap.bundle_adjustment(model, adjustment)
    camera = next(iter(model.cameras.values()))
    given = 0.5 * (result.intrinsics.fx + result.intrinsics.fy)
    return float(0.5 * (camera.params[0] + camera.params[1])), float(given)


def assess_sfm(result: SfmResult, options: SfmOptions | None = None, max_focal_error: float = 0.10) -> dict:
    """``trustworthy``, ``checks`` (every check with its figure and limit) and ``quality`` (the failed
    ones, plus what the pipeline itself flagged) of an SfM result, as ``host process`` reports them."""
    options = options or SfmOptions()
    checks = []

    def check(name: str, passed: bool, figure: float, limit: str, detail: str) -> None:
        checks.append(
            {
                "check": name,
                "passed": bool(passed),
                "figure": round(figure, 4),
                "limit": limit,
                "detail": detail,
            }
        )

    share = len(result.cam_from_world) / max(len(result.image_names), 1)
    check(
        "registered_share",
        share >= 0.999,
        share,
        "all images",
        f"{len(result.cam_from_world)} of {len(result.image_names)} images registered",
    )
    check(
        "reprojection_px",
        result.mean_reprojection_px <= options.max_mean_reprojection_px,
        result.mean_reprojection_px,
        f"<= {options.max_mean_reprojection_px}",
        "mean reprojection error",
    )
    preferred, given = focal_consistency(result)
    error = preferred / given - 1.0
    check(
        "focal_consistency",
        abs(error) <= max_focal_error,
        error,
        f"|error| <= {max_focal_error:.0%}",
        f"with the focal length free the model prefers {preferred:.0f} px, {error:+.0%} from the given "
        f"{given:.0f} px"
        + ("" if abs(error) <= max_focal_error else ": wrong intrinsics (or resized images)?"),
    )
    if result.alignment is not None:
        check(
            "scale",
            True,
            result.alignment.rms,
            "pose priors fitted (else refused)",
            f"metric by the pose priors, rms camera-centre residual {result.alignment.rms * 1e3:.2f} mm",
        )
    failed = [f"{c['check']}: {c['detail']}" for c in checks if not c["passed"]]
    # the registered share is already in the pipeline's own list when images were left out
    quality = list(result.quality) + [
        q
        for q in failed
        if not (q.startswith("registered_share") and any("registered" in r for r in result.quality))
    ]
    metric = result.alignment is not None
    return {
        "trustworthy": not quality,
        "quality": quality,
        "checks": checks,
        "metric": metric,
        "units": "m" if metric else "arbitrary (no pose or scale prior: the model is up to scale)",
    }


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

    Raises ``ReconstructionError`` (naming the stage) when the model cannot be trusted; softer problems
    are listed in ``result.quality``.
    """
    options = options or SfmOptions()
    names = list(image_names)
    prior_centres = (
        None if not prior_poses else {n: camera_centre(np.asarray(p)) for n, p in prior_poses.items()}
    )
    if len(names) < 3:
        raise ReconstructionError(f"sfm/input: need at least 3 images, got {len(names)}")
    missing = [n for n in names if not (Path(image_dir) / n).is_file()]
    if missing:
        raise ReconstructionError(f"sfm/input: images not found in {image_dir}: {missing[:5]}")
    check_image_sizes(Path(image_dir), names, intrinsics)
    owns_work_dir = work_dir is None
    work_dir = Path(tempfile.mkdtemp(prefix="phenorig-sfm-")) if work_dir is None else Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    database = work_dir / "database.db"
    if database.exists():
        database.unlink()
    times: dict[str, float] = {}
    quality: list[str] = []
    bound = log.bind(stage="sfm", images=len(names))
    try:
        with _colmap_warnings_only(), tqdm(total=4, desc="sfm", unit="stage", leave=False) as progress:
            start = time.perf_counter()
            if options.pre_blur_sigma_px > 0:
                image_dir = _blurred_copies(
                    Path(image_dir), names, work_dir / "images", options.pre_blur_sigma_px
                )
            mask_dir = None
            if masks:
                mask_dir = work_dir / "masks"
                _write_masks(masks, mask_dir)
            progress.set_postfix_str("features")
            _extract(database, Path(image_dir), names, intrinsics, mask_dir, options)
            features = _features_per_image(database)
            if prior_centres and options.use_prior_positions:
                _write_position_priors(database, prior_centres, options.prior_sigma_m)
            times["features"] = time.perf_counter() - start
            progress.update()
            weak = sorted(n for n in names if features.get(n, 0) < options.min_features_per_image)
            if weak:
                quality.append(
                    f"features: {len(weak)} image(s) with < {options.min_features_per_image} "
                    f"features (blur or empty mask?): {weak[:6]}"
                )
            if len(weak) > len(names) * (1.0 - options.min_registered_fraction):
                raise ReconstructionError(
                    f"sfm/features: {len(weak)} of {len(names)} images have fewer than "
                    f"{options.min_features_per_image} SIFT features (blurred, dark or masked out)"
                )

            start = time.perf_counter()
            progress.set_postfix_str("matching")
            mode = _match(database, names, work_dir, options)
            rig = None
            if turntable_angles_deg and not prior_poses:
                rig = _rig_from_database(database, turntable_angles_deg, intrinsics, options)
                prior_poses = _rig_poses(rig, turntable_angles_deg, names)
                prior_centres = {n: camera_centre(p) for n, p in prior_poses.items()}
                # no position priors in the mapping: a rig a degree off would bend the model towards it
            times["matching"] = time.perf_counter() - start
            progress.update()

            start = time.perf_counter()
            progress.set_postfix_str("mapping")
            model = _map(
                database,
                Path(image_dir),
                work_dir,
                options,
                with_priors=bool(prior_centres) and options.use_prior_positions and rig is None,
            )
            if model is not None and options.robust_final_ba:
                _robust_bundle_adjust(model, options)
            match_rig = rig
            if (
                rig is not None
                and model is not None
                and model.num_reg_images() >= options.min_registered_fraction * len(names)
            ):
                # pose-less sweep mapped freely: its own cameras tell the rig better than the matches
                rig = _rig_from_model(model, turntable_angles_deg, rig)
                prior_poses = _rig_poses(rig, turntable_angles_deg, names)
                prior_centres = {n: camera_centre(p) for n, p in prior_poses.items()}
            free_problem, contradicts = _model_problem(model, names, prior_centres, options)
            if contradicts and rig is not match_rig:
                # a free model that is no turntable sweep (bent round the ring): back to the rig from the
                # matches, the points triangulated with its poses
                bound.warning(
                    "free model is no turntable sweep; using the rig from the matches", problem=free_problem
                )
                rig, contradicts = match_rig, False
                prior_poses = _rig_poses(rig, turntable_angles_deg, names)
                prior_centres = {n: camera_centre(p) for n, p in prior_poses.items()}
            if contradicts:
                # a complete model that disagrees with the priors: the images and the metadata cannot
                # both be right (two-view checks cannot tell a wrong focal length on a turntable)
                raise ReconstructionError(
                    f"sfm/alignment: {free_problem}: wrong intrinsics, wrong camera "
                    f"pose, wrong table angles, or a model bent by a gap in the ring"
                )
            if free_problem and prior_poses:
                bound.warning("free mapping rejected; rebuilding from the pose priors", problem=free_problem)
                # poses stay at the priors: a pose BA on a weakly linked ring bends it again
                model = _prior_model(database, Path(image_dir), work_dir, prior_poses)
                error = model.compute_mean_reprojection_error() if model.num_points3D() else math.inf
                if error > options.max_mean_reprojection_px:
                    raise ReconstructionError(
                        f"sfm/mapping: free SfM failed ({free_problem}) and the matches do not fit the pose "
                        f"priors either ({error:.2f} px mean reprojection error): wrong intrinsics, camera "
                        f"pose or table angles"
                    )
                quality.append(
                    f"mapping: free SfM rejected ({free_problem}); points triangulated with the "
                    f"cameras at their pose priors"
                )
            elif free_problem:
                raise ReconstructionError(f"sfm/mapping: {free_problem}")
            if model is None or model.num_reg_images() == 0:
                raise ReconstructionError("sfm/mapping: no model was built (too few matches between views?)")
            times["mapping"] = time.perf_counter() - start
            progress.update()

            registered = {model.images[i].name: i for i in model.reg_image_ids()}
            fraction = len(registered) / len(names)
            bound.info(
                "sfm model",
                matching=mode,
                registered=len(registered),
                points=model.num_points3D(),
                reprojection_px=round(model.compute_mean_reprojection_error(), 3),
            )
            if fraction < options.min_registered_fraction:
                raise ReconstructionError(
                    f"sfm/mapping: only {len(registered)} of {len(names)} images registered "
                    f"(need {options.min_registered_fraction:.0%})"
                )
            if len(registered) < len(names):
                quality.append(
                    f"mapping: {len(names) - len(registered)} image(s) not registered: "
                    f"{[n for n in names if n not in registered][:6]}"
                )
            reprojection = model.compute_mean_reprojection_error()
            if reprojection > options.max_mean_reprojection_px:
                quality.append(
                    f"mapping: mean reprojection error {reprojection:.2f} px > "
                    f"{options.max_mean_reprojection_px} px (wrong intrinsics?)"
                )
            if model.num_points3D() < options.min_points:
                raise ReconstructionError(f"sfm/mapping: only {model.num_points3D()} 3D points triangulated")

            start = time.perf_counter()
            progress.set_postfix_str("alignment")
            alignment = None
            if prior_centres:
                alignment = _align_to_priors(model, registered, prior_centres, options)
            times["alignment"] = time.perf_counter() - start
            progress.update()
        result = _result(model, intrinsics, names, features, alignment, quality, times)
        result.turntable_rig = rig
        return result
    finally:
        if owns_work_dir:
            shutil.rmtree(work_dir, ignore_errors=True)


def _rig_poses(rig, angles_deg: Mapping[str, float], names: Sequence[str]) -> dict[str, np.ndarray]:
    return {n: turntable_cam_from_table(rig.cam_from_table_at_zero, angles_deg[n]) for n in names}


def _rig_from_model(model: pycolmap.Reconstruction, angles_deg: Mapping[str, float], previous):
    from host.scale import turntable_rig_from_poses

    poses = {}
    for image_id in model.reg_image_ids():
        image = model.images[image_id]
        pose = np.eye(4)
        pose[:3, :] = image.cam_from_world().matrix()
        poses[image.name] = pose
    return turntable_rig_from_poses(poses, angles_deg, previous.distance, previous)


def _rig_from_database(
    database: Path, angles_deg: Mapping[str, float], intrinsics: Intrinsics, options: SfmOptions
):
    """The turntable rig fitted to the verified inlier matches of every matched pair."""
    from host.scale import turntable_rig_from_matches

    pairs = []
    with pycolmap.Database.open(database) as db:
        images = {image.image_id: image.name for image in db.read_all_images()}
        keypoints = {i: db.read_keypoints(i)[:, :2].astype(np.float64) for i in images}
        ids = sorted(images)
        for a_index, first in enumerate(ids):
            for second in ids[a_index + 1 :]:
                if not db.exists_two_view_geometry(first, second):
                    continue
                inliers = np.asarray(db.read_two_view_geometry(first, second).inlier_matches)
                if len(inliers) < 15:
                    continue
                name_1, name_2 = images[first], images[second]
                delta = float(angles_deg[name_2]) - float(angles_deg[name_1])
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


def _prior_model(
    database: Path, image_dir: Path, work_dir: Path, prior_poses: Mapping[str, np.ndarray]
) -> pycolmap.Reconstruction:
    """Points triangulated from the verified matches with the cameras held at their prior poses."""
    reconstruction = pycolmap.Reconstruction()
    with pycolmap.Database.open(database) as db:
        for camera in db.read_all_cameras():
            reconstruction.add_camera_with_trivial_rig(camera)
        for image in db.read_all_images():
            if image.name not in prior_poses:
                continue
            keypoints = db.read_keypoints(image.image_id)[:, :2].astype(np.float64)
            posed = pycolmap.Image(
                name=image.name,
                camera_id=image.camera_id,
                image_id=image.image_id,
                points2D=pycolmap.Point2DList([pycolmap.Point2D(p) for p in keypoints]),
            )
            pose = np.asarray(prior_poses[image.name], dtype=np.float64)
            reconstruction.add_image_with_trivial_frame(posed, pycolmap.Rigid3d(pose[:3, :]))
    options = pycolmap.IncrementalPipelineOptions()
    options.triangulation.ignore_two_view_tracks = False
    out_dir = work_dir / "prior_model"
    out_dir.mkdir(exist_ok=True)
    return pycolmap.triangulate_points(reconstruction, database, image_dir, out_dir, options=options)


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
    poses = {}
    for image_id in model.reg_image_ids():
        image = model.images[image_id]
        pose = np.eye(4)
        pose[:3, :] = image.cam_from_world().matrix()
        poses[image.name] = pose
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


def save_sfm_products(result: SfmResult, out_dir: Path, stem: str = "sparse") -> dict[str, Path]:
    """Write the sparse cloud (PLY), camera poses (JSON), COLMAP model and a PNG of cameras + points."""
    from host.cloud import write_ply

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    products = {"cloud": write_ply(out_dir / f"{stem}.ply", result.points, result.colors)}
    cameras = {
        "intrinsics": asdict(result.intrinsics),
        "cam_from_world": {n: p.tolist() for n, p in result.cam_from_world.items()},
        "summary": result.summary(),
    }
    products["cameras"] = out_dir / f"{stem}_cameras.json"
    products["cameras"].write_text(json.dumps(cameras, indent=1))
    model_dir = out_dir / f"{stem}_colmap"
    model_dir.mkdir(exist_ok=True)
    result.reconstruction.write_text(str(model_dir))
    products["model"] = model_dir
    products["picture"] = plot_sfm(result, out_dir / f"{stem}.png")
    return products


def plot_sfm(result: SfmResult, path: Path) -> Path:
    """Top and side views of the sparse points and the camera centres."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    centres = np.array([camera_centre(p) for p in result.cam_from_world.values()])
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    for ax, (i, j), title in zip(axes, [(0, 1), (0, 2)], ["top (x-y)", "side (x-z)"], strict=True):
        if len(result.points):
            ax.scatter(result.points[:, i], result.points[:, j], s=0.5, c=result.colors / 255.0)
        ax.scatter(centres[:, i], centres[:, j], s=12, c="red", marker="^", label="cameras")
        ax.set_title(title)
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].legend(loc="upper right")
    fig.suptitle(
        f"SfM: {len(result.cam_from_world)}/{len(result.image_names)} views, "
        f"{len(result.points)} points, {result.mean_reprojection_px:.2f} px"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def _sfm_parser() -> argparse.ArgumentParser:
    from host.cli_types import bounded_int, existing_dir, existing_file, finite_float

    parser = argparse.ArgumentParser(prog="python -m host sfm", description=main_sfm.__doc__)
    parser.add_argument("images_dir", type=existing_dir)
    parser.add_argument("--out", type=Path, help="products folder (default IMAGES_DIR/sfm)")
    parser.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels, or a JSON file with them (kept fixed)")
    parser.add_argument(
        "--middlebury-par",
        type=existing_file,
        help="Middlebury *_par.txt: take K from it and report camera-centre errors",
    )
    parser.add_argument("--masks-dir", type=existing_dir, help="folder of masks (non-zero = object)")
    parser.add_argument("--matching", choices=["auto", "exhaustive", "ring"], default="auto")
    parser.add_argument("--pattern", default="*.png", help="image file pattern (default *.png)")
    parser.add_argument(
        "--angles", type=existing_file, help="CSV image,angle_deg: the ring order of the views"
    )
    parser.add_argument("--angle-start", type=finite_float(-360, 360), help="angle of the first image (deg)")
    parser.add_argument(
        "--angle-step", type=finite_float(-359.99, 359.99), help="angle step in name order (deg)"
    )
    parser.add_argument("--seed", type=bounded_int(0, 2**31 - 1), default=0)
    return parser


def _ring_hint(options: SfmOptions, count: int, ordered_by_angles: bool) -> str:
    mode = options.matching
    why = "--matching ring"
    if mode == "auto":
        mode = "exhaustive" if count <= options.exhaustive_up_to else "ring"
        why = f"auto: {count} views > {options.exhaustive_up_to}"
    if mode != "ring" or ordered_by_angles:
        return ""
    return (
        f" [ring matching ({why}) pairs each view with its "
        f"neighbours in file-name order; if the names are not in angle order give --angles CSV (or "
        f"--angle-start/--angle-step), or use --matching exhaustive]"
    )


def main_sfm(argv: list[str]) -> int:
    """``python -m host sfm IMAGES_DIR``: reconstruct a folder of images; prints a JSON summary with
    ``trustworthy`` and ``quality``."""
    from host.files.inputs import angles_from_step, find_masks, read_angles, read_intrinsics

    parser = _sfm_parser()
    args = parser.parse_args(argv)
    names = sorted(p.name for p in args.images_dir.glob(args.pattern) if p.is_file())
    if not names:
        raise ReconstructionError(f"sfm/input: no images matching {args.pattern} in {args.images_dir}")
    truth = None
    width, height = image_size(args.images_dir / names[0])
    if args.middlebury_par:
        calibrations, truth = load_middlebury_cameras(args.middlebury_par)
        names = [n for n in names if n in truth]
        if not names:
            raise ReconstructionError(f"sfm/input: {args.middlebury_par} names none of the images")
        k = calibrations[names[0]]
        intrinsics = Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], width, height)
    elif args.intrinsics:
        intrinsics = Intrinsics.from_dict(read_intrinsics(args.intrinsics, width, height))
    else:
        parser.error("give --intrinsics fx,fy,cx,cy or --middlebury-par FILE (intrinsics are kept fixed)")
    angles = None
    if args.angles:
        angles = read_angles(args.angles, names)
    elif (args.angle_start is None) != (args.angle_step is None):
        parser.error("--angle-start and --angle-step go together")
    elif args.angle_step is not None:
        angles = angles_from_step(names, args.angle_start, args.angle_step)
    if angles:  # the ring order comes from the angles, never from the names
        names = sorted(names, key=lambda n: angles[n])
    masks = find_masks(args.masks_dir, names, (height, width)) if args.masks_dir else None
    options = SfmOptions(matching=args.matching, seed=args.seed)
    try:
        result = run_sfm(args.images_dir, names, intrinsics, masks=masks, options=options)
    except ReconstructionError as error:
        hint = _ring_hint(options, len(names), bool(angles)) if "registered" in str(error) else ""
        raise ReconstructionError(f"{error}{hint}") from None
    summary = result.summary()
    summary.update(assess_sfm(result, options))
    if angles:
        summary["angles_deg"] = {n: angles[n] for n in names}
    if truth is not None:
        errors = centre_errors(result, truth)
        summary["centre_error_vs_truth"] = {k: v for k, v in errors.items() if k != "per_image_m"}
    out_dir = args.out or (args.images_dir / "sfm")
    summary["products"] = {k: str(v) for k, v in save_sfm_products(result, out_dir).items()}
    (Path(out_dir) / "sfm_summary.json").write_text(json.dumps(summary, indent=1, default=str))
    print(json.dumps(summary, indent=1, default=str))
    return 0
