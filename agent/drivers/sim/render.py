"""Ray-casting renderer of the simulated rig: cameras, primitives and the render loop.

Pure numpy + cv2 so it runs on the rig's board. Each primitive is intersected analytically in its own
frame, and only for the pixels inside its projected screen-space bounding box, so the cost of a
primitive scales with its image area. A z-buffer pass finds the nearest surface per pixel; a second pass
shades only the pixels each primitive won (Lambertian light near the camera plus ambient, like a light
box), evaluates texture in the object frame and the surface temperature.

Conventions: metres; OpenCV pinhole camera (x right, y down, z forward), pixel centres at integer
coordinates; a pose is a 4x4 ``world_to_cam`` (x_cam = R x_world + t). Depth is the distance along the
camera z axis: rays are built with a unit z component, so the ray parameter *is* the depth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent.drivers.sim import texture as tx

NEAR_M = 1e-3  # nearest accepted hit along a ray (the depth floor)


# --------------------------------------------------------------------------------------------------
# cameras and poses


@dataclass(frozen=True)
class PinholeCamera:
    """Ideal pinhole intrinsics (no distortion), OpenCV convention."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")

    @classmethod
    def from_fov(cls, width: int, height: int, fx: float, fy: float | None = None) -> PinholeCamera:
        """Square pixels by default, principal point at the image centre."""
        return cls(
            int(width),
            int(height),
            float(fx),
            float(fy if fy is not None else fx),
            (width - 1) / 2.0,
            (height - 1) / 2.0,
        )

    @classmethod
    def from_hfov_deg(cls, width: int, height: int, hfov_deg: float) -> PinholeCamera:
        fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls.from_fov(width, height, fx)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict[str, float | int]:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PinholeCamera:
        return cls(
            int(data["width"]),
            int(data["height"]),
            float(data["fx"]),
            float(data["fy"]),
            float(data["cx"]),
            float(data["cy"]),
        )

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) pixel coordinates."""
        p = np.asarray(points_cam, float).reshape(-1, 3)
        return np.stack(
            [self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], axis=1
        )


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 world_to_cam of a camera at ``eye`` looking at ``target`` with image-up towards ``up``.

    When the view direction is parallel to ``up`` (a gantry camera looking straight down with z up),
    world +y is used as image-up instead, so the image x axis is world +x."""
    eye = np.asarray(eye, float)
    forward = np.asarray(target, float) - eye
    norm = np.linalg.norm(forward)
    if norm < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    forward /= norm
    up = np.asarray(up, float)
    for candidate in (up, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])):
        right = np.cross(forward, candidate)
        if np.linalg.norm(right) > 1e-6 * max(np.linalg.norm(candidate), 1e-12):
            break
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward])
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = -rot @ eye
    return pose


def right_of(world_to_cam: np.ndarray, baseline_m: float) -> np.ndarray:
    """Pose of the right camera of a rectified stereo pair whose left camera is ``world_to_cam``: the
    same orientation, displaced by ``baseline_m`` along the left camera's x axis (so a point at depth z
    appears ``fx * baseline / z`` pixels further left in the right image)."""
    pose = np.array(world_to_cam, float, copy=True)
    pose[0, 3] -= baseline_m
    return pose


def rotation_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_axis_angle(axis, deg: float) -> np.ndarray:
    """Rodrigues rotation about ``axis`` by ``deg`` degrees."""
    axis = np.asarray(axis, float)
    axis = axis / np.linalg.norm(axis)
    a = math.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * (k @ k)


