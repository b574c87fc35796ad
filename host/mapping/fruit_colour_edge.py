"""The fruit the colour gate hides: the count's expected error from the fruit it barely saw.

A fruit is found only if enough of its surface passes the fruit-colour gate (``fruit.find_fruit``: points
whose CIELAB colour is over 4 sigma from the scene's foliage). Ripe fruit pass whole. An unripe fruit's
green sits near the foliage's, so the gate cuts through its colour spread: on fresh seed 46 every
missed visible fruit was green, four of the five well mapped (385-523 map points on the sphere) with only
8-25 % of those points through the gate, while the counted fruit's lowest share was 16 % (docs/mapping.md,
18e). Such a miss leaves no fruit-shaped cluster of fruit colour for :mod:`host.mapping.fruit_misses`.

The run's own evidence is the counted fruit's shares. Those counted with under :data:`EDGE_SHARE` (30 %) of
their surface fruit-coloured sit at the gate's edge; the least share a fit can still be counted on is about
half that (the seeds need a pile of votes from fruit-coloured points). A gate cutting through a colour class
has no reason to thin it just above its cut, so the fruit below the cut are estimated as many as those in
the band just above it (a flat density over [0, 2 x floor]): each edge fruit counted stands for one that
was likely missed. The estimate is cautious by design: it flags a count of many unripe fruit even when the
gate happened to catch them, and that false-flag cost is reported by the bench.
"""

from __future__ import annotations

from typing import Any

import numpy as np

EDGE_SHARE = 0.30  # ~2 x the least share a counted fruit shows (0.155-0.157 on seeds 46 and 50)
SHELL_M = 0.004  # a point within this of a fruit's sphere lies on its surface (map noise ~2-3 mm)
MIN_SHELL_POINTS = 40  # a fruit whose surface holds fewer map points gives no share worth counting


def surface_shares(pts: np.ndarray, fruit_coloured: np.ndarray, fruits: list) -> list[float | None]:
    """Per counted fruit: the share of the map's points on its sphere that passed the fruit-colour gate
    (None where too few points lie on it to tell)."""
    if not fruits or not len(pts):
        return [None] * len(fruits)
    from scipy.spatial import cKDTree

    tree = cKDTree(pts)
    out: list[float | None] = []
    for f in fruits:
        idx = np.asarray(tree.query_ball_point(f.centre, f.radius_m + SHELL_M), int)
        on = idx[np.abs(np.linalg.norm(pts[idx] - f.centre, axis=1) - f.radius_m) < SHELL_M]
        out.append(float(fruit_coloured[on].mean()) if len(on) >= MIN_SHELL_POINTS else None)
    return out


def colour_edge(pts: np.ndarray, fruit_coloured: np.ndarray, fruits: list) -> dict[str, Any]:
    """The counted fruit at the colour gate's edge and the misses they imply (module doc)."""
    shares = [s for s in surface_shares(pts, fruit_coloured, fruits) if s is not None]
    edge = sum(1 for s in shares if s < EDGE_SHARE)
    spread = np.percentile(shares, [5, 25, 50]).round(3).tolist() if shares else []
    return {
        "colour_edge_fruit": edge,
        "colour_edge_share": EDGE_SHARE,
        "expected_hidden": edge,
        "least_share": round(min(shares), 3) if shares else None,
        "share_p5_p25_p50": spread,
    }
