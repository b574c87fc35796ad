"""A pose-less scale from the pot's rim circle in the views (the hull showed no pot) is judged on its
own evidence, as the hull's pot is: the path is a note; a rim its views do not support is flagged
(and one whose diameter and height above the table disagree, by make_metric's spread check)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

import host.turntable_poseless as poseless
from agent.errors import ReconstructionError
from host.pot_rim import AnywhereRim
from host.scale import ScaleEstimate, ScalePrior
from host.turntable import TurntableOptions
from host.turntable_masks import TableTop


def _run(monkeypatch, spread: float):
    """_scale_from_pot_on_table with a hull that shows no pot and a rim whose figures are given."""

    def no_pot(_hull):
        raise ReconstructionError("pot: only 2 round slices on one line at the bottom of the hull")

    def rim(sfm, scene_masks, table, options, images, quality):
        estimate = ScaleEstimate(1.25, spread, "pot_prior", 1, {"table_z_model": table.z})
        return estimate, table.z, None

    monkeypatch.setattr(poseless, "_pot_hull_unscaled", lambda *a, **k: None)
    monkeypatch.setattr(poseless, "find_pot", no_pot)
    monkeypatch.setattr(poseless, "_scale_from_rim", rim)
    sfm = SimpleNamespace(notes=[])
    options = TurntableOptions(scale_prior=ScalePrior(pot_diameter_m=0.12, pot_height_m=0.1))
    quality: list[str] = []
    estimate, _, _ = poseless._scale_from_pot_on_table(
        sfm, {}, {}, TableTop(-0.3, 0.12, 1.0), options, quality
    )
    return estimate, quality, sfm.notes


def test_the_rim_path_is_a_note_when_its_figures_agree(monkeypatch):
    estimate, quality, notes = _run(monkeypatch, spread=0.003)  # 3069: 0.33 %, every view on the rim
    assert quality == []
    assert "rim circle in the views" in estimate.details["path"] and "2 round slices" in notes[0]


def test_a_rim_most_views_do_not_carry_is_flagged():
    weak = AnywhereRim((0.01, 0.0), -0.2, 0.048, 0.7, poseless.MIN_RIM_VIEWS_SUPPORTED - 0.2, 0.8)
    problems = poseless._anywhere_problems(weak)
    assert len(problems) == 1 and "40%" in problems[0] and "not clearly seen" in problems[0]
    strong = AnywhereRim((0.01, 0.0), -0.2, 0.048, 0.96, 1.0, 0.23)
    assert poseless._anywhere_problems(strong) == []


def test_a_scale_spread_that_moves_the_height_past_its_goal_is_flagged():
    # fresh seed 3110: spread 1.7 % on a 0.33 m plant (height +3.7 mm); 3113: 0.73 % (+1.8 mm)
    doubtful = poseless.scale_doubt_problems({"height_above_turntable_m": 0.33}, {"relative_spread": 0.017})
    assert len(doubtful) == 1 and "5.6 mm" in doubtful[0] and "1.7%" in doubtful[0]
    assert (
        poseless.scale_doubt_problems({"height_above_turntable_m": 0.33}, {"relative_spread": 0.0073}) == []
    )
    assert poseless.scale_doubt_problems({"volume_m3": 1e-4}, {"relative_spread": 0.05}) == []  # a tuber
    assert poseless.scale_doubt_problems({"height_above_turntable_m": 0.33}, None) == []  # posed


def _run_with_hull_pot(monkeypatch, rim_spread: float | None):
    """_scale_from_pot_on_table with a hull whose pot is 20 mm wide and 25 mm high in model units
    (fresh seed 3148: its two figures 52 % apart, scale +380 %) on a table 0.3 below the cameras; the
    rim circle's spread given (None: no rim found)."""
    from host.pot import PotFit

    pot = PotFit(
        rim_z=-0.3 + 0.0255, foot_z=-0.3, top_diameter=0.0201, centre_xy=(0.0, 0.0), roundness=0.9,
        line_rms_rel=0.01, slices=4, problems=("pot: narrow",), confidence=0.9,
    )  # fmt: skip

    def rim(sfm, scene_masks, table, options, images, quality):
        if rim_spread is None:
            raise ReconstructionError("scale/pot: no round rim above the table follows the static outline")
        return ScaleEstimate(1.25, rim_spread, "pot_prior", 1, {"table_z_model": table.z}), table.z, None

    monkeypatch.setattr(poseless, "_pot_hull_unscaled", lambda *a, **k: None)
    monkeypatch.setattr(poseless, "find_pot", lambda _hull: pot)
    monkeypatch.setattr(poseless, "_scale_from_rim", rim)
    sfm = SimpleNamespace(notes=[])
    options = TurntableOptions(scale_prior=ScalePrior(pot_diameter_m=0.12, pot_height_m=0.1))
    quality: list[str] = []
    estimate, _, _ = poseless._scale_from_pot_on_table(
        sfm, {}, {}, TableTop(-0.3, 0.12, 1.0), options, quality
    )
    return estimate, quality, sfm.notes


def test_a_hull_pot_whose_two_figures_disagree_gives_way_to_the_rim_circle(monkeypatch):
    estimate, quality, notes = _run_with_hull_pot(monkeypatch, rim_spread=0.005)  # 3148's rim: 0.51 %
    assert estimate.scale == 1.25 and estimate.spread == 0.005
    assert quality == []  # the hull's pot's problems are not the rim's
    assert "52% apart" in estimate.details["path"] and "rim circle" in notes[0]


def test_a_hull_pot_whose_two_figures_disagree_is_refused_early_without_a_better_rim(monkeypatch):
    with pytest.raises(ReconstructionError, match=r"52% apart \(> 25%: a wrong prior.*no rim circle"):
        _run_with_hull_pot(monkeypatch, rim_spread=None)
    with pytest.raises(ReconstructionError, match=r"52% apart.*rim circle's 60%"):
        _run_with_hull_pot(monkeypatch, rim_spread=0.6)
