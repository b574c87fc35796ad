"""Which traits each quality flag makes untrustworthy (``trait_trust`` in the turntable summary and in
``traits.json``).

Why: ``trustworthy`` is false when any check failed, and a flag raised for one trait then hid another
that its own checks supported. Seed 3096: the masks reached above the hull's top (its height low), and
its width, within 0.35 mm and placed by its own silhouette check, was reported untrustworthy with it.

What: every check's line starts with its subject, and the subjects below name the traits they speak
for; a line whose subject is not listed marks every trait (it is run-wide). Run-wide on purpose:
``masks:`` (the learnt masks against the sparse points: every trait is measured on the masks),
``hull:`` (sparse points outside the hull: a part of the plant is missing, wherever it is),
``cloud:`` (stray parts in the hull), ``coverage:`` (a hole in the ring loosens the hull everywhere),
``levelling:`` (a tilted or offset table moves every height and width), ``silhouettes:``, ``sfm/``
(poses). Pose-less runs keep every line run-wide (their pot and table are their scale, every length),
and so do tubers (their volume and axes come from the one closed hull).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from host.turntable_width import horizontal_diameter

__all__ = ["PLANT_SCOPES", "plant_scopes", "trait_trust", "width_rim_free"]

HEIGHTS = ("height_above_turntable_m", "height_above_rim_m", "box_volume_m3", "convex_hull_volume_m3")
WIDTHS = ("width_m", "width_x_m", "width_y_m", "box_volume_m3", "convex_hull_volume_m3")
RIM = ("height_above_rim_m", "pot_rim_z_m", "pot_top_diameter_m")

# (how the line starts, the traits it speaks for), the first match wins
PLANT_SCOPES: tuple[tuple[str, tuple[str, ...]], ...] = (
    # the plant's top against the masks (host.turntable_top, check_top_in_masks): its heights
    ("height:", HEIGHTS),
    # the width's own silhouette check (host.turntable_width)
    ("width:", WIDTHS),
    # the pot's fit (host.pot, check_wall_above_rim): the rim, and the width taken above the rim
    # (unless the width is rim-free, plant_scopes)
    ("pot:", RIM + WIDTHS),
    # masks holding the table top (check_table_in_hull): heights above the table hold (its own line)
    ("masks: the hull at the table", RIM + WIDTHS),
)


# the whole plant's width and the width above the rim this close: the width's ends stand above any rim
RIM_FREE_M = 0.0005


def width_rim_free(points: np.ndarray, above_rim: np.ndarray) -> bool:
    """Whether the width taken above the rim (``above_rim``) is the whole cloud's (``points``): then
    both its ends stand above the rim and no rim, right or wrong, moves it (a rim found too high drops
    no wider part; one too low adds no wider pot)."""
    whole = horizontal_diameter(np.asarray(points)[:, :2])
    return bool(abs(whole - horizontal_diameter(np.asarray(above_rim)[:, :2])) <= RIM_FREE_M)


def plant_scopes(summary: Mapping) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """``PLANT_SCOPES`` for this run: a pot's flag leaves the width when the width is rim-free
    (``summary["width"]["rim_free"]``)."""
    if not summary.get("width", {}).get("rim_free"):
        return PLANT_SCOPES
    return tuple((start, RIM) if start == "pot:" else (start, names) for start, names in PLANT_SCOPES)


def trait_trust(
    traits: Mapping, quality: list[str], scopes: tuple[tuple[str, tuple[str, ...]], ...] = ()
) -> dict[str, dict]:
    """Per numeric trait, ``{"trustworthy", "reasons"}``: the lines of ``quality`` whose subject
    (``scopes``) names it, and every line no scope names."""
    names = [name for name, value in traits.items() if _measured(value)]
    trust = {name: {"trustworthy": True, "reasons": []} for name in names}
    for line in quality:
        affected = next((names_ for start, names_ in scopes if line.startswith(start)), None)
        for name in names if affected is None else [n for n in affected if n in trust]:
            trust[name]["trustworthy"] = False
            trust[name]["reasons"].append(line)
    return trust


def _measured(value) -> bool:
    """A measured trait: a float or a list of them (a tuber's axes), not a count."""
    if isinstance(value, list | tuple):
        return bool(value) and all(isinstance(item, float) for item in value)
    return isinstance(value, float)
