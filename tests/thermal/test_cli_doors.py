"""The thermal CLI's doors (``python -m host thermal regions|run``): object specs, masks, IRimage
parameter tables and option files that cannot be measured with are refused in one line naming what
is wrong, and nothing is written; good ones still go through."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from agent.drivers.flir import read_flir_jpeg
from host.__main__ import main
from tests.cli_refusal import refused_in_one_line

JPEG = "flir_thermal_leaves/comparison_with_flir_tools/200_deg_neutral.jpg"


@pytest.fixture(scope="module")
def jpeg(shared_data) -> Path:
    return shared_data / JPEG


@pytest.fixture()
def mask(jpeg, tmp_path) -> Path:
    """A mask of the image's size with object 1 (red, BGR 0,0,255) in its top-left quarter."""
    height, width = read_flir_jpeg(jpeg).raw.shape
    image = np.zeros((height, width, 3), np.uint8)
    image[: height // 2, : width // 2] = (0, 0, 255)
    path = tmp_path / "mask.png"
    cv2.imwrite(str(path), image)
    return path


def _regions(jpeg: Path, mask: Path, out: Path, *extra: str) -> list[str]:
    return ["thermal", "regions", str(jpeg), "--mask", str(mask), "--out", str(out), *extra]


def test_a_good_object_spec_measures_its_region(jpeg, mask, tmp_path, capsys):
    out = tmp_path / "regions.csv"
    assert main(_regions(jpeg, mask, out, "--object", "1:0,0,255")) == 0
    capsys.readouterr()
    rows = out.read_text().strip().splitlines()
    assert len(rows) == 2 and rows[1].split(",")[2] != "0"  # an area, a mean: a measurement


@pytest.mark.parametrize(
    ("spec", "named"),
    [
        ("x:1,2,3", "want NUMBER:B,G,R"),
        ("1:255,0", "want NUMBER:B,G,R"),
        ("1:255,0,0,0", "want NUMBER:B,G,R"),
        ("1:nan,0,0", "want NUMBER:B,G,R"),
        ("1:-1,0,0", "want NUMBER:B,G,R"),
        ("1:1.5,0,0", "want NUMBER:B,G,R"),
        ("1:300,0,0", "B,G,R 0-255"),
        ("0:0,0,255", "object number must be 1-65535"),
        ("true:0,0,255", "want NUMBER:B,G,R"),
        ("\uff11:0,0,255", "want NUMBER:B,G,R"),  # a full-width digit is no ASCII number
        ("", "want NUMBER:B,G,R"),
        ("1", "want NUMBER:B,G,R"),
    ],
)
def test_a_bad_object_spec_is_refused_in_one_line(jpeg, mask, tmp_path, capsys, spec, named):
    out = tmp_path / "regions.csv"
    line = refused_in_one_line(_regions(jpeg, mask, out, "--object", spec), capsys)
    assert "--object" in line and named in line, line
    assert not out.exists() and not out.with_suffix(".png").exists()


def test_an_object_colour_in_no_pixel_of_the_mask_is_refused(jpeg, mask, tmp_path, capsys):
    out = tmp_path / "regions.csv"  # the default object 1 is BGR 255,0,0 (blue): not in this mask
    line = refused_in_one_line(
        _regions(jpeg, mask, out, "--object", "1:0,0,255", "--object", "2:255,0,0"), capsys
    )
    assert "no pixel has the colour of object 2" in line, line
    assert not out.exists()


HEADER = ",Image,Obj_emissivity,Obj_distance,Air_temp,Air_rel_hum,App_refl_temp,Camera_model\n"


@pytest.mark.parametrize(
    ("table", "named"),
    [
        (HEADER + "1,200_deg_neutral,nan,4,30.8,45,32,E40\n", "'nan' is not a finite number"),
        (HEADER + "1,200_deg_neutral,0.95,inf,30.8,45,32,E40\n", "'inf' is not a finite number"),
        (HEADER + "1,200_deg_neutral,high,4,30.8,45,32,E40\n", "'high' is not a number"),
        (HEADER + "1,200_deg_neutral,0,4,30.8,45,32,E40\n", "emissivity"),
        (HEADER + "1,200_deg_neutral,0.95,4,30.8,45,-400,E40\n", "reflected_temp_c"),
        (HEADER + "1,200_deg_neutral,0.95,4\n", "None is not a number"),
        (",Image,Obj_emissivity\n1,200_deg_neutral,0.95\n", "lack the column(s) Obj_distance"),
        ("", "lack the column(s) Image"),
    ],
)
def test_a_bad_irimage_parameter_table_is_refused_naming_file_and_line(
    jpeg, mask, tmp_path, capsys, table, named
):
    params = tmp_path / "parameters.csv"
    params.write_text(table)
    out = tmp_path / "regions.csv"
    line = refused_in_one_line(
        _regions(jpeg, mask, out, "--object", "1:0,0,255", "--params", str(params)), capsys
    )
    assert str(params) in line and named in line, line
    assert not out.exists()


def test_a_good_irimage_parameter_table_is_used(jpeg, mask, tmp_path, capsys):
    params = tmp_path / "parameters.csv"
    params.write_text(HEADER + "1,200_deg_neutral,0.95,4,30.8,45,32,E40\n")
    out = tmp_path / "regions.csv"
    assert main(_regions(jpeg, mask, out, "--object", "1:0,0,255", "--params", str(params))) == 0
    capsys.readouterr()
    assert out.exists()


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ('{"ratio": NaN}', "NaN"),
        ('{"ratio": Infinity}', "Infinity"),
        ('{"ratio": 0.7, "ratio": 0.8}', "ratio"),  # a key given twice: which one counts?
        ("", "cannot read it as JSON"),
    ],
)
def test_a_bad_thermal_option_file_is_refused_in_one_line(tmp_path, capsys, text, named):
    config = tmp_path / "thermal.json"
    config.write_text(text)
    line = refused_in_one_line(["thermal", "run", str(tmp_path), "--config", str(config)], capsys)
    assert line.startswith("error: thermal:") and str(config) in line and named in line, line


def test_a_huge_thermal_option_file_is_refused_without_reading_it(tmp_path, capsys):
    config = tmp_path / "thermal.json"
    with open(config, "wb") as handle:  # sparse: 200 MB on paper
        handle.seek(200 * 1024 * 1024)
        handle.write(b"}")
    assert "too big" in refused_in_one_line(
        ["thermal", "run", str(tmp_path), "--config", str(config)], capsys
    )


def test_a_good_option_file_reaches_the_run(tmp_path, capsys):
    config = tmp_path / "thermal.json"
    config.write_text(json.dumps({"ratio": 0.7}))
    line = refused_in_one_line(["thermal", "run", str(tmp_path), "--config", str(config)], capsys)
    assert "thermal.json" not in line  # the options passed; what is refused is the folder (no run)
