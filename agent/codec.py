"""Frame payload encodings on the bus and in the spool (see docs/protocol.md).

- ``image/png``: lossless PNG; colour images are RGB in metadata terms (PNG stores them as RGB too),
  depth is 16-bit PNG in millimetres.
- ``application/octet-stream;phenorig-raw``: the array's bytes, C order, little endian, with ``dtype``
  and ``shape`` in the metadata (fastest; used for float32 thermal frames always).
- ``application/octet-stream;phenorig-raw;zstd;FILTER``: the same bytes after a reversible filter, then
  Zstandard level 1 (fast lossless; what fits a board's SD card). FILTER is ``none`` (16-bit depth:
  its plateaus compress best as they are), ``shuffle`` (float32 thermal: the four byte planes one after
  another) or ``planar`` (colour: one plane per channel, each minus its left neighbour modulo 256). Undo
  the filter after decompressing (docs/protocol.md). The choices are measured in bench/codec_bench.py.
- ``image/jpeg``: previews only (lossy).
"""

from __future__ import annotations

import importlib
import math
import sys
import time
from typing import Any

import cv2
import numpy as np
import xxhash
import zstandard

from agent.errors import StorageError

PNG = "image/png"
RAW = "application/octet-stream;phenorig-raw"
JPEG = "image/jpeg"
ZSTD = RAW + ";zstd"
ZSTD_LEVEL = 1  # measured in bench/codec_bench.py: level 3 buys a few % of size for half the speed
_MAX_DECOMPRESSED = 1 << 31  # a frame header claiming more than 2 GiB is corrupt, not a frame


def _filter_name(image: np.ndarray) -> str:
    if image.dtype == np.uint16:
        return "none"
    if image.dtype == np.uint8:
        return "planar"
    return "shuffle"


def _apply_filter(arr: np.ndarray, name: str) -> bytes:
    if name == "none":
        return arr.tobytes()
    if name == "planar":  # uint8 (H, W[, C]): channel planes, each as left-neighbour differences
        chan = arr if arr.ndim == 3 else arr[:, :, None]
        pred = np.diff(chan, axis=1, prepend=np.zeros_like(chan[:, :1]))
        return np.moveaxis(pred, -1, 0).tobytes()
    if name == "shuffle":  # any other dtype: byte planes (exponents compress apart from mantissas)
        return np.moveaxis(arr.reshape(-1).view(np.uint8).reshape(-1, arr.itemsize), -1, 0).tobytes()
    raise ValueError(f"unknown filter {name!r}")


def _undo_filter(data: bytes, name: str, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    buf = np.frombuffer(data, np.uint8)
    if name == "none":
        return buf.view(dtype).reshape(shape)
    if name == "planar":
        h, w = shape[:2]
        c = shape[2] if len(shape) == 3 else 1
        pred = np.moveaxis(buf.reshape(c, h, w), 0, -1)
        img = np.cumsum(pred, axis=1, dtype=np.uint8)
        return img if len(shape) == 3 else img[:, :, 0]
    if name == "shuffle":
        planes = buf.reshape(dtype.itemsize, -1)
        return np.ascontiguousarray(planes.T).view(dtype).reshape(shape)
    raise StorageError(f"unknown frame filter {name!r}")


def grab_buffer(shape: tuple[int, ...], dtype=np.uint8) -> np.ndarray:
    """A zeroed, writable array whose memory is a ``bytearray``. A driver that grabs (converts, adds
    noise, ...) straight into it hands the raw encoding that very buffer: ``encode`` returns it as the
    payload without copying, so the only copy left on the way to the wire is Zenoh's own."""
    dt = np.dtype(dtype)
    return np.frombuffer(bytearray(int(np.prod(shape)) * dt.itemsize), dt).reshape(shape)


def _owning_buffer(arr: np.ndarray) -> bytes | bytearray | None:
    """The bytes/bytearray ``arr`` views in full (same start, same length, C order), else None."""
    base = arr.base
    while isinstance(base, np.ndarray):
        base = base.base
    if isinstance(base, memoryview):  # np.frombuffer keeps a memoryview of the buffer it wraps
        base = base.obj
    if not isinstance(base, (bytes, bytearray)) or len(base) != arr.nbytes or not arr.flags.c_contiguous:
        return None
    if arr.dtype.byteorder == ">" or (arr.dtype.byteorder == "=" and sys.byteorder == "big"):
        return None
    if arr.nbytes == 0:
        return None
    # a C-contiguous array as long as the buffer it lies in can only start at its start: no address
    # comparison needed (``ctypes.data`` costs ~5 us a call, a few % of a frame's own Python work)
    return base


def raw_payload(image: np.ndarray) -> bytes | bytearray:
    """The array's bytes, C order, little endian: its own buffer when it is a grab buffer (no copy)."""
    owned = _owning_buffer(image)
    if owned is not None:
        return owned
    arr = np.ascontiguousarray(image)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    return arr.tobytes()


def choose_encoding(image: np.ndarray, preferred: str) -> str:
    """PNG holds uint8/uint16 only; anything else (float32 thermal) travels raw (or zstd)."""
    if preferred == "png" and image.dtype in (np.uint8, np.uint16):
        return PNG
    if preferred == "zstd":
        return f"{ZSTD};{_filter_name(image)}"
    return RAW


def encode(image: np.ndarray, encoding: str, png_compression: int = 1) -> bytes | bytearray:
    if encoding == PNG:
        img = image
        if img.ndim == 3 and img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)  # cv2 writes BGR input as RGB PNG
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, png_compression])
        if not ok:
            raise StorageError(f"PNG encoding failed for an array of {image.dtype} {image.shape}")
        return buf.tobytes()
    if encoding == RAW:
        return raw_payload(image)
    if encoding.startswith(ZSTD + ";"):
        arr = np.ascontiguousarray(image)
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        filtered = _apply_filter(arr, encoding.rsplit(";", 1)[1])
        return zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(filtered)
    raise ValueError(f"unknown frame encoding {encoding!r}")


