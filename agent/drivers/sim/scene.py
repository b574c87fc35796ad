"""Scenes of the simulated rig, with their ground truth.

``make_scene(name, seed, **params)`` builds one of ``SCENE_NAMES``; ``Scene.render(camera, world_to_cam,
turntable_deg=...)`` draws it (colour, depth, temperature, object ids) with the ray caster in
:mod:`agent.drivers.sim.render`; ``Scene.ground_truth(turntable_deg)`` returns what the host pipelines
must find (JSON-serialisable, SI units: m, m^2, m^3, degC). Every scene is deterministic from
(name, seed, params).

World frame: z up; the turntable axis is the world z axis, its top at z=0. Turntable scenes mount their
objects on the table (they turn with ``turntable_deg``, counter-clockwise seen from above); field and
gantry scenes are fixed in the world.

Scenes (``scene_parameters(name)`` lists each one's parameters and defaults):

- ``tuber``: a perturbed ellipsoid (~45 x 30 x 25 mm semi-axes, smooth bumps and shallow eyes) with
  yellow-brown lenticelled skin (CIELAB b* > 15) on a plain dark-grey table in a light box (b* ~ 0).
  Truth ``tuber``: semi_axes_m, axis_lengths_m (extents along its principal axes), volume_m3,
  surface_area_m2 (quadrature of the exact shape), centroid_m, principal_axes_world, local_to_world.
- ``potted_plant``: terracotta pot (0.12 m top, 0.10 m high), soil, a stem and veined leaves; only the
  plant is green (OpenCV hue 35-100). Truth ``plant``: height_above_rim_m, height_above_turntable_m,
  width_m, leaves, stem; ``pot``: diameters, height, rim and soil z.
- ``stems``: stems of 9-35 mm diameter with slight tilt, bark texture, collars or leaves, on soil, for a
  stereo pair 0.38 m away (``right_of(pose, 0.038)``). Truth ``stems``: diameter_m, axis_point_m (where
  the axis meets z=0), axis_direction, length_m, attachments. ``varied=True`` draws look and layout
  per seed (``BARK_LOOKS`` green/olive/brown/reddish/grey bark, ``SOIL_LOOKS`` soils, 3-7 stems of
  6-40 mm leaning up to 12 degrees, apart in space and in the default view); truth ``look``.
- ``fruit``: red spheres of 30-70 mm among leaf discs and vines. Truth ``fruit``: count, centres_m,
  radii_m, object_ids.
- ``canopy``: gantry view from above: soil, potted plants with disc leaves, a wet (blue-grey cloth) and
  a dry (white) reference. Truth ``canopy``: air, wet and dry reference and soil temperatures, per-leaf
  temperatures (area means), canopy_mean_temp_c, per-plant means and CWSI. ``varied=True``: pots of
  8-18 cm, leaves 2-30 cm above them, any soil look and leaf shade, air 15-35 degC, references
  anywhere along the far edge (the thermal mount varies in ``sim.thermal.varied_thermal_mount``).

``varied=True`` (tuber, potted_plant) draws the look from the seed instead: skins from pale yellow to
red and purple with soil patches, pots of any colour (terracotta or plastic), leaf shades, light box and
table colours, a world-fixed key light of random direction and strength, the object off centre, a tuber
held on a pin above the table; ``varied_camera_for(name, seed)`` places the camera (height, distance,
aim). The default looks stay as they were (the demo's scenes).

Every truth also lists ``objects`` (id, name, role, kind, mount) matching the ``object_id`` image;
``Scene.mask(object_id, *roles)`` turns it into masks and ``Scene.sample_surface(*roles)`` gives points on
the true surfaces for cloud-to-truth distances.
"""

from __future__ import annotations

import inspect
import math
import threading
import zlib
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from agent.drivers.sim import texture as tx
from agent.drivers.sim.render import (
    BumpyEllipsoid,
    Cylinder,
    Frustum,
    Lighting,
    PinholeCamera,
    Planar,
    Primitive,
    Render,
    Sphere,
    Temperature,
    frame_from_z,
    look_at,
    render_primitives,
    right_of,
    rigid,
    rotation_axis_angle,
    rotation_z,
)

__all__ = [
    "SCENE_NAMES",
    "PinholeCamera",
    "Render",
    "Scene",
    "default_camera_for",
    "look_at",
    "varied_camera_for",
    "make_scene",
    "right_of",
    "rotation_z",
]

SCENE_NAMES = ("tuber", "potted_plant", "stems", "fruit", "canopy")

_CACHE_SIZE = 4  # ~12 MB per full 1280x720 entry: enough for a still depth stream and a stereo pair
LIGHT_BOX_RGB = (0.88, 0.88, 0.88)
TURNTABLE_RADIUS_M = 0.15
TURNTABLE_THICKNESS_M = 0.02


