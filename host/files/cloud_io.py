"""Point clouds from other scanners: PLY, PCD (ascii/binary) and XYZ text, read in float64.

Georeferenced clouds carry coordinates of 10^5-10^6 m (UTM); in float32 they lose whole centimetres, so
everything is read as float64 and then shifted by a recorded offset (the cloud's minimum corner) before
any arithmetic, which keeps sub-millimetre precision in the local frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent.errors import StorageError
from host.cloud import read_ply

__all__ = ["LoadedCloud", "read_cloud", "read_pcd", "read_xyz", "LABEL_FIELDS"]

# per-point leaf labels go by many names in public plant data sets (Pheno4D, ROSE-X, PLANesT-3D...)
LABEL_FIELDS = ("leaf", "leaf_id", "label", "instance", "instance_id", "scalar_label", "object", "class")
MAX_POINTS = 50_000_000


@dataclass
class LoadedCloud:
    points: np.ndarray  # (N, 3) float64, in file units, minus ``offset``
    offset: np.ndarray  # (3,) float64 subtracted from the file's coordinates
    colors: np.ndarray | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)  # other per-point values
    dropped_non_finite: int = 0


def read_cloud(path: str | Path) -> LoadedCloud:
    """Read ``path`` by its suffix; drops non-finite points (counted) and records the offset."""
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise StorageError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise StorageError(f"{path}: the file is empty")
    if suffix == ".ply":
        ply = read_ply(path)
        points, colors, extra = ply.points, ply.colors, ply.extra
    elif suffix == ".pcd":
        points, colors, extra = read_pcd(path)
    elif suffix in (".xyz", ".txt", ".csv", ".pts"):
        points, colors, extra = read_xyz(path)
    else:
        raise StorageError(f"{path}: unknown cloud format {suffix!r} (want .ply, .pcd or .xyz)")
    finite = np.isfinite(points).all(axis=1)
    dropped = int((~finite).sum())
    if not finite.any():
        raise StorageError(f"{path}: no point with finite coordinates ({len(points)} points)")
    points = points[finite]
    colors = None if colors is None else colors[finite]
    extra = {k: np.asarray(v)[finite] for k, v in extra.items()}
    offset = np.floor(points.min(axis=0))
    return LoadedCloud(points - offset, offset, colors, extra, dropped)


# ------------------------------------------------------------------------------------------------ PCD

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}
_PCD_TYPES |= {("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _pcd_header(handle, path: Path) -> dict[str, list[str]]:
    header: dict[str, list[str]] = {}
    for _ in range(64):
        line = handle.readline()
        if not line:
            break
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0].startswith("#"):
            continue
        header[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            return header
    raise StorageError(f"{path}: not a PCD file (no DATA line in its header)")


def _pcd_dtype(header: dict[str, list[str]], path: Path) -> np.dtype:
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        kinds = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
    except (KeyError, ValueError) as exc:
        raise StorageError(f"{path}: PCD header lacks or garbles FIELDS/SIZE/TYPE/COUNT ({exc})") from None
    if not (len(names) == len(sizes) == len(kinds) == len(counts)):
        raise StorageError(f"{path}: PCD header FIELDS/SIZE/TYPE/COUNT have different lengths")
    parts = []
    for name, size, kind, count in zip(names, sizes, kinds, counts, strict=True):
        code = _PCD_TYPES.get((kind.upper(), size))
        if code is None:
            raise StorageError(f"{path}: PCD field {name!r} has unsupported type {kind}{size}")
        parts.append((name, "<" + code) if count == 1 else (name, "<" + code, (count,)))
    return np.dtype(parts)


def read_pcd(path: Path) -> tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
    """PCL's .pcd (v0.7), ``DATA ascii`` or ``binary`` (``binary_compressed`` is refused with a hint)."""
    size = path.stat().st_size
    with open(path, "rb") as handle:
        header = _pcd_header(handle, path)
        dtype = _pcd_dtype(header, path)
        try:
            count = int(header.get("POINTS", header.get("WIDTH", ["0"]))[0])
        except ValueError:
            raise StorageError(f"{path}: PCD POINTS is not a number") from None
        if count < 0 or count > MAX_POINTS:
            raise StorageError(f"{path}: PCD POINTS {count} is out of range (0..{MAX_POINTS})")
        mode = header["DATA"][0].lower() if header["DATA"] else ""
        if mode == "ascii":
            table = _numeric_rows(handle.read().decode("ascii", errors="replace"), path, count)
            width = sum(int(np.prod(dtype[n].shape or (1,))) for n in dtype.names)
            if table.shape[1] < width:
                raise StorageError(f"{path}: PCD rows have {table.shape[1]} values, the header says {width}")
            record = _columns(table, dtype)
        elif mode == "binary":
            need = dtype.itemsize * count
            if need > size - handle.tell():
                raise StorageError(f"{path}: PCD data is truncated ({count} points need {need} bytes)")
            record = np.frombuffer(handle.read(need), dtype=dtype)
            record = {n: np.asarray(record[n]) for n in dtype.names}
        else:
            raise StorageError(
                f"{path}: PCD DATA {mode or '?'} is not supported (want ascii or binary; convert "
                f"binary_compressed with `pcl_convert_pcd_ascii_binary IN OUT 1`)"
            )
    if not {"x", "y", "z"} <= set(record):
        raise StorageError(f"{path}: PCD has no x/y/z fields (fields: {sorted(record)})")
    points = np.stack([record.pop(a) for a in "xyz"], axis=1).astype(np.float64)
    colors = None
    if "rgb" in record or "rgba" in record:
        packed = np.asarray(record.pop("rgb") if "rgb" in record else record.pop("rgba"))
        # PCL packs 8-bit r, g, b into the bits of a float32 (or a uint32)
        bits = (
            packed.astype(np.float32).view(np.uint32)
            if packed.dtype.kind == "f"
            else packed.astype(np.uint32)
        )
        colors = np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=1).astype(np.uint8)
    return points, colors, record


