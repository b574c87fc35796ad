"""The SfM data types: intrinsics, options, similarity, result."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2  # noqa: F401  (must be imported before pycolmap, see host.sfm)
import numpy as np
import pycolmap
import structlog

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

    # "exhaustive", "ring" (pairs up to ring_neighbours apart in name order, wrapping), "angles" (pairs
    # up to angle_window_deg apart by the views' known angles, see colmap.angle_pairs) or "auto"
    # (angles when they are known, else exhaustive up to exhaustive_up_to views, else ring)
    matching: str = "auto"
    ring_neighbours: int = 4
    # measured on the temple ring (mean centre error): exhaustive 1.02 mm, 50 deg 1.08, 70 deg 0.99
    angle_window_deg: float = 70.0
    exhaustive_up_to: int = 30  # "auto" matches exhaustively up to this many images, else as a ring
    max_num_features: int = 8192
    peak_threshold: float = 0.0067  # SIFT DoG peak threshold (COLMAP's default 0.02 / 3)
    max_image_size: int = -1
    # SIFT's first octave: -1 starts on the image upsampled 2x (COLMAP's default), 0 on the image itself
    # (4x fewer pixels per level, 3x faster). Measured with 0: the temple (640x480) registers 12 of 16
    # views, the simulated tuber (1280x720) maps 4.8 mm rms off its pose priors; hence -1
    first_octave: int = -1
    # affine-shape SIFT (covariant detector) costs 1.4x the extraction time; with the pairs chosen by
    # angle and no two-view tracks it no longer pays: temple mean / max centre error 0.81 / 1.49 mm
    # with it, 0.84 / 1.89 mm without (both under half plain pycolmap's 1.9 / 6 mm), SfM CPU time
    # 1.17x plain pycolmap's with it, 0.84x without (bench/sfm_bench.py)
    estimate_affine_shape: bool = False
    refine_intrinsics: bool = False
    # points seen by two views only (one ray pair, no check by a third view) in incremental mapping:
    # on the temple ring they add 2.5x the points, double the bundle adjustment's time and pull the
    # cameras off (affine features: mean centre error 0.99 mm with them, 0.81 without; sfm_bench)
    two_view_tracks: bool = False
    robust_final_ba: bool = True
    # bundle adjustments stop when an iteration improves the cost by less than this share (Ceres'
    # own default; COLMAP sets 0 and runs to 100 iterations): on the temple the robust BA takes a
    # third of the time for the same cameras (0.811 mm mean centre error either way)
    ba_function_tolerance: float = 1e-6
    filter_stationary_matches: bool = True
    # a light Gaussian blur before SIFT: sensor noise on weak texture otherwise breeds unstable
    # keypoints (on the simulated pot, sigma 1 px gives 8x more verified matches; clean images such
    # as the Middlebury temple lose views with it, hence off by default)
    pre_blur_sigma_px: float = 0.0
    # stretch each view's grey levels inside its mask to the full 0-255 range before SIFT: the DoG
    # peak threshold is absolute, so a dim light box or a dark pot loses the features of its texture
    # (varied plant seed 3000, half size: ~100 features per view as shot, ~225 stretched)
    normalise_contrast: bool = False
    # with known camera poses (``prior_poses`` without ``turntable_angles_deg``): the sparse model is
    # triangulated from the verified matches with the cameras held at those poses (COLMAP's point
    # triangulator), no free incremental mapping that weak texture can make fail or drift
    triangulate_known_poses: bool = False
    known_pose_max_point_error_px: float = 2.0  # known-pose points fitting their rays worse: dropped
    # camera-centre priors also enter COLMAP's mapping (position-prior BA), not only the final
    # alignment: weakly textured objects otherwise drift round the ring and never close the loop
    use_prior_positions: bool = True
    # pose-less sweeps (``turntable_angles_deg``) rebuilt on their rig: the rig's three angles adjusted
    # with the points on the tracks' reprojection error (host.sfm.rig_adjust) instead of held as the
    # two-view matches left them (a fraction of a degree off: points > 1 px off, refused)
    adjust_rig_on_tracks: bool = True
    prior_sigma_m: float = 0.003
    stationary_max_px: float = 2.0
    num_threads: int = -1
    # pose-less sweeps run COLMAP on this many threads (0: ``num_threads``): on two threads the same
    # sweep gave other tracks (points' hashes differ, 888 vs 890 observations) and scales 0.015 % apart
    # (seed 3014), on one the same figures every run; CPU seconds the same (features 16.5 vs 16.6-19.1)
    poseless_num_threads: int = 1
    seed: int = 0
    # quality gates
    min_registered_fraction: float = 0.75  # below this the reconstruction is refused
    max_mean_reprojection_px: float = 1.0  # above this the model is flagged
    max_prior_residual_fraction: float = 0.01  # rms centre residual / camera distance; above: refused
    # posed runs freely mapped: the focal length the views ask for with every camera held at its
    # commanded pose (host.sfm.held_focal), off the calibrated one by more than this share: refused
    max_focal_disagreement: float = 0.25
    # ... by more than this: flagged. A calibration e off scales a hull carved on the commanded poses
    # by about e (a tuber's volume by 3e: 1 % is the 3 % goal); right calibrations read 0.04-0.51 % off
    # on the tubers measured (3005, 3460, 3461, 3464, 3508), 0.98x reads 2.2 % (3461)
    max_held_focal_error: float = 0.01
    check_held_pose_focal: bool = True  # also on posed runs whose free model fits the priors
    # a posed run whose complete free model contradicts its priors is rebuilt on them, and trusted when
    # the views confirm them: the focal length above, and at most this share of the points triangulated
    # on them fitting badly (3464: 2.5 %; its table angles 3 % off: 9 %, the camera 5 mm aside: 19 %)
    max_held_dropped_share: float = 0.06
    min_features_per_image: int = 100  # images with fewer are flagged (blur, empty mask)
    min_points: int = 50
    # a pose-less sweep rebuilt on its rig adjusted on the tracks: three unknowns for all the poses, so
    # fewer points still fix it; down to this many the model is kept and flagged, not refused
    min_points_on_rig: int = 25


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
    # CPU seconds of the process (all threads) per stage: what bounds the time on an idle machine
    stage_cpu_seconds: dict[str, float] = field(default_factory=dict)
    # runs without a camera pose: the camera's pose relative to the table found from the matches
    turntable_rig: object | None = None
    # pose-less sweeps rebuilt on the rig: the figures of its adjustment on the tracks (host.sfm.rig_adjust)
    rig_adjustment: dict = field(default_factory=dict)
    # what was done that is no problem in itself (a pose-less sweep rebuilt on its rig, as designed)
    notes: list[str] = field(default_factory=list)
    # pose-less runs: the sparse points the empty light box refutes, dropped (host.turntable_poseless)
    refuted_dropped: dict = field(default_factory=dict)
    # posed runs: the focal length the views ask for on the commanded poses (host.sfm.held_focal)
    held_pose_focal: dict = field(default_factory=dict)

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
            "notes": list(self.notes),
            "stage_seconds": {k: round(v, 3) for k, v in self.stage_seconds.items()},
            "stage_cpu_seconds": {k: round(v, 3) for k, v in self.stage_cpu_seconds.items()},
        }
        if self.turntable_rig is not None:
            out["turntable_rig"] = {
                "rms_sampson_px": self.turntable_rig.rms_sampson_px,
                "matches": self.turntable_rig.matches,
                "pairs": self.turntable_rig.pairs,
                "nominal_distance": self.turntable_rig.distance,
                "source": self.turntable_rig.source,
            }
        if self.rig_adjustment:
            out["rig_adjustment"] = dict(self.rig_adjustment)
        if self.refuted_dropped:
            out["refuted_dropped"] = dict(self.refuted_dropped)
        if self.held_pose_focal:
            out["held_pose_focal"] = dict(self.held_pose_focal)
        if self.alignment is not None:
            out["prior_alignment"] = {
                "scale": self.alignment.scale,
                "rms_centre_residual_m": self.alignment.rms,
                "max_centre_residual_m": float(self.alignment.residuals.max()),
            }
        return out