@dataclass(eq=False)
class Scene:
    """A set of primitives plus everything needed to render it and to state its ground truth."""

    name: str
    seed: int
    params: dict[str, Any]
    primitives: list[Primitive]
    background_rgb: tuple[float, float, float]
    ambient_temp_c: float
    truth: Callable[[Scene, float], dict[str, Any]]
    lighting: Lighting = field(default_factory=Lighting)

    def __post_init__(self):
        for index, prim in enumerate(self.primitives):
            prim.object_id = index
        self._cache: OrderedDict[tuple, Render] = OrderedDict()
        self._cache_lock = threading.Lock()

    # --- queries
    def objects(self) -> list[dict[str, Any]]:
        return [p.describe() for p in self.primitives]

    def ids_with_role(self, *roles: str) -> list[int]:
        return [p.object_id for p in self.primitives if p.role in roles]

    def mask(self, object_id: np.ndarray, *roles: str) -> np.ndarray:
        """Boolean mask of the pixels of an ``object_id`` image that show any of ``roles``."""
        return np.isin(object_id, self.ids_with_role(*roles))

    def sample_surface(
        self, *roles: str, n: int = 20000, turntable_deg: float = 0.0, seed: int = 0
    ) -> np.ndarray:
        """(n, 3) world points on the true surfaces with any of ``roles`` (all objects if none), uniform
        by area, at a turntable angle: the reference for cloud-to-truth distances of a reconstruction."""
        prims = [p for p in self.primitives if not roles or p.role in roles]
        if not prims:
            raise ValueError(
                f"scene {self.name!r} has no objects with roles {roles}; it has "
                f"{sorted({p.role for p in self.primitives})}"
            )
        rng = np.random.default_rng(seed)
        areas = np.array([p.surface_area() for p in prims])
        counts = rng.multinomial(n, areas / areas.sum())
        table = _table_rotation(turntable_deg)
        chunks = []
        for prim, count in zip(prims, counts, strict=True):
            if count:
                pose = (table if prim.mount == "turntable" else np.eye(4)) @ prim.pose
                chunks.append(_apply(pose, prim.sample_local(int(count), rng)))
        return np.concatenate(chunks)

    def primitive(self, name: str) -> Primitive:
        for prim in self.primitives:
            if prim.name == name:
                return prim
        raise KeyError(f"scene {self.name!r} has no object named {name!r}")

    # --- rendering
    def render(
        self,
        camera: PinholeCamera,
        world_to_cam: np.ndarray,
        turntable_deg: float = 0.0,
        outputs=("color", "depth"),
        noise_seed: int | None = None,
        exposure_gain: float = 1.0,
        noise_std: float = 2.0,
        thermal_noise_c: float = 0.05,
        depth_noise_m: float = 0.0,
    ) -> Render:
        """Render this scene from ``camera`` at pose ``world_to_cam``.

        Noise (colour std ``noise_std`` in 8-bit steps, thermal ``thermal_noise_c``, depth
        ``depth_noise_m``) is added only when ``noise_seed`` is given, reproducibly from it. The last few
        renders are cached: identical inputs return the cached (read-only) arrays."""
        outputs = tuple(dict.fromkeys(outputs))
        w2c = np.ascontiguousarray(world_to_cam, dtype=float)
        key = (
            camera,
            w2c.tobytes(),
            float(turntable_deg),
            noise_seed,
            float(exposure_gain),
            float(noise_std),
            float(thermal_noise_c),
            float(depth_noise_m),
        )
        with self._cache_lock:
            hit = self._cache.get(key)
            if hit is not None and all(getattr(hit, name) is not None for name in outputs):
                self._cache.move_to_end(key)
                return Render(**{name: getattr(hit, name) for name in outputs})
        result = render_primitives(
            self.primitives,
            camera,
            w2c,
            turntable_deg=turntable_deg,
            outputs=outputs,
            background_rgb=self.background_rgb,
            background_temp_c=self.ambient_temp_c,
            lighting=self.lighting,
            exposure_gain=exposure_gain,
            noise_seed=noise_seed,
            noise_std=noise_std,
            thermal_noise_c=thermal_noise_c,
            depth_noise_m=depth_noise_m,
        )
        with self._cache_lock:
            self._cache[key] = result
            self._cache.move_to_end(key)
            while len(self._cache) > _CACHE_SIZE:
                self._cache.popitem(last=False)
        return result

    def clear_cache(self) -> None:
        with self._cache_lock:
            self._cache.clear()

    # --- truth
    def ground_truth(self, turntable_deg: float = 0.0) -> dict[str, Any]:
        body = self.truth(self, float(turntable_deg))
        return _jsonable(
            {
                "scene": self.name,
                "seed": self.seed,
                "params": self.params,
                "units": {"length": "m", "area": "m^2", "volume": "m^3", "temperature": "degC"},
                "turntable_deg": float(turntable_deg),
                "air_temp_c": self.ambient_temp_c,
                "objects": self.objects(),
                **body,
            }
        )


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating | float):
        return float(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _rng(name: str, seed: int) -> np.random.Generator:
    # crc32, not hash(): str hashes are salted per process and would break determinism
    return np.random.default_rng([int(seed), zlib.crc32(name.encode())])


def _table_rotation(deg: float) -> np.ndarray:
    return rigid(rotation_z(deg))


def _apply(pose: np.ndarray, points) -> np.ndarray:
    pts = np.asarray(points, float).reshape(-1, 3)
    return pts @ pose[:3, :3].T + pose[:3, 3]


def _turntable(rng: np.random.Generator, temp_c: float) -> list[Primitive]:
    """The plain dark-grey table: a flat top (cheap to shade) and its rim."""
    material = tx.Material("plain", (0.24, 0.24, 0.24), texel_m=1e-3).with_offsets(rng)
    top = Planar(
        name="turntable",
        role="turntable",
        material=material,
        temperature=Temperature(temp_c),
        shape="ellipse",
        a=TURNTABLE_RADIUS_M,
        b=TURNTABLE_RADIUS_M,
    )
    rim = Cylinder(
        name="turntable_rim",
        role="turntable",
        material=material,
        temperature=Temperature(temp_c),
        pose=rigid(translation=(0.0, 0.0, -TURNTABLE_THICKNESS_M)),
        radius=TURNTABLE_RADIUS_M,
        length=TURNTABLE_THICKNESS_M,
        cap_top=False,
    )
    return [top, rim]


def _require(ok: bool, scene: str, message: str) -> None:
    if not ok:
        raise ValueError(f"scene {scene!r}: {message}")


def _count(value, scene: str, name: str, minimum: int = 1) -> int:
    _require(
        isinstance(value, int | np.integer) and not isinstance(value, bool) and value >= minimum,
        scene,
        f"{name} must be an integer >= {minimum}, got {value!r}",
    )
    return int(value)


def _positive(value, scene: str, name: str) -> float:
    _require(
        isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value > 0,
        scene,
        f"{name} must be a positive number, got {value!r}",
    )
    return float(value)


def _random_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# --------------------------------------------------------------------------------------------------
# varied looks (``varied=True``): what another rig, another light box, another crop would look like


def _lab(rgb) -> np.ndarray:
    """CIELAB of one sRGB colour (0-1), for keeping drawn colours apart."""
    import cv2

    return cv2.cvtColor(np.asarray(rgb, np.float32).reshape(1, 1, 3), cv2.COLOR_RGB2LAB).reshape(3)


def _jitter(rng: np.random.Generator, rgb, amount: float) -> tuple[float, float, float]:
    return tuple(float(np.clip(c * (1.0 + rng.uniform(-amount, amount)), 0.02, 0.98)) for c in rgb)


def _blend(rng: np.random.Generator, palette: list[tuple[float, float, float]]) -> np.ndarray:
    """A colour between two neighbours of a palette (a continuous range, not a few fixed colours)."""
    i = int(rng.integers(len(palette)))
    j = min(i + 1, len(palette) - 1)
    t = float(rng.uniform(0, 1))
    return (1 - t) * np.asarray(palette[i]) + t * np.asarray(palette[j])


_BOX_COLOURS = [
    (0.92, 0.92, 0.90),
    (0.70, 0.70, 0.72),
    (0.55, 0.62, 0.78),
    (0.25, 0.32, 0.55),
    (0.07, 0.07, 0.08),
]


def _varied_box(rng: np.random.Generator, avoid: list) -> tuple[tuple[float, float, float], tuple]:
    """Background and table colours drawn far enough (Delta E > 25) from each other and from ``avoid``
    (a rig operator does not put a black pot in a black box)."""
    for _ in range(50):
        background = _jitter(rng, _BOX_COLOURS[int(rng.integers(len(_BOX_COLOURS)))], 0.08)
        grey = float(rng.uniform(0.12, 0.5))
        table = _jitter(
            rng, (grey, grey * float(rng.uniform(0.9, 1.1)), grey * float(rng.uniform(0.85, 1.15))), 0.05
        )
        labs = [_lab(c) for c in avoid]
        if np.linalg.norm(_lab(background) - _lab(table)) > 25 and all(
            np.linalg.norm(_lab(background) - lab) > 25 for lab in labs
        ):
            return background, table
    return (0.88, 0.88, 0.88), (0.24, 0.24, 0.24)


def _varied_lighting(rng: np.random.Generator) -> Lighting:
    """Ambient, a light at the lens and a world-fixed key light of random shares and direction; the
    total is what a camera's auto-exposure would bring a lit surface to (0.9-1.25 of the default)."""
    elevation = math.radians(rng.uniform(25, 90))
    azimuth = math.radians(rng.uniform(0, 360))
    shares = rng.dirichlet([3.0, 2.0, 1.5])
    total = float(rng.uniform(0.9, 1.25)) * 1.1
    return Lighting(
        ambient=float(total * max(shares[0], 0.2)),
        diffuse=float(total * shares[1]),
        key=float(total * shares[2]),
        key_towards_world=(
            math.cos(elevation) * math.cos(azimuth),
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
        ),
    )


def _off_centre(rng: np.random.Generator, max_m: float) -> np.ndarray:
    r, a = max_m * math.sqrt(float(rng.uniform(0, 1))), float(rng.uniform(0, 2 * math.pi))
    return np.array([r * math.cos(a), r * math.sin(a)])


_SKINS = [(0.88, 0.80, 0.55), (0.80, 0.62, 0.34), (0.62, 0.42, 0.28), (0.68, 0.26, 0.22), (0.40, 0.18, 0.32)]
_SOILS = [(0.22, 0.16, 0.11), (0.36, 0.27, 0.18), (0.48, 0.42, 0.34), (0.32, 0.30, 0.28)]

# --------------------------------------------------------------------------------------------------
# tuber


def tuber_integrals(tuber: BumpyEllipsoid, n_theta: int = 128, n_phi: int = 256) -> dict[str, Any]:
    """Volume, area, centroid, principal axes and extents of the tuber in its own frame (see
    :meth:`BumpyEllipsoid.integrals`)."""
    return tuber.integrals(n_theta, n_phi)


def _build_tuber(
    rng: np.random.Generator,
    *,
    semi_axes_m=None,
    bump_amplitude: float = 0.07,
    n_bumps: int = 7,
    n_eyes: int = 8,
    yaw_deg: float | None = None,
    air_temp_c: float = 22.0,
    tuber_temp_c: float | None = None,
    varied: bool = False,
):
    n_bumps, n_eyes = _count(n_bumps, "tuber", "n_bumps", 0), _count(n_eyes, "tuber", "n_eyes", 0)
    _require(0 <= bump_amplitude <= 0.3, "tuber", f"bump_amplitude must be in 0..0.3, got {bump_amplitude!r}")
    if semi_axes_m is not None:
        _require(len(semi_axes_m) == 3, "tuber", "semi_axes_m needs three values (m)")
        for value in semi_axes_m:
            _positive(value, "tuber", "semi_axes_m")
    base = np.array([0.045, 0.030, 0.025])
    axes = (
        np.asarray(semi_axes_m, float)
        if semi_axes_m is not None
        else base * (1.0 + rng.uniform(-0.08, 0.08, 3))
    )
    centres = _random_unit(rng, n_bumps + n_eyes)
    amps = np.concatenate(
        [rng.uniform(-0.5, 1.0, n_bumps) * bump_amplitude, -rng.uniform(0.010, 0.020, n_eyes)]
    )
    kappas = np.concatenate([rng.uniform(3.0, 9.0, n_bumps), rng.uniform(150.0, 300.0, n_eyes)])
    yaw = float(rng.uniform(0, 360)) if yaw_deg is None else float(yaw_deg)
    skin = tx.Material(
        "skin", (0.80, 0.62, 0.34), texel_m=2.2e-4, secondary_rgb=(0.50, 0.32, 0.10)
    ).with_offsets(rng)
    look = _varied_tuber_look(rng) if varied else None
    if look is not None:
        skin = look["skin"]
    t_tuber = air_temp_c - 1.5 if tuber_temp_c is None else tuber_temp_c
    tuber = BumpyEllipsoid(
        name="tuber",
        role="tuber",
        material=skin,
        temperature=Temperature(t_tuber, (0.0, 0.0, 4.0)),
        axes=tuple(axes),
        bump_amplitudes=tuple(amps),
        bump_kappas=tuple(kappas),
        bump_centres=tuple(map(tuple, centres)),
    )
    stats = tuber_integrals(tuber)
    rot = rotation_z(yaw)
    lowest = (rot @ stats["min_point"])[2]
    # the tuber rests on the table: its lowest point touches z=0 (denser search than the quadrature grid)
    dirs = _random_unit(np.random.default_rng(0), 50000)
    pts = np.stack(tuber.surface_points(dirs[:, 0], dirs[:, 1], dirs[:, 2]), axis=1) @ rot.T
    lowest = min(lowest, float(pts[:, 2].min()))
    tuber.pose = rigid(rot, (0.0, 0.0, -lowest))
    table = _turntable(rng, air_temp_c)
    extra: list[Primitive] = []
    if look is not None:
        # off centre, and on a pin above the table (the shaded underside is then in view)
        lowest_xy = pts[np.argmin(pts[:, 2]), :2]
        shift = np.array([*look["offset_xy"], look["lift_m"]])
        tuber.pose = rigid(rot, (shift[0], shift[1], shift[2] - lowest))
        for part in table:
            part.material = replace(part.material, rgb=look["table_rgb"])
        if look["lift_m"] > 0:
            extra.append(
                Cylinder(
                    name="pin",
                    role="pin",
                    material=tx.Material("plain", (0.55, 0.56, 0.58)),
                    temperature=Temperature(air_temp_c),
                    pose=rigid(translation=(*(lowest_xy + shift[:2]), 0.0)),
                    radius=0.0015,
                    length=look["lift_m"] + 0.006,  # pushed 6 mm into the flesh
                    cap_top=True,
                )
            )

    def truth(scene: Scene, deg: float) -> dict[str, Any]:
        to_world = _table_rotation(deg) @ tuber.pose
        centroid = _apply(to_world, stats["centroid"])[0]
        principal = to_world[:3, :3] @ stats["principal_axes"]
        return {
            "tuber": {
                "object_id": tuber.object_id,
                "semi_axes_m": list(tuber.axes),
                "axis_lengths_m": stats["extents"],
                "principal_axes_world": principal.T,  # rows: length, width, thickness directions
                "volume_m3": stats["volume"],
                "surface_area_m2": stats["area"],
                "centroid_m": centroid,
                "local_to_world": to_world,
                "yaw_deg": (yaw + deg) % 360.0,
                "temperature_c": tuber.temperature.base_c,
                "bumps": {"amplitudes": amps, "kappas": kappas, "centres": centres},
            }
        }

    if look is not None:
        return [*table, *extra, tuber], look["background_rgb"], air_temp_c, truth, look["lighting"]
    return [*table, tuber], LIGHT_BOX_RGB, air_temp_c, truth


def _varied_tuber_look(rng: np.random.Generator) -> dict[str, Any]:
    """Skin from pale yellow through russet and red to purple, soil patches on some, any light box."""
    base = _jitter(rng, _blend(rng, _SKINS), 0.06)
    second = _jitter(rng, np.asarray(base) * rng.uniform(0.45, 0.7), 0.1)
    soiled = rng.uniform() < 0.5
    skin = tx.Material(
        "skin",
        base,
        texel_m=float(rng.uniform(1.8e-4, 2.8e-4)),
        secondary_rgb=second,
        patch_rgb=tuple(_blend(rng, _SOILS)) if soiled else None,
        patch_cover=float(rng.uniform(0.05, 0.3)) if soiled else 0.0,
    ).with_offsets(rng)
    background, table = _varied_box(rng, [base])
    placement = rng.uniform()
    return {
        "skin": skin,
        "background_rgb": background,
        "table_rgb": table,
        "lighting": _varied_lighting(rng),
        "offset_xy": _off_centre(rng, 0.035) if placement > 0.3 else np.zeros(2),
        "lift_m": float(rng.uniform(0.015, 0.035)) if placement > 0.55 else 0.0,
    }


# --------------------------------------------------------------------------------------------------
# potted plant


def _leaf_outline(leaf: Planar, n: int = 96) -> np.ndarray:
    s = np.linspace(-1.0, 1.0, n)
    half = leaf.b * (1.0 - s * s) if leaf.shape == "leaf" else leaf.b * np.sqrt(np.clip(1 - s * s, 0, 1))
    x = np.concatenate([s * leaf.a, s[::-1] * leaf.a])
    y = np.concatenate([half, -half[::-1]])
    return np.stack([x, y, np.zeros_like(x)], axis=1)


def _circle_points(centre, axis_rot: np.ndarray, radius: float, n: int = 48) -> np.ndarray:
    ang = np.linspace(0, 2 * math.pi, n, endpoint=False)
    local = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(n)], axis=1)
    return local @ axis_rot.T + np.asarray(centre, float)


