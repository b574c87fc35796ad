"""The pure-Python PNG decoder ``agent.drivers.flir.decode_png_gray16`` used before it went through
OpenCV: the reference that proves the OpenCV path gives identical samples (tests/thermal/test_flir.py)
and the baseline of bench/library_bench.py. Validation only: nothing in the product imports it."""

from __future__ import annotations

import struct
import zlib

import numpy as np

from agent.errors import ProtocolError


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    if pa <= pb and pa <= pc:
        return a
    return b if pb <= pc else c


def _unfilter(rows: np.ndarray, width: int, bpp: int, source: str) -> np.ndarray:
    """Undo the PNG row filters (None, Sub, Up, Average, Paeth) of (height, stride + 1) bytes."""
    height, stride = rows.shape[0], rows.shape[1] - 1
    out = np.zeros((height, stride), dtype=np.uint8)
    prior = np.zeros(stride, dtype=np.uint8)
    for y in range(height):
        kind, line = rows[y, 0], rows[y, 1:]
        if kind == 0:
            cur = line.copy()
        elif kind == 1:  # Sub: running sum per byte lane, mod 256
            lanes = line.reshape(width, bpp).astype(np.uint32)
            cur = (np.cumsum(lanes, axis=0) % 256).astype(np.uint8).reshape(stride)
        elif kind == 2:  # Up
            cur = (line.astype(np.uint16) + prior).astype(np.uint8)
        elif kind in (3, 4):  # Average / Paeth depend on the left neighbour: sequential
            cur_list = [0] * stride
            raw_line, up = line.tolist(), prior.tolist()
            for i in range(stride):
                left = cur_list[i - bpp] if i >= bpp else 0
                if kind == 3:
                    pred = (left + up[i]) >> 1
                else:
                    pred = _paeth(left, up[i], up[i - bpp] if i >= bpp else 0)
                cur_list[i] = (raw_line[i] + pred) & 0xFF
            cur = np.array(cur_list, dtype=np.uint8)
        else:
            raise ProtocolError(source, f"PNG row {y} has unknown filter type {kind}")
        out[y] = cur
        prior = cur
    return out


def decode_png_gray16_zlib(png: bytes, source: str = "png") -> np.ndarray:
    """Decode a non-interlaced 8/16-bit greyscale PNG with stdlib zlib (16-bit samples big-endian)."""
    if png[:8] != b"\x89PNG\r\n\x1a\n":
        raise ProtocolError(source, "embedded raw image is not a PNG")
    pos, idat, header = 8, [], None
    while pos + 8 <= len(png):
        length, kind = struct.unpack(">I4s", png[pos : pos + 8])
        body = png[pos + 8 : pos + 8 + length]
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + length
    if header is None:
        raise ProtocolError(source, "PNG has no IHDR chunk")
    width, height, depth, colour, _comp, _filt, interlace = header
    if colour != 0 or depth not in (8, 16) or interlace:
        raise ProtocolError(source, f"unsupported PNG (colour type {colour}, depth {depth})")
    bpp = depth // 8
    stride = width * bpp
    try:
        data = zlib.decompress(b"".join(idat))
    except zlib.error as exc:
        raise ProtocolError(source, f"PNG data corrupt: {exc}") from exc
    if len(data) < height * (stride + 1):
        raise ProtocolError(source, "PNG data truncated")
    rows = np.frombuffer(data, dtype=np.uint8, count=height * (stride + 1)).reshape(height, stride + 1)
    out = _unfilter(rows, width, bpp, source)
    if bpp == 1:
        return out.astype(np.uint16)
    return out.view(">u2").reshape(height, width).astype(np.uint16)
