"""The push-pin head in a tuber cloud (the 3DPotatoTwin protocol: one 11 mm coloured pin per tuber).

A pin head is told from everything else on a tuber by geometry first, colour only as the hint that
proposes where to look: the candidates are compact groups of points whose chroma is far from the tuber's
own skin (learnt per cloud, no colour constants); a candidate is a pin only if it is the size of a pin
head and stands proud of the skin around it. "Proud" is measured against a quadric fitted to the skin
in a ring around the candidate, not a plane: on a 30 mm radius tuber a plane through a 16 mm disc of skin
lies ~2 mm below its centre, so a soil clod lying flat on the apex used to look as proud as a pin
(the false pins of issue 17). Soil clods and blemishes lie on the skin (< 0.5 mm), a pin head's cap
stands ~3.5 mm out (about 2 mm left in a fused, smoothed RGB-D cloud).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PIN_HEAD_M = (0.006, 0.02)  # bounding-box diagonal of a push-pin head as seen: 11 mm across, 4 mm high
PIN_PROUD_M = 0.0012  # its cap stands out of the skin (3.5 mm; ~2 mm left after denoising)
RING_M = (0.002, 0.009)  # skin ring around the candidate's edge that the quadric is fitted to
MAX_SKIN_RESIDUAL_M = 0.0008  # the ring must be smooth skin for the proudness to mean anything


@dataclass
class Pin:
    centre: np.ndarray
    normal: np.ndarray  # outward, unit
    points: int
    proud_m: float  # height of the head above the skin quadric
    lab: np.ndarray  # mean CIELAB (L, a, b) of the head, 0-255 OpenCV scale

    def hue_deg(self) -> float:
        a, b = float(self.lab[1]) - 128.0, float(self.lab[2]) - 128.0
        return float(np.degrees(np.arctan2(b, a)) % 360.0)


def _lab(colors: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.asarray(colors, np.uint8).reshape(-1, 1, 3), cv2.COLOR_RGB2LAB).reshape(-1, 3)


def _local_frame(normal: np.ndarray) -> np.ndarray:
    """Rows: two tangent axes and the normal."""
    helper = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(normal, u), normal])


def proud_height(group: np.ndarray, skin: np.ndarray, outward: np.ndarray) -> tuple[float, np.ndarray, float]:
    """(height of the group's top above the skin around it, outward skin normal, quadric residual RMS).

    The skin in a ring around the group's edge is fitted by w = quadric(u, v) in a local frame whose
    w axis is the ring's normal; returned is the height above that surface of the group's middle (points
    within half its radius of its axis): a pin's cap is flat and proud there, while a flat clod on a
    strongly curved tip stands off the skin only at its rim. (inf residual when the ring is too sparse.)"""
    centre = group.mean(axis=0)
    radius = float(np.max(np.linalg.norm(group - centre, axis=1)))
    d = np.linalg.norm(skin - centre, axis=1)
    ring = skin[(d > radius + RING_M[0]) & (d < radius + RING_M[1])]
    if len(ring) < 30:
        return 0.0, outward, float("inf")
    mid = ring.mean(axis=0)
    _, _, vt = np.linalg.svd(ring - mid, full_matrices=False)
    normal = vt[2] if vt[2] @ outward >= 0 else -vt[2]
    frame = _local_frame(normal)
    r, g = (ring - centre) @ frame.T, (group - centre) @ frame.T

    def design(q: np.ndarray) -> np.ndarray:
        u, v = q[:, 0], q[:, 1]
        return np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=1)

    coef, *_ = np.linalg.lstsq(design(r), r[:, 2], rcond=None)
    residual = float(np.sqrt(np.mean((design(r) @ coef - r[:, 2]) ** 2)))
    above = g[:, 2] - design(g) @ coef
    middle = np.hypot(g[:, 0], g[:, 1]) < 0.5 * radius
    if middle.sum() < 5:
        return 0.0, normal, residual
    return float(np.percentile(above[middle], 75)), normal, residual


def find_pin(points: np.ndarray, colors: np.ndarray, cluster_m: float = 0.008) -> Pin | None:
    """The pin head of a tuber cloud, or None if there is none (see the module docstring). Of several
    candidates the proudest wins."""
    from host.cloud import euclidean_clusters
    from host.conveyor.measure import colour_outliers

    points = np.asarray(points, float)
    odd = colour_outliers(colors, k=3.5, floor=8.0)
    if odd.sum() < 15:
        return None
    p = points[odd]
    labels = euclidean_clusters(p, 0.0015, min_size=15)
    skin = points[~odd]
    lab = _lab(colors)[odd]
    body = points.mean(axis=0)
    best: Pin | None = None
    for k in range(labels.max() + 1):
        group = p[labels == k]
        extent = float(np.linalg.norm(group.max(axis=0) - group.min(axis=0)))
        if not PIN_HEAD_M[0] <= extent <= PIN_HEAD_M[1]:
            continue
        centre = group.mean(axis=0)
        proud, normal, residual = proud_height(group, skin, centre - body)
        if residual > MAX_SKIN_RESIDUAL_M or proud < PIN_PROUD_M:
            continue  # lying on the skin: soil, a blemish, a label
        if best is None or proud > best.proud_m:
            best = Pin(centre, normal, len(group), proud, lab[labels == k].mean(axis=0))
    return best