def _max_horizontal_extent(points: np.ndarray) -> float:
    xy = points[:, :2]
    best = 0.0
    for start in range(0, len(xy), 512):  # chunked pairwise distances: a few thousand points at most
        d = np.linalg.norm(xy[start : start + 512, None, :] - xy[None, :, :], axis=2)
        best = max(best, float(d.max()))
    return best


def _make_leaf(
    rng,
    name,
    attach,
    azimuth_deg,
    elevation_deg,
    roll_deg,
    half_length,
    half_width,
    material,
    temperature,
    mount,
    role="leaf",
    petiole=0.004,
):
    """A flat leaf whose base sits at ``attach``, pointing out along azimuth and raised by elevation."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    x_axis = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    side = np.array([-math.sin(az), math.cos(az), 0.0])
    side = rotation_axis_angle(x_axis, roll_deg) @ side
    normal = np.cross(x_axis, side)
    rot = np.stack([x_axis, side, normal], axis=1)
    centre = np.asarray(attach, float) + x_axis * (half_length + petiole)
    return Planar(
        name=name,
        role=role,
        material=material,
        temperature=temperature,
        pose=rigid(rot, centre),
        mount=mount,
        shape="leaf",
        a=half_length,
        b=half_width,
        vein_spacing_m=max(half_length * 0.28, 0.004),
    )


def _build_potted_plant(
    rng: np.random.Generator,
    *,
    plant_height_m: float | None = None,
    n_leaves: int = 8,
    pot_top_diameter_m: float = 0.12,
    pot_bottom_diameter_m: float = 0.09,
    pot_height_m: float = 0.10,
    air_temp_c: float = 22.0,
    leaf_temp_c: float | None = None,
    varied: bool = False,
):
    n_leaves = _count(n_leaves, "potted_plant", "n_leaves")
    look = _varied_plant_look(rng) if varied else None
    r1 = _positive(pot_top_diameter_m, "potted_plant", "pot_top_diameter_m") / 2
    r0 = _positive(pot_bottom_diameter_m, "potted_plant", "pot_bottom_diameter_m") / 2
    h = _positive(pot_height_m, "potted_plant", "pot_height_m")
    _require(h > 0.02, "potted_plant", "pot_height_m must exceed 0.02 m (the soil sits 1 cm below the rim)")
    if plant_height_m is not None:
        _require(
            0.03 <= _positive(plant_height_m, "potted_plant", "plant_height_m") <= 2.0,
            "potted_plant",
            "plant_height_m must be within 0.03..2 m",
        )
    soil_z = h - 0.01
    r_soil = r0 + (r1 - r0) * soil_z / h
    pot = Frustum(
        name="pot",
        role="pot",
        material=look["pot"]
        if look
        else tx.Material("terracotta", (0.72, 0.38, 0.24), texel_m=2e-4).with_offsets(rng),
        temperature=Temperature(air_temp_c),
        r0=r0,
        r1=r1,
        height=h,
    )
    soil = Planar(
        name="soil",
        role="soil",
        material=tx.Material(
            "soil", (0.30, 0.22, 0.15), texel_m=1.5e-4, secondary_rgb=(0.46, 0.40, 0.33)
        ).with_offsets(rng),
        temperature=Temperature(air_temp_c - 1.0),
        pose=rigid(translation=(0, 0, soil_z)),
        shape="ellipse",
        a=r_soil,
        b=r_soil,
    )
    target = float(rng.uniform(0.16, 0.21)) if plant_height_m is None else float(plant_height_m)
    stem_len = max(target - 0.015, 0.03) + (h - soil_z)
    stem_r = 0.003
    t_leaf = air_temp_c - 1.0 if leaf_temp_c is None else leaf_temp_c
    stem = Cylinder(
        name="stem",
        role="stem",
        material=tx.Material(
            "bark", (0.30, 0.48, 0.18), texel_m=0.8e-4, secondary_rgb=(0.42, 0.58, 0.24)
        ).with_offsets(rng),
        temperature=Temperature(t_leaf),
        pose=rigid(translation=(0, 0, soil_z - 0.002)),
        radius=stem_r,
        length=stem_len + 0.002,
        cap_top=True,
    )
    leaves = []
    golden = 137.5
    az0 = float(rng.uniform(0, 360))
    for i in range(n_leaves):
        frac = 0.25 + 0.72 * (i / max(n_leaves - 1, 1))
        attach_z = soil_z + frac * stem_len
        half_length = float(rng.uniform(0.035, 0.055)) * (1.1 - 0.4 * frac)
        half_width = half_length * float(rng.uniform(0.35, 0.5))
        azimuth = az0 + golden * i + float(rng.uniform(-15, 15))
        elevation = float(rng.uniform(-5, 30)) + 20.0 * frac
        material = tx.Material(
            "leaf", (0.22, 0.45, 0.14), texel_m=1.2e-4, secondary_rgb=(0.45, 0.62, 0.25)
        ).with_offsets(rng)
        if look:
            material = replace(material, rgb=look["leaf_rgb"], secondary_rgb=look["vein_rgb"])
        attach = np.array(
            [stem_r * math.cos(math.radians(azimuth)), stem_r * math.sin(math.radians(azimuth)), attach_z]
        )
        leaves.append(
            _make_leaf(
                rng,
                f"leaf{i}",
                attach,
                azimuth,
                elevation,
                float(rng.uniform(-25, 25)),
                half_length,
                half_width,
                material,
                Temperature(t_leaf + float(rng.uniform(-0.5, 0.5))),
                "turntable",
            )
        )
    table = _turntable(rng, air_temp_c)
    if look:
        _place_potted_plant(look, table, pot, soil, stem, leaves)

    def plant_points(deg: float) -> np.ndarray:
        rot = _table_rotation(deg)
        pts = [_apply(rot @ leaf.pose, _leaf_outline(leaf)) for leaf in leaves]
        pts.append(_apply(rot @ stem.pose, _circle_points((0, 0, stem.length), np.eye(3), stem_r)))
        pts.append(_apply(rot @ stem.pose, _circle_points((0, 0, 0.002), np.eye(3), stem_r)))
        return np.concatenate(pts)

    width = _max_horizontal_extent(plant_points(0.0))  # turning about z does not change it

    def truth(scene: Scene, deg: float) -> dict[str, Any]:
        pts = plant_points(deg)
        top_z = float(pts[:, 2].max())
        return {
            "plant": {
                "height_above_rim_m": top_z - h,
                "height_above_turntable_m": top_z,
                "width_m": width,
                "bbox_min_m": pts.min(axis=0),
                "bbox_max_m": pts.max(axis=0),
                "leaf_count": len(leaves),
                "leaf_area_m2": sum(leaf.area() for leaf in leaves),
                "leaves": [
                    {
                        "object_id": leaf.object_id,
                        "centre_m": _apply(_table_rotation(deg) @ leaf.pose, [0, 0, 0])[0],
                        "length_m": 2 * leaf.a,
                        "width_m": 2 * leaf.b,
                        "area_m2": leaf.area(),
                        "temperature_c": leaf.temperature.base_c,
                    }
                    for leaf in leaves
                ],
                "stem": {
                    "object_id": stem.object_id,
                    "diameter_m": 2 * stem_r,
                    "base_z_m": soil_z,
                    "top_z_m": soil_z - 0.002 + stem.length,
                },
                "plant_object_ids": [stem.object_id] + [leaf.object_id for leaf in leaves],
            },
            "pot": {
                "object_id": pot.object_id,
                "top_diameter_m": 2 * r1,
                "bottom_diameter_m": 2 * r0,
                "height_m": h,
                "rim_z_m": h,
                "soil_z_m": soil_z,
                "centre_xy_m": pot.pose[:2, 3],
                "soil_object_id": soil.object_id,
            },
        }

    prims = [*table, pot, soil, stem, *leaves]
    if look:
        return prims, look["background_rgb"], air_temp_c, truth, look["lighting"]
    return prims, LIGHT_BOX_RGB, air_temp_c, truth


_POTS = [
    ("terracotta", (0.72, 0.38, 0.24)),
    ("plastic", (0.10, 0.10, 0.11)),
    ("plastic", (0.90, 0.90, 0.88)),
    ("plastic", (0.20, 0.45, 0.22)),
    ("plastic", (0.45, 0.46, 0.48)),
    ("plastic", (0.20, 0.30, 0.60)),
    ("plastic", (0.65, 0.18, 0.15)),
]
_LEAVES = [(0.30, 0.55, 0.12), (0.22, 0.45, 0.14), (0.12, 0.32, 0.12), (0.30, 0.40, 0.20), (0.45, 0.22, 0.16)]


def _varied_plant_look(rng: np.random.Generator) -> dict[str, Any]:
    """Pots of any colour, greens from yellow-green to dark (and a bronze-leaved cultivar), any box."""
    kind, rgb = _POTS[int(rng.integers(len(_POTS)))]
    pot_rgb = _jitter(rng, rgb, 0.08)
    pot = tx.Material(kind, pot_rgb, texel_m=float(rng.uniform(1.5e-4, 3e-4))).with_offsets(rng)
    leaf = _jitter(rng, _blend(rng, _LEAVES), 0.08)
    background, table = _varied_box(rng, [pot_rgb, leaf])
    return {
        "pot": pot,
        "leaf_rgb": leaf,
        "vein_rgb": _jitter(rng, np.asarray(leaf) * 1.35, 0.05),
        "soil_rgb": tuple(_blend(rng, _SOILS)),
        "background_rgb": background,
        "table_rgb": table,
        "lighting": _varied_lighting(rng),
        "offset_xy": _off_centre(rng, 0.025) if rng.uniform() > 0.3 else np.zeros(2),
    }


def _place_potted_plant(look, table, pot, soil, stem, leaves) -> None:
    """Colours of the table and soil, and the whole plant moved off the table's centre."""
    for part in table:
        part.material = replace(part.material, rgb=look["table_rgb"])
    soil.material = replace(soil.material, rgb=look["soil_rgb"])
    shift = rigid(translation=(*look["offset_xy"], 0.0))
    for prim in (pot, soil, stem, *leaves):
        prim.pose = shift @ prim.pose