def rigid(rotation: np.ndarray | None = None, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    pose = np.eye(4)
    if rotation is not None:
        pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def frame_from_z(z_axis, x_hint=(1.0, 0.0, 0.0)) -> np.ndarray:
    """Rotation whose third column is ``z_axis`` and first column is as close as possible to x_hint."""
    z = np.asarray(z_axis, float)
    z = z / np.linalg.norm(z)
    x = np.asarray(x_hint, float) - np.dot(x_hint, z) * z
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - z[1] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


# --------------------------------------------------------------------------------------------------
# temperature fields


@dataclass(frozen=True)
class Temperature:
    """Surface temperature in degC: ``base`` plus a linear gradient over the object-frame point."""

    base_c: float
    gradient_c_per_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def at(self, px: np.ndarray, py: np.ndarray, pz: np.ndarray) -> np.ndarray:
        gx, gy, gz = self.gradient_c_per_m
        out = np.full(px.shape, self.base_c, np.float32)
        if gx:
            out += gx * px
        if gy:
            out += gy * py
        if gz:
            out += gz * pz
        return out


# --------------------------------------------------------------------------------------------------
# primitives (intersections in the object frame)


@dataclass(eq=False)
class Primitive:
    """A surface in its own frame, placed by ``pose`` (object -> parent) on a mount: ``"turntable"``
    (rotates with the table) or ``"world"``. ``role`` groups primitives for masks (tuber, leaf, pot...)."""

    name: str
    role: str
    material: tx.Material
    temperature: Temperature
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    mount: str = "turntable"
    object_id: int = -1

    def local_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def intersect(self, o: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray) -> np.ndarray:
        """Nearest ray parameter t > NEAR_M of rays o + t d (d arrays of one shape); inf = miss."""
        raise NotImplementedError

    def normal(self, px, py, pz):
        raise NotImplementedError

    def projections(self, px, py, pz, nx, ny, nz):
        return tx.triplanar(px, py, pz, nx, ny, nz)

    def pattern(self, px, py, pz):
        return None

    def describe(self) -> dict[str, Any]:
        return {
            "id": self.object_id,
            "name": self.name,
            "role": self.role,
            "kind": type(self).__name__,
            "mount": self.mount,
        }

    def sample_local(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) points on the surface in the object frame, uniform by area."""
        raise NotImplementedError

    def surface_area(self) -> float:
        raise NotImplementedError


def _nearest_root(a, b, c):
    """Both roots of a t^2 + 2 b t + c = 0 (nan where none), smaller first."""
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        root = np.sqrt(disc)
        # numerically stable form: avoid cancellation for the small root
        q = -(b + np.copysign(root, b))
        t1 = q / a
        t2 = c / q
    lo = np.fmin(t1, t2)
    hi = np.fmax(t1, t2)
    bad = ~(disc >= 0)
    lo[bad] = np.nan
    hi[bad] = np.nan
    return lo, hi


@dataclass(eq=False)
class Planar(Primitive):
    """A flat shape in the local z=0 plane, seen from both sides.

    shape: "ellipse" (semi-axes a, b), "rect" (half sizes a, b), "leaf" (length 2a along x, max
    half-width b, pointed at both ends), "annulus" (outer radius a, inner radius b)."""

    shape: str = "ellipse"
    a: float = 0.05
    b: float = 0.05
    vein_spacing_m: float = 0.0  # leaves: lateral vein spacing; 0 = no veins

    def local_bounds(self):
        return np.array(
            [-self.a, -max(self.a, self.b) if self.shape == "annulus" else -self.b, 0.0]
        ), np.array([self.a, max(self.a, self.b) if self.shape == "annulus" else self.b, 0.0])

    def inside(self, x, y):
        if self.shape == "ellipse":
            return (x / self.a) ** 2 + (y / self.b) ** 2 <= 1.0
        if self.shape == "rect":
            return (np.abs(x) <= self.a) & (np.abs(y) <= self.b)
        if self.shape == "leaf":
            s = x / self.a
            return (np.abs(s) <= 1.0) & (np.abs(y) <= self.b * (1.0 - s * s))
        if self.shape == "annulus":
            r2 = x * x + y * y
            return (r2 <= self.a * self.a) & (r2 >= self.b * self.b)
        raise ValueError(f"unknown planar shape {self.shape!r}")

    def surface_area(self) -> float:
        return self.area()

    def sample_local(self, n, rng):
        lo, hi = self.local_bounds()
        out = np.zeros((0, 2))
        while len(out) < n:  # rejection from the bounding rectangle (acceptance >= 2/3 for a leaf)
            xy = rng.uniform(lo[:2], hi[:2], (2 * n + 16, 2))
            out = np.concatenate([out, xy[self.inside(xy[:, 0], xy[:, 1])]])
        return np.column_stack([out[:n], np.zeros(n)])

    def area(self) -> float:
        if self.shape == "ellipse":
            return math.pi * self.a * self.b
        if self.shape == "rect":
            return 4.0 * self.a * self.b
        if self.shape == "leaf":
            return 8.0 * self.a * self.b / 3.0
        return math.pi * (self.a**2 - self.b**2)

    def intersect(self, o, dx, dy, dz):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / dz
        x = o[0] + t * dx
        y = o[1] + t * dy
        hit = (t > NEAR_M) & self.inside(x, y)
        return np.where(hit, t, np.inf)

    def normal(self, px, py, pz):
        return 0.0, 0.0, 1.0  # constant: the renderer shades flat primitives with a scalar normal

    def projections(self, px, py, pz, nx, ny, nz):
        return [(px, py, None)]

    def pattern(self, px, py, pz):
        if self.shape not in ("leaf", "ellipse") or self.vein_spacing_m <= 0:
            return None
        s = px / self.a
        if self.shape == "leaf":
            half_width = np.maximum(self.b * (1.0 - s * s), 1e-6)
        else:
            half_width = self.b * np.sqrt(np.clip(1.0 - s * s, 1e-12, 1.0))
        midrib = smooth_line(py, 0.0012 * (1.0 - 0.6 * (s + 1.0) / 2.0))
        # lateral veins leave the midrib towards the tip at ~50 degrees
        phase = (px - 0.9 * np.abs(py)) / self.vein_spacing_m
        dist = np.abs(phase - np.round(phase)) * self.vein_spacing_m
        lateral = smooth_line(dist, 0.0005) * (np.abs(py) < 0.92 * half_width)
        return np.clip(0.75 * midrib + 0.5 * lateral, 0.0, 0.85)


def smooth_line(distance, half_width):
    return np.clip(1.0 - np.abs(distance) / half_width, 0.0, 1.0)


@dataclass(eq=False)
class Cylinder(Primitive):
    """Circular cylinder about local z from z=0 to z=length, radius ``radius``; optional flat caps."""

    radius: float = 0.01
    length: float = 0.1
    cap_bottom: bool = False
    cap_top: bool = True

    def local_bounds(self):
        r = self.radius
        return np.array([-r, -r, 0.0]), np.array([r, r, self.length])

    def surface_area(self) -> float:
        caps = int(self.cap_top) + int(self.cap_bottom)
        return 2 * math.pi * self.radius * self.length + caps * math.pi * self.radius**2

    def sample_local(self, n, rng):
        side = 2 * math.pi * self.radius * self.length
        part = rng.choice(
            3,
            n,
            p=np.array(
                [side, math.pi * self.radius**2 * self.cap_bottom, math.pi * self.radius**2 * self.cap_top]
            )
            / self.surface_area(),
        )
        ang = rng.uniform(0, 2 * math.pi, n)
        rho = np.where(part == 0, self.radius, self.radius * np.sqrt(rng.uniform(0, 1, n)))
        z = np.where(part == 0, rng.uniform(0, self.length, n), np.where(part == 1, 0.0, self.length))
        return np.column_stack([rho * np.cos(ang), rho * np.sin(ang), z])

    def intersect(self, o, dx, dy, dz):
        r = self.radius
        a = dx * dx + dy * dy
        b = o[0] * dx + o[1] * dy
        c = o[0] ** 2 + o[1] ** 2 - r * r
        lo, hi = _nearest_root(a, b, c)
        best = np.full(dx.shape, np.inf)
        for t in (hi, lo):  # lo last so it wins where both are valid
            z = o[2] + t * dz
            ok = (t > NEAR_M) & (z >= 0.0) & (z <= self.length)
            best = np.where(ok & (t < best), t, best)
        for enabled, zc in ((self.cap_bottom, 0.0), (self.cap_top, self.length)):
            if not enabled:
                continue
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (zc - o[2]) / dz
            x = o[0] + t * dx
            y = o[1] + t * dy
            ok = (t > NEAR_M) & (x * x + y * y <= r * r) & (t < best)
            best = np.where(ok, t, best)
        return best

    def normal(self, px, py, pz):
        rho = np.sqrt(px * px + py * py)
        side_gap = np.abs(rho - self.radius)
        nx, ny = px / np.maximum(rho, 1e-12), py / np.maximum(rho, 1e-12)
        nz = np.zeros_like(px)
        for enabled, zc, sign in ((self.cap_bottom, 0.0, -1.0), (self.cap_top, self.length, 1.0)):
            if enabled:
                on_cap = np.abs(pz - zc) < side_gap
                nx = np.where(on_cap, 0.0, nx)
                ny = np.where(on_cap, 0.0, ny)
                nz = np.where(on_cap, sign, nz)
        return nx, ny, nz


@dataclass(eq=False)
class Frustum(Primitive):
    """Open truncated cone about local z: radius r0 at z=0 to r1 at z=height (a pot's wall), two-sided."""

    r0: float = 0.045
    r1: float = 0.06
    height: float = 0.1

    def local_bounds(self):
        r = max(self.r0, self.r1)
        return np.array([-r, -r, 0.0]), np.array([r, r, self.height])

    def surface_area(self) -> float:
        return math.pi * (self.r0 + self.r1) * math.hypot(self.r1 - self.r0, self.height)

    def sample_local(self, n, rng):
        # the area element grows with the radius: invert the CDF of r(z) along the height
        u = rng.uniform(0, 1, n)
        if abs(self.r1 - self.r0) < 1e-12:
            frac = u
        else:
            r = np.sqrt(self.r0**2 + u * (self.r1**2 - self.r0**2))
            frac = (r - self.r0) / (self.r1 - self.r0)
        radius = self.r0 + (self.r1 - self.r0) * frac
        ang = rng.uniform(0, 2 * math.pi, n)
        return np.column_stack([radius * np.cos(ang), radius * np.sin(ang), frac * self.height])

    def intersect(self, o, dx, dy, dz):
        k = (self.r1 - self.r0) / self.height
        r_o = self.r0 + k * o[2]
        a = dx * dx + dy * dy - k * k * dz * dz
        b = o[0] * dx + o[1] * dy - k * r_o * dz
        c = o[0] ** 2 + o[1] ** 2 - r_o * r_o
        lo, hi = _nearest_root(a, b, c)
        best = np.full(dx.shape, np.inf)
        for t in (hi, lo):
            z = o[2] + t * dz
            ok = (t > NEAR_M) & (z >= 0.0) & (z <= self.height) & (t < best)
            best = np.where(ok, t, best)
        return best

    def normal(self, px, py, pz):
        k = (self.r1 - self.r0) / self.height
        return px, py, -k * (self.r0 + k * pz)


@dataclass(eq=False)
class Sphere(Primitive):
    radius: float = 0.025

    def local_bounds(self):
        r = self.radius
        return np.array([-r, -r, -r]), np.array([r, r, r])

    def surface_area(self) -> float:
        return 4 * math.pi * self.radius**2

    def sample_local(self, n, rng):
        v = rng.standard_normal((n, 3))
        return self.radius * v / np.linalg.norm(v, axis=1, keepdims=True)

    def intersect(self, o, dx, dy, dz):
        a = dx * dx + dy * dy + dz * dz
        b = o[0] * dx + o[1] * dy + o[2] * dz
        c = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - self.radius**2
        lo, hi = _nearest_root(a, b, c)
        t = np.where(lo > NEAR_M, lo, np.where(hi > NEAR_M, hi, np.inf))
        return np.where(np.isnan(t), np.inf, t)

    def normal(self, px, py, pz):
        return px, py, pz


@dataclass(eq=False)
class BumpyEllipsoid(Primitive):
    """Star-shaped perturbed ellipsoid. In scaled coordinates q = p / axes the surface is
    |q| = 1 + h(q/|q|) with smooth bumps h(u) = sum_k A_k exp(kappa_k (u . c_k - 1))."""

    axes: tuple[float, float, float] = (0.045, 0.03, 0.025)
    bump_amplitudes: tuple[float, ...] = ()
    bump_kappas: tuple[float, ...] = ()
    bump_centres: tuple[tuple[float, float, float], ...] = ()
    # samples along the bounding chord before the root is refined: a grazing ray whose chord through
    # the skin is shorter than a step goes unseen (12: silhouettes up to a tenth of a pixel tight on
    # the outline, seed 0 lost 21 of 26 486 pixels and its exact-mask hull 0.1 % of the volume; 32: 3)
    ray_samples: int = 32
    refine_steps: int = 4

    def __post_init__(self):
        self._axes = np.asarray(self.axes, float)
        self._amp = np.asarray(self.bump_amplitudes, float)
        self._kappa = np.asarray(self.bump_kappas, float)
        self._centres = np.asarray(self.bump_centres, float).reshape(-1, 3)
        # h can never exceed the sum of positive amplitudes nor drop below the sum of negative ones
        self.h_max = float(self._amp[self._amp > 0].sum()) if self._amp.size else 0.0
        self.h_min = float(self._amp[self._amp < 0].sum()) if self._amp.size else 0.0
        # python floats: they do not promote float32 ray arrays to float64
        self._bumps = [
            (float(a), float(k), *map(float, c))
            for a, k, c in zip(self._amp, self._kappa, self._centres, strict=True)
        ]
        if self._amp.size:
            # a tight bounding ellipsoid saves marching rays that miss: the sampled maximum of h plus a
            # margin far above its sampling error (h is smooth; its positive bumps are wide)
            dirs = np.random.default_rng(7).standard_normal((50_000, 3))
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            sampled = float(self.h(dirs[:, 0], dirs[:, 1], dirs[:, 2]).max())
            self.h_max = min(self.h_max, max(sampled, 0.0) + 0.01)

    # --- the shape function and its gradient (extension of h to R^3, evaluated on unit vectors)
    # Narrow bumps (eyes) are evaluated only inside their cap: beyond 1 - u.c > 16/kappa a bump is
    # below exp(-16) ~ 1e-7 of its amplitude, far under any render or truth tolerance.
    _CUTOFF = 16.0

    def _bump_terms(self, ux, uy, uz):
        """Yield (amp * exp(kappa (u.c - 1)), kappa, centre, flat index or None) per bump."""
        for amp, kappa, cx, cy, cz in self._bumps:
            dot = ux * cx + uy * cy + uz * cz
            if kappa > 2.0 * self._CUTOFF:  # narrow: its cap is a small part of the sphere
                flat = dot.reshape(-1)
                idx = np.flatnonzero(flat > 1.0 - self._CUTOFF / kappa)
                if idx.size:
                    yield amp * np.exp(kappa * (flat[idx] - 1.0)), kappa, (cx, cy, cz), idx
            else:
                yield amp * np.exp(kappa * (dot - 1.0)), kappa, (cx, cy, cz), None

    def h(self, ux, uy, uz):
        out = np.zeros_like(ux)
        flat = out.reshape(-1)
        for term, _kappa, _c, idx in self._bump_terms(ux, uy, uz):
            if idx is None:
                out += term
            else:
                flat[idx] += term
        return out

    def h_grad(self, ux, uy, uz):
        return self.h_and_grad(ux, uy, uz)[1:]

    def h_and_grad(self, ux, uy, uz):
        """h and the gradient of its extension sum A exp(kappa (x.c - 1)) over R^3, sharing the exps."""
        h, gx, gy, gz = (np.zeros_like(ux) for _ in range(4))
        flats = [a.reshape(-1) for a in (h, gx, gy, gz)]
        for term, kappa, (cx, cy, cz), idx in self._bump_terms(ux, uy, uz):
            if idx is None:
                h += term
                w = term * kappa
                gx += w * cx
                gy += w * cy
                gz += w * cz
            else:
                w = term * kappa
                flats[0][idx] += term
                flats[1][idx] += w * cx
                flats[2][idx] += w * cy
                flats[3][idx] += w * cz
        return h, gx, gy, gz

    def radius(self, ux, uy, uz):
        """Radial function in scaled space along unit directions."""
        return 1.0 + self.h(ux, uy, uz)

    def surface_points(self, ux, uy, uz):
        r = self.radius(ux, uy, uz)
        a, b, c = self.axes
        return a * r * ux, b * r * uy, c * r * uz

    def local_bounds(self):
        ext = self._axes * (1.0 + self.h_max)
        return -ext, ext

    def _area_per_solid_angle(self, u: np.ndarray) -> np.ndarray:
        """dA/dOmega of the surface p(u) = D r(u) u along unit directions u (N, 3)."""
        # |p_t x p_s| for two orthonormal tangents t, s of the unit sphere at u
        helper = np.where(np.abs(u[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        t = np.cross(u, helper)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        s_ = np.cross(u, t)
        r = self.radius(u[:, 0], u[:, 1], u[:, 2])[:, None]
        grad = np.stack(self.h_grad(u[:, 0], u[:, 1], u[:, 2]), axis=1)
        axes = self._axes[None, :]
        p_t = axes * ((grad * t).sum(1, keepdims=True) * u + r * t)
        p_s = axes * ((grad * s_).sum(1, keepdims=True) * u + r * s_)
        return np.linalg.norm(np.cross(p_t, p_s), axis=1)

    def integrals(self, n_theta: int = 128, n_phi: int = 256) -> dict[str, Any]:
        """Volume, surface area, centroid, second moments and principal extents of the perturbed
        ellipsoid in its own frame, by Gauss-Legendre (polar) x trapezoid (azimuth, spectrally accurate for
        a periodic integrand) quadrature of its radial function."""
        nodes, weights = np.polynomial.legendre.leggauss(n_theta)
        theta = (nodes + 1.0) * (math.pi / 2.0)
        w_theta = weights * (math.pi / 2.0)
        phi = np.arange(n_phi) * (2.0 * math.pi / n_phi)
        w = (w_theta[:, None] * (2.0 * math.pi / n_phi)) * np.ones((1, n_phi))
        th, ph = np.meshgrid(theta, phi, indexing="ij")
        st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
        ux, uy, uz = st * cp, st * sp, ct
        r = self.radius(ux, uy, uz)
        gx, gy, gz = self.h_grad(ux, uy, uz)
        # tangents of the unit sphere and the radial derivatives along them
        utx, uty, utz = ct * cp, ct * sp, -st
        upx, upy, upz = -st * sp, st * cp, np.zeros_like(st)
        r_t = gx * utx + gy * uty + gz * utz
        r_p = gx * upx + gy * upy + gz * upz
        a, b, c = self.axes
        pt = np.stack([a * (r_t * ux + r * utx), b * (r_t * uy + r * uty), c * (r_t * uz + r * utz)])
        pp = np.stack([a * (r_p * ux + r * upx), b * (r_p * uy + r * upy), c * (r_p * uz + r * upz)])
        area = float(np.sum(w * np.linalg.norm(np.cross(pt, pp, axis=0), axis=0)))
        jac = a * b * c * st * w
        volume = float(np.sum(jac * r**3 / 3.0))
        scale = np.array([a, b, c])
        u = np.stack([ux, uy, uz])
        first = np.array([scale[i] * np.sum(jac * u[i] * r**4 / 4.0) for i in range(3)])
        second = np.array(
            [
                [scale[i] * scale[j] * np.sum(jac * u[i] * u[j] * r**5 / 5.0) for j in range(3)]
                for i in range(3)
            ]
        )
        centroid = first / volume
        covariance = second / volume - np.outer(centroid, centroid)
        evals, evecs = np.linalg.eigh(covariance)
        order = np.argsort(evals)[::-1]
        axes_dirs = evecs[:, order]
        surface = np.stack(self.surface_points(ux, uy, uz)).reshape(3, -1)
        proj = axes_dirs.T @ (surface - centroid[:, None])
        extents = proj.max(axis=1) - proj.min(axis=1)
        return {
            "volume": volume,
            "area": area,
            "centroid": centroid,
            "principal_axes": axes_dirs,
            "extents": extents,
            "min_point": surface[:, np.argmin(surface[2])],
        }

    def surface_area(self) -> float:
        if not hasattr(self, "_area"):
            self._area = self.integrals()["area"]
        return self._area

    def sample_local(self, n, rng):
        out = []
        count = 0
        bound = None
        while count < n:
            u = rng.standard_normal((max(2 * n, 1024), 3))
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            density = self._area_per_solid_angle(u)
            bound = density.max() * 1.2 if bound is None else bound
            keep = u[rng.uniform(0, bound, len(u)) < density]
            out.append(keep)
            count += len(keep)
        u = np.concatenate(out)[:n]
        return np.stack(self.surface_points(u[:, 0], u[:, 1], u[:, 2]), axis=1)

    def _g(self, qx, qy, qz):
        norm = np.sqrt(qx * qx + qy * qy + qz * qz)
        inv = 1.0 / np.maximum(norm, 1e-12)
        return norm - 1.0 - self.h(qx * inv, qy * inv, qz * inv)

    def intersect(self, o, dx, dy, dz):
        a, b, c = self.axes
        s = 1.0 + self.h_max + 1e-6  # bounding ellipsoid in scaled space
        qo = (o[0] / a, o[1] / b, o[2] / c)
        qdx, qdy, qdz = dx / a, dy / b, dz / c
        aa = qdx * qdx + qdy * qdy + qdz * qdz
        bb = qo[0] * qdx + qo[1] * qdy + qo[2] * qdz
        cc = qo[0] ** 2 + qo[1] ** 2 + qo[2] ** 2 - s * s
        t_in, t_out = _nearest_root(aa, bb, cc)
        result = np.full(dx.shape, np.inf)
        cand = np.flatnonzero(np.isfinite(t_in) & (t_out > NEAR_M))
        if cand.size == 0:
            return result
        qdx, qdy, qdz = qdx.ravel()[cand], qdy.ravel()[cand], qdz.ravel()[cand]
        t_in = np.maximum(t_in.ravel()[cand], NEAR_M)
        t_out = t_out.ravel()[cand]
        step = (t_out - t_in) / (self.ray_samples - 1)

        def g_at(t, ix):
            return self._g(qo[0] + t * qdx[ix], qo[1] + t * qdy[ix], qo[2] + t * qdz[ix])

        # march along the bounding chord: only rays without a sign change yet are evaluated again,
        # so solid hits cost two or three evaluations and only grazing rays pay for all samples
        active = np.arange(cand.size)
        t_prev = t_in.copy()
        g_prev = g_at(t_prev, active)
        dtype = qdx.dtype
        bracket_lo = np.full(cand.size, np.nan, dtype)
        bracket_hi = np.full(cand.size, np.nan, dtype)
        g_lo = np.zeros(cand.size, dtype)
        g_hi = np.zeros(cand.size, dtype)
        inside_start = g_prev <= 0  # camera inside the bound or a hit right at the entry
        if inside_start.any():
            bracket_lo[inside_start] = t_prev[inside_start]
            bracket_hi[inside_start] = t_prev[inside_start]
        active = active[~inside_start]
        t_prev_a, g_prev_a = t_prev[active], g_prev[active]
        for k in range(1, self.ray_samples):
            if active.size == 0:
                break
            t_k = t_in[active] + k * step[active]
            g_k = g_at(t_k, active)
            crossed = g_k <= 0
            idx = active[crossed]
            bracket_lo[idx], bracket_hi[idx] = t_prev_a[crossed], t_k[crossed]
            g_lo[idx], g_hi[idx] = g_prev_a[crossed], g_k[crossed]
            keep = ~crossed
            active, t_prev_a, g_prev_a = active[keep], t_k[keep], g_k[keep]
        found = np.flatnonzero(np.isfinite(bracket_lo))
        lo, hi = bracket_lo[found], bracket_hi[found]
        glo, ghi = g_lo[found], g_hi[found]
        qdx_f, qdy_f, qdz_f = qdx[found], qdy[found], qdz[found]
        # one regula-falsi step inside the bracket, then safeguarded Newton with the analytic slope
        with np.errstate(divide="ignore", invalid="ignore"):
            denom = glo - ghi
            t_est = np.where(denom != 0, lo + glo * (hi - lo) / denom, lo)
        for _ in range(self.refine_steps):
            qx, qy, qz = qo[0] + t_est * qdx_f, qo[1] + t_est * qdy_f, qo[2] + t_est * qdz_f
            norm = np.sqrt(qx * qx + qy * qy + qz * qz)
            ux, uy, uz = qx / norm, qy / norm, qz / norm
            h, gx, gy, gz = self.h_and_grad(ux, uy, uz)
            g = norm - 1.0 - h
            radial = gx * ux + gy * uy + gz * uz
            slope = (
                (ux - (gx - radial * ux) / norm) * qdx_f
                + (uy - (gy - radial * uy) / norm) * qdy_f
                + (uz - (gz - radial * uz) / norm) * qdz_f
            )
            outside = g > 0
            lo = np.where(outside, t_est, lo)
            hi = np.where(outside, hi, t_est)
            with np.errstate(divide="ignore", invalid="ignore"):
                t_new = t_est - g / slope
            bad = ~((t_new >= lo) & (t_new <= hi))
            t_est = np.where(bad, 0.5 * (lo + hi), t_new)
        flat = result.ravel()
        flat[cand[found]] = t_est
        return flat.reshape(dx.shape)

    def normal(self, px, py, pz):
        a, b, c = self.axes
        qx, qy, qz = px / a, py / b, pz / c
        norm = np.maximum(np.sqrt(qx * qx + qy * qy + qz * qz), 1e-12)
        ux, uy, uz = qx / norm, qy / norm, qz / norm
        gx, gy, gz = self.h_grad(ux, uy, uz)
        radial = gx * ux + gy * uy + gz * uz
        # grad_q g = u - (grad h - (grad h . u) u) / |q|, then chain rule through q = p / axes
        nqx = ux - (gx - radial * ux) / norm
        nqy = uy - (gy - radial * uy) / norm
        nqz = uz - (gz - radial * uz) / norm
        return nqx / a, nqy / b, nqz / c


# --------------------------------------------------------------------------------------------------
# the render loop


@dataclass
class Render:
    """One rendered view. Arrays are read-only (renders are cached and shared); copy to modify."""

    color: np.ndarray | None = None  # HxWx3 uint8 RGB
    depth: np.ndarray | None = None  # HxW float32 metres along camera z, 0 = no surface
    temperature: np.ndarray | None = None  # HxW float32 degC
    object_id: np.ndarray | None = None  # HxW int16, -1 = background


@dataclass(frozen=True)
class Lighting:
    """Light-box lighting: ambient plus a Lambertian light near the camera, and optionally a distant
    key light fixed in the world (``key`` > 0: a lamp above or beside the rig that does not turn with
    the camera, so undersides and far sides fall into shade)."""

    ambient: float = 0.5
    diffuse: float = 0.6
    light_offset_cam: tuple[float, float, float] = (0.0, -0.08, 0.0)  # light just above the lens
    key: float = 0.0
    key_towards_world: tuple[float, float, float] = (0.0, 0.0, 1.0)  # direction from the scene to the key

    def key_in_camera(self, world_to_cam: np.ndarray) -> tuple[float, float, float] | None:
        if self.key <= 0:
            return None
        direction = np.asarray(self.key_towards_world, float)
        direction = world_to_cam[:3, :3] @ (direction / np.linalg.norm(direction))
        return tuple(float(v) for v in direction)


_VALID_OUTPUTS = {"color", "depth", "temperature", "object_id"}


def _screen_bbox(prim: Primitive, local_to_cam: np.ndarray, cam: PinholeCamera):
    """Pixel bounds (u0, u1, v0, v1) (half-open) of the primitive's projected local bounding box, or
    None if it is entirely behind the camera or off screen."""
    lo, hi = prim.local_bounds()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pc = corners @ local_to_cam[:3, :3].T + local_to_cam[:3, 3]
    z = pc[:, 2]
    if np.all(z <= NEAR_M):
        return None
    if np.any(z <= NEAR_M):
        return 0, cam.width, 0, cam.height  # straddles the camera plane: test every pixel
    u = cam.fx * pc[:, 0] / z + cam.cx
    v = cam.fy * pc[:, 1] / z + cam.cy
    u0 = max(int(math.floor(u.min())), 0)
    u1 = min(int(math.ceil(u.max())) + 1, cam.width)
    v0 = max(int(math.floor(v.min())), 0)
    v1 = min(int(math.ceil(v.max())) + 1, cam.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, u1, v0, v1


_CHUNK = 65536


def _shade(
    prim: Primitive,
    rot: np.ndarray,
    origin,
    t: np.ndarray,
    cx_dir: np.ndarray,
    cy_dir: np.ndarray,
    want_temp: bool,
    want_color: bool,
    lighting: Lighting,
    gain255: np.float32,
    key_cam: tuple[float, float, float] | None = None,
):
    """Temperature and 8-bit colour of the pixels a primitive won (rays (cx, cy, 1) hit at depth t)."""
    # hit points in the object frame: camera ray (unit z) mapped by the inverse rotation
    m = rot.T.tolist()
    px = origin[0] + t * (m[0][0] * cx_dir + m[0][1] * cy_dir + m[0][2])
    py = origin[1] + t * (m[1][0] * cx_dir + m[1][1] * cy_dir + m[1][2])
    pz = origin[2] + t * (m[2][0] * cx_dir + m[2][1] * cy_dir + m[2][2])
    temps = prim.temperature.at(px, py, pz) if want_temp else None
    if not want_color:
        return temps, None
    nx, ny, nz = prim.normal(px, py, pz)
    if np.ndim(nx) == 0:  # constant normal (flat primitives)
        n_cam = (rot @ np.array([nx, ny, nz], float)) / math.sqrt(nx * nx + ny * ny + nz * nz)
        ncx, ncy, ncz = (float(v) for v in n_cam)  # python floats keep the arrays float32
        nx, ny, nz = (np.full(px.shape, v, np.float32) for v in (nx, ny, nz))
    else:
        inv = 1.0 / np.maximum(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
        nx, ny, nz = (
            (nx * inv).astype(np.float32),
            (ny * inv).astype(np.float32),
            (nz * inv).astype(np.float32),
        )
        r32 = rot.astype(np.float32)
        ncx = r32[0, 0] * nx + r32[0, 1] * ny + r32[0, 2] * nz
        ncy = r32[1, 0] * nx + r32[1, 1] * ny + r32[1, 2] * nz
        ncz = r32[2, 0] * nx + r32[2, 1] * ny + r32[2, 2] * nz
    # two-sided surfaces: shade the side that faces the camera
    flip = np.where(ncx * cx_dir + ncy * cy_dir + ncz > 0, np.float32(-1.0), np.float32(1.0))
    lx = np.float32(lighting.light_offset_cam[0]) - t * cx_dir
    ly = np.float32(lighting.light_offset_cam[1]) - t * cy_dir
    lz = np.float32(lighting.light_offset_cam[2]) - t
    lambert = (ncx * lx + ncy * ly + ncz * lz) * flip / np.sqrt(lx * lx + ly * ly + lz * lz)
    shade = np.float32(lighting.ambient) + np.float32(lighting.diffuse) * np.maximum(lambert, 0.0)
    if key_cam is not None:
        facing = (ncx * key_cam[0] + ncy * key_cam[1] + ncz * key_cam[2]) * flip
        shade = shade + np.float32(lighting.key) * np.maximum(facing, 0.0)
    if prim.material.kind == "plain":
        rgb = np.asarray(prim.material.rgb, np.float32)[None, :]
    else:
        chans = tx.texture_channels(prim.material, prim.projections(px, py, pz, nx, ny, nz))
        rgb = tx.albedo(prim.material, chans, prim.pattern(px, py, pz))
    shaded = rgb * (shade * gain255)[:, None]
    shaded += np.float32(0.5)
    np.clip(shaded, 0, 255, out=shaded)
    return temps, shaded.astype(np.uint8)


def render_primitives(
    primitives: list[Primitive],
    camera: PinholeCamera,
    world_to_cam: np.ndarray,
    turntable_deg: float = 0.0,
    outputs=("color", "depth"),
    background_rgb=(0.88, 0.88, 0.88),
    background_temp_c: float = 22.0,
    lighting: Lighting = Lighting(),
    exposure_gain: float = 1.0,
    noise_seed: int | None = None,
    noise_std: float = 2.0,
    thermal_noise_c: float = 0.05,
    depth_noise_m: float = 0.0,
    use_bbox: bool = True,
) -> Render:
    """Ray-cast ``primitives`` from one camera. See :class:`Render` for the outputs."""
    outputs = tuple(outputs)
    unknown = set(outputs) - _VALID_OUTPUTS
    if unknown:
        raise ValueError(f"unknown render outputs {sorted(unknown)}; choose from {sorted(_VALID_OUTPUTS)}")
    w2c = np.asarray(world_to_cam, float)
    if w2c.shape != (4, 4):
        raise ValueError(f"world_to_cam must be 4x4, got {w2c.shape}")
    H, W = camera.height, camera.width
    # float32 rays: depth precision ~1e-7 relative (0.05 um at 0.5 m), half the memory traffic
    xn = ((np.arange(W) - camera.cx) / camera.fx).astype(np.float32)
    yn = ((np.arange(H) - camera.cy) / camera.fy).astype(np.float32)
    table = rigid(rotation_z(turntable_deg))
    zbuf = np.full((H, W), np.inf, np.float32)
    ids = np.full((H, W), -1, np.int16)

    placed = []
    for prim in primitives:
        mount = table if prim.mount == "turntable" else np.eye(4)
        local_to_cam = w2c @ mount @ prim.pose
        box = _screen_bbox(prim, local_to_cam, camera) if use_bbox else (0, W, 0, H)
        if box is None:
            continue
        u0, u1, v0, v1 = box
        rot = local_to_cam[:3, :3]
        m = rot.T.tolist()  # python floats keep the float32 arrays float32
        # camera centre in the object frame, as python floats
        origin = tuple(float(v) for v in -rot.T @ local_to_cam[:3, 3])
        xs, ys = xn[u0:u1][None, :], yn[v0:v1][:, None]
        dx = m[0][0] * xs + m[0][1] * ys + m[0][2]
        dy = m[1][0] * xs + m[1][1] * ys + m[1][2]
        dz = m[2][0] * xs + m[2][1] * ys + m[2][2]
        t = prim.intersect(origin, dx, dy, dz)
        region = zbuf[v0:v1, u0:u1]
        closer = t < region
        if not closer.any():
            continue
        np.copyto(region, t, where=closer)
        np.copyto(ids[v0:v1, u0:u1], np.int16(prim.object_id), where=closer)
        placed.append((prim, box, rot, origin))

    want_color = "color" in outputs
    want_temp = "temperature" in outputs
    gain255 = np.float32(255.0 * exposure_gain)
    key_cam = lighting.key_in_camera(w2c)
    color = None
    if want_color:  # composed directly in 8 bits: no full-frame float passes
        color = np.empty((H * W, 3), np.uint8)
        color[:] = np.clip(np.asarray(background_rgb) * 255.0 * exposure_gain + 0.5, 0, 255).astype(np.uint8)
    temp = np.full(H * W, background_temp_c, np.float32) if want_temp else None

    if want_color or want_temp:
        zflat = zbuf.ravel()
        for prim, (u0, u1, v0, v1), rot, origin in placed:
            won = ids[v0:v1, u0:u1] == prim.object_id
            rows, cols = np.nonzero(won)
            if rows.size == 0:
                continue
            rows += v0
            cols += u0
            # chunks small enough to stay in cache: numpy's per-element passes then run several times faster
            for start in range(0, rows.size, _CHUNK):
                r, c = rows[start : start + _CHUNK], cols[start : start + _CHUNK]
                flat_index = r * W + c
                temps, rgb = _shade(
                    prim,
                    rot,
                    origin,
                    zflat[flat_index],
                    xn[c],
                    yn[r],
                    want_temp,
                    want_color,
                    lighting,
                    gain255,
                    key_cam,
                )
                if temps is not None:
                    temp[flat_index] = temps
                if rgb is not None:
                    color[flat_index] = rgb

    result = Render()
    rng = np.random.default_rng(noise_seed) if noise_seed is not None else None
    if want_color:
        img = color.reshape(H, W, 3)
        if rng is not None and noise_std > 0:
            noisy = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise_std)
            img = np.clip(noisy + 0.5, 0, 255).astype(np.uint8)
        result.color = img
    if "depth" in outputs:
        depth = zbuf
        depth[np.isinf(depth)] = 0.0
        if rng is not None and depth_noise_m > 0:
            hit = depth > 0
            depth[hit] += (rng.standard_normal(int(hit.sum())) * depth_noise_m).astype(np.float32)
        result.depth = depth
    if want_temp:
        temperature = temp.reshape(H, W)
        if rng is not None and thermal_noise_c > 0:
            temperature = temperature + rng.standard_normal(temperature.shape, dtype=np.float32) * np.float32(
                thermal_noise_c
            )
        result.temperature = temperature
    if "object_id" in outputs:
        result.object_id = ids
    for name in ("color", "depth", "temperature", "object_id"):
        arr = getattr(result, name)
        if arr is not None:
            arr.setflags(write=False)
    return result
