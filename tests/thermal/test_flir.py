"""FLIR radiometric JPEG decoder against the IRimage / FLIR Tools reference exports (real files)."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from agent.drivers.flir import (
    FlirParams,
    encode_flir_jpeg,
    raw_to_temperature,
    read_flir_jpeg,
    temperature_to_raw,
)
from agent.errors import ProtocolError
from host.thermal import mask_region_stats

COMPARISON = ("200_deg_neutral", "IR_Fussbodenheizung", "IR_moving_car", "Linear_load")
LEAVES = ("IR_8234", "IR_8236", "IR_8238", "IR_8240", "IR_8242")


@pytest.fixture(scope="module")
def flir_dir(shared_data) -> Path:
    return shared_data / "flir_thermal_leaves"


def _leaf_dir(flir_dir: Path) -> Path:
    return flir_dir / "example_use_case" / "measurements_leaves_fixed_param"


def _leaf_parameters(flir_dir: Path) -> dict[str, dict[str, float]]:
    with open(_leaf_dir(flir_dir) / "results" / "parameters.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    return {
        row["Image"]: {
            "emissivity": float(row["Obj_emissivity"]),
            "object_distance_m": float(row["Obj_distance"]),
            "atmospheric_temp_c": float(row["Air_temp"]),
            "relative_humidity": float(row["Air_rel_hum"]),  # percent: converted
            "reflected_temp_c": float(row["App_refl_temp"]),
        }
        for row in rows
    }


def test_comparison_images_match_irimage_and_flir_tools(flir_dir):
    """Each file decoded with its own parameters vs IRimage text and FLIR Tools CSV exports."""
    folder = flir_dir / "comparison_with_flir_tools"
    print("\nFLIR decode MAE per reference image (degC), file's own parameters:")
    for name in COMPARISON:
        image = read_flir_jpeg(folder / f"{name}.jpg")
        temperature = image.temperature()
        for kind, path in (
            ("IRimage text", folder / "text" / f"{name}.txt"),
            ("FLIR Tools csv", folder / "csv" / f"{name}.csv"),
        ):
            reference = np.loadtxt(path, delimiter="\t")
            assert temperature.shape == reference.shape, (name, kind)
            mae = float(np.mean(np.abs(temperature - reference)))
            worst = float(np.max(np.abs(temperature - reference)))
            print(
                f"  {name:22s} {kind:15s} {image.info['camera_model']:16s} {image.raw_format:4s} "
                f"{temperature.shape[1]}x{temperature.shape[0]}  MAE {mae:.4f}  max {worst:.4f}"
            )
            assert mae <= 0.1, (name, kind, mae)
            assert mae <= 0.005, f"{name} {kind}: MAE {mae:.4f} degC, the decoder used to reach < 0.005"


def test_leaf_images_with_session_parameters_match_irimage(flir_dir):
    params = _leaf_parameters(flir_dir)
    print("\nFLIR decode MAE per leaf image (degC), parameters.csv object parameters:")
    for name in LEAVES:
        image = read_flir_jpeg(_leaf_dir(flir_dir) / f"{name}.jpg")
        assert image.info["camera_model"] == "FLIR E40bx"
        temperature = image.temperature(**params[name])
        reference = np.loadtxt(_leaf_dir(flir_dir) / "text" / f"{name}.txt", delimiter="\t")
        mae = float(np.mean(np.abs(temperature - reference)))
        print(f"  {name}  MAE {mae:.4f}  max {float(np.max(np.abs(temperature - reference))):.4f}")
        assert mae <= 0.005, (name, mae)
        # the file's own parameters differ (27 degC air, 50 % RH): overriding must matter
        assert float(np.mean(np.abs(image.temperature() - reference))) > 0.2


def test_per_leaf_means_match_results_csv(flir_dir):
    params = _leaf_parameters(flir_dir)
    mask = cv2.imread(str(_leaf_dir(flir_dir) / "mask" / "leaves.tif"), cv2.IMREAD_COLOR)
    with open(_leaf_dir(flir_dir) / "results" / "measurements_leaves.csv", newline="") as handle:
        expected = {(row["Image"], int(row["Object"])): row for row in csv.DictReader(handle)}
    checked = 0
    for name in LEAVES:
        temperature = read_flir_jpeg(_leaf_dir(flir_dir) / f"{name}.jpg").temperature(**params[name])
        stats = mask_region_stats(temperature, mask, {1: (255, 0, 0), 2: (0, 0, 255)})
        for number, got in stats.items():
            row = expected[(name, number)]
            assert got["area"] == int(row["Obj_area"])
            for key, column in (("mean", "Obj_mean_temp"), ("min", "Obj_min_temp"), ("max", "Obj_max_temp")):
                assert abs(got[key] - float(row[column])) <= 0.1, (name, number, key, got[key], row[column])
            assert abs(got["mean"] - float(row["Obj_mean_temp"])) <= 0.01
            checked += 1
    assert checked == 2 * len(LEAVES)


def test_plain_jpeg_is_refused_clearly(tmp_path):
    ok, jpeg = cv2.imencode(".jpg", np.full((32, 32, 3), 128, np.uint8))
    path = tmp_path / "holiday.jpg"
    path.write_bytes(jpeg.tobytes())
    with pytest.raises(ProtocolError, match="no FLIR radiometric data"):
        read_flir_jpeg(path)
    with pytest.raises(ProtocolError, match="not a JPEG"):
        read_flir_jpeg(b"GIF89a....")


def test_truncated_multi_segment_file_is_refused(flir_dir):
    data = (flir_dir / "comparison_with_flir_tools" / "IR_moving_car.jpg").read_bytes()
    # drop the second of its three FLIR APP1 segments
    first = data.index(b"FLIR\x00\x01\x01")
    start = first - 4
    length = int.from_bytes(data[start + 2 : start + 4], "big")
    with pytest.raises(ProtocolError, match="missing"):
        read_flir_jpeg(data[:start] + data[start + 2 + length :])


@pytest.mark.parametrize("byte_order", ["<", ">"])
def test_synthetic_file_round_trip_and_overrides(byte_order):
    params = FlirParams(
        emissivity=0.97,
        object_distance_m=2.5,
        reflected_temp_c=18.0,
        atmospheric_temp_c=22.0,
        relative_humidity=0.6,
    )
    truth = np.linspace(10.0, 45.0, 96 * 128).reshape(96, 128)
    raw = np.round(temperature_to_raw(truth, params)).astype(np.uint16)
    ok, preview = cv2.imencode(".jpg", np.zeros((96, 128, 3), np.uint8))
    # small segments force the multi-segment path
    data = encode_flir_jpeg(preview.tobytes(), raw, params, raw_byte_order=byte_order, segment_size=4000)
    image = read_flir_jpeg(data)
    np.testing.assert_array_equal(image.raw, raw)
    assert image.params.emissivity == pytest.approx(0.97)
    assert image.params.relative_humidity == pytest.approx(0.6)
    assert float(np.max(np.abs(image.temperature() - truth))) < 0.05  # 1-count quantisation only
    # overriding the emissivity downwards must raise the estimate of a warmer-than-ambient object
    warmer = image.temperature(emissivity=0.90)
    assert float(warmer[-1, -1]) > float(image.temperature()[-1, -1]) + 0.5
    # humidity in percent is accepted as thermographers write it
    np.testing.assert_allclose(image.temperature(relative_humidity=60), image.temperature(), atol=1e-4)
    with pytest.raises(ValueError, match="unknown FLIR parameter"):
        image.temperature(emisivity=0.9)
    with pytest.raises(ValueError, match="emissivity"):
        raw_to_temperature(raw, params.overridden(emissivity=0.0))


def test_regions_cli_reproduces_measurements_leaves_csv(flir_dir, tmp_path):
    from host.thermal import main_thermal

    leaf_dir = _leaf_dir(flir_dir)
    out = tmp_path / "leaves.csv"
    code = main_thermal(
        [
            "regions",
            *[str(leaf_dir / f"{n}.jpg") for n in LEAVES],
            "--mask",
            str(leaf_dir / "mask" / "leaves.tif"),
            "--object",
            "1:255,0,0",
            "--object",
            "2:0,0,255",
            "--params",
            str(leaf_dir / "results" / "parameters.csv"),
            "--out",
            str(out),
        ]
    )
    assert code == 0 and out.with_suffix(".png").exists()
    with open(leaf_dir / "results" / "measurements_leaves.csv", newline="") as handle:
        expected = {(r["Image"], r["Object"]): r for r in csv.DictReader(handle)}
    with open(out, newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 2 * len(LEAVES)
    worst = 0.0
    for row in rows:
        ref = expected[(row["Image"], row["Object"])]
        for column in ("Obj_mean_temp", "Obj_min_temp", "Obj_max_temp", "Obj_st_dev_temp"):
            worst = max(worst, abs(float(row[column]) - float(ref[column])))
        assert row["Obj_area"] == ref["Obj_area"]
    print(f"\nper-leaf table vs results/measurements_leaves.csv: worst difference {worst:.4f} degC")
    assert worst <= 0.01