def decode(payload: bytes, encoding: str, dtype: str, shape: list[int] | tuple[int, ...]) -> np.ndarray:
    """Decode a frame payload; raises ``StorageError`` if it does not match its metadata."""
    if encoding.startswith(PNG):
        img = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise StorageError("payload is not a decodable PNG")
        if img.ndim == 3 and img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif encoding.startswith(ZSTD + ";"):
        img = _decode_zstd(payload, encoding.rsplit(";", 1)[1], dtype, tuple(shape))
    elif encoding.startswith("application/octet-stream"):
        if not all(type(n) is int and n >= 0 for n in shape):
            raise StorageError(f"frame shape {str(shape)[:60]} is not a list of sizes")
        dt = np.dtype(dtype).newbyteorder("<")
        expected = math.prod(shape) * dt.itemsize  # (np.prod of a list costs ~8 us a frame)
        if len(payload) != expected:
            raise StorageError(f"raw payload has {len(payload)} bytes, metadata says {expected}")
        img = np.frombuffer(payload, dt).reshape(shape).astype(np.dtype(dtype), copy=False)
    else:
        raise StorageError(f"unknown frame encoding {encoding!r}")
    if tuple(img.shape) != tuple(shape) or img.dtype != np.dtype(dtype):
        raise StorageError(f"decoded {img.dtype} {img.shape}, metadata says {dtype} {tuple(shape)}")
    return img


