"""The simulated UGV's motion around a greenhouse row, and the IMU it carries.

World frame: floor z = 0, the row along +x at y = 0 from x = 0 to ``row_length_m``. The vehicle drives a
loop around the row: along the aisle at y = -aisle, a half circle round the row's end, back along
y = +aisle, a half circle round its start (so a 20 m loop is a 6.2 m row with 0.9 m aisles). The RGB-D
camera looks out of the vehicle's left side, i.e. always at the row. The vehicle stands for
``standstill_s`` while the recording starts (as a UGV does for its IMU to initialise), then pulls away;
speed wanders by ±10 % around its mean and the floor is not quite flat (sub-degree roll and pitch, a few
mm of bounce).

The IMU (a D435i carries a Bosch BMI055) sits in the camera housing; its axes are the camera's (OpenCV:
x right, y down, z forward). Specific force and angular rate come from the exact motion, plus white
noise and a bias that random-walks. Figures from the BMI055 datasheet (BST-BMI055-DS000): accelerometer
noise density 150 ug/sqrt(Hz), zero-g offset up to +-70 mg (we draw 5-40 mg, a calibrated unit);
gyroscope noise density 0.014 deg/s/sqrt(Hz), zero-rate offset up to +-1 deg/s (we draw 0.1-0.5 deg/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRAVITY = 9.80665
ACCEL_NOISE_DENSITY = 150e-6 * GRAVITY  # m/s^2/sqrt(Hz), BMI055
GYRO_NOISE_DENSITY = math.radians(0.014)  # rad/s/sqrt(Hz), BMI055
ACCEL_BIAS_WALK = 4e-4  # m/s^2/sqrt(s): slow thermal drift of the offset
GYRO_BIAS_WALK = 2e-5  # rad/s/sqrt(s)


def loop_length(row_length_m: float, aisle_m: float, margin_m: float) -> float:
    return 2.0 * (row_length_m + 2.0 * margin_m) + 2.0 * math.pi * aisle_m


@dataclass(frozen=True)
class LoopPath:
    """Arc length -> position and heading on the loop round the row (counter-clockwise seen from above)."""

    row_length_m: float
    aisle_m: float = 0.9
    margin_m: float = 0.5

    @property
    def length(self) -> float:
        return loop_length(self.row_length_m, self.aisle_m, self.margin_m)

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) positions and (N,) headings (rad, of the direction of travel) at arc lengths ``s``."""
        x0, x1, a = -self.margin_m, self.row_length_m + self.margin_m, self.aisle_m
        straight, half = x1 - x0, math.pi * a
        s = np.mod(np.asarray(s, float), self.length)
        pos = np.zeros((s.size, 2))
        head = np.zeros(s.size)
        seg1 = s < straight
        seg2 = (s >= straight) & (s < straight + half)
        seg3 = (s >= straight + half) & (s < 2 * straight + half)
        seg4 = s >= 2 * straight + half
        pos[seg1] = np.stack([x0 + s[seg1], np.full(seg1.sum(), -a)], axis=1)
        phi = (s[seg2] - straight) / a - math.pi / 2  # round the far end, centre (x1, 0)
        pos[seg2] = np.stack([x1 + a * np.cos(phi), a * np.sin(phi)], axis=1)
        head[seg2] = phi + math.pi / 2
        pos[seg3] = np.stack([x1 - (s[seg3] - straight - half), np.full(seg3.sum(), a)], axis=1)
        head[seg3] = math.pi
        phi = (s[seg4] - 2 * straight - half) / a + math.pi / 2  # round the near end, centre (x0, 0)
        pos[seg4] = np.stack([x0 + a * np.cos(phi), a * np.sin(phi)], axis=1)
        head[seg4] = phi + math.pi / 2
        return pos, head


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


# vehicle body (x forward, y left, z up) -> camera (x right, y down, z forward): the camera looks left
BODY_TO_CAM_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]).T  # columns: cam axes


