"""Keyframe RGB-D odometry with a gyroscope prior, loop closure and pose-graph optimisation.

Why Open3D: it is already a dependency, its tensor RGB-D odometry (multi-scale, hybrid photometric +
point-to-plane, C++) is maintained, and its pose graph + Levenberg-Marquardt global optimisation with
line-process loop-closure pruning is the standard one of its reconstruction system. ORB-SLAM3 has no
maintained Python package.

Every frame is tracked against the current keyframe, initialised by the gyroscope's rotation since the
previous frame (bias learnt online from the frames that tracked well) and a constant-velocity translation.
A result that disagrees with the gyroscope by more than ``gyro_gate_deg`` is a tracking failure (the photo-
metric term slid), as is a low inlier fraction; the frame is then tracked against the previous frame, and
if that fails too it takes the IMU prediction and counts as *lost*. A frame that has moved
``keyframe_m`` / ``keyframe_deg`` from its keyframe becomes the next keyframe (an odometry edge with
Open3D's information matrix). After the run, keyframes that are near in space but far apart along the path
are registered to each other (loop closure candidates); accepted ones become uncertain edges and the graph
is optimised. Poses are camera-to-map (map = the first camera frame).

The IMU: the gyro bias is the gyro's mean while the vehicle stands at the start (VIO initialisation); then
each pair of consecutive keyframes also gets a *gyro edge*, the gyro's rotation between them with its own
(small) uncertainty and no say on translation. RGB-D odometry alone drifts in yaw (a sideways step and a
small turn look alike to it: ~0.2 deg per keyframe here when under-converged, ~0.04 deg with the
``iterations`` below), the gyro does not; the optimiser, through the odometry edges' coupled
rotation/translation information, moves the translations to agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from host.conveyor.frames import RGBDFrame

GYRO_ANGLE_WALK = 2.5e-4  # rad/sqrt(s): a MEMS gyro's angle random walk (BMI055: 0.014 deg/s/sqrt(Hz))


@dataclass(frozen=True)
class OdometryOptions:
    depth_max_m: float = 2.2
    keyframe_m: float = 0.10
    keyframe_deg: float = 6.0
    min_fitness: float = 0.12
    max_inlier_rmse_m: float = 0.02
    gyro_gate_deg: float = 2.0
    loop_radius_m: float = 0.6
    loop_deg: float = 35.0
    loop_min_path_m: float = 3.0
    loop_min_fitness: float = 0.15
    track_width_px: int = 320  # odometry runs on images this wide (the TSDF gets the full frames)
    # Gauss-Newton iterations per pyramid level, coarse to fine. The finest level needs ~10 to converge:
    # with 3 (Open3D's example default, 10/5/3) a sideways step stops 0.1-1 deg short in heading, and the
    # result inherits its start, i.e. the previous frame's error: more frames per keyframe, more drift.
    # A coarser third level only adds that ambiguity back (the gyro + constant-velocity start is good).
    # Measured on frame pairs of seed 12 at 640x480 (bench/odometry_iterations.py).
    iterations: tuple[int, ...] = (3, 10)
    still_m: float = 0.01  # the images see no more motion than this at a standstill (tracking jitter)
    min_still_samples: int = 100  # 0.5 s at 200 Hz for a standstill gyro bias
    gyro_sigma_floor_rad: float = 3e-4  # the least rotation uncertainty a gyro edge claims


def _so3_exp(w: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def rotation_deg(r: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(r[:3, :3]) - 1) / 2))))


def gyro_rotation(samples: list[dict[str, Any]], t_from: float, t_to: float, bias: np.ndarray) -> np.ndarray:
    """Rotation of the camera from ``t_from`` to ``t_to`` (R_prev^T R_cur) from the gyro samples."""
    r = np.eye(3)
    last = t_from
    for s in samples:
        t = min(float(s["t_s"]), t_to)
        if t <= last:
            continue
        r = r @ _so3_exp((np.asarray(s["gyro_rps"], float) - bias) * (t - last))
        last = t
    if samples and last < t_to:  # hold the last rate to the frame time
        r = r @ _so3_exp((np.asarray(samples[-1]["gyro_rps"], float) - bias) * (t_to - last))
    return r


def subsample_colour(color: np.ndarray, step: int) -> np.ndarray:
    """Every ``step``-th pixel from ``step // 2`` of a box-filtered image: the depth's pixel centres.

    A plain area resize averages the block [s*j, s*j + s - 1], centred at s*j + (s - 1) / 2: for an even
    step that is half a full-resolution pixel off the depth sample at s*j + s // 2, so colour and depth
    of one tracking pixel would not be the same ray (and the photometric term is biased at every edge).
    The box here has s + 1 taps with half weights at its ends for an even step, so it is centred on the
    depth sample."""
    import cv2

    taps = np.ones(step + 1 - step % 2, np.float32)
    if step % 2 == 0:
        taps[[0, -1]] = 0.5
    taps /= taps.sum()
    smooth = cv2.sepFilter2D(color, -1, taps, taps, borderType=cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(smooth[step // 2 :: step, step // 2 :: step])


@dataclass
class Keyframe:
    index: int  # frame index
    t_s: float
    pose: np.ndarray  # camera -> map
    color: np.ndarray
    depth_mm: np.ndarray
    path_m: float  # distance travelled when it was made


@dataclass
class Trajectory:
    """Result of tracking: keyframes, per-frame poses (relative to their keyframe) and the pose graph."""

    keyframes: list[Keyframe] = field(default_factory=list)
    frame_kf: list[int] = field(default_factory=list)  # keyframe of each frame
    frame_rel: list[np.ndarray] = field(default_factory=list)  # frame -> its keyframe
    times: list[float] = field(default_factory=list)
    lost: int = 0
    fallbacks: int = 0
    edges: list = field(default_factory=list)  # (source kf, target kf, T source->target, info, uncertain)
    loops: list[dict[str, Any]] = field(default_factory=list)
    gravity_cam: list[np.ndarray] = field(default_factory=list)  # mean accelerometer per frame (camera)
    gyro_bias: dict[str, Any] = field(default_factory=dict)  # how the bias was found, and its value

    def frame_poses(self) -> np.ndarray:
        return np.stack(
            [self.keyframes[k].pose @ rel for k, rel in zip(self.frame_kf, self.frame_rel, strict=True)]
        )


class Tracker:
    def __init__(self, frame: RGBDFrame, options: OdometryOptions | None = None):
        import open3d as o3d

        self.o3d, self.core = o3d, o3d.core
        self.options = options or OdometryOptions()
        i = frame.intrinsics
        self.K = np.array([[i.fx, 0, i.cx], [0, i.fy, i.cy], [0, 0, 1.0]])
        self.step = max(1, round(i.width / self.options.track_width_px))  # pixel stride for tracking
        k = self.K.copy()
        k[:2] /= self.step
        k[:2, 2] = (self.K[:2, 2] - self.step // 2) / self.step  # the subsampled depth's pixel centres
        self.K_t = o3d.core.Tensor(k)
        self.traj = Trajectory()
        self.gyro_bias = np.zeros(3)
        self._bias_n = 0
        self._prev: tuple | None = None  # (rgbd, pose, t, frame)
        self._velocity = np.eye(4)  # last frame-to-frame motion (prev -> cur in prev frame)
        self._path = 0.0
        self._kf_rgbd = None
        self._still: list[np.ndarray] | None = []  # gyro samples while parked at the start (None: moved)
        self._gyro_kf = np.eye(3)  # gyro rotation since the current keyframe
        self._gyro_kf_s = 0.0

    def rgbd(self, color: np.ndarray, depth_mm: np.ndarray):
        """Open3D RGB-D image at tracking resolution (colour box-averaged, depth subsampled: no mixing
        of depths across edges), both sampled at the same pixel centres."""
        g = self.o3d.t.geometry
        if self.step > 1:
            h, w = depth_mm.shape
            color = subsample_colour(color, self.step)[: h // self.step, : w // self.step]
            depth_mm = depth_mm[self.step // 2 :: self.step, self.step // 2 :: self.step][
                : h // self.step, : w // self.step
            ]
        return g.RGBDImage(
            g.Image(self.core.Tensor(np.ascontiguousarray(color))), g.Image(self.core.Tensor(depth_mm))
        )

    def register(self, source, target, init: np.ndarray, iterations: tuple[int, ...] | None = None):
        """(T source->target, fitness, inlier rmse) of hybrid multi-scale odometry."""
        odo = self.o3d.t.pipelines.odometry
        criteria = [odo.OdometryConvergenceCriteria(n) for n in iterations or self.options.iterations]
        try:
            res = odo.rgbd_odometry_multi_scale(
                source, target, self.K_t, self.core.Tensor(init), 1000.0, self.options.depth_max_m, criteria
            )
        except RuntimeError:  # Open3D: "singular 6x6 system" when a view holds no usable depth
            return init, 0.0, math.inf
        return res.transformation.numpy(), float(res.fitness), float(res.inlier_rmse)

    def information(self, source, target, t: np.ndarray) -> np.ndarray:
        """Open3D's 6x6 information of an odometry edge; a weak one if there are no correspondences."""
        odo = self.o3d.t.pipelines.odometry
        try:
            info = odo.compute_odometry_information_matrix(
                source.depth,
                target.depth,
                self.K_t,
                self.core.Tensor(t),
                0.02,
                1000.0,
                self.options.depth_max_m,
            ).numpy()
        except RuntimeError:
            info = np.zeros((6, 6))
        return info.astype(np.float64) + np.eye(6) * 1.0

    def _good(self, t: np.ndarray, fit: float, rmse: float, gyro_pred: np.ndarray) -> bool:
        o = self.options
        if not (np.all(np.isfinite(t)) and fit >= o.min_fitness and rmse <= o.max_inlier_rmse_m):
            return False
        return rotation_deg(gyro_pred.T @ t[:3, :3]) <= o.gyro_gate_deg

    def _learn_bias(self, r_visual: np.ndarray, samples: list, t_from: float, t_to: float) -> None:
        """Gyro bias = mean (gyro - visual rate) over well-tracked frames (an EMA after the first 30)."""
        if t_to - t_from <= 0 or not samples:
            return
        r_gyro = gyro_rotation(samples, t_from, t_to, self.gyro_bias)
        delta = r_gyro.T @ r_visual  # residual rotation the bias caused
        angle = math.radians(rotation_deg(delta))
        if angle > 0.05:
            return
        w = np.array([delta[2, 1] - delta[1, 2], delta[0, 2] - delta[2, 0], delta[1, 0] - delta[0, 1]]) / 2
        residual_rate = -w / (t_to - t_from)
        self._bias_n += 1
        alpha = 1.0 / self._bias_n if self._bias_n < 30 else 1.0 / 30
        self.gyro_bias = self.gyro_bias + alpha * residual_rate

    def _update_bias(self, pose, imu, prev_pose, prev_t: float, t: float) -> None:
        """While the vehicle is still parked, the gyro's mean is its bias; when it moves off, that mean is
        kept (>= ``min_still_samples``) or, without a standstill, the bias is learnt against the images."""
        o = self.options
        if self._still is not None:
            gyro = np.array([s["gyro_rps"] for s in imu], float)
            accel = np.array([s["accel_mps2"] for s in imu], float)
            quiet = len(imu) >= 5 and accel.std(axis=0).max() < 0.06 and gyro.std(axis=0).max() < 0.012
            if quiet and np.linalg.norm(pose[:3, 3]) < o.still_m:  # zero-velocity: IMU and images agree
                self._still.extend(gyro)
                return
            if len(self._still) >= o.min_still_samples:
                self.gyro_bias = np.mean(self._still, axis=0)
                self.traj.gyro_bias = {"source": "standstill", "samples": len(self._still)}
            else:
                self.traj.gyro_bias = {"source": "learnt online (no standstill at the start)"}
            self._still = None
        if self.traj.gyro_bias.get("source") != "standstill":
            self._learn_bias(prev_pose[:3, :3].T @ pose[:3, :3], imu, prev_t, t)

    def _gyro_edge(self, k_new: int, rel: np.ndarray) -> None:
        """An edge holding the gyro's rotation between two keyframes (translation left to the images)."""
        if self._gyro_kf_s <= 0 or self.traj.gyro_bias.get("source") != "standstill":
            return
        t = rel.copy()
        t[:3, :3] = self._gyro_kf
        sigma = max(GYRO_ANGLE_WALK * math.sqrt(self._gyro_kf_s), self.options.gyro_sigma_floor_rad)
        info = np.diag([1 / sigma**2] * 3 + [1e-6] * 3)
        self.traj.edges.append((k_new, k_new - 1, t, info, False))

    def _new_keyframe(self, frame: RGBDFrame, rgbd, pose: np.ndarray) -> None:
        kf = Keyframe(frame.index, frame.t_s, pose, frame.color.copy(), frame.depth_mm.copy(), self._path)
        self.traj.keyframes.append(kf)
        self._kf_rgbd = rgbd

    def track(self, frame: RGBDFrame) -> None:
        """Add one frame: track it, maybe make it a keyframe."""
        rgbd = self.rgbd(frame.color, frame.depth_mm)
        imu = frame.meta.get("imu") or []
        accel = [s["accel_mps2"] for s in imu]
        self.traj.gravity_cam.append(np.mean(accel, axis=0) if accel else np.full(3, np.nan))
        self.traj.times.append(frame.t_s)
        if self._prev is None:
            self._new_keyframe(frame, rgbd, np.eye(4))
            self.traj.frame_kf.append(0)
            self.traj.frame_rel.append(np.eye(4))
            self._prev = (rgbd, np.eye(4), frame.t_s)
            return
        prev_rgbd, prev_pose, prev_t = self._prev
        kf = self.traj.keyframes[-1]
        pred_rel = np.eye(4)  # cur -> prev
        pred_rel[:3, :3] = (
            gyro_rotation(imu, prev_t, frame.t_s, self.gyro_bias) if imu else self._velocity[:3, :3]
        )
        pred_rel[:3, 3] = self._velocity[:3, 3]
        pose = self._track_pose(rgbd, prev_rgbd, prev_pose, kf, pred_rel)
        if imu:
            self._update_bias(pose, imu, prev_pose, prev_t, frame.t_s)
            self._gyro_kf = self._gyro_kf @ gyro_rotation(imu, prev_t, frame.t_s, self.gyro_bias)
            self._gyro_kf_s += frame.t_s - prev_t
        rel_prev = np.linalg.inv(prev_pose) @ pose
        self._path += float(np.linalg.norm(rel_prev[:3, 3]))
        self._velocity = rel_prev
        self._prev = (rgbd, pose, frame.t_s)
        self._maybe_keyframe(frame, rgbd, pose, kf)

    def _track_pose(self, rgbd, prev_rgbd, prev_pose, kf: Keyframe, pred_rel: np.ndarray) -> np.ndarray:
        """Camera -> map of the new frame: keyframe odometry, else frame-to-frame, else the prediction."""
        pred_pose = prev_pose @ pred_rel
        init = np.linalg.inv(kf.pose) @ pred_pose
        t, fit, rmse = self.register(rgbd, self._kf_rgbd, init)
        gyro_kf = init[:3, :3]
        if self._good(t, fit, rmse, gyro_kf):
            return kf.pose @ t
        self.traj.fallbacks += 1
        t, fit, rmse = self.register(rgbd, prev_rgbd, pred_rel)
        if self._good(t, fit, rmse, pred_rel[:3, :3]):
            return prev_pose @ t
        self.traj.lost += 1
        return pred_pose

    def _maybe_keyframe(self, frame: RGBDFrame, rgbd, pose: np.ndarray, kf: Keyframe) -> None:
        rel = np.linalg.inv(kf.pose) @ pose
        o = self.options
        if np.linalg.norm(rel[:3, 3]) >= o.keyframe_m or rotation_deg(rel) >= o.keyframe_deg:
            k_prev = len(self.traj.keyframes) - 1
            info = self.information(rgbd, self._kf_rgbd, rel)
            self._new_keyframe(frame, rgbd, pose)
            self.traj.edges.append((k_prev + 1, k_prev, rel, info, False))  # source -> target
            self._gyro_edge(k_prev + 1, rel)
            self._gyro_kf, self._gyro_kf_s = np.eye(3), 0.0
            self.traj.frame_kf.append(k_prev + 1)
            self.traj.frame_rel.append(np.eye(4))
        else:
            self.traj.frame_kf.append(len(self.traj.keyframes) - 1)
            self.traj.frame_rel.append(rel)