# --------------------------------------------------------------------------------------------------
# stems (field stereo)


# bark and soil looks of the varied stems scene (sRGB albedo, 0-1): the colours field stems and soils
# come in, each jittered per stem so no two scenes share a palette
BARK_LOOKS = {
    "green": (0.30, 0.46, 0.18),
    "olive": (0.44, 0.43, 0.22),
    "brown": (0.40, 0.27, 0.16),
    "reddish": (0.52, 0.24, 0.17),
    "grey": (0.47, 0.46, 0.44),
}
SOIL_LOOKS = {
    "dark": (0.22, 0.17, 0.12),
    "brown": (0.36, 0.26, 0.17),
    "sandy": (0.62, 0.52, 0.38),
    "red": (0.50, 0.28, 0.18),
    "grey": (0.40, 0.39, 0.37),
}


def _jitter_rgb(rng: np.random.Generator, rgb, spread: float = 0.18) -> tuple[float, float, float]:
    out = np.clip(np.asarray(rgb) * rng.uniform(1 - spread, 1 + spread, 3), 0.03, 0.95)
    return tuple(float(v) for v in out)


STEMS_EYE = np.array([0.0, -0.38, 0.16])  # the stems scene's default (left) camera


def _stems_apart(grounds: np.ndarray, directions: np.ndarray, diameters: np.ndarray) -> bool:
    """True when, over 0-0.3 m of height, every two stem surfaces stay 2 cm apart in space and 1 cm
    apart as the default camera sees them (stems of one row do not grow through each other, and an
    operator aims the rig at a row where each stem is in view)."""
    heights = np.linspace(0.0, 0.3, 16)
    axes = grounds[:, None, :] + heights[None, :, None] * directions[:, None, :] / directions[:, None, 2:3]
    rel = axes - STEMS_EYE
    depth = rel[..., 1]  # the camera looks along +y
    across = rel[..., 0] / depth * 0.38  # lateral position seen at the 0.38 m reference distance
    radius_seen = diameters[:, None] / 2 / depth * 0.38
    for i in range(len(diameters)):
        for j in range(i + 1, len(diameters)):
            if np.min(np.linalg.norm(axes[i] - axes[j], axis=1)) < (diameters[i] + diameters[j]) / 2 + 0.02:
                return False
            if np.min(np.abs(across[i] - across[j]) - radius_seen[i] - radius_seen[j]) < 0.01:
                return False
    return True


