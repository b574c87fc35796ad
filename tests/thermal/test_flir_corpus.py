"""Every radiometric FLIR JPEG we have, decoded by us and independently by ExifTool (Debian's
libimage-exiftool-perl): the same raw counts, the same parameters, the right byte order either way the
samples are stored, and impossible stored parameters refused.

Corpus: the shared IRimage set (FLIR E40bx leaves, E60 and InfraCAM comparison images). The one FLIR
sample found on PyPI (ExifTool's own test image FLIR.jpg, FLIR i7, shipped in flirpy 0.6.2's wheel)
holds an 8-bit RGB thumbnail in place of the raw; our decoder refuses it ("unsupported PNG (colour type
2, depth 8)"), so it adds no decode case and the 10 MB wheel is not fetched by the tests.
"""

from __future__ import annotations

import json
import shutil
import struct
import subprocess

import cv2
import numpy as np
import pytest

from agent.drivers.flir import FlirParams, encode_flir_jpeg, pick_byte_order, read_flir_jpeg
from agent.errors import ProtocolError

EXIFTOOL = shutil.which("exiftool")
needs_exiftool = pytest.mark.skipif(
    EXIFTOOL is None, reason="exiftool absent (apt-get install libimage-exiftool-perl)"
)
TAGS = [
    "RawThermalImageType",
    "RawThermalImageWidth",
    "RawThermalImageHeight",
    "PlanckR1",
    "PlanckR2",
    "PlanckB",
    "PlanckF",
    "PlanckO",
    "Emissivity",
    "ObjectDistance",
    "ReflectedApparentTemperature",
    "AtmosphericTemperature",
    "RelativeHumidity",
    "RawValueRange",
    "Model",
]


def _corpus(shared_data):
    folder = shared_data / "flir_thermal_leaves"
    files = sorted(folder.glob("comparison_with_flir_tools/*.jpg"))
    files += sorted(folder.glob("example_use_case/measurements_leaves_fixed_param/IR_*.jpg"))
    assert len(files) >= 9
    return files


def _exiftool(paths, tmp_path):
    """ExifTool's tags and raw images of ``paths`` (two runs in all), the raw decoded by OpenCV: TIFF as
    written; FLIR's PNGs hold little-endian samples (ExifTool's documentation of RawThermalImage), so
    they are byte-swapped."""
    run = {"capture_output": True, "check": True, "timeout": 120}
    tags = json.loads(
        subprocess.run([EXIFTOOL, "-j", "-n", *(f"-{t}" for t in TAGS), *map(str, paths)], **run).stdout
    )
    pattern = str(tmp_path / "%f.raw")
    subprocess.run([EXIFTOOL, "-q", "-b", "-RawThermalImage", "-w", pattern, *map(str, paths)], **run)
    out = {}
    for entry in tags:
        name = entry["SourceFile"].rsplit("/", 1)[-1]
        blob = (tmp_path / (name.rsplit(".", 1)[0] + ".raw")).read_bytes()
        raw = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED)
        out[name] = (entry, raw.byteswap() if entry["RawThermalImageType"] == "PNG" else raw)
    return out


@needs_exiftool
def test_every_file_matches_exiftool(shared_data, tmp_path):
    models = set()
    corpus = _corpus(shared_data)
    independent = _exiftool(corpus, tmp_path)
    assert len(independent) == len(corpus)
    for path in corpus:
        ours = read_flir_jpeg(path)
        tags, raw = independent[path.name]
        models.add(tags["Model"])
        assert ours.raw.shape == (tags["RawThermalImageHeight"], tags["RawThermalImageWidth"]), path.name
        np.testing.assert_array_equal(ours.raw, raw, err_msg=path.name)
        p = ours.params
        for mine, theirs in (
            (p.planck_r1, tags["PlanckR1"]),
            (p.planck_r2, tags["PlanckR2"]),
            (p.planck_b, tags["PlanckB"]),
            (p.planck_o, tags["PlanckO"]),
            (p.emissivity, tags["Emissivity"]),
            (p.object_distance_m, tags["ObjectDistance"]),
            (p.reflected_temp_c, tags["ReflectedApparentTemperature"]),
            (p.atmospheric_temp_c, tags["AtmosphericTemperature"]),
            (p.relative_humidity, tags["RelativeHumidity"]),
        ):
            assert mine == pytest.approx(theirs, rel=1e-5, abs=1e-4), path.name
        assert ours.info["raw_value_range"] == tags["RawValueRange"]
    assert {"FLIR E40bx", "FLIR E60"} <= models


def _preview() -> bytes:
    ok, jpeg = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    return jpeg.tobytes()


def test_byte_order_is_found_either_way_the_samples_are_stored(shared_data):
    """Each real raw image rewritten with its samples in the record's order and in the other one
    (as different cameras do), with and without the recorded range: the decoder returns the same image."""
    preview = _preview()
    for path in _corpus(shared_data):
        real = read_flir_jpeg(path)
        for record_order in ("<", ">"):
            for samples in ("<", ">"):
                for hint in (real.info["raw_value_range"], 0):
                    data = encode_flir_jpeg(
                        preview,
                        real.raw,
                        real.params,
                        raw_byte_order=record_order,
                        samples_byte_order=samples,
                        raw_range=hint,
                    )
                    np.testing.assert_array_equal(
                        read_flir_jpeg(data).raw,
                        real.raw,
                        err_msg=f"{path.name} {record_order}{samples} {hint}",
                    )


def test_the_recorded_range_settles_an_image_too_flat_for_smoothness():
    """A nearly uniform scene: smoothness alone cannot tell; the recorded range can."""
    rng = np.random.default_rng(0)
    raw = (rng.integers(0, 3, (60, 80)) + 0x1280).astype(np.uint16)  # noise in the low byte only
    swapped = raw.byteswap()
    assert pick_byte_order((swapped, raw), range_hint=2) == 1
    assert pick_byte_order((raw, swapped), range_hint=2) == 0


@pytest.mark.parametrize(
    "field, value, why",
    [
        ("emissivity", 0.0, "emissivity"),
        ("emissivity", float("nan"), "not a finite"),
        ("relative_humidity", -0.2, "relative_humidity"),
        ("object_distance_m", -1.0, "object_distance_m"),
        ("atmospheric_temp_c", 3.0e38, "atmospheric_temp_c"),
        ("planck_b", float("inf"), "not a finite"),
    ],
)
def test_impossible_stored_parameters_are_refused(shared_data, field, value, why):
    real = read_flir_jpeg(_corpus(shared_data)[0])
    with pytest.raises(ValueError, match=why):
        FlirParams(**{**real.params.to_dict(), field: value})
    # written into a file by a broken camera or tool: refused on reading, naming the field
    data = bytearray(encode_flir_jpeg(_preview(), real.raw, real.params))
    offsets = {
        "emissivity": 0x20,
        "object_distance_m": 0x24,
        "atmospheric_temp_c": 0x2C,
        "relative_humidity": 0x3C,
        "planck_b": 0x5C,
    }
    stored = value + 273.15 if field == "atmospheric_temp_c" else value
    start = bytes(data).index(b"FFF\x00")
    # the CameraInfo record is the first record after the 64-byte header and a 2-entry index
    camera_info = start + 64 + 2 * 32
    struct.pack_into("<f", data, camera_info + offsets[field], stored)
    with pytest.raises(ProtocolError, match=f"impossible parameter: {field}"):
        read_flir_jpeg(bytes(data))
