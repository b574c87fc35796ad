"""The simulated conveyor: tubers riding a belt under a downward-looking D405-like RGB-D camera.

World frame: the belt surface is z = 0 and moves along +x at ``belt_speed_mps``; the camera looks straight
down from ``camera_height_m`` over x = y = 0 (image x = world +x, so tubers cross the image left to right).
Every tuber is a perturbed ellipsoid (:class:`~agent.drivers.sim.render.BumpyEllipsoid`) resting on the belt
(lowest point at z = 0, small random tilt), with a randomised skin colour, 0-3 soil clods stuck to it, and
(``pin_fraction`` of them) an 11 mm push-pin head pressed into its upper side, as in the 3DPotatoTwin set-up.
Neighbours touch with probability ``touching_fraction``.

Depth gets a D405-like error model (:func:`d405_depth`): stereo error growing with the square of depth
(sigma_z = z^2 * sigma_d / (f * b), D405 baseline 18 mm, subpixel RMS ~0.08 px: Intel's D400 depth
tuning guide), spatially correlated by the matching window; the band of background the right imager cannot
see beside each object's left edge invalidated (holes at edges); flying pixels mixing foreground and
background across silhouettes; a little random dropout.

``ConveyorScene.ground_truth()`` lists every tuber near the view at the current belt time: id, shape
parameters (the exact mesh comes from :func:`tuber_mesh`), volume, principal axes and extents, pose
(local -> world) at this frame, the pin's head centre and normal, and the pixels it covers.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from agent.drivers.sim import texture as tx
from agent.drivers.sim.render import (
    BumpyEllipsoid,
    Cylinder,
    Lighting,
    PinholeCamera,
    Planar,
    Render,
    Temperature,
    frame_from_z,
    look_at,
    render_primitives,
    rigid,
    rotation_axis_angle,
    rotation_z,
)

# Intel RealSense D405 (datasheet; factory intrinsics of a real unit, ../shared/data/realsense_d405_intrinsics)
D405_BASELINE_M = 0.018
D405_FX_1280 = 653.76
D405_FY_1280 = 652.12
D405_CX_1280 = 643.48
D405_CY_1280 = 366.06
PIN_HEAD_DIAMETER_M = 0.011
PIN_HEAD_HEIGHT_M = 0.004
VIEW_MARGIN_M = 0.15  # tubers this far beyond the image edge are still rendered / listed


def d405_camera(width: int = 1280, height: int = 720) -> PinholeCamera:
    """The D405's colour intrinsics scaled to a resolution of the same aspect."""
    s = width / 1280.0
    return PinholeCamera(
        width, height, D405_FX_1280 * s, D405_FY_1280 * s, D405_CX_1280 * s, D405_CY_1280 * s
    )


@dataclass
class BeltTuber:
    id: int
    body: BumpyEllipsoid
    rest: np.ndarray  # local -> world at belt offset 0
    x0: float
    stats: dict[str, Any]
    extras: list  # soil clods and the pin head (primitives fixed to the tuber)
    rest_extras: list  # their local -> world at belt offset 0
    pin: dict[str, Any] | None

    def pose(self, offset_m: float) -> np.ndarray:
        return rigid(None, (offset_m, 0.0, 0.0)) @ self.rest


def _skin(rng: np.random.Generator) -> tx.Material:
    """Skin colours of real cultivars vary: pale yellow, buff, russet brown, red."""
    kind = rng.choice(["yellow", "buff", "russet", "red"], p=[0.35, 0.25, 0.2, 0.2])
    base = {
        "yellow": (0.85, 0.72, 0.42),
        "buff": (0.78, 0.64, 0.45),
        "russet": (0.58, 0.42, 0.26),
        "red": (0.66, 0.28, 0.24),
    }[kind]
    rgb = tuple(float(np.clip(c * rng.uniform(0.85, 1.12), 0, 1)) for c in base)
    dark = tuple(float(c * rng.uniform(0.45, 0.65)) for c in rgb)
    return tx.Material(
        "skin", rgb, texel_m=float(rng.uniform(1.8e-4, 2.6e-4)), secondary_rgb=dark
    ).with_offsets(rng)


