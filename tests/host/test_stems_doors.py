"""The stems door (``python -m host stems RUN_DIR``): a band, depth range or calibration file the fit
cannot use is refused in one line, on a real recorded run, before any pair is matched, and leaves the
run's products as they were."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from host.calibration import load_calibration
from host.stems.fit import checked_band
from host.stems.run import process_stems_run
from tests.cli_refusal import refused_in_one_line
from tests.ecosystem.runs import stems_run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return stems_run(tmp_path_factory.mktemp("stems_door"))


def _products(run: Path) -> set[str]:
    products = run / "products"
    return {p.name for p in products.iterdir()} if products.is_dir() else set()


@pytest.mark.parametrize(
    ("band", "named"),
    [
        (["0.10", "0.05"], "0.1-0.05 m"),  # upside down
        (["0.05", "0.05"], "0.05-0.05 m"),  # no height at all
        (["0.05", "0.055"], "at least 0.01 m wide"),  # one 5 mm slice: a widened one cannot be told
        (["-0.05", "0.1"], "must be >= 0"),  # under the ground
        (["0.05", "3"], "must be <= 2"),  # above any field camera
        (["nan", "0.1"], "not a finite number"),
        (["0.05", "inf"], "not a finite number"),
        (["0.05", "ten"], "not a number"),
    ],
)
def test_a_band_the_fit_cannot_use_is_refused_before_any_pair(run_dir, capsys, band, named):
    before = _products(run_dir)
    line = refused_in_one_line(["stems", str(run_dir), "--band", *band], capsys)
    assert named in line and line.startswith("python -m host stems: error:")
    assert _products(run_dir) == before  # nothing measured, nothing written


def test_a_depth_range_upside_down_or_not_finite_is_refused(run_dir, capsys):
    assert "NEAR < FAR" in refused_in_one_line(["stems", str(run_dir), "--match-depth", "2", "0.5"], capsys)
    assert "finite" in refused_in_one_line(["stems", str(run_dir), "--match-depth", "0.2", "nan"], capsys)
    assert "must be >" in refused_in_one_line(["stems", str(run_dir), "--match-depth", "0", "1"], capsys)


def _write(path: Path, text: str | bytes) -> Path:
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


@pytest.mark.parametrize(
    ("content", "named"),
    [
        ("", "cannot read it as JSON"),
        ('{"schema": "phenorig.stereo_calibration/1", "baseline_m": NaN}', "NaN"),
        ('{"schema": "phenorig.stereo_calibration/1", "baseline_m": Infinity}', "Infinity"),
        ('{"schema": 5}', "'schema' must be one of"),
        ('{"schema": "phenorig.stereo_calibration/1"}', "calibration lacks"),
        ("[1, 2, 3]", "'schema' must be one of"),
        (b"\xff\xfe\x00binary", "not a text"),
    ],
)
def test_a_bad_calibration_file_is_refused_naming_it(run_dir, tmp_path, capsys, content, named):
    before = _products(run_dir)
    path = _write(tmp_path / "calibration.json", content)
    line = refused_in_one_line(["stems", str(run_dir), "--calibration", str(path)], capsys)
    assert line.startswith("error: stems:") and str(path) in line and named in line, line
    assert _products(run_dir) == before


def test_a_calibration_with_wrong_types_is_refused_naming_the_field(run_dir, tmp_path, capsys):
    good = {
        "schema": "phenorig.stereo_calibration/1",
        "image_size": [64, 48],
        "left": {"K": [[50, 0, 32], [0, 50, 24], [0, 0, 1]], "dist": [0, 0, 0, 0, 0]},
        "right": {"K": [[50, 0, 32], [0, 50, 24], [0, 0, 1]], "dist": [0, 0, 0, 0, 0]},
        "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
        "T": [-0.038, 0, 0],
        "R1": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
        "R2": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
        "P1": [[50, 0, 32, 0], [0, 50, 24, 0], [0, 0, 1, 0]],
        "P2": [[50, 0, 32, -1.9], [0, 50, 24, 0], [0, 0, 1, 0]],
        "Q": [[1, 0, 0, -32], [0, 1, 0, -24], [0, 0, 0, 50], [0, 0, 26.3, 0]],
        "baseline_m": 0.038,
    }
    load_calibration(_write(tmp_path / "good.json", json.dumps(good)))  # the good one passes
    bad = json.loads(json.dumps(good))
    bad["left"]["K"][0][0] = "50"  # a number written as text is not a number
    path = _write(tmp_path / "calibration.json", json.dumps(bad))
    line = refused_in_one_line(["stems", str(run_dir), "--calibration", str(path)], capsys)
    assert "left.K" in line, line


def test_a_huge_calibration_file_is_refused_without_reading_it(run_dir, tmp_path, capsys):
    path = tmp_path / "huge.json"
    with open(path, "wb") as handle:  # sparse: 200 MB on paper, no time spent writing it
        handle.seek(200 * 1024 * 1024)
        handle.write(b"}")
    line = refused_in_one_line(["stems", str(run_dir), "--calibration", str(path)], capsys)
    assert "too big" in line, line


@pytest.mark.parametrize(
    "band", [(0.1, 0.05), (True, 0.1), ("0.05", 0.1), (0.05, float("nan")), (0.05,), [0.0, 0.1, 0.2]]
)
def test_checked_band_refuses_what_the_fit_cannot_use(band):
    with pytest.raises(ValueError, match="stem band") as caught:
        checked_band(band)
    assert "\n" not in str(caught.value)


def test_checked_band_keeps_a_good_band_and_the_library_refuses_a_bad_one(run_dir):
    assert checked_band((0.05, 0.1)) == (0.05, 0.1) and checked_band([0, 1]) == (0.0, 1.0)
    before = _products(run_dir)
    with pytest.raises(ValueError, match="stem band"):
        process_stems_run(run_dir, band_m=(0.1, 0.05))
    assert _products(run_dir) == before
