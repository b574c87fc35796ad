"""The fruit count's own evidence of fruit it missed, and the misses it can honestly recover.

After the seeded fits (:func:`host.mapping.fruit.find_fruit`), the fruit-coloured points that lie on no
counted fruit are what is left to explain. They are clustered (8 mm single linkage: the map's points are
5 mm apart, so one surface is one cluster) and an algebraic sphere is fitted to each cluster of 80 points or
more. Most leftovers are not fruit: foliage whose colour strays past the foliage gate (a sunlit leaf edge,
a stem), the cap of a counted fruit beyond its fitted sphere, a floor patch. Those fit no sphere, or one of
the wrong size, or one inside a counted fruit. A cluster whose sphere is fruit-sized (20-33 mm), smooth
(rms under 4 mm) and outside every counted fruit (fruit are solid: centres at least 0.8 x the sum of the
radii apart, the rule the seeded fits are merged by) is a **probable miss**.

Recovery: each probable miss is fitted again exactly as a seeded fit is (RANSAC round the cluster's centre
on the map's points, refined, then judged by the same :data:`host.mapping.fruit.FIT_LIMITS`), so a
recovered fruit meets the bar of every counted fruit and gets its own per-fruit verdict; it is marked
``found_by = "leftover"``. No pile of normals' votes stands behind it (that is why it was missed), so it
must meet the bar of a *trusted* fruit to be counted at all (coverage 0.45, 80 points): a leftover cap of a
leaf or the far side of a counted fruit fits a fruit-sized sphere over a smaller part of it. A probable miss whose refit fails that bar is not counted but stays evidence.

The check (``fruit_count_complete``): the probable misses still uncounted after recovery, plus the fits
the merge rule folded into a fruit their centre lies outside of (:func:`merged_apart`: a touching
neighbour lost to the rule as likely as a second fit of the same fruit; a 2.5x noisier depth unit on
tuning seed 21 lost 30 % of the fruit that way and left no fruit-shaped leftover), as a share of the
count, against the count's goal (5 %). A leftover cluster that is a real fruit the refit could not
pin down is exactly what makes the count low; one that is not a fruit at all mostly fails the sphere test.
The fruit the colour gate hid (an unripe fruit whose green sits near the foliage's shows too few
fruit-coloured points to leave any cluster here) are estimated from the counted fruit at the gate's edge
(:mod:`host.mapping.fruit_colour_edge`) and added to the same share.
The earlier figure (the share of fruit-coloured points on counted fruit) is still reported, but no longer
decides: it also counts every stray foliage point, so it flagged good counts in bright scenes and missed a
low count in a dull one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

LINK_M = 0.008  # single-linkage distance: a surface sampled at 5 mm stays one cluster
MARGIN_M = 0.006  # a point within a counted fruit's radius + this lies on that fruit
MIN_CLUSTER_POINTS = 80  # the trusted fruit's least support (FIT_LIMITS["trusted_points"])
RADIUS_M = (0.020, 0.033)  # the fruit bounds (23-30 mm) widened by an algebraic fit's error on a cap
MAX_RMS_M = 0.004  # a fruit cap's residual in the fused map (its depth noise ~2-3 mm)
SAME_FRUIT = 0.8  # centres closer than this x the sum of radii are one fruit (also fruit._merge_duplicates)
MAX_MISSED_FRACTION = 0.05  # issue 18's count goal


@dataclass
class Leftover:
    """One cluster of fruit-coloured points on no counted fruit, and the sphere through it."""

    centre: np.ndarray
    radius_m: float
    rms_m: float
    points: int
    index: np.ndarray  # the cluster's indices into the candidate points

    def fruit_like(self) -> bool:
        return RADIUS_M[0] <= self.radius_m <= RADIUS_M[1] and self.rms_m < MAX_RMS_M

    def record(self) -> dict[str, Any]:
        return {"x_m": round(float(self.centre[0]), 3), "y_m": round(float(self.centre[1]), 3),
                "z_m": round(float(self.centre[2]), 3), "radius_mm": round(1000 * self.radius_m, 1),
                "rms_mm": round(1000 * self.rms_m, 2), "points": self.points}  # fmt: skip


def uncounted(cand: np.ndarray, fruits: list) -> np.ndarray:
    """Mask of the candidate points that lie on no counted fruit."""
    if not len(cand) or not fruits:
        return np.ones(len(cand), bool)
    from scipy.spatial import cKDTree

    centres = np.array([f.centre for f in fruits])
    radii = np.array([f.radius_m for f in fruits])
    d, k = cKDTree(centres).query(cand)
    return d >= radii[k] + MARGIN_M


def clusters(
    pts: np.ndarray, link_m: float = LINK_M, min_points: int = MIN_CLUSTER_POINTS
) -> list[np.ndarray]:
    """Index arrays of the single-linkage clusters of ``pts`` with ``min_points`` or more, largest first."""
    if len(pts) < min_points:
        return []
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(pts).query_pairs(link_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts)))
    _n, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    big = np.flatnonzero(sizes >= min_points)
    return [np.flatnonzero(labels == k) for k in big[np.argsort(-sizes[big])]]


def sphere_through(p: np.ndarray) -> tuple[np.ndarray, float, float] | None:
    """(centre, radius, rms) of the algebraic least-squares sphere through ``p``."""
    from host.mapping.fruit import _sphere_from

    s = _sphere_from(p)
    if s is None:
        return None
    c, r = s
    return c, r, float(np.sqrt(np.mean((np.linalg.norm(p - c, axis=1) - r) ** 2)))


def outside_counted(centre: np.ndarray, radius: float, fruits: list) -> bool:
    """Fruit are solid: a sphere whose centre lies within 0.8 x the radii's sum of a counted one is it."""
    return all(np.linalg.norm(centre - f.centre) >= SAME_FRUIT * (radius + f.radius_m) for f in fruits)