def _random_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _make_body(rng: np.random.Generator, index: int) -> BumpyEllipsoid:
    length = rng.uniform(0.032, 0.058)  # semi-axes: tubers of 65-115 mm
    width = length * rng.uniform(0.62, 0.88)
    thick = width * rng.uniform(0.72, 0.92)
    n_bumps, n_eyes = int(rng.integers(4, 9)), int(rng.integers(4, 10))
    amps = np.concatenate(
        [rng.uniform(-0.4, 1.0, n_bumps) * rng.uniform(0.03, 0.08), -rng.uniform(0.01, 0.02, n_eyes)]
    )
    kappas = np.concatenate([rng.uniform(3.0, 9.0, n_bumps), rng.uniform(150.0, 300.0, n_eyes)])
    return BumpyEllipsoid(
        name=f"tuber{index}",
        role="tuber",
        material=_skin(rng),
        temperature=Temperature(20.0, (0.0, 0.0, 0.0)),
        axes=(float(length), float(width), float(thick)),
        bump_amplitudes=tuple(map(float, amps)),
        bump_kappas=tuple(map(float, kappas)),
        bump_centres=tuple(map(tuple, _random_unit(rng, n_bumps + n_eyes))),
        mount="world",
    )


def _resting_pose(body: BumpyEllipsoid, rng: np.random.Generator, y: float) -> tuple[np.ndarray, np.ndarray]:
    """Local -> world with the tuber lying on its flat side (small random tilt), lowest point on z = 0;
    also the dense surface sample used to find it (world, before the x placement)."""
    tilt_axis = np.array([*rng.standard_normal(2), 0.0])
    rot = rotation_z(float(rng.uniform(0, 360))) @ rotation_axis_angle(tilt_axis, float(rng.uniform(0, 8)))
    dirs = _random_unit(np.random.default_rng(0), 20000)
    pts = np.stack(body.surface_points(dirs[:, 0], dirs[:, 1], dirs[:, 2]), axis=1) @ rot.T
    pose = rigid(rot, (0.0, y, -float(pts[:, 2].min())))
    return pose, pts + pose[:3, 3]