def _varied_stem_layout(rng: np.random.Generator, n_stems: int, spread_m: float, max_tilt_deg: float):
    """Stem diameters, ground positions and axis directions (leaning up to ``max_tilt_deg``) drawn
    until the stems stand apart (``_stems_apart``); a crowded draw loses a stem."""
    diameters = rng.uniform(0.006, 0.040, n_stems)
    for _ in range(300):
        xs = rng.uniform(-spread_m / 2, spread_m / 2, n_stems)
        ys = rng.uniform(-0.06, 0.06, n_stems)
        tilts = np.radians(rng.uniform(0, max_tilt_deg, n_stems))
        azimuths = rng.uniform(0, 2 * np.pi, n_stems)
        directions = np.column_stack(
            [np.sin(tilts) * np.cos(azimuths), np.sin(tilts) * np.sin(azimuths), np.cos(tilts)]
        )
        if _stems_apart(np.column_stack([xs, ys, np.zeros(n_stems)]), directions, diameters):
            return diameters, xs, ys, directions
    return _varied_stem_layout(rng, max(1, n_stems - 1), spread_m, max_tilt_deg)


def _build_stems(
    rng: np.random.Generator,
    *,
    n_stems: int = 5,
    diameters_m=None,
    max_tilt_deg: float = 5.0,
    attachments: bool = True,
    air_temp_c: float = 24.0,
    spread_m: float = 0.26,
    varied: bool = False,
    bark_look: str | None = None,
):
    """``varied``: draw the look and layout per seed from wide ranges (any bark and soil colour of
    ``BARK_LOOKS``/``SOIL_LOOKS``, 3-7 stems of 6-40 mm, leaning up to 12 degrees, anywhere across the
    view but apart from each other, see ``_stems_apart``); the default keeps the demo scene as it was.
    ``bark_look`` names the bark colour of a varied scene instead of drawing it."""
    soil_rgb, soil_secondary = (0.34, 0.25, 0.16), (0.50, 0.42, 0.33)
    if varied:
        soil_rgb = _jitter_rgb(rng, SOIL_LOOKS[str(rng.choice(list(SOIL_LOOKS)))])
        soil_secondary = _jitter_rgb(rng, np.asarray(soil_rgb) * 1.35, 0.1)
    soil = Planar(
        name="soil",
        role="soil",
        material=tx.Material("soil", soil_rgb, texel_m=2.5e-4, secondary_rgb=soil_secondary).with_offsets(
            rng
        ),
        temperature=Temperature(air_temp_c + 3.0),
        mount="world",
        shape="rect",
        a=1.5,
        b=1.5,
    )
    _require(0.0 <= max_tilt_deg <= 45.0, "stems", f"max_tilt_deg must be in 0..45, got {max_tilt_deg!r}")
    directions = None  # drawn with the layout in a varied scene, per stem below otherwise
    if varied and diameters_m is None:
        n_stems = int(rng.integers(3, 8))
        max_tilt_deg = max(max_tilt_deg, 12.0)
        diameters, xs, ys, directions = _varied_stem_layout(
            rng, n_stems, float(rng.uniform(0.20, 0.34)), max_tilt_deg
        )
        n_stems = len(diameters)
    else:
        if diameters_m is None:
            n_stems = _count(n_stems, "stems", "n_stems")
            diameters = rng.uniform(0.009, 0.035, n_stems)
        else:
            diameters = np.array([_positive(d, "stems", "diameters_m") for d in diameters_m])
            _require(diameters.size >= 1, "stems", "diameters_m must list at least one diameter")
            n_stems = len(diameters)
        xs = np.linspace(-spread_m / 2, spread_m / 2, n_stems) + rng.uniform(-0.01, 0.01, n_stems)
        ys = rng.uniform(-0.03, 0.03, n_stems)
    _require(
        bark_look is None or bark_look in BARK_LOOKS,
        "stems",
        f"bark_look must be one of {sorted(BARK_LOOKS)}, got {bark_look!r}",
    )
    drawn_look = str(rng.choice(list(BARK_LOOKS))) if varied else "olive"
    bark_look = bark_look or drawn_look
    prims: list[Primitive] = [soil]
    stems_truth = []
    for i in range(n_stems):
        radius = float(diameters[i]) / 2.0
        if directions is not None:
            direction = directions[i]
            tilt = math.degrees(math.acos(float(direction[2])))
        else:
            tilt = float(rng.uniform(0, max_tilt_deg))
            tilt_az = math.radians(float(rng.uniform(0, 360)))
            direction = np.array(
                [
                    math.sin(math.radians(tilt)) * math.cos(tilt_az),
                    math.sin(math.radians(tilt)) * math.sin(tilt_az),
                    math.cos(math.radians(tilt)),
                ]
            )
        ground_point = np.array([xs[i], ys[i], 0.0])
        length = float(rng.uniform(0.40, 0.55))
        below = 0.03  # start under the soil so the stem meets the ground without a gap
        rot = frame_from_z(direction)
        bark_rgb, bark_secondary = (0.44, 0.43, 0.22), (0.28, 0.22, 0.11)
        if varied:  # one look per scene (a field of one crop), each stem a little different
            bark_rgb = _jitter_rgb(rng, BARK_LOOKS[bark_look], 0.12)
            bark_secondary = _jitter_rgb(rng, np.asarray(bark_rgb) * 0.62, 0.1)
        material = tx.Material("bark", bark_rgb, texel_m=1.1e-4, secondary_rgb=bark_secondary).with_offsets(
            rng
        )
        stem = Cylinder(
            name=f"stem{i}",
            role="stem",
            material=material,
            temperature=Temperature(air_temp_c - 1.0 + float(rng.uniform(-0.5, 0.5))),
            pose=rigid(rot, ground_point - below * direction),
            mount="world",
            radius=radius,
            length=length + below,
            cap_top=True,
        )
        prims.append(stem)
        entry = {
            "index": i,
            "name": stem.name,
            "diameter_m": 2 * radius,
            "axis_point_m": ground_point,
            "axis_direction": direction,
            "length_m": length,
            "top_point_m": ground_point + length * direction,
            "tilt_deg": tilt,
            "attachments": [],
        }
        if attachments:
            along = float(rng.uniform(0.08, 0.25))
            centre = ground_point + along * direction
            if rng.uniform() < 0.5:
                collar_r, collar_h = (
                    radius + float(rng.uniform(0.003, 0.006)),
                    float(rng.uniform(0.005, 0.009)),
                )
                collar = Cylinder(
                    name=f"collar{i}",
                    role="collar",
                    material=material,
                    temperature=stem.temperature,
                    mount="world",
                    pose=rigid(rot, centre - 0.5 * collar_h * direction),
                    radius=collar_r,
                    length=collar_h,
                    cap_top=True,
                    cap_bottom=True,
                )
                prims.append(collar)
                entry["attachments"].append(
                    {
                        "kind": "collar",
                        "object_id_index": len(prims) - 1,
                        "centre_m": centre,
                        "diameter_m": 2 * collar_r,
                        "height_m": collar_h,
                    }
                )
            else:
                leaf_rgb = _jitter_rgb(rng, (0.24, 0.44, 0.15), 0.25) if varied else (0.24, 0.44, 0.15)
                leaf_mat = tx.Material(
                    "leaf", leaf_rgb, texel_m=1.2e-4, secondary_rgb=(0.45, 0.60, 0.25)
                ).with_offsets(rng)
                az = float(rng.uniform(-150, -30))  # towards the camera side (-y) so it is seen
                attach = centre + radius * np.array(
                    [math.cos(math.radians(az)), math.sin(math.radians(az)), 0]
                )
                leaf = _make_leaf(
                    rng,
                    f"leaf{i}",
                    attach,
                    az,
                    float(rng.uniform(10, 35)),
                    float(rng.uniform(-20, 20)),
                    float(rng.uniform(0.04, 0.07)),
                    float(rng.uniform(0.012, 0.02)),
                    leaf_mat,
                    Temperature(air_temp_c - 2.0),
                    "world",
                    petiole=0.002,
                )
                prims.append(leaf)
                entry["attachments"].append(
                    {
                        "kind": "leaf",
                        "object_id_index": len(prims) - 1,
                        "attach_m": attach,
                        "length_m": 2 * leaf.a,
                        "width_m": 2 * leaf.b,
                    }
                )
        stems_truth.append(entry)

    def truth(scene: Scene, deg: float) -> dict[str, Any]:
        out = []
        for entry in stems_truth:
            e = dict(entry)
            e["object_id"] = scene.primitive(entry["name"]).object_id
            e["attachments"] = [
                {
                    **{k: v for k, v in a.items() if k != "object_id_index"},
                    "object_id": scene.primitives[a["object_id_index"]].object_id,
                }
                for a in entry["attachments"]
            ]
            out.append(e)
        return {
            "stems": out,
            "stem_count": len(out),
            "stereo_baseline_m": 0.038,
            "look": {"bark": bark_look, "varied": bool(varied)},
        }

    return prims, (0.80, 0.84, 0.88), air_temp_c, truth


