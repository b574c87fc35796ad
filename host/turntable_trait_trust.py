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

__all__ = ["PLANT_SCOPES", "trait_trust"]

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
    ("pot:", RIM + WIDTHS),
    # masks holding the table top (check_table_in_hull): heights above the table hold (its own line)
    ("masks: the hull at the table", RIM + WIDTHS),
)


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