def _surface_frame(body: BumpyEllipsoid, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Surface point and outward normal (local frame) in direction ``u``."""
    p = np.array(body.surface_points(u[0:1], u[1:2], u[2:3]))[:, 0]
    n = np.array(body.normal(p[0:1], p[1:2], p[2:3]), float)[:, 0]
    return p, n / np.linalg.norm(n)


def _upward_direction(
    body: BumpyEllipsoid, rot: np.ndarray, rng: np.random.Generator, min_up: float
) -> np.ndarray:
    for _ in range(200):
        u = _random_unit(rng, 1)[0]
        _, n = _surface_frame(body, u)
        if (rot @ n)[2] > min_up:
            return u
    return rot.T @ np.array([0.0, 0.0, 1.0])


def _attachments(body: BumpyEllipsoid, rest: np.ndarray, rng: np.random.Generator, with_pin: bool):
    """Soil clods (flat soil-coloured discs on the skin) and the pin head, with their rest poses."""
    prims, poses, pin = [], [], None
    rot = rest[:3, :3]
    soil = tx.Material(
        "soil",
        tuple(float(c) for c in rng.uniform([0.28, 0.2, 0.12], [0.42, 0.32, 0.2])),
        1.5e-4,
        secondary_rgb=(0.18, 0.13, 0.08),
    ).with_offsets(rng)
    for k in range(int(rng.integers(0, 4))):
        p, n = _surface_frame(body, _upward_direction(body, rot, rng, -0.2))
        r = float(rng.uniform(0.004, 0.012))
        disc = Planar(
            name=f"{body.name}.soil{k}",
            role="soil",
            material=soil,
            temperature=Temperature(20.0, (0, 0, 0)),
            shape="ellipse",
            a=r,
            b=r * float(rng.uniform(0.5, 1.0)),
            mount="world",
        )
        prims.append(disc)
        poses.append(rest @ rigid(frame_from_z(n), p + n * 0.0004))
    if with_pin:
        p, n = _surface_frame(body, _upward_direction(body, rot, rng, 0.6))
        hue = float(rng.uniform(0, 180))
        rgb = cv2.cvtColor(np.uint8([[[hue, 230, 235]]]), cv2.COLOR_HSV2RGB)[0, 0] / 255.0
        head = Cylinder(
            name=f"{body.name}.pin",
            role="pin",
            material=tx.Material("plain", tuple(float(c) for c in rgb)),
            temperature=Temperature(20.0, (0, 0, 0)),
            radius=PIN_HEAD_DIAMETER_M / 2,
            length=PIN_HEAD_HEIGHT_M,
            cap_top=True,
            mount="world",
        )
        prims.append(head)
        poses.append(rest @ rigid(frame_from_z(n), p - n * 0.0005))
        pin = {
            "surface_point_local": p,
            "normal_local": n,
            "rgb": [float(c) for c in rgb],
            "head_top_local": p + n * (PIN_HEAD_HEIGHT_M - 0.0005),
        }
    return prims, poses, pin


def build_belt(
    rng: np.random.Generator, n_tubers: int, touching_fraction: float, pin_fraction: float, start_x: float
) -> list[BeltTuber]:
    """Tubers in belt order: the first reaches the view first (they ride towards +x)."""
    tubers: list[BeltTuber] = []
    front = start_x  # the x (at belt offset 0) the next tuber's leading edge must stay behind
    lane_y = 0.0
    for i in range(n_tubers):
        body = _make_body(rng, i)
        touching = i > 0 and rng.uniform() < touching_fraction
        lane_y = float(lane_y + rng.uniform(-0.01, 0.01)) if touching else float(rng.uniform(-0.09, 0.09))
        rest, pts = _resting_pose(body, rng, lane_y)
        gap = float(rng.uniform(-0.001, 0.0)) if touching else float(rng.uniform(0.015, 0.07))
        # slide it back so its leading edge sits ``gap`` behind the previous tuber's trailing edge, measured
        # where the two overlap across the belt (touching pairs touch)
        shift = front - gap - float(pts[:, 0].max())
        rest[0, 3] += shift
        pts[:, 0] += shift
        stats = body.integrals(96, 192)
        prims, poses, pin = _attachments(body, rest, rng, rng.uniform() < pin_fraction)
        tubers.append(BeltTuber(i, body, rest, float(rest[0, 3]), stats, prims, poses, pin))
        front = float(pts[:, 0].min())
    return tubers


def d405_depth(
    depth_m: np.ndarray,
    fx: float,
    rng: np.random.Generator,
    *,
    subpixel_rms: float = 0.08,
    flying_fraction: float = 0.35,
    dropout: float = 0.003,
) -> np.ndarray:
    """D405-like measured depth (m, 0 = no value) from true depth; see the module docstring."""
    z = np.array(depth_m, np.float32, copy=True)
    valid = z > 0
    fb = np.float32(fx * D405_BASELINE_M)
    noise = cv2.GaussianBlur(rng.standard_normal(z.shape).astype(np.float32), (0, 0), 1.2)
    noise *= np.float32(1.0 / max(float(noise.std()), 1e-6))
    z = np.where(valid, z + z * z * np.float32(subpixel_rms) / fb * noise, 0).astype(np.float32)
    disp = np.where(valid, fb / np.maximum(depth_m, 1e-6), 0).astype(np.float32)
    occluded = np.zeros(z.shape, bool)
    for k in range(1, 16):  # a pixel the right imager cannot see: a nearer surface k px to its right
        occluded[:, :-k] |= disp[:, k:] - disp[:, :-k] > k
    # silhouettes: neighbours more than 1 cm apart in depth
    dz = np.zeros(z.shape, np.float32)
    dz[:, 1:] = np.abs(np.diff(depth_m, axis=1))
    dz[:, :-1] = np.maximum(dz[:, :-1], dz[:, 1:])
    edge = cv2.dilate(((dz > 0.01) & valid).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    flying = edge & (rng.uniform(size=z.shape) < flying_fraction)
    far = cv2.dilate(depth_m, np.ones((3, 3), np.uint8))
    near = -cv2.dilate(-np.where(valid, depth_m, 9.0).astype(np.float32), np.ones((3, 3), np.uint8))
    mix = rng.uniform(0.2, 0.8, z.shape).astype(np.float32)
    z = np.where(flying, near + (far - near) * mix, z)
    lost = (
        occluded
        | (edge & ~flying & (rng.uniform(size=z.shape) < 0.3))
        | (rng.uniform(size=z.shape) < dropout)
    )
    z[lost | ~valid] = 0.0
    return z


class ConveyorScene:
    """A belt of tubers; ``at_time(t)`` moves it, ``render`` and ``ground_truth`` show that instant."""

    name = "conveyor"

    def __init__(
        self,
        seed: int = 0,
        *,
        n_tubers: int = 50,
        belt_speed_mps: float = 0.8,
        camera_height_m: float = 0.33,
        touching_fraction: float = 0.3,
        pin_fraction: float = 0.6,
        start_s: float = 0.0,
    ):
        if not 0 < belt_speed_mps <= 3.0:
            raise ValueError(f"conveyor: belt_speed_mps must be in (0, 3], got {belt_speed_mps!r}")
        if not 1 <= int(n_tubers) <= 2000:
            raise ValueError(f"conveyor: n_tubers must be 1..2000, got {n_tubers!r}")
        if not 0.12 <= camera_height_m <= 0.6:
            raise ValueError(
                f"conveyor: camera_height_m must be 0.12..0.6 (D405 range), got {camera_height_m!r}"
            )
        self.seed = int(seed)
        self.params = {
            "n_tubers": int(n_tubers),
            "belt_speed_mps": float(belt_speed_mps),
            "camera_height_m": float(camera_height_m),
            "touching_fraction": float(touching_fraction),
            "pin_fraction": float(pin_fraction),
        }
        rng = np.random.default_rng(np.random.SeedSequence([0xC0FFEE, self.seed]))
        self.speed = float(belt_speed_mps)
        self.height = float(camera_height_m)
        half_view = self.height * D405_CX_1280 / D405_FX_1280
        self.tubers = build_belt(rng, int(n_tubers), touching_fraction, pin_fraction, -half_view - 0.02)
        belt_rgb = tuple(float(c) for c in rng.uniform([0.12, 0.12, 0.12], [0.3, 0.3, 0.28]))
        self.belt = Planar(
            name="belt",
            role="belt",
            material=tx.Material("cloth", belt_rgb, 4e-4).with_offsets(rng),
            temperature=Temperature(20.0, (0, 0, 0)),
            shape="rect",
            a=3.0,
            b=0.35,
            mount="world",
        )
        self.lighting = Lighting(
            ambient=float(rng.uniform(0.4, 0.6)),
            diffuse=float(rng.uniform(0.45, 0.7)),
            light_offset_cam=(0.0, float(rng.uniform(-0.1, 0.1)), 0.0),
        )
        self.noise = {
            "subpixel_rms": float(rng.uniform(0.06, 0.11)),
            "flying_fraction": float(rng.uniform(0.2, 0.5)),
        }
        self.time_s = float(start_s)
        self.frame_index = 0
        self._lock = threading.Lock()
        self.last_object_id: np.ndarray | None = None
        self._ids: dict[int, int] = {}

    # --- time and geometry
    def at_time(self, t_s: float) -> None:
        with self._lock:
            self.time_s = float(t_s)
            self.frame_index += 1

    @property
    def offset_m(self) -> float:
        return self.speed * self.time_s

    def duration_s(self) -> float:
        """Belt time until the last tuber has left the view."""
        half_view = self.height * D405_CX_1280 / D405_FX_1280
        return (half_view + 0.1 - min(t.x0 for t in self.tubers) + 0.1) / self.speed

    def world_to_cam(self) -> np.ndarray:
        return look_at((0.0, 0.0, self.height), (0.0, 0.0, 0.0))

    def _near_view(self, t: BeltTuber, offset: float, cam: PinholeCamera) -> bool:
        half = self.height * max(cam.cx, cam.width - cam.cx) / cam.fx + VIEW_MARGIN_M
        return abs(t.x0 + offset) < half

    # --- rendering
    def render(
        self,
        camera: PinholeCamera,
        world_to_cam: np.ndarray,
        turntable_deg: float = 0.0,
        outputs=("color", "depth"),
        exposure_gain: float = 1.0,
        **_ignored,
    ) -> Render:
        """Colour, D405-like depth (m) and object ids at the current belt time. Depth noise is drawn
        afresh for every frame (seeded by scene seed and frame index)."""
        with self._lock:
            offset, frame = self.offset_m, self.frame_index
        self.belt.pose = rigid(None, (offset % 1.0, 0.0, 0.0))
        prims = [self.belt]
        self._ids = {}
        for t in self.tubers:
            if not self._near_view(t, offset, camera):
                continue
            t.body.pose = t.pose(offset)
            prims.append(t.body)
            for prim, rest in zip(t.extras, t.rest_extras, strict=True):
                prim.pose = rigid(None, (offset, 0.0, 0.0)) @ rest
                prims.append(prim)
        for index, prim in enumerate(prims):
            prim.object_id = index
        for t in self.tubers:
            if t.body in prims:
                self._ids[t.id] = t.body.object_id
        wanted = tuple(dict.fromkeys((*outputs, "depth", "object_id")))
        out = render_primitives(
            prims,
            camera,
            world_to_cam,
            outputs=wanted,
            background_rgb=(0.1, 0.1, 0.1),
            lighting=self.lighting,
            exposure_gain=exposure_gain,
        )
        self.last_object_id = out.object_id
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, frame, 17]))
        depth = d405_depth(out.depth, camera.fx, rng, **self.noise) if "depth" in outputs else None
        return Render(
            color=out.color, depth=depth, object_id=out.object_id if "object_id" in outputs else None
        )

    def clear_cache(self) -> None:
        pass

    def objects(self) -> list[dict[str, Any]]:
        return [{"id": t.id, "name": t.body.name, "role": "tuber"} for t in self.tubers]

    # --- truth
    def tuber_truth(self, t: BeltTuber, offset: float) -> dict[str, Any]:
        to_world = t.pose(offset)
        rot = to_world[:3, :3]
        out = {
            "id": t.id,
            "shape": {
                "semi_axes_m": list(t.body.axes),
                "bump_amplitudes": list(t.body.bump_amplitudes),
                "bump_kappas": list(t.body.bump_kappas),
                "bump_centres": [list(c) for c in t.body.bump_centres],
            },
            "volume_m3": t.stats["volume"],
            "surface_area_m2": t.stats["area"],
            "axis_lengths_m": list(t.stats["extents"]),
            "principal_axes_world": (rot @ t.stats["principal_axes"]).T.tolist(),
            "centroid_m": (rot @ t.stats["centroid"] + to_world[:3, 3]).tolist(),
            "local_to_world": to_world.tolist(),
            "height_m": float(to_world[2, 3] + self._top_local_z(t)),
            "skin_rgb": list(t.body.material.rgb),
            "pin": None,
        }
        if t.pin is not None:
            out["pin"] = {
                "head_top_m": (rot @ t.pin["head_top_local"] + to_world[:3, 3]).tolist(),
                "normal_world": (rot @ t.pin["normal_local"]).tolist(),
                "head_top_local": list(t.pin["head_top_local"]),
                "normal_local": list(t.pin["normal_local"]),
                "rgb": t.pin["rgb"],
                "head_diameter_m": PIN_HEAD_DIAMETER_M,
            }
        ids = self.last_object_id
        if ids is not None and t.id in self._ids:
            out["visible_px"] = int(np.count_nonzero(ids == self._ids[t.id]))
        return out

    def _top_local_z(self, t: BeltTuber) -> float:
        if not hasattr(t, "_top"):
            dirs = _random_unit(np.random.default_rng(1), 20000)
            pts = (
                np.stack(t.body.surface_points(dirs[:, 0], dirs[:, 1], dirs[:, 2]), axis=1) @ t.rest[:3, :3].T
            )
            t._top = float(pts[:, 2].max())
        return t._top

    def ground_truth(self, turntable_deg: float = 0.0) -> dict[str, Any]:
        offset = self.offset_m
        cam = d405_camera()
        near = [self.tuber_truth(t, offset) for t in self.tubers if self._near_view(t, offset, cam)]
        return {
            "scene": "conveyor",
            "seed": self.seed,
            "params": self.params,
            "units": {"length": "m", "volume": "m^3", "speed": "m/s"},
            "time_s": self.time_s,
            "belt": {
                "speed_mps": self.speed,
                "direction_world": [1.0, 0.0, 0.0],
                "offset_m": offset,
                "plane_world": [0.0, 0.0, 1.0, 0.0],
            },
            "camera_height_m": self.height,
            "tuber_count": len(self.tubers),
            "tubers": near,
        }


def tuber_body(shape: dict[str, Any]) -> BumpyEllipsoid:
    """The exact tuber of a truth record's ``shape``."""
    return BumpyEllipsoid(
        name="tuber",
        role="tuber",
        material=tx.Material("plain", (0.8, 0.7, 0.5)),
        temperature=Temperature(20.0, (0, 0, 0)),
        axes=tuple(shape["semi_axes_m"]),
        bump_amplitudes=tuple(shape["bump_amplitudes"]),
        bump_kappas=tuple(shape["bump_kappas"]),
        bump_centres=tuple(map(tuple, shape["bump_centres"])),
    )


def tuber_mesh(shape: dict[str, Any], n_lat: int = 48, n_lon: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) m, faces (M, 3)) of the tuber in its local frame: a latitude-longitude grid on
    its radial function (the shape is star-shaped, so the grid is a closed manifold)."""
    body = tuber_body(shape)
    theta = np.linspace(0, math.pi, n_lat + 1)[1:-1]
    phi = np.arange(n_lon) * 2 * math.pi / n_lon
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    u = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    u = np.vstack([[0, 0, 1.0], u, [0, 0, -1.0]])
    verts = np.stack(body.surface_points(u[:, 0], u[:, 1], u[:, 2]), axis=1)
    faces = []
    ring = lambda i: 1 + i * n_lon  # noqa: E731
    for j in range(n_lon):
        faces.append([0, ring(0) + j, ring(0) + (j + 1) % n_lon])
        faces.append([len(verts) - 1, ring(n_lat - 2) + (j + 1) % n_lon, ring(n_lat - 2) + j])
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b = ring(i) + j, ring(i) + (j + 1) % n_lon
            c, d = ring(i + 1) + j, ring(i + 1) + (j + 1) % n_lon
            faces += [[a, c, b], [b, c, d]]
    return verts, np.asarray(faces, np.int64)


def sample_tuber_surface(shape: dict[str, Any], n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) local points uniform by area on the exact tuber."""
    return tuber_body(shape).sample_local(n, rng)