# ---------------------------------------------------------------------------------------- loops + graph
def loop_candidates(traj: Trajectory, options: OdometryOptions) -> list[tuple[int, int]]:
    """(i, j) keyframe pairs, j > i: close in space and angle, far apart along the path; the nearest i per j."""
    kfs = traj.keyframes
    pos = np.array([k.pose[:3, 3] for k in kfs])
    out = []
    for j in range(len(kfs)):
        best, best_d = None, options.loop_radius_m
        for i in range(j):
            if kfs[j].path_m - kfs[i].path_m < options.loop_min_path_m:
                break
            d = float(np.linalg.norm(pos[i] - pos[j]))
            if d < best_d and rotation_deg(kfs[i].pose[:3, :3].T @ kfs[j].pose[:3, :3]) < options.loop_deg:
                best, best_d = i, d
        if best is not None:
            out.append((best, j))
    return out


def close_loops(tracker: Tracker, traj: Trajectory) -> None:
    """Register loop candidates; accepted ones become uncertain edges (j -> i) with their correction."""
    o = tracker.options
    for i, j in loop_candidates(traj, o):
        ki, kj = traj.keyframes[i], traj.keyframes[j]
        src, dst = tracker.rgbd(kj.color, kj.depth_mm), tracker.rgbd(ki.color, ki.depth_mm)
        init = np.linalg.inv(ki.pose) @ kj.pose
        t, fit, rmse = tracker.register(src, dst, init, iterations=(30, 20, 20))
        correction = np.linalg.inv(init) @ t
        record = {
            "keyframes": [i, j],
            "fitness": round(fit, 3),
            "inlier_rmse_m": round(rmse, 4),
            "drift_m": round(float(np.linalg.norm(correction[:3, 3])), 4),
            "drift_deg": round(rotation_deg(correction), 3),
        }
        accepted = (
            fit >= o.loop_min_fitness and rmse <= o.max_inlier_rmse_m and record["drift_m"] < o.loop_radius_m
        )
        record["accepted"] = bool(accepted)
        traj.loops.append(record)
        if accepted:
            traj.edges.append((j, i, t, tracker.information(src, dst, t), True))


