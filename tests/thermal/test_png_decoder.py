"""The FLIR raw PNG decoder goes through OpenCV: identical samples to the pure-Python reference decoder
(bench/png_reference.py, the one it replaced) on every real FLIR file, every row filter, 8 and 16 bit
(big-endian samples, as the PNG standard stores them), and the same typed error on damaged bytes."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from agent.drivers import flir
from agent.drivers.flir import decode_png_gray16
from agent.errors import ProtocolError
from bench.png_reference import decode_png_gray16_zlib


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png_by_hand(samples: np.ndarray, filter_type: int = 0) -> bytes:
    """A greyscale PNG written byte by byte: 16-bit samples stored big-endian (most significant first)."""
    height, width = samples.shape
    depth = 16 if samples.dtype == np.uint16 else 8
    raw = samples.astype(">u2" if depth == 16 else np.uint8).tobytes()
    stride = len(raw) // height
    rows = b"".join(bytes([filter_type]) + raw[y * stride : (y + 1) * stride] for y in range(height))
    assert filter_type == 0  # unfiltered rows: the bytes in the file are the big-endian samples
    ihdr = struct.pack(">IIBBBBB", width, height, depth, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(rows))
        + _chunk(b"IEND", b"")
    )


def _embedded_pngs(shared_data) -> list[bytes]:
    """The raw-image PNG of every FLIR JPEG of the shared data (reassembled from its APP1 segments)."""
    out = []
    for path in sorted((shared_data / "flir_thermal_leaves").rglob("*.jpg")):
        try:
            records = flir._records(flir._jpeg_flir_blob(path.read_bytes(), path.name), path.name)
        except ProtocolError:
            continue  # a plain JPEG (no radiometric data)
        body = records.get(flir.RECORD_RAW_DATA, b"")[32:]
        if body[:4] == b"\x89PNG":
            out.append(body)
    return out


def test_identical_on_every_real_flir_file(shared_data):
    pngs = _embedded_pngs(shared_data)
    assert len(pngs) >= 2  # the shared data: two cameras store a PNG, the others raw samples
    for png in pngs:
        ours, reference = decode_png_gray16(png), decode_png_gray16_zlib(png)
        assert ours.dtype == reference.dtype == np.uint16
        np.testing.assert_array_equal(ours, reference)


def test_identical_on_every_filter_and_both_depths():
    rng = np.random.default_rng(3)
    image = np.add.outer(np.arange(50) * 300, np.arange(70) * 170) + rng.integers(0, 900, (50, 70))
    for samples in (image.astype(np.uint16), (image % 256).astype(np.uint8)):
        ok, encoded = cv2.imencode(".png", samples)  # OpenCV's encoder mixes all five row filters
        assert ok
        ours = decode_png_gray16(encoded.tobytes())
        np.testing.assert_array_equal(ours, decode_png_gray16_zlib(encoded.tobytes()))
        np.testing.assert_array_equal(ours, samples.astype(np.uint16))


def test_sixteen_bit_samples_are_read_big_endian():
    samples = np.array([[0x0102, 0xA0B0, 0xFFFE], [0, 1, 0x8000]], np.uint16)
    png = _png_by_hand(samples)
    assert b"\x01\x02\xa0\xb0" in zlib.decompress(png[png.index(b"IDAT") + 4 : png.index(b"IEND") - 8])
    np.testing.assert_array_equal(decode_png_gray16(png), samples)
    np.testing.assert_array_equal(decode_png_gray16_zlib(png), samples)


def _damaged(png: bytes) -> dict[str, bytes]:
    idat = png.index(b"IDAT")
    flipped = bytearray(png)
    flipped[idat + 10] ^= 0xFF
    return {
        "not a png": b"GIF89a" + png[6:],
        "cut in half": png[: len(png) // 2],
        "no IEND": png[:-12],
        "flipped byte": bytes(flipped),
        "empty": b"",
    }


@pytest.mark.parametrize("case", ["not a png", "cut in half", "no IEND", "flipped byte", "empty"])
def test_damaged_bytes_give_the_same_typed_error(case, capfd):
    ok, encoded = cv2.imencode(".png", np.arange(64 * 48, dtype=np.uint16).reshape(48, 64) * 7)
    bad = _damaged(encoded.tobytes())[case]
    with pytest.raises(ProtocolError) as ours:
        decode_png_gray16(bad, "cam0")
    assert ours.value.device == "cam0" and str(ours.value).startswith("[cam0] ")
    if case != "no IEND":  # the reference decoder read a file without IEND; OpenCV's libpng does not
        with pytest.raises(ProtocolError):
            decode_png_gray16_zlib(bad, "cam0")
    assert "libpng" not in capfd.readouterr().err  # refused before libpng can print its own line


def test_a_colour_png_is_refused():
    ok, encoded = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ProtocolError, match="unsupported PNG"):
        decode_png_gray16(encoded.tobytes(), "cam0")
