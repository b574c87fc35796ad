"""A compact object's mask is grown only where its sparse points say it is too tight (a soil patch
of the table's colour at the outline bites into it), not all round."""

import numpy as np

from host.masks import points_outside_share
from host.tuber_masks import grow_towards_points, outline_widening_px
from host.turntable_masks import _grow_and_check


def _disc(shape, centre, radius):
    yy, xx = np.indices(shape)
    return np.hypot(xx - centre[0], yy - centre[1]) <= radius


def _rim_points(centre, radius, n=400):
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle)], axis=1)


def _bitten_mask():
    """A disc of radius 60 with a 10 px deep bite on its right (points on the true rim 2 px in)."""
    shape, centre = (200, 200), (100, 100)
    truth = _disc(shape, centre, 60)
    mask = truth & ~_disc(shape, (170, 100), 20)
    points = _rim_points(centre, 58)
    return truth, mask, points


def test_a_bite_is_filled_where_the_points_are_and_nowhere_else():
    truth, mask, points = _bitten_mask()
    assert points_outside_share(mask, points) > 0.02
    grown, pixels, before, after = grow_towards_points(mask, points, np.ones_like(mask))
    assert before > 0.02 and after <= 0.01 and 6 <= pixels <= 12
    # the bite is filled ...
    assert (grown & truth & ~mask).sum() > 0.7 * (truth & ~mask).sum()
    # ... and the rest of the outline did not move (a growth all round would add ~2 px x 377 px)
    far_side = np.zeros_like(mask)
    far_side[:, :130] = True
    assert (grown & ~mask & far_side).sum() == 0
    assert (grown & ~truth).sum() < 0.05 * truth.sum()
    assert outline_widening_px(mask, grown) < 2.0


def test_a_wrong_mask_is_left_for_the_flag_and_a_good_one_alone():
    truth, _, points = _bitten_mask()
    half = truth.copy()
    half[:, 100:] = False  # half the points outside: not tight, wrong
    same, pixels, before, after = grow_towards_points(half, points, np.ones_like(half))
    assert pixels == 0 and before == after > 0.3 and np.array_equal(same, half)
    same, pixels, _, _ = grow_towards_points(truth, points, np.ones_like(truth))
    assert pixels == 0 and np.array_equal(same, truth)


def test_growth_stays_inside_the_allowed_pixels():
    truth, mask, points = _bitten_mask()
    allowed = np.ones_like(mask)
    allowed[:, 165:] = False  # the scene mask says the light box starts there
    grown, _, _, _ = grow_towards_points(mask, points, allowed)
    assert not (grown & ~mask & ~allowed).any()


def _five_views(first_mask, points):
    """Five views: the first with the mask under test, four more whose masks hold every point (a
    point outside one view in five is consistent: the mask is what is wrong)."""
    shape = first_mask.shape
    names = [f"v{i}" for i in range(5)]
    masks = {n: (first_mask if i == 0 else _disc(shape, (100, 100), 66)) for i, n in enumerate(names)}
    everything = {n: np.ones(shape, bool) for n in names}
    no_light_box = {n: np.zeros(shape, bool) for n in names}
    return masks, {n: points for n in names}, everything, everything, no_light_box


def test_the_check_flags_a_growth_that_widens_the_whole_outline():
    """Some points 10 px outside all round: no local bite, the report flags the widening; a bite
    filled is no widening, but a bite deeper than 6 px is still flagged (where the points found a
    bite, the colours may have bitten where none landed: seed 3201)."""
    points = np.concatenate([_rim_points((100, 100), 48, 370), _rim_points((100, 100), 57, 30)])
    masks, *rest = _five_views(_disc((200, 200), (100, 100), 50), points)
    report = _grow_and_check(masks, *rest, local=True)
    assert report.widest_growth_px > 2.0 and any("widened" in p for p in report.problems), report
    _, bitten, rim = _bitten_mask()
    masks, *rest = _five_views(bitten, rim)
    report = _grow_and_check(masks, *rest, local=True)
    assert report.most_grown_px >= 6 and 0 < report.widest_growth_px < 2.0, report
    assert not any("widened" in p for p in report.problems), report
    assert bool(report.problems) == (report.most_grown_px > 6), report
    assert all("had to grow" in p for p in report.problems), report


def test_a_mask_that_fills_the_box_is_told_from_one_on_the_object():
    """The box's image bounds the object with room to spare: a mask along its outline took the table
    for the object; the pixels away from the points' outline are the table by geometry."""
    from host.tuber_masks import box_edge_share, near_table_pixels

    shape = (200, 200)
    region = np.zeros(shape, bool)
    region[20:180, 20:180] = True
    scene = np.ones(shape, bool)
    points = _rim_points((100, 100), 38, 200)
    good = {"v": _disc(shape, (100, 100), 40)}
    wild = {"v": region.copy()}
    assert box_edge_share(good, {"v": region}, {"v": scene}) == 0.0
    assert box_edge_share(wild, {"v": region}, {"v": scene}) > 0.9
    table = near_table_pixels(points, region)
    assert not (table & good["v"]).any()  # never on the object
    assert table.sum() > 0.3 * region.sum() and not (table & ~region).any()