def _columns(table: np.ndarray, dtype: np.dtype) -> dict[str, np.ndarray]:
    out, column = {}, 0
    for name in dtype.names:
        width = int(np.prod(dtype[name].shape or (1,)))
        values = table[:, column : column + width]
        base = dtype[name].base
        if name in ("rgb", "rgba") and base.kind == "f":  # packed colour as a float's bits
            values = values.astype(np.float32)
        out[name] = values[:, 0] if width == 1 else values
        column += width
    return out


# ------------------------------------------------------------------------------------------------ XYZ


def _numeric_rows(text: str, path: Path, expected: int | None = None) -> np.ndarray:
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].replace(",", " ").replace(";", " ").strip()
        if not line:
            continue
        try:
            rows.append([float(v) for v in line.split()])
        except ValueError:
            if not rows:  # a header line (e.g. "x y z r g b"): skip it
                continue
            raise StorageError(f"{path}: line {number} is not numbers: {line[:60]!r}") from None
        if len(rows[-1]) != len(rows[0]):
            raise StorageError(f"{path}: line {number} has {len(rows[-1])} values, line 1 has {len(rows[0])}")
        if len(rows) > MAX_POINTS:
            raise StorageError(f"{path}: more than {MAX_POINTS} points")
    if not rows:
        raise StorageError(f"{path}: no numeric rows")
    if expected is not None and len(rows) < expected:
        raise StorageError(f"{path}: truncated: {len(rows)} of {expected} points")
    return np.asarray(rows, dtype=np.float64)


def read_xyz(path: Path) -> tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
    """Text rows ``x y z`` [``r g b``] [``label``] (spaces, commas or semicolons; ``#`` comments).

    4 columns: x y z label; 6: x y z r g b; 7: x y z r g b label. Colours above 1 are 0-255."""
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise StorageError(f"{path}: not a text XYZ file (bytes that are not UTF-8)") from None
    table = _numeric_rows(text, path)
    width = table.shape[1]
    if width < 3:
        raise StorageError(f"{path}: XYZ rows need at least 3 values (x y z), got {width}")
    colors, extra = None, {}
    if width in (6, 7):
        rgb = table[:, 3:6]
        colors = np.clip(rgb * (255.0 if rgb.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if width in (4, 7):
        extra["label"] = table[:, -1]
    elif width not in (3, 6):
        raise StorageError(f"{path}: XYZ rows have {width} values (want 3, 4, 6 or 7)")
    return table[:, :3], colors, extra
