"""Procedural surface texture for the simulated rig.

Texture is a function of the object-frame surface point (and normal), so it moves exactly with the
surface when the turntable turns: structure-from-motion and stereo see real, stable features.

The expensive part (band-limited noise) is computed once per process into a small tileable atlas of
four noise channels; a surface point is mapped into the atlas by planar or triplanar projection of its
object-frame coordinates and looked up with ``cv2.remap`` (bilinear, wrapping), which is far cheaper
per pixel than evaluating multi-octave 3D noise in numpy. Materials then mix the channels into colour.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np

ATLAS_SIZE = 1024  # texels per side; the atlas tiles seamlessly
_ATLAS_SEED = 20240611  # the atlas is fixed; per-object offsets come from the scene seed

# channel indices in the atlas
LOW, MID, FINE, STREAK = 0, 1, 2, 3


def _band_filter(size: int, shortest_wl: float, longest_wl: float, stretch_v: float = 1.0) -> np.ndarray:
    """Smooth band-pass in log-frequency; wavelengths in texels. ``stretch_v`` > 1 elongates features
    along the atlas v axis (rows), which gives bark streaks."""
    fv = np.fft.fftfreq(size)[:, None] * stretch_v
    fu = np.fft.rfftfreq(size)[None, :]
    f = np.sqrt(fu * fu + fv * fv)
    f[0, 0] = 1e-9
    lo, hi = 1.0 / longest_wl, 1.0 / shortest_wl
    centre = 0.5 * (np.log(lo) + np.log(hi))
    half_width = 0.5 * (np.log(hi) - np.log(lo)) + 0.35
    band = np.exp(-0.5 * ((np.log(f) - centre) / half_width) ** 4)
    band[0, 0] = 0.0
    return band


@lru_cache(maxsize=1)
def atlas() -> np.ndarray:
    """The shared (S, S, 4) float32 noise atlas, each channel zero mean and unit variance."""
    rng = np.random.default_rng(_ATLAS_SEED)
    size = ATLAS_SIZE
    specs = [  # (shortest, longest wavelength in texels, stretch along v)
        (150.0, 700.0, 1.0),  # LOW: mottling, colour patches
        (14.0, 48.0, 1.0),  # MID: blobs
        (6.0, 11.0, 1.0),  # FINE: thresholded into speckles/lenticels
        (7.0, 24.0, 6.0),  # STREAK: anisotropic, long along v
    ]
    channels = []
    for shortest, longest, stretch in specs:
        white = rng.standard_normal((size, size))
        spectrum = np.fft.rfft2(white) * _band_filter(size, shortest, longest, stretch)
        noise = np.fft.irfft2(spectrum, s=(size, size))
        noise = (noise - noise.mean()) / noise.std()
        channels.append(noise.astype(np.float32))
    return np.ascontiguousarray(np.stack(channels, axis=-1))


def sample_atlas(u_texels: np.ndarray, v_texels: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping lookup of all four channels at texel coordinates; returns (M, 4) float32."""
    tex = atlas()
    size = tex.shape[0]
    count = u_texels.size
    if count == 0:
        return np.zeros((0, 4), np.float32)
    # remap works in fixed point on short coordinates: wrap into [0, S) first and use a 2D map shape
    cols = 1024
    rows = -(-count // cols)
    map_u = np.zeros(rows * cols, np.float32)
    map_v = np.zeros(rows * cols, np.float32)
    # BORDER_WRAP wraps any coordinate, but remap works on 16-bit integer coordinates internally:
    # fold into range only when needed (np.mod is one of the costliest steps otherwise)
    for dst, src in ((map_u, u_texels), (map_v, v_texels)):
        if src.size and max(-float(src.min()), float(src.max())) > 16000.0:
            src = np.mod(src, size)
        dst[:count] = src
    out = cv2.remap(
        tex,
        map_u.reshape(rows, cols),
        map_v.reshape(rows, cols),
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )
    return out.reshape(rows * cols, 4)[:count]


def smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class Material:
    """How a surface looks. ``kind`` selects the colour recipe; ``rgb`` is the base sRGB albedo (0-1);
    ``texel_m`` sets the physical size of one atlas texel on this surface; ``offsets`` shifts each
    projection plane into its own part of the atlas so objects do not share patterns."""

    kind: str
    rgb: tuple[float, float, float]
    texel_m: float = 1.2e-4
    offsets: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    secondary_rgb: tuple[float, float, float] | None = None  # spots / veins / darker patches
    patch_rgb: tuple[float, float, float] | None = None  # skin: clinging soil patches of this colour
    patch_cover: float = 0.0  # skin: rough share of the surface the soil patches cover (0-0.5)

    def with_offsets(self, rng: np.random.Generator) -> Material:
        offs = tuple(float(x) for x in rng.uniform(0, ATLAS_SIZE, 6))
        return replace(self, offsets=offs)


def texture_channels(
    material: Material, projections: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]
) -> np.ndarray:
    """Blend atlas lookups of several planar projections ``(u_m, v_m, weight)``; weight None = 1."""
    scale = 1.0 / material.texel_m
    total = None
    for index, (u, v, weight) in enumerate(projections):
        du, dv = material.offsets[2 * index], material.offsets[2 * index + 1]
        if weight is None:
            sample = sample_atlas(u * scale + du, v * scale + dv)
            total = sample if total is None else total + sample
            continue
        if total is None:
            total = np.zeros((u.size, 4), np.float32)
        # only look up where this projection contributes (triplanar weights are mostly ~0 or ~1)
        used = np.flatnonzero(weight > 0)
        if used.size == 0:
            continue
        sample = sample_atlas(u[used] * scale + du, v[used] * scale + dv)
        total[used] += sample * weight[used, None].astype(np.float32)
    return total