def open_conveyor(options: Any) -> tuple[ConveyorScene, PinholeCamera, np.ndarray]:
    """The hook of ``sim.rgbd`` with ``scene = "conveyor"``: scene, D405 intrinsics at the configured size
    (16:9), and the downward view."""
    width = options.width or 1280
    height = options.height or round(width * 9 / 16)
    scene = ConveyorScene(
        options.seed,
        n_tubers=getattr(options, "belt_tubers", 50),
        belt_speed_mps=getattr(options, "belt_speed_mps", 0.8),
    )
    return scene, d405_camera(width, height), scene.world_to_cam()


def _albedo_at(prim: Any, local: np.ndarray) -> np.ndarray:
    """Unlit sRGB (uint8) of a primitive's surface at local points (what a multi-view model records)."""
    px, py, pz = (local[:, i].astype(np.float32) for i in range(3))
    if prim.material.kind == "plain":
        rgb = np.repeat(np.asarray(prim.material.rgb, np.float32)[None], len(local), 0)
    else:
        nx, ny, nz = (
            np.asarray(v, np.float32) * np.ones(len(local), np.float32) for v in prim.normal(px, py, pz)
        )
        norm = np.sqrt(nx * nx + ny * ny + nz * nz) + 1e-12
        nx, ny, nz = nx / norm, ny / norm, nz / norm
        chans = tx.texture_channels(prim.material, prim.projections(px, py, pz, nx, ny, nz))
        rgb = tx.albedo(prim.material, chans, prim.pattern(px, py, pz))
    return np.clip(rgb * 255 * 0.85 + 0.5, 0, 255).astype(np.uint8)


def twin_cloud(t: BeltTuber, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The tuber's complete coloured surface in its own frame (local), with its pin head and soil: the
    "digital twin" a close-range multi-view (SfM) scan of the same tuber would give."""
    pts = t.body.sample_local(n, rng)
    cols = _albedo_at(t.body, pts)
    to_local = np.linalg.inv(t.rest)
    out_p, out_c = [pts], [cols]
    for prim, rest in zip(t.extras, t.rest_extras, strict=True):
        m = max(50, int(n * prim.surface_area() / t.stats["area"]))
        local = prim.sample_local(m, rng)
        part_to_body = to_local @ rest
        out_p.append(local @ part_to_body[:3, :3].T + part_to_body[:3, 3])
        out_c.append(_albedo_at(prim, local))
    return np.concatenate(out_p), np.concatenate(out_c)