# --------------------------------------------------------------------------------------------------
# fruit (UGV RGB-D)


def _build_fruit(rng: np.random.Generator, *, n_fruit: int = 7, n_leaves: int = 28, air_temp_c: float = 24.0):
    n_fruit, n_leaves = _count(n_fruit, "fruit", "n_fruit"), _count(n_leaves, "fruit", "n_leaves", 0)
    centres, radii = [], []
    tries = 0
    while len(centres) < n_fruit and tries < 5000:
        tries += 1
        r = float(rng.uniform(0.015, 0.035))
        c = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.04, 0.04), rng.uniform(0.12, 0.45)])
        if all(np.linalg.norm(c - c2) > r + r2 + 0.005 for c2, r2 in zip(centres, radii, strict=True)):
            centres.append(c)
            radii.append(r)
    prims: list[Primitive] = [
        Planar(
            name="soil",
            role="soil",
            material=tx.Material(
                "soil", (0.34, 0.25, 0.16), texel_m=3e-4, secondary_rgb=(0.5, 0.42, 0.33)
            ).with_offsets(rng),
            temperature=Temperature(air_temp_c + 3.0),
            mount="world",
            shape="rect",
            a=1.5,
            b=1.5,
        )
    ]
    for i, x in enumerate((-0.16, 0.0, 0.17)):  # vines the fruit hang from
        prims.append(
            Cylinder(
                name=f"vine{i}",
                role="stem",
                material=tx.Material(
                    "bark", (0.30, 0.46, 0.18), texel_m=1.2e-4, secondary_rgb=(0.42, 0.58, 0.24)
                ).with_offsets(rng),
                temperature=Temperature(air_temp_c - 1.0),
                mount="world",
                pose=rigid(
                    frame_from_z([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 1.0]), (x, 0.05, -0.01)
                ),
                radius=0.005,
                length=0.6,
            )
        )
    fruit_ids = []
    for i, (c, r) in enumerate(zip(centres, radii, strict=True)):
        prims.append(
            Sphere(
                name=f"fruit{i}",
                role="fruit",
                material=tx.Material(
                    "fruit", (0.78, 0.12, 0.08), texel_m=1e-4, secondary_rgb=(0.92, 0.55, 0.30)
                ).with_offsets(rng),
                temperature=Temperature(air_temp_c + 1.0),
                pose=rigid(translation=c),
                mount="world",
                radius=r,
            )
        )
        fruit_ids.append(len(prims) - 1)
    placed = 0
    tries = 0
    while placed < n_leaves and tries < 5000:
        tries += 1
        c = np.array([rng.uniform(-0.32, 0.32), rng.uniform(-0.09, 0.12), rng.uniform(0.06, 0.56)])
        rad = float(rng.uniform(0.025, 0.045))
        if any(np.linalg.norm(c - c2) < r2 + rad * 0.6 for c2, r2 in zip(centres, radii, strict=True)):
            continue
        normal = np.array([rng.uniform(-0.8, 0.8), -1.0, rng.uniform(-0.3, 1.0)])
        prims.append(
            Planar(
                name=f"leaf{placed}",
                role="leaf",
                material=tx.Material(
                    "leaf", (0.22, 0.45, 0.14), texel_m=1.2e-4, secondary_rgb=(0.45, 0.62, 0.25)
                ).with_offsets(rng),
                temperature=Temperature(air_temp_c - 2.0),
                pose=rigid(frame_from_z(normal, (1, 0, 0)), c),
                mount="world",
                shape="ellipse",
                a=rad,
                b=rad * float(rng.uniform(0.55, 0.8)),
                vein_spacing_m=rad * 0.3,
            )
        )
        placed += 1

    def truth(scene: Scene, deg: float) -> dict[str, Any]:
        return {
            "fruit": {
                "count": len(centres),
                "centres_m": centres,
                "radii_m": radii,
                "diameters_m": [2 * r for r in radii],
                "object_ids": [scene.primitives[i].object_id for i in fruit_ids],
            }
        }

    return prims, (0.80, 0.84, 0.88), air_temp_c, truth


