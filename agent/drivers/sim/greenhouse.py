"""The simulated tomato greenhouse: a row of string-hung plants seen by a UGV's D435i-like RGB-D camera.

World frame: floor z = 0, the target row along +x at y = 0 (plants from x = 0 to ``row_length_m``), the
neighbouring rows at y = +-``row_spacing_m``. Every plant is a stem (a slightly leaning, wobbling tube on
its string, the string carried on up to the wire), compound leaves (drooping elliptic blades on petioles),
and trusses of 2-6 fruit, spheres of radius 23-30 mm, red, turning or green; leaves hang in front of
some of them. Colours, light, spacing, sizes and leaf placement are drawn per seed.

The vehicle (:mod:`agent.drivers.sim.greenhouse_motion`) drives a loop around the target row; ``at_time``
moves it. Geometry is one triangle mesh ray-cast by Open3D's ``RaycastingScene`` (C++; ~0.1 s for a
640x480 view on one core), shaded with a sun + sky model and a world-fixed texture, so what the camera
sees is consistent from frame to frame (which RGB-D odometry needs).

Depth gets the D400-family stereo error model of :func:`agent.drivers.sim.conveyor.d405_depth` (error
growing with z^2 * subpixel / (f * b), correlated noise, edge holes, flying pixels, dropout) with the
D435i's 50 mm baseline (Intel D435i datasheet; subpixel RMS 0.06-0.1 px: Intel's D400 tuning guide).

Truth: :meth:`GreenhouseScene.truth` gives per-plant height, canopy width (extent across the row),
volume (convex hull of the plant), and every fruit's centre, radius and colour class; each frame's
``ground_truth()`` gives the camera pose and how many pixels of each fruit that view shows.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent.drivers.sim.conveyor import d405_depth
from agent.drivers.sim.greenhouse_motion import LoopPath, SimIMU, VehicleMotion
from agent.drivers.sim.render import PinholeCamera, Render

D435I_BASELINE_M = 0.050
D405_BASELINE_M = 0.018
FRUIT_RADIUS_M = (0.023, 0.030)
KIND_FLOOR, KIND_STEM, KIND_LEAF, KIND_FRUIT, KIND_STRING, KIND_OTHER = range(6)


def d435i_camera(width: int = 640, height: int = 480) -> PinholeCamera:
    """D435i depth-module intrinsics (87 x 58 deg; ~383 px focal at 640x480), colour aligned to depth."""
    f = 383.0 * width / 640.0
    return PinholeCamera(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)


# ---------------------------------------------------------------------------------------------- meshes
@dataclass
class MeshBuilder:
    """Triangles with a per-triangle object id, kind and albedo."""

    verts: list = field(default_factory=list)
    faces: list = field(default_factory=list)
    ids: list = field(default_factory=list)
    kinds: list = field(default_factory=list)
    albedo: list = field(default_factory=list)
    _n: int = 0

    def add(self, v: np.ndarray, f: np.ndarray, obj: int, kind: int, rgb) -> None:
        self.verts.append(np.asarray(v, np.float32))
        self.faces.append(np.asarray(f, np.int32) + self._n)
        self._n += len(v)
        self.ids.append(np.full(len(f), obj, np.int32))
        self.kinds.append(np.full(len(f), kind, np.int8))
        self.albedo.append(np.tile(np.asarray(rgb, np.float32), (len(f), 1)))

    def arrays(self) -> tuple[np.ndarray, ...]:
        return tuple(np.concatenate(x) for x in (self.verts, self.faces, self.ids, self.kinds, self.albedo))


def _grid_faces(rows: int, cols: int, wrap: bool) -> np.ndarray:
    """Two triangles per cell of a (rows + 1) x cols vertex grid (columns wrap round for tubes/spheres)."""
    i, j = np.meshgrid(np.arange(rows), np.arange(cols if wrap else cols - 1), indexing="ij")
    a = i * cols + j
    b = i * cols + (j + 1) % cols
    return np.concatenate([np.stack([a, a + cols, b], -1), np.stack([b, a + cols, b + cols], -1)]).reshape(
        -1, 3
    )


def tube(points: np.ndarray, radius: float, sides: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A tube of ``sides`` faces along a polyline (open ends)."""
    pts = np.asarray(points, float)
    d = pts[np.minimum(np.arange(len(pts)) + 1, len(pts) - 1)] - pts[np.maximum(np.arange(len(pts)) - 1, 0)]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ref = np.where(np.abs(d[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    a = np.cross(d, ref)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(d, a)
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.cos(ang)[None, :, None] * a[:, None] + np.sin(ang)[None, :, None] * b[:, None]
    verts = (pts[:, None] + radius * ring).reshape(-1, 3)
    return verts, _grid_faces(len(pts) - 1, sides, True)


def _unit_sphere_mesh(n_lat: int, n_lon: int) -> tuple[np.ndarray, np.ndarray]:
    theta = np.linspace(0, np.pi, n_lat + 1)
    phi = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    return v, _grid_faces(n_lat, n_lon, True)


_SPHERES: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def sphere(centre, radius: float, n_lat: int = 10, n_lon: int = 16) -> tuple[np.ndarray, np.ndarray]:
    if (n_lat, n_lon) not in _SPHERES:
        _SPHERES[(n_lat, n_lon)] = _unit_sphere_mesh(n_lat, n_lon)
    v, f = _SPHERES[(n_lat, n_lon)]
    return np.asarray(centre) + radius * v, f


def fruit_sphere(centre, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """A fruit's mesh: 20 x 32 facets, its vertices pushed out so the mesh holds the true sphere's volume.

    A polyhedron on the sphere lies inside it: the former 10 x 16 mesh held 4.9 % less volume (1.7 % less
    radius) than the truth it was scored against, a bias no fit can remove; this one holds it exactly, its surface within 0.4 % of the radius."""
    v, f = sphere((0.0, 0.0, 0.0), 1.0, 20, 32)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    volume = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0
    scale = (4.0 / 3.0 * math.pi / volume) ** (1.0 / 3.0)
    return np.asarray(centre) + radius * scale * v, f


def leaf_blade(base, azimuth, length, width, droop, rng) -> tuple[np.ndarray, np.ndarray]:
    """A drooping elliptic blade from ``base`` outwards along ``azimuth`` (a grid of 6 x 4 cells)."""
    u = np.linspace(0, 1, 7)
    w = np.linspace(-1, 1, 5)
    uu, ww = np.meshgrid(u, w, indexing="ij")
    half = width / 2 * np.sin(np.pi * np.clip(uu, 0.02, 0.98)) ** 0.8
    along = uu * length
    across = ww * half
    drop = -droop * along**2 / max(length, 1e-3) - 0.15 * np.abs(across) * rng.uniform(0.2, 1.0)
    d = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    s = np.array([-d[1], d[0], 0.0])
    tilt = rng.uniform(-0.9, 0.9)  # the blade is rolled about its midrib
    v = base + along[..., None] * d + across[..., None] * (s + tilt * np.array([0, 0, 1.0]))
    v[..., 2] += drop
    return v.reshape(-1, 3), _grid_faces(6, 5, False)


# ---------------------------------------------------------------------------------------------- plants
@dataclass
class Plant:
    id: int
    base: np.ndarray  # (x, y) on the floor
    stem: np.ndarray  # (N, 3) polyline
    leaves: list  # (verts, faces) blades and petioles
    fruits: list  # dicts: id, centre_m, radius_m, colour, truss
    colours: dict


def _colour(rng, rgb, spread=0.1) -> tuple:
    return tuple(float(np.clip(c * rng.uniform(1 - spread, 1 + spread), 0.02, 1.0)) for c in rgb)


def _fruit_colour(rng) -> tuple[str, tuple]:
    kind = rng.choice(["red", "turning", "green"], p=[0.45, 0.15, 0.4])
    base = {"red": (0.78, 0.12, 0.08), "turning": (0.85, 0.45, 0.12), "green": (0.52, 0.72, 0.28)}[kind]
    return str(kind), _colour(rng, base, 0.12)


def _trusses(rng, stem, height, plant_id, first_fruit_id) -> list[dict]:
    """2-3 trusses of 2-6 fruit. No fruit enters another, of its own truss or of another truss of the
    plant (fruit are solid; trusses at nearby heights used to interpenetrate: 39 pairs on seed 1, which
    no counting can resolve)."""
    fruits, fid = [], first_fruit_id
    on_plant: list[tuple[np.ndarray, float]] = []
    for truss in range(int(rng.integers(2, 4))):
        h = height * rng.uniform(0.15, 0.65)
        k = int(np.searchsorted(stem[:, 2], h))
        anchor = stem[min(k, len(stem) - 1)]
        az = rng.uniform(0, 2 * np.pi)
        kind, rgb = _fruit_colour(rng)
        placed: list[tuple[np.ndarray, float]] = []
        for _ in range(int(rng.integers(2, 7))):
            for _try in range(30):
                r = float(rng.uniform(*FRUIT_RADIUS_M))
                a = az + rng.uniform(-0.9, 0.9)
                dist = rng.uniform(0.035, 0.09)
                c = anchor + np.array([dist * math.cos(a), dist * math.sin(a), rng.uniform(-0.09, 0.0)])
                if all(np.linalg.norm(c - pc) > r + pr + 0.003 for pc, pr in placed + on_plant):
                    placed.append((c, r))
                    break
        on_plant += placed
        for c, r in placed:
            ripe_kind, ripe_rgb = (
                (kind, _colour(rng, rgb, 0.05)) if rng.uniform() < 0.8 else _fruit_colour(rng)
            )
            fruits.append(
                {
                    "id": fid,
                    "plant": plant_id,
                    "truss": truss,
                    "centre_m": [round(float(x), 6) for x in c],
                    "radius_m": round(r, 6),
                    "colour_class": ripe_kind,
                    "rgb": ripe_rgb,
                }
            )
            fid += 1
    return fruits


def make_plant(rng, plant_id: int, base_xy, first_fruit_id: int, colours: dict) -> Plant:
    height = float(rng.uniform(0.62, 1.0))
    n = 12
    z = np.linspace(0, height, n)
    lean = rng.normal(0, 0.04, 2)
    wobble = np.cumsum(rng.normal(0, 0.006, (n, 2)), axis=0)
    xy = np.asarray(base_xy) + np.outer(z / height, lean) + wobble - wobble[0]
    stem = np.column_stack([xy, z])
    leaves = []
    n_leaves = int(rng.integers(6, 11))
    heights = np.sort(rng.uniform(0.18, 0.92, n_leaves)) * height
    az0 = rng.uniform(0, 2 * np.pi)
    for i, h in enumerate(heights):
        k = min(int(np.searchsorted(z, h)), n - 1)
        az = az0 + i * 2.4 + rng.normal(0, 0.25)  # phyllotaxis near the golden angle
        petiole = rng.uniform(0.03, 0.07)
        d = np.array([math.cos(az), math.sin(az), 0.35])
        attach = stem[k] + petiole * d / np.linalg.norm(d)
        leaves.append(tube(np.stack([stem[k], attach]), 0.0025, 5))
        scale = 1.0 - 0.45 * (h / height)  # young leaves at the top are smaller
        leaves.append(
            leaf_blade(
                attach,
                az,
                rng.uniform(0.14, 0.22) * scale + 0.04,
                rng.uniform(0.08, 0.13) * scale + 0.02,
                rng.uniform(0.15, 0.5),
                rng,
            )
        )
    # the growing tip: a small leaf cluster that defines the plant's top
    leaves.append(leaf_blade(stem[-1], az0, 0.05, 0.03, -0.2, rng))
    fruits = _trusses(rng, stem, height, plant_id, first_fruit_id)
    return Plant(plant_id, np.asarray(base_xy, float), stem, leaves, fruits, colours)


# ---------------------------------------------------------------------------------------------- scene
class GreenhouseScene:
    """A row of tomato plants and the vehicle looping round it; see the module docstring."""

    name = "greenhouse"

    def __init__(
        self,
        seed: int = 0,
        *,
        row_length_m: float = 6.2,
        speed_mps: float = 0.3,
        aisle_m: float = 0.9,
        row_spacing_m: float = 1.8,
        laps: float = 1.0,
        strings: bool = True,
        exact_depth: bool = False,
        depth_noise_scale: float = 1.0,
        gyro_bias_step_dps: float = 0.0,
    ):
        if not 0.5 <= row_length_m <= 50:
            raise ValueError(f"greenhouse: row_length_m must be 0.5..50, got {row_length_m!r}")
        if not 0.05 <= speed_mps <= 2.0:
            raise ValueError(f"greenhouse: speed_mps must be 0.05..2, got {speed_mps!r}")
        if not 0.6 <= aisle_m <= 1.5 or not aisle_m * 1.5 <= row_spacing_m <= 4.0:
            raise ValueError(f"greenhouse: aisle {aisle_m!r} / row spacing {row_spacing_m!r} out of range")
        for name, value, lo, hi in (("depth_noise_scale", depth_noise_scale, 0.5, 5.0),
                                    ("gyro_bias_step_dps", gyro_bias_step_dps, -1.0, 1.0)):  # fmt: skip
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
                raise ValueError(f"greenhouse: {name} must be a number in {lo}..{hi}, got {value!r}")
        self.seed = int(seed)
        self.params = {
            "row_length_m": float(row_length_m),
            "speed_mps": float(speed_mps),
            "aisle_m": float(aisle_m),
            "row_spacing_m": float(row_spacing_m),
            "laps": float(laps),
            "depth_noise_scale": float(depth_noise_scale),
            "gyro_bias_step_dps": float(gyro_bias_step_dps),
        }
        rng = np.random.default_rng(np.random.SeedSequence([0x6EE4, self.seed]))
        self.path = LoopPath(float(row_length_m), float(aisle_m))
        self.motion = VehicleMotion(self.path, rng, speed_mps=speed_mps, laps=laps)
        # study knobs (bench/mapping_bench.py --bad): a yaw-rate offset step after the standstill (the
        # camera's y axis is the vehicle's vertical), a noisier depth unit
        step = (0.0, math.radians(float(gyro_bias_step_dps)), 0.0)
        self.imu = SimIMU(self.motion, np.random.default_rng([self.seed, 0x1A0]), gyro_bias_step_rps=step)
        self.colours = {
            "leaf": _colour(rng, (0.16, 0.42, 0.12), 0.2),
            "stem": _colour(rng, (0.3, 0.5, 0.2), 0.15),
            "floor": _colour(rng, (0.55, 0.52, 0.48), 0.2),
            "string": (0.85, 0.85, 0.8),
        }
        self.light = {
            "sun_dir": self._sun(rng),
            "sun": float(rng.uniform(0.45, 0.8)),
            "sky": float(rng.uniform(0.3, 0.5)),
            "texture_seed": int(rng.integers(0, 2**31)),
        }
        self.noise = {
            "subpixel_rms": float(rng.uniform(0.06, 0.1)) * float(depth_noise_scale),
            "flying_fraction": 0.3,
        }
        self.plants = self._row(rng, 0.0, 0, float(row_length_m))
        self.neighbours = [
            self._row(rng, y, 1000 * (k + 1), float(row_length_m), 10_000 * (k + 1))
            for k, y in enumerate((-row_spacing_m, row_spacing_m))
        ]
        self.strings = strings
        self.exact_depth = bool(exact_depth)  # studies only (bench/fruit_radius_study.py): depth = the truth
        self._build_mesh()
        self.time_s = 0.0
        self._lock = threading.Lock()
        self.frame_index = 0

    @staticmethod
    def _sun(rng) -> tuple:
        el, az = math.radians(rng.uniform(25, 70)), rng.uniform(0, 2 * math.pi)
        return (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))

    def _row(self, rng, y, first_id, length, first_fruit=0) -> list[Plant]:
        plants, x, fruit_id = [], float(rng.uniform(0.0, 0.1)), first_fruit
        while x <= length:
            base = (x, y + rng.normal(0, 0.015))
            p = make_plant(rng, first_id + len(plants), base, fruit_id, self.colours)
            plants.append(p)
            fruit_id += len(p.fruits)
            x += float(rng.uniform(0.42, 0.58))
        return plants

    def _build_mesh(self) -> None:
        import open3d as o3d

        mb = MeshBuilder()
        big = 60.0
        mb.add([[-big, -big, 0], [big, -big, 0], [big, big, 0], [-big, big, 0]], [[0, 1, 2], [0, 2, 3]], 0,
               KIND_FLOOR, self.colours["floor"])  # fmt: skip
        for plant in self.plants + [p for row in self.neighbours for p in row]:
            self._add_plant(mb, plant)
        v, f, self.tri_id, self.tri_kind, self.tri_albedo = mb.arrays()
        self.mesh_vertices, self.mesh_faces = v, f
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f.astype(np.uint32)))
        self._raycaster = scene

    def _add_plant(self, mb: MeshBuilder, plant: Plant) -> None:
        obj = 1 + plant.id
        leaf = _colour(np.random.default_rng(plant.id), self.colours["leaf"], 0.08)
        mb.add(*tube(plant.stem, 0.006), obj, KIND_STEM, self.colours["stem"])
        if self.strings:  # the string continues from the top to the wire at 3 m
            top = plant.stem[-1]
            mb.add(*tube(np.stack([top, top + [0, 0, 0.02], [top[0], top[1], 3.0]]), 0.0008, 4), -2,
                   KIND_STRING, self.colours["string"])  # fmt: skip
        for v, f in plant.leaves:
            mb.add(v, f, obj, KIND_LEAF, leaf)
        for fr in plant.fruits:
            mb.add(*fruit_sphere(fr["centre_m"], fr["radius_m"]), 100_000 + fr["id"], KIND_FRUIT, fr["rgb"])
            # the calyx: a little green star on top
            mb.add(*sphere(np.add(fr["centre_m"], [0, 0, fr["radius_m"] * 0.92]), fr["radius_m"] * 0.3, 3, 6),
                   obj, KIND_STEM, self.colours["stem"])  # fmt: skip

    # --- time
    def at_time(self, t_s: float) -> None:
        with self._lock:
            self.time_s = float(t_s)
            self.frame_index += 1

    def duration_s(self) -> float:
        return self.motion.duration_s

    def world_to_cam(self, t_s: float | None = None) -> np.ndarray:
        return self.motion.world_to_cam(self.time_s if t_s is None else t_s)

    def current_world_to_cam(self) -> np.ndarray:
        return self.world_to_cam()

    def imu_between(self, t_from: float, t_to: float) -> list[dict]:
        return self.imu.samples(t_from, t_to)

    # --- rendering
    def _cast(self, camera: PinholeCamera, world_to_cam: np.ndarray) -> dict[str, np.ndarray]:
        import open3d as o3d

        k = camera.K.astype(np.float64)
        k[:2, 2] += (
            0.5  # Open3D casts through pixel corners + 0.5; we state centres (OpenCV: u = fx x/z + cx)
        )
        k = o3d.core.Tensor(k)
        rays = self._raycaster.create_rays_pinhole(
            k, o3d.core.Tensor(np.asarray(world_to_cam, np.float64)), camera.width, camera.height
        )
        ans = self._raycaster.cast_rays(rays)
        hit = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        normals = ans["primitive_normals"].numpy()
        r = rays.numpy()
        valid = np.isfinite(hit)
        prim[~valid] = 0
        return {"rays": r, "t": np.where(valid, hit, 0.0), "prim": prim, "n": normals, "valid": valid}

    def _texture(self, pts: np.ndarray, kind: np.ndarray) -> np.ndarray:
        """World-fixed brightness pattern: two octaves of hashed cells (3 mm and 12 mm, floor 8/30 mm)."""
        seed = np.uint64(self.light["texture_seed"])
        out = np.zeros(len(pts), np.float32)
        floor = kind == KIND_FLOOR
        for cell, weight in ((0.003, 0.55), (0.012, 0.45)):
            size = np.where(floor, np.float32(1 / (cell * 2.6)), np.float32(1 / cell))[:, None]
            q = np.floor(pts * size).astype(np.int64).astype(np.uint64)
            h = (
                (q[:, 0] * np.uint64(73856093))
                ^ (q[:, 1] * np.uint64(19349663))
                ^ (q[:, 2] * np.uint64(83492791))
            )
            h = (h ^ seed) * np.uint64(0x9E3779B97F4A7C15)
            out += weight * ((h >> np.uint64(40)) & np.uint64(0xFFFF)).astype(np.float32) / 65535.0
        return out

    def _shade(self, cast: dict, exposure_gain: float) -> np.ndarray:
        """sRGB uint8 colour: albedo x (sun + sky + fill) x texture, on the hit pixels only."""
        valid = cast["valid"]
        r = cast["rays"][valid]
        d = r[:, 3:] / np.linalg.norm(r[:, 3:], axis=1, keepdims=True)
        pts = r[:, :3] + r[:, 3:] * cast["t"][valid][:, None]
        prim = cast["prim"][valid]
        kind = self.tri_kind[prim]
        n = cast["n"][valid]
        facing = np.einsum("ij,ij->i", n, d)
        n *= np.where(facing > 0, -1.0, 1.0).astype(np.float32)[:, None]  # two-sided leaves
        sun = np.clip(n @ np.asarray(self.light["sun_dir"], np.float32), 0, None)
        shade = self.light["sun"] * sun + self.light["sky"] * (0.5 + 0.5 * n[:, 2]) + 0.15
        tex = self._texture(pts, kind)
        contrast = np.where(kind == KIND_FRUIT, 0.12, np.where(kind == KIND_FLOOR, 0.6, 0.35)).astype(
            np.float32
        )
        bright = shade * (1 - contrast / 2 + contrast * tex) * np.float32(exposure_gain)
        linear = self.tri_albedo[prim] * bright[:, None]
        out = np.empty(valid.shape + (3,), np.uint8)
        out[:] = _SRGB[min(int(0.8 * exposure_gain * 4095), 4095)]  # greenhouse roof / sky
        out[valid] = _SRGB[np.clip(linear * 4095, 0, 4095).astype(np.int32)]
        return out

    def render(
        self,
        camera: PinholeCamera,
        world_to_cam: np.ndarray,
        turntable_deg: float = 0.0,
        outputs=("color", "depth"),
        exposure_gain: float = 1.0,
        **_ignored,
    ) -> Render:
        """Colour, D435i-like depth (m, 0 = none) and object ids of one view (fresh depth noise per frame)."""
        with self._lock:
            frame = self.frame_index
        cast = self._cast(camera, world_to_cam)
        color = self._shade(cast, exposure_gain)
        z_cam = cast["t"] * (cast["rays"][..., 3:] @ np.asarray(world_to_cam)[2, :3])  # along optical axis
        true_depth = np.where(cast["valid"], z_cam, 0.0).astype(np.float32)
        ids = np.where(cast["valid"], self.tri_id[cast["prim"]], -1).astype(np.int32)
        self.last_object_id = ids
        depth = None
        if "depth" in outputs and self.exact_depth:
            depth = true_depth.copy()
        elif "depth" in outputs:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, frame, 18]))
            fx_d405 = camera.fx * D435I_BASELINE_M / D405_BASELINE_M  # same f*b as the D435i
            depth = d405_depth(true_depth, fx_d405, rng, **self.noise)
        return Render(color=color, depth=depth, object_id=ids)

    def clear_cache(self) -> None:
        pass

    # --- truth
    def visible_fruit_pixels(self, ids: np.ndarray) -> dict[int, int]:
        fruit = ids[(ids >= 100_000) & (ids < 110_000)] - 100_000  # the target row's fruit
        counts = np.bincount(fruit) if fruit.size else np.zeros(0, int)
        return {int(i): int(c) for i, c in enumerate(counts) if c > 0}

    def ground_truth(self, turntable_deg: float = 0.0) -> dict[str, Any]:
        w2c = self.world_to_cam()
        visible = self.visible_fruit_pixels(self.last_object_id) if self.last_object_id is not None else {}
        return {
            "scene": "greenhouse",
            "seed": self.seed,
            "params": self.params,
            "time_s": self.time_s,
            "cam_to_world": np.linalg.inv(w2c).round(7).tolist(),
            "fruit_pixels": visible,
        }

    def truth(self) -> dict[str, Any]:
        """The row's plants and fruit (target row only), with traits computed from the exact geometry."""
        from scipy.spatial import ConvexHull

        plants = []
        for p in self.plants:
            pts = np.concatenate([p.stem] + [v for v, _f in p.leaves])
            fr = [np.asarray(f["centre_m"]) + f["radius_m"] * _unit_sphere() for f in p.fruits]
            allpts = np.concatenate([pts, *fr], axis=0)
            plants.append(
                {
                    "id": p.id,
                    "base_xy_m": [round(float(v), 5) for v in p.base],
                    "height_m": round(float(allpts[:, 2].max()), 5),
                    "canopy_width_m": round(float(np.ptp(allpts[:, 1])), 5),
                    "volume_m3": round(float(ConvexHull(allpts).volume), 7),
                    "fruit_count": len(p.fruits),
                }
            )
        fruits = [
            {k: v for k, v in f.items() if k != "rgb"} | {"volume_m3": 4 / 3 * math.pi * f["radius_m"] ** 3}
            for p in self.plants
            for f in p.fruits
        ]
        return {"scene": "greenhouse", "seed": self.seed, "params": self.params, "plants": plants,
                "fruits": fruits, "loop_length_m": self.path.length * self.params["laps"]}  # fmt: skip


_SRGB = (np.clip(np.arange(4096) / 4095.0, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)


def _unit_sphere(n: int = 26) -> np.ndarray:
    v, _ = sphere((0, 0, 0), 1.0, 4, 8)
    return v


def open_greenhouse(options: Any) -> tuple[GreenhouseScene, PinholeCamera, np.ndarray]:
    """The hook of ``sim.rgbd`` with ``scene = "greenhouse"``: scene, D435i intrinsics, the first view."""
    width = options.width or 640
    height = options.height or round(width * 3 / 4)
    scene = GreenhouseScene(options.seed)
    return scene, d435i_camera(width, height), scene.world_to_cam(0.0)