def triplanar(px: np.ndarray, py: np.ndarray, pz: np.ndarray, nx: np.ndarray, ny: np.ndarray, nz: np.ndarray):
    """Three axis-aligned projections blended by the (sharpened) normal, for curved surfaces.

    The side projections put z on v so anisotropic channels (bark) run along the object's z axis."""
    ax, ay, az = nx * nx, ny * ny, nz * nz
    wx, wy, wz = ax * ax, ay * ay, az * az
    norm = 1.0 / (wx + wy + wz + 1e-12)
    wx, wy, wz = wx * norm, wy * norm, wz * norm
    # drop negligible contributions (and renormalise) so most pixels need one or two lookups
    wx, wy, wz = (np.where(w < 0.03, 0.0, w) for w in (wx, wy, wz))
    norm = 1.0 / (wx + wy + wz + 1e-12)
    return [(py, pz, wx * norm), (px, pz, wy * norm), (px, py, wz * norm)]


def albedo(material: Material, channels: np.ndarray, pattern: np.ndarray | None = None) -> np.ndarray:
    """Colour recipe per material kind. ``channels`` (M, 4) from :func:`texture_channels`; ``pattern``
    (M,) optional 0-1 geometric pattern from the primitive (leaf veins). Returns (M, 3) float32 sRGB 0-1."""
    base = np.asarray(material.rgb, np.float32)[None, :]
    second = np.asarray(material.secondary_rgb or material.rgb, np.float32)[None, :]
    low, mid, fine, streak = (channels[:, i : i + 1] for i in range(4))
    kind = material.kind
    if kind == "skin":  # potato skin: mottled, netted, dense dark lenticels
        # bounded (tanh) modulation keeps every pixel saturated yellow-brown (CIELAB b* > 15)
        colour = base * (1.0 + 0.08 * np.tanh(low)) * (1.0 + 0.35 * np.tanh(mid / 1.2))
        spots = smoothstep(0.7, 1.3, fine) * 0.85
        net = smoothstep(0.6, 1.4, np.abs(streak)) * 0.25
        colour = colour * (1.0 - net) + second * net
        colour = colour * (1.0 - spots) + second * spots
        if material.patch_rgb is not None and material.patch_cover > 0:
            # soil left on the skin: blotches where the coarse channel is high, sharp-edged
            edge = 1.2 - 2.4 * material.patch_cover
            soil = smoothstep(edge, edge + 0.25, low + 0.3 * mid) * 0.9
            colour = colour * (1.0 - soil) + np.asarray(material.patch_rgb, np.float32)[None, :] * soil
    elif kind == "plastic":  # moulded pots: nearly uniform, a faint grain and mould lines
        colour = base * (1.0 + 0.03 * low + 0.05 * np.clip(fine, -2.5, 2.5) * 0.5 + 0.04 * streak)
    elif kind == "leaf":
        colour = base * (1.0 + 0.10 * low + 0.12 * mid + 0.06 * fine)
        if pattern is not None:
            veins = pattern[:, None].astype(np.float32)
            colour = colour * (1.0 - veins) + second * veins
        dots = smoothstep(1.3, 2.0, fine) * 0.5
        colour = colour * (1.0 - dots) + second * dots
    elif kind == "bark":
        colour = base * (1.0 + 0.12 * low + 0.12 * streak + 0.08 * mid)
        marks = smoothstep(1.0, 1.8, fine) * 0.6
        colour = colour * (1.0 - marks) + second * marks
    elif kind == "terracotta":
        colour = base * (1.0 + 0.05 * low + 0.07 * mid)
        grit = np.clip(fine, -2.5, 2.5) * 0.04
        colour = colour * (1.0 + grit)
    elif kind == "soil":
        clods = smoothstep(-0.4, 0.8, mid)
        colour = base * (0.75 + 0.45 * clods) * (1.0 + 0.10 * low)
        grains = smoothstep(1.1, 1.7, fine) * 0.6
        colour = colour * (1.0 - grains) + second * grains
    elif kind == "fruit":
        colour = base * (1.0 + 0.05 * low + 0.04 * mid)
        flecks = smoothstep(1.6, 2.2, fine) * 0.5
        colour = colour * (1.0 - flecks) + second * flecks
    elif kind == "cloth":
        colour = base * (1.0 + 0.04 * low + 0.05 * streak + 0.04 * mid)
    else:  # "plain": painted/plastic surfaces, almost uniform
        colour = base * (1.0 + 0.015 * low)
    return np.clip(colour, 0.0, 1.0).astype(np.float32)