# --------------------------------------------------------------------------------------------------
# canopy (gantry, from above)


def _build_canopy(
    rng: np.random.Generator,
    *,
    rows: int = 2,
    cols: int = 3,
    spacing_m: float = 0.32,
    leaves_per_plant: int = 8,
    air_temp_c: float = 25.0,
    wet_ref_temp_c: float | None = None,
    dry_ref_temp_c: float | None = None,
    soil_temp_c: float | None = None,
    varied: bool = False,
):
    """``varied``: pots of 8-18 cm, leaves from 2 to 30 cm above the rim, any soil look and leaf shade,
    air 15-35 degC; the default keeps the demo scene as it was."""
    rows, cols = _count(rows, "canopy", "rows"), _count(cols, "canopy", "cols")
    leaves_per_plant = _count(leaves_per_plant, "canopy", "leaves_per_plant")
    spacing_m = _positive(spacing_m, "canopy", "spacing_m")
    look = np.random.default_rng(rng.integers(2**63)) if varied else None  # keeps the default draws
    if look is not None:
        air_temp_c = float(look.uniform(15.0, 35.0))
    t_wet = air_temp_c - 7.0 if wet_ref_temp_c is None else float(wet_ref_temp_c)
    t_dry = air_temp_c + 7.0 if dry_ref_temp_c is None else float(dry_ref_temp_c)
    t_soil = air_temp_c + 4.0 if soil_temp_c is None else float(soil_temp_c)
    if not t_wet < t_dry:
        raise ValueError(f"wet reference ({t_wet} degC) must be cooler than the dry one ({t_dry} degC)")
    prims: list[Primitive] = [
        Planar(
            name="soil",
            role="soil",
            material=tx.Material(
                "soil",
                (0.36, 0.27, 0.18)
                if look is None
                else _jitter_rgb(look, SOIL_LOOKS[str(look.choice(list(SOIL_LOOKS)))]),
                texel_m=5e-4,
                secondary_rgb=(0.52, 0.45, 0.36),
            ).with_offsets(rng),
            temperature=Temperature(t_soil, (0.8, -0.6, 0.0)),
            mount="world",
            shape="rect",
            a=0.9,
            b=0.9,
        )
    ]
    wet_xy, dry_xy = (-0.40, 0.34), (0.40, 0.34)
    if look is not None:  # anywhere along the far edge, on either side
        side = float(look.choice([-1.0, 1.0]))
        wet_xy = (side * float(look.uniform(0.18, 0.42)), float(look.uniform(0.25, 0.32)))
        dry_xy = (-side * float(look.uniform(0.18, 0.42)), float(look.uniform(0.25, 0.32)))
    wet = Planar(
        name="wet_reference",
        role="reference_wet",
        material=tx.Material("cloth", (0.40, 0.46, 0.55), texel_m=3e-4).with_offsets(rng),
        temperature=Temperature(t_wet),
        pose=rigid(translation=(*wet_xy, 0.004)),
        mount="world",
        shape="rect",
        a=0.07,
        b=0.07,
    )
    dry = Planar(
        name="dry_reference",
        role="reference_dry",
        material=tx.Material("plain", (0.86, 0.86, 0.85), texel_m=3e-4).with_offsets(rng),
        temperature=Temperature(t_dry),
        pose=rigid(translation=(*dry_xy, 0.004)),
        mount="world",
        shape="rect",
        a=0.07,
        b=0.07,
    )
    prims += [wet, dry]
    plants = []
    pot_h, pot_r0, pot_r1 = 0.12, 0.05, 0.065
    span = min(t_dry - t_wet, 14.0)
    leaf_rise = (0.03, 0.16)
    leaf_rgb = (0.22, 0.46, 0.15)
    if look is not None:
        leaf_rise = (0.02, float(look.uniform(0.08, 0.30)))
        leaf_rgb = _jitter_rgb(look, leaf_rgb, 0.2)
    for row in range(rows):
        for col in range(cols):
            if look is not None:
                pot_h = float(look.uniform(0.08, 0.18))
            base = np.array(
                [(col - (cols - 1) / 2) * spacing_m, (row - (rows - 1) / 2) * spacing_m * 0.8 - 0.06, 0.0]
            )
            base[:2] += rng.uniform(-0.02, 0.02, 2)
            index = len(plants)
            pot = Frustum(
                name=f"pot{index}",
                role="pot",
                mount="world",
                material=tx.Material("terracotta", (0.70, 0.37, 0.24), texel_m=4e-4).with_offsets(rng),
                temperature=Temperature(air_temp_c + 2.0),
                pose=rigid(translation=base),
                r0=pot_r0,
                r1=pot_r1,
                height=pot_h,
            )
            soil_z = pot_h - 0.012
            r_soil = pot_r0 + (pot_r1 - pot_r0) * soil_z / pot_h
            pot_soil = Planar(
                name=f"pot_soil{index}",
                role="soil",
                mount="world",
                material=tx.Material(
                    "soil", (0.28, 0.20, 0.14), texel_m=3e-4, secondary_rgb=(0.42, 0.36, 0.28)
                ).with_offsets(rng),
                temperature=Temperature(t_soil - 1.0),  # watered: cooler than the floor
                pose=rigid(translation=base + [0, 0, soil_z]),
                shape="ellipse",
                a=r_soil,
                b=r_soil,
            )
            prims += [pot, pot_soil]
            # water status per plant: stressed plants run warmer (closer to the dry reference)
            stress = float(rng.uniform(0.1, 0.6))  # keeps every leaf cooler than the soil
            plant_temp = t_wet + stress * span
            leaves = []
            az0 = float(rng.uniform(0, 360))
            for k in range(leaves_per_plant):
                az = math.radians(az0 + k * 360.0 / leaves_per_plant + float(rng.uniform(-12, 12)))
                reach = float(rng.uniform(0.03, 0.07))
                height = pot_h + float(rng.uniform(*leaf_rise))
                centre = base + np.array([reach * math.cos(az), reach * math.sin(az), height])
                tilt_normal = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), 1.0])
                temp_c = plant_temp + float(rng.uniform(-0.6, 0.6))
                rad = float(rng.uniform(0.03, 0.055))
                leaf = Planar(
                    name=f"plant{index}_leaf{k}",
                    role="leaf",
                    mount="world",
                    material=tx.Material(
                        "leaf", leaf_rgb, texel_m=2.5e-4, secondary_rgb=(0.42, 0.60, 0.25)
                    ).with_offsets(rng),
                    # linear gradient along the leaf, zero mean over the symmetric disc
                    temperature=Temperature(temp_c, (float(rng.uniform(-8, 8)), 0.0, 0.0)),
                    pose=rigid(frame_from_z(tilt_normal, (math.cos(az), math.sin(az), 0)), centre),
                    shape="ellipse",
                    a=rad,
                    b=rad * float(rng.uniform(0.6, 0.85)),
                    vein_spacing_m=rad * 0.3,
                )
                leaves.append(leaf)
            prims += leaves
            plants.append({"index": index, "base_m": base, "pot": pot, "leaves": leaves, "stress": stress})

    def truth(scene: Scene, deg: float) -> dict[str, Any]:
        leaf_rows, all_t, all_a = [], [], []
        plant_rows = []
        for plant in plants:
            temps = [leaf.temperature.base_c for leaf in plant["leaves"]]
            areas = [leaf.area() for leaf in plant["leaves"]]
            for leaf, t, a in zip(plant["leaves"], temps, areas, strict=True):
                leaf_rows.append(
                    {
                        "object_id": leaf.object_id,
                        "plant": plant["index"],
                        "temperature_c": t,
                        "area_m2": a,
                        "centre_m": leaf.pose[:3, 3],
                    }
                )
            all_t += temps
            all_a += areas
            mean_t = float(np.average(temps, weights=areas))
            plant_rows.append(
                {
                    "index": plant["index"],
                    "pot_centre_m": plant["base_m"],
                    "pot_object_id": plant["pot"].object_id,
                    "mean_leaf_temp_c": mean_t,
                    "cwsi": (mean_t - t_wet) / (t_dry - t_wet),
                    "top_z_m": max(float(leaf.pose[2, 3]) + leaf.a for leaf in plant["leaves"]),
                }
            )
        canopy_mean = float(np.average(all_t, weights=all_a))
        return {
            "canopy": {
                "air_temp_c": air_temp_c,
                "wet_ref_temp_c": t_wet,
                "dry_ref_temp_c": t_dry,
                "soil_temp_c": t_soil,
                "wet_ref_object_id": wet.object_id,
                "dry_ref_object_id": dry.object_id,
                "wet_ref_centre_m": wet.pose[:3, 3],
                "dry_ref_centre_m": dry.pose[:3, 3],
                "reference_size_m": [2 * wet.a, 2 * wet.b],
                "canopy_mean_temp_c": canopy_mean,
                "canopy_cwsi": (canopy_mean - t_wet) / (t_dry - t_wet),
                "leaves": leaf_rows,
                "plants": plant_rows,
                "note": "leaf temperatures are area means; each leaf has a zero-mean linear gradient along it",
            }
        }

    return prims, (0.36, 0.27, 0.18), t_soil, truth


