"""The table's height from its outline: the levelling check's evidence when the table has too few
sparse points of its own.

A plain table top gives few SIFT features: on fresh seed 3032 13 of the 34 sparse points near z = 0
were the table's, the rest the pot's foot, so the plane through them (6.9 deg, 4.2 mm) said nothing
of the table and the run was only "unconfirmed". The table's far edge is in every view, though: the
far half of the circle of the table's top (host.turntable_masks._far_edge_score: on the scene mask's
outline, the light box just beyond) fits at one height only. Scored over heights round z = 0, the
best height (a parabola through the best score and its neighbours) is where the model puts the
table's top: on 3032 and 3024 the score peaks at 0.72 at z = 0 and falls under 0.5 two to four
millimetres off (a table 2 deg tilted spreads its edge over +-5 mm at a 15 cm radius and scores low).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["OutlineLevel", "table_height_from_outline"]

HEIGHTS_M = np.arange(-0.02, 0.02 + 1e-9, 0.001)  # searched round z = 0
RADII_M = np.arange(0.05, 0.45, 0.001)
MIN_SCORE = 0.5  # the far edge's share on the outline at the best height (3032, 3024: 0.72)


@dataclass(frozen=True)
class OutlineLevel:
    z_m: float  # the table top's height the outline fits best
    score: float  # the far edge's share on the scene masks' outline there
    radius_m: float

    def confirms(self, max_offset_m: float) -> bool:
        return self.score >= MIN_SCORE and abs(self.z_m) <= max_offset_m

    def summary(self) -> dict:
        return {
            "z_mm": round(self.z_m * 1e3, 2),
            "score": round(self.score, 3),
            "radius_mm": round(self.radius_m * 1e3, 1),
        }


def table_height_from_outline(scene_masks: dict, poses: dict, matrix: np.ndarray) -> OutlineLevel | None:
    """Where (height, radius) the table's far edge runs along the scene masks' outline in six views
    of the ring; None with fewer than two views."""
    from host.turntable_masks import _far_edge_score

    names = [n for n in list(poses)[:: max(1, len(poses) // 6)] if n in scene_masks]
    if len(names) < 2:
        return None
    scores = np.array(
        [[_far_edge_score(scene_masks, poses, matrix, z, RADII_M, n) for n in names] for z in HEIGHTS_M]
    ).mean(axis=1)
    best = scores.max(axis=1)
    k = int(np.argmax(best))
    z = float(HEIGHTS_M[k])
    if 0 < k < len(HEIGHTS_M) - 1:  # the peak between the grid's heights
        left, mid, right = best[k - 1 : k + 2]
        curve = left - 2 * mid + right
        if curve < 0:
            z += float(np.clip(0.5 * (left - right) / curve, -0.5, 0.5)) * float(HEIGHTS_M[1] - HEIGHTS_M[0])
    return OutlineLevel(z, float(best[k]), float(RADII_M[int(np.argmax(scores[k]))]))