def optimise(traj: Trajectory) -> dict[str, Any]:
    """Levenberg-Marquardt on the keyframe pose graph (Open3D); keyframe poses updated in place."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    graph = reg.PoseGraph()
    for k in traj.keyframes:
        graph.nodes.append(reg.PoseGraphNode(k.pose))
    for s, t, trans, info, uncertain in traj.edges:
        graph.edges.append(reg.PoseGraphEdge(s, t, trans, info, uncertain=uncertain))
    if len(traj.keyframes) < 2:
        return {"optimised": False, "loop_edges": 0}
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=0.03,
        edge_prune_threshold=0.25,
        preference_loop_closure=2.0,
        reference_node=0,
    )
    reg.global_optimization(
        graph, reg.GlobalOptimizationLevenbergMarquardt(), reg.GlobalOptimizationConvergenceCriteria(), option
    )
    moved = []
    for k, node in zip(traj.keyframes, graph.nodes, strict=True):
        moved.append(float(np.linalg.norm(node.pose[:3, 3] - k.pose[:3, 3])))
        k.pose = np.asarray(node.pose)
    kept = sum(1 for e in graph.edges if e.uncertain and e.confidence > 0.5)
    gyro_edges = len(traj.edges) - len(traj.keyframes) + 1 - sum(1 for e in traj.edges if e[4])
    return {
        "optimised": True,
        "loop_edges": kept,
        "gyro_edges": gyro_edges,
        "max_keyframe_shift_m": round(max(moved), 4),
    }