_BUILDERS = {
    "tuber": _build_tuber,
    "potted_plant": _build_potted_plant,
    "stems": _build_stems,
    "fruit": _build_fruit,
    "canopy": _build_canopy,
}


def scene_parameters(name: str) -> dict[str, Any]:
    """The parameters a scene accepts, with their defaults."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown scene {name!r}; choose from {', '.join(SCENE_NAMES)}")
    sig = inspect.signature(_BUILDERS[name])
    return {k: p.default for k, p in sig.parameters.items() if p.kind is inspect.Parameter.KEYWORD_ONLY}


def make_scene(name: str, seed: int = 0, **params) -> Scene:
    """Build scene ``name`` (one of ``SCENE_NAMES``); the same (name, seed, params) give the same scene."""
    accepted = scene_parameters(name)
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise ValueError(f"scene {name!r} does not take {unknown}; it accepts {sorted(accepted)}")
    built = _BUILDERS[name](_rng(name, seed), **params)
    prims, background, ambient, truth = built[:4]
    tx.atlas()  # build the shared texture now, not inside a camera's first (timed) grab
    lighting = (
        Lighting(ambient=0.55, diffuse=0.55)
        if name in ("tuber", "potted_plant")
        else Lighting(ambient=0.3, diffuse=0.75)
    )
    if len(built) > 4:  # a varied look brings its own light
        lighting = built[4]
    return Scene(
        name=name,
        seed=int(seed),
        params=dict(params),
        primitives=prims,
        background_rgb=background,
        ambient_temp_c=float(ambient),
        truth=truth,
        lighting=lighting,
    )


def default_camera_for(scene_name: str) -> tuple[PinholeCamera, np.ndarray]:
    """A good default view of a scene: (camera, world_to_cam)."""
    cam = PinholeCamera.from_fov(1280, 720, 1000.0)
    if scene_name == "tuber":
        target = np.array([0.0, 0.0, 0.025])
        distance, elevation = 0.34, 25.0
    elif scene_name == "potted_plant":
        target = np.array([0.0, 0.0, 0.15])
        distance, elevation = 0.60, 20.0
    elif scene_name == "stems":
        return cam, look_at((0.0, -0.38, 0.16), (0.0, 0.0, 0.15))
    elif scene_name == "fruit":
        return cam, look_at((0.0, -0.62, 0.32), (0.0, 0.0, 0.29))
    elif scene_name == "canopy":
        return cam, look_at((0.0, 0.0, 1.2), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    else:
        raise ValueError(f"unknown scene {scene_name!r}; choose from {', '.join(SCENE_NAMES)}")
    el = math.radians(elevation)
    # the slant distance puts the camera ``distance`` from the axis horizontally
    eye = target + np.array([0.0, -distance, distance * math.tan(el)])
    return cam, look_at(eye, target)


def varied_camera_for(scene_name: str, seed: int) -> tuple[PinholeCamera, np.ndarray]:
    """A turntable camera placed as another rig would place it: height (elevation 12-40 deg), distance
    and aim (a tilt that puts the object off the image centre) drawn from ``seed``."""
    rng = _rng(f"camera/{scene_name}", seed)
    cam = PinholeCamera.from_fov(1280, 720, 1000.0)
    if scene_name == "tuber":
        target = np.array([*rng.uniform(-0.01, 0.01, 2), rng.uniform(0.015, 0.04)])
        distance, elevation = float(rng.uniform(0.30, 0.38)), float(rng.uniform(15.0, 40.0))
    elif scene_name == "potted_plant":
        target = np.array([*rng.uniform(-0.015, 0.015, 2), rng.uniform(0.12, 0.17)])
        distance, elevation = float(rng.uniform(0.58, 0.68)), float(rng.uniform(12.0, 30.0))
    else:
        raise ValueError(f"no varied turntable camera for scene {scene_name!r} (tuber, potted_plant)")
    el = math.radians(elevation)
    azimuth = math.radians(float(rng.uniform(-20, 20)) - 90.0)
    eye = target + distance * np.array([math.cos(azimuth), math.sin(azimuth), math.tan(el)])
    return cam, look_at(eye, target)