def leftovers(cand: np.ndarray, fruits: list) -> tuple[list[Leftover], int]:
    """The fruit-coloured points on no counted fruit as spheres (clusters of 80+ points), and how many
    such points there are."""
    left = np.flatnonzero(uncounted(cand, fruits))
    out = []
    for idx in clusters(cand[left]):
        s = sphere_through(cand[left[idx]])
        if s is not None:
            out.append(Leftover(s[0], s[1], s[2], len(idx), left[idx]))
    return out, len(left)


def probable_misses(cand: np.ndarray, fruits: list) -> tuple[list[Leftover], dict[str, Any]]:
    """Leftover clusters that look like a fruit the count does not hold (module doc), with a record."""
    found, n_left = leftovers(cand, fruits)
    probable = [c for c in found if c.fruit_like() and outside_counted(c.centre, c.radius_m, fruits)]
    return probable, {"uncounted_points": n_left, "leftover_clusters": len(found)}


def recover(
    pts: np.ndarray, lab_pts: np.ndarray, cand_index: np.ndarray, fruits: list, rng: np.random.Generator,
    opt: dict[str, float],
) -> tuple[list, dict[str, Any]]:  # fmt: skip
    """Fruit recovered from the probable misses (module doc): (new fruit, record). ``cand_index`` are the
    indices of the fruit-coloured points into ``pts``."""
    from scipy.spatial import cKDTree

    from host.mapping.fruit import fit_fruit

    probable, record = probable_misses(pts[cand_index], fruits)
    tree = cKDTree(pts)
    kept: list = []
    refused: dict[str, int] = {}
    for miss in probable:
        f, why = fit_fruit(pts, lab_pts, tree, miss.centre, rng, opt)
        if f is not None and (f.coverage < opt["trusted_coverage"] or f.points < opt["trusted_points"]):
            f, why = None, "weak"  # no normals' vote stands behind it: it must meet the trusted bar
        if f is None or not outside_counted(f.centre, f.radius_m, fruits + kept):
            why = why or "inside a counted fruit"
            refused[why] = refused.get(why, 0) + 1
            continue
        f.found_by = "leftover"
        kept.append(f)
    _distrust_touching(kept, fruits)
    record |= {"probable_misses": len(probable), "recovered": len(kept), "refit_refused": refused}
    return kept, record


def _distrust_touching(new: list, counted: list) -> None:
    """A recovered fruit that interpenetrates a counted one (centres under the radii's sum apart) keeps
    its count, not its radius: the same rule as between seeded fits."""
    for f in new:
        for k in counted + [g for g in new if g is not f]:
            if np.linalg.norm(f.centre - k.centre) < f.radius_m + k.radius_m:
                f.trustworthy = False
                f.reasons.append(f"touches the fit at {np.round(k.centre, 3).tolist()}: radius uncertain")
                break


def merged_apart(fits: list, kept: list) -> list:
    """Fits the merge rule folded into a kept fruit although their centre lies outside it (farther from
    the kept centre than either radius): two fits of one fruit share a centre within a few mm, so such a
    fit is as likely a touching neighbour lost to the rule as the same fruit. Fits that entered two or
    more kept fruit (wedged into their gap, no fruit: ``fruit._drop_wedged``) are not counted here."""
    kept_ids = {id(k) for k in kept}
    out = []
    for f in fits:
        if id(f) in kept_ids or not kept:
            continue
        d = np.array([np.linalg.norm(f.centre - k.centre) for k in kept])
        r = np.array([k.radius_m for k in kept])
        if np.sum(d < f.radius_m + r) >= 2:
            continue  # wedged
        j = int(np.argmin(d))
        if d[j] > min(f.radius_m, r[j]):
            out.append(f)
    return out


def count_check(n_fruit: int, record: dict[str, Any], still_missed: list[Leftover], merged: list | None = None,
                edge: dict[str, Any] | None = None) -> dict[str, Any]:  # fmt: skip
    """``fruit_count_complete``: the probable misses left uncounted, the fits merged away with their
    centre outside the fruit they were merged into, and the fruit the colour gate likely hid
    (``edge``: host.mapping.fruit_colour_edge), as a share of the count (module doc)."""
    merged = merged or []
    edge = edge or {}
    hidden = int(edge.get("expected_hidden", 0))
    share = (len(still_missed) + len(merged) + hidden) / max(n_fruit, 1)
    check = {
        "check": "fruit_count_complete",
        "passed": share <= MAX_MISSED_FRACTION,
        "probable_missed_fraction": round(share, 4),
        "limit": MAX_MISSED_FRACTION,
        "probable_misses_left": len(still_missed),
        "merged_apart": len(merged),
        "hidden_by_colour": hidden,
        "left": [c.record() for c in still_missed],
        **{k: v for k, v in record.items() if k != "left"},
        **edge,
    }
    if not check["passed"]:
        check["why"] = (
            f"{len(still_missed)} clusters of fruit-coloured points on no counted fruit fit a fruit-sized "
            f"sphere, {len(merged)} fits were merged into a fruit their centre lies outside of and "
            f"{hidden} counted fruit showed under {100 * edge.get('colour_edge_share', 0):.0f} % fruit colour "
            f"(as many likely hidden by the colour gate) ({100 * share:.1f} % of the {n_fruit} counted, over "
            f"{100 * MAX_MISSED_FRACTION:.0f} %): "
            "fruit were missed, the count is low"
        )
    return check