class VehicleMotion:
    """Camera pose of the UGV as a smooth function of time; randomised per seed."""

    def __init__(
        self,
        path: LoopPath,
        rng: np.random.Generator,
        speed_mps: float = 0.3,
        camera_height_m: float = 0.55,
        laps: float = 1.0,
        standstill_s: float = 2.0,
    ):
        self.path, self.camera_height = path, float(camera_height_m)
        self.standstill_s = float(standstill_s)  # parked while the recording starts (IMU initialisation)
        self.duration_s = self.standstill_s + 1.0 + laps * path.length / speed_mps
        # speed: mean plus two slow sinusoids (the driver is not a metronome), a 1 s ramp from standstill
        self._grid_t = np.arange(0.0, self.duration_s + 2.0, 0.005)
        f = rng.uniform(0.03, 0.12, 2)
        ph = rng.uniform(0, 2 * np.pi, 2)
        v = speed_mps * (1 + 0.06 * np.sin(2 * np.pi * f[0] * self._grid_t + ph[0]))
        v *= 1 + 0.04 * np.sin(2 * np.pi * f[1] * self._grid_t + ph[1])
        ramp = np.clip(self._grid_t - self.standstill_s, 0.0, 1.0)
        v *= ramp * ramp * (3 - 2 * ramp)
        s = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * np.diff(self._grid_t))])
        self._grid_s = s * (laps * path.length / np.interp(self.duration_s, self._grid_t, s))
        self._bumps = {
            "roll": (rng.uniform(0.2, 0.6, 2), rng.uniform(0.3, 1.5, 2), rng.uniform(0, 2 * np.pi, 2)),
            "pitch": (rng.uniform(0.2, 0.6, 2), rng.uniform(0.3, 1.5, 2), rng.uniform(0, 2 * np.pi, 2)),
            "bounce": (rng.uniform(0.001, 0.003, 2), rng.uniform(0.5, 2.0, 2), rng.uniform(0, 2 * np.pi, 2)),
        }

    def _wave(self, name: str, t: np.ndarray) -> np.ndarray:
        """Floor bumps: they grow with the speed (nothing rocks a parked vehicle)."""
        amp, freq, phase = self._bumps[name]
        moving = np.clip(t - self.standstill_s, 0.0, 1.0)
        wave = sum(a * np.sin(2 * np.pi * f * t + p) for a, f, p in zip(amp, freq, phase, strict=True))
        return wave * moving

    def cam_to_world(self, t) -> np.ndarray:
        """(N, 4, 4) camera-to-world at times ``t`` (s); a scalar gives (4, 4)."""
        scalar = np.ndim(t) == 0
        t = np.atleast_1d(np.asarray(t, float))
        s = np.interp(t, self._grid_t, self._grid_s)
        pos, head = self.path.at(s)
        roll = np.radians(self._wave("roll", t))
        pitch = np.radians(self._wave("pitch", t))
        body = _rot_z(head) @ _rot_y(pitch) @ _rot_x(roll)
        out = np.tile(np.eye(4), (t.size, 1, 1))
        out[:, :3, :3] = body @ BODY_TO_CAM_AXES
        out[:, :2, 3] = pos
        out[:, 2, 3] = self.camera_height + self._wave("bounce", t)
        return out[0] if scalar else out

    def world_to_cam(self, t: float) -> np.ndarray:
        return np.linalg.inv(self.cam_to_world(float(t)))


def _log_so3(r: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 3) rotation vectors (small angles: no special cases needed past pi)."""
    cos = np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    w = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], axis=1)
    scale = np.where(angle > 1e-9, angle / (2 * np.sin(np.maximum(angle, 1e-9))), 0.5)
    return w * scale[:, None]


class SimIMU:
    """200 Hz accelerometer + gyroscope in the camera frame; biases random-walk from a random start."""

    def __init__(
        self, motion: VehicleMotion, rng: np.random.Generator, rate_hz: float = 200.0,
        gyro_bias_step_rps: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ):  # fmt: skip
        self.motion, self.rate_hz = motion, float(rate_hz)
        self.rng = rng
        # a study knob (default off): the gyro's zero-rate offset steps once the vehicle pulls away, as
        # when the motors warm the housing (BMI055: offset drift +-0.015 deg/s per K); the standstill
        # bias the tracker learns is then wrong by this much for the whole run
        self.gyro_bias_step_rps = np.asarray(gyro_bias_step_rps, float)
        self.accel_bias0 = rng.uniform(0.05, 0.4, 3) * rng.choice([-1, 1], 3)  # m/s^2 (5-40 mg)
        self.gyro_bias0 = np.radians(rng.uniform(0.1, 0.5, 3)) * rng.choice([-1, 1], 3)
        n = int(motion.duration_s * self.rate_hz) + 2
        dt = 1.0 / self.rate_hz
        self._accel_bias = self.accel_bias0 + np.cumsum(rng.normal(0, ACCEL_BIAS_WALK * dt**0.5, (n, 3)), 0)
        self._gyro_bias = self.gyro_bias0 + np.cumsum(rng.normal(0, GYRO_BIAS_WALK * dt**0.5, (n, 3)), 0)
        sq = self.rate_hz**0.5  # white noise: sigma = density * sqrt(rate), one draw per sample
        self._accel_noise = rng.normal(0, ACCEL_NOISE_DENSITY * sq, (n, 3))
        self._gyro_noise = rng.normal(0, GYRO_NOISE_DENSITY * sq, (n, 3))

    def true_rates(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact (specific force m/s^2, angular rate rad/s) in the camera frame at times ``t``."""
        h = 1e-3
        c2w = [self.motion.cam_to_world(t + d) for d in (-h, 0.0, h)]
        accel_world = (c2w[2][:, :3, 3] - 2 * c2w[1][:, :3, 3] + c2w[0][:, :3, 3]) / h**2
        rot = c2w[1][:, :3, :3]
        force = np.einsum("nji,nj->ni", rot, accel_world + np.array([0.0, 0.0, GRAVITY]))
        rel = np.einsum("nji,njk->nik", c2w[0][:, :3, :3], c2w[2][:, :3, :3])
        return force, _log_so3(rel) / (2 * h)

    def samples(self, t_from: float, t_to: float) -> list[dict]:
        """Samples with t_from < t <= t_to (scene seconds): t_s, accel_mps2, gyro_rps."""
        k0 = max(math.floor(t_from * self.rate_hz) + 1, 0)
        k1 = math.floor(t_to * self.rate_hz)
        if k1 < k0:
            return []
        k = np.arange(k0, k1 + 1)
        t = k / self.rate_hz
        force, rate = self.true_rates(t)
        idx = np.clip(k, 0, len(self._accel_bias) - 1)
        accel = force + self._accel_bias[idx] + self._accel_noise[idx]
        gyro = rate + self._gyro_bias[idx] + self._gyro_noise[idx]
        gyro += np.outer(t > self.motion.standstill_s, self.gyro_bias_step_rps)
        return [
            {"t_s": round(float(ti), 6), "accel_mps2": a.round(5).tolist(), "gyro_rps": g.round(6).tolist()}
            for ti, a, g in zip(t, accel, gyro, strict=True)
        ]