def _decode_zstd(payload: bytes, filter_name: str, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    dt = np.dtype(dtype).newbyteorder("<")
    expected = int(np.prod(shape)) * dt.itemsize
    try:
        claimed = zstandard.frame_content_size(payload)
        if claimed > expected:  # refused before inflating anything (a corrupt or hostile header)
            raise StorageError(f"zstd payload claims {claimed} bytes, metadata says {expected}")
        data = zstandard.ZstdDecompressor().decompress(
            payload, max_output_size=min(expected, _MAX_DECOMPRESSED)
        )
    except zstandard.ZstdError as exc:
        raise StorageError(f"zstd payload does not decompress: {exc}") from exc
    if len(data) != expected:
        raise StorageError(f"zstd payload holds {len(data)} bytes, metadata says {expected}")
    return _undo_filter(data, filter_name, dt, shape).astype(np.dtype(dtype), copy=False)


CRC32C = "crc32c"
XXH3_64 = "xxh3_64"
CHECKSUM_ALGORITHMS = (CRC32C, XXH3_64)
_HEX_DIGITS = {CRC32C: 8, XXH3_64: 16}
_CRC32C_CHECK = (b"123456789", 0xE3069283)  # the catalogued check value of CRC-32C (iSCSI)


def _crc32c_candidates() -> list[tuple[str, Any]]:
    """(name, function) of each CRC-32C package installed that gives the catalogued check value."""
    found = []
    for module, name in (("crc32c_rs", "crc32c-rs"), ("crc32c", "crc32c")):
        try:
            fn = importlib.import_module(module).crc32c
            if fn(_CRC32C_CHECK[0]) == _CRC32C_CHECK[1]:
                found.append((name, fn))
        except (ImportError, AttributeError, RuntimeError, TypeError):
            continue
    return found


def _cpu_ns(fn: Any, data: bytes, rounds: int = 5) -> int:
    best = None
    for _ in range(rounds):
        start = time.thread_time_ns()
        fn(data)
        spent = time.thread_time_ns() - start
        best = spent if best is None else min(best, spent)
    return best


def _crc32c_backend() -> tuple[str, Any]:
    """The fastest CRC-32C package here, timed at import on 512 KiB (~0.2 ms). Both are dependencies
    and give the same value; which is faster depends on the processor: crc32c-rs interleaves the CRC
    instructions with carry-less-multiply folding (x86-64 PCLMULQDQ, ARMv8 PMULL), 31 GB/s cache-warm
    and 28 from memory on this x86-64 against the ``crc32c`` package's 24 and 16
    (bench/frame_profile.py), but where its folding needs an extension the processor lacks (ARMv8
    crypto: absent on a Raspberry Pi 4) it falls back to tables, while ``crc32c`` still uses the CRC
    instructions alone. crc32c-rs is kept unless the other is 10 % faster, so the choice is stable."""
    return _fastest(_crc32c_candidates(), _cpu_ns)


def _fastest(found: list[tuple[str, Any]], cost: Any) -> tuple[str, Any]:
    """The first of ``found`` unless another costs 10 % less (``cost(fn, probe)``, any unit)."""
    if not found:
        raise ImportError("no CRC-32C package: pip install crc32c-rs (or crc32c)")
    probe = bytes(range(256)) * 2048
    timed = [(cost(fn, probe) * (1.0 if i == 0 else 1.1), i) for i, (_, fn) in enumerate(found)]
    return found[min(timed)[1]]


CRC32C_BACKEND, crc32c_value = _crc32c_backend()


def checksum(payload: bytes | bytearray | memoryview, algorithm: str = CRC32C) -> str:
    """The payload's checksum as lowercase hex (docs/protocol.md#checksum); it catches torn spool
    files and corrupted copies.

    - ``crc32c`` (8 digits, the default and what a frame without ``checksum_algorithm`` carries):
      CRC-32C (Castagnoli), in hardware (SSE4.2 + PCLMULQDQ, ARMv8 CRC), ~0.09 ms for a 2.8 MB
      frame (``CRC32C_BACKEND``); a pure-Python version is in the protocol page, so a consumer
      needs no package for it.
    - ``xxh3_64`` (16 digits): XXH3 64-bit, seed 0, canonical (big-endian) form; ~0.06 ms for the
      same frame (SIMD, memory speed); needs the ``xxhash`` package to verify."""
    if algorithm == CRC32C:
        return f"{crc32c_value(payload):08x}"
    if algorithm == XXH3_64:
        return f"{xxhash.xxh3_64_intdigest(payload):016x}"
    raise StorageError(f"unknown checksum algorithm {algorithm!r} (known: {', '.join(CHECKSUM_ALGORITHMS)})")


def checksum_algorithm(meta: dict) -> str:
    """The algorithm a frame's metadata names (``crc32c`` when it names none: older agents, spooled
    frames and recorded runs from before the field existed); an unknown or malformed one is refused."""
    algorithm = meta.get("checksum_algorithm", CRC32C)
    if algorithm not in CHECKSUM_ALGORITHMS:
        raise StorageError(f"unknown checksum algorithm {str(algorithm)[:40]!r}")
    return algorithm


def verify(payload: bytes | bytearray | memoryview, meta: dict) -> bool:
    """True when the payload matches the metadata's checksum under the algorithm the metadata names.
    A checksum of the wrong length for that algorithm (a mislabelled frame) never matches."""
    algorithm = checksum_algorithm(meta)
    expected = meta.get("checksum")
    if not isinstance(expected, str) or len(expected) != _HEX_DIGITS[algorithm]:
        return False
    return checksum(payload, algorithm) == expected


def preview_jpeg(image: np.ndarray, width: int, quality: int) -> bytes:
    """A small lossy preview; depth and thermal get a false-colour rendering."""
    img = image
    if img.dtype != np.uint8:
        valid = img[np.isfinite(img)] if img.dtype.kind == "f" else img[img > 0]
        lo, hi = np.percentile(valid, [2, 98]) if valid.size else (0, 1)
        scaled = np.clip((img.astype(np.float32) - lo) / max(hi - lo, 1e-6), 0, 1)
        img = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    elif img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    h, w = img.shape[:2]
    if w > width:
        img = cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise StorageError("JPEG preview encoding failed")
    return buf.tobytes()
