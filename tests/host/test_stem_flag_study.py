"""The stems bench's flag study counts, per self-check, the good stems it fires on and the wrong stems
it alone catches (the ones that would be unflagged without it)."""

from __future__ import annotations

from bench.robustness.rows import result_row
from bench.robustness.stem_flags import flag_study, print_flag_study


def _stem(seed: int, error: float, failed: list[str], **figures: float) -> dict:
    row = result_row(
        "stems", seed, "diameter_mm stem0", 10.0 + error, 10.0, 3.0, bool(failed), "; ".join(failed)
    )
    checks = {"pixels_across": 40.0, "rms_residual_mm": 0.5, **figures}
    return {**row, "checks": checks, "failed": failed}


def test_counts_false_alarms_and_the_wrong_stems_a_check_alone_catches(capsys):
    rows = [
        _stem(1, +0.2, ["pixels_across"], pixels_across=20.0),  # good, flagged: a false alarm
        _stem(2, -0.4, [], pixels_across=30.0),  # good, passed
        _stem(3, +3.5, ["pixels_across"], pixels_across=21.0),  # wrong, caught by this check alone
        _stem(4, +4.0, ["pixels_across", "rms_residual_mm"], pixels_across=19.0, rms_residual_mm=1.6),
        _stem(5, +0.1, ["rms_residual_mm"], rms_residual_mm=1.4),
        {**result_row("stems", 6, "pair", None, None, 3.0, False, "crash: boom")},  # no fit: left out
    ]
    study = flag_study(rows)
    pixels, rms = study["pixels_across"], study["rms_residual_mm"]
    assert (pixels["fires_good"], pixels["alone_good"], pixels["fires_wrong"]) == (1, 1, 2)
    assert [seed for seed, *_ in pixels["alone_wrong"]] == [3]  # seed 4 is also caught by the residual
    assert pixels["good_flagged_figures"] == [20.0] and pixels["good_passed_figures"] == [30.0, 40.0]
    assert (rms["fires_good"], rms["fires_wrong"], rms["alone_wrong"]) == (1, 1, [])
    print_flag_study(rows, "synthetic")
    out = capsys.readouterr().out
    assert "pixels_across: fires on 1 good (1 alone) and 2 wrong (1 alone" in out
    assert "seed 3 stem0 error +3.50 mm reads 21 (alone)" in out
