"""FLIR radiometric JPEG decoding: the embedded raw sensor image and its conversion to degC.

Pure Python (numpy + stdlib) so the agent and the host share one decoder and nothing needs exiftool.

File layout (as documented publicly by ExifTool's FLIR module and the Thermimage/IRimage authors):

- The JPEG carries one or more APP1 segments starting ``b"FLIR\\0"``, then one byte (format, 1), the
  segment's index and the index of the last segment. Concatenated in index order the payloads form an
  FFF ("FLIR file format") blob.
- FFF header (64 bytes, big-endian here, detected by the version field at 0x14 being 100..199): magic
  ``FFF\\0`` or ``AFF\\0``, creator, version, offset of the record index (0x18), number of entries (0x1c).
- Each index entry is 32 bytes: type (u16), subtype (u16), version (u32), id (u32), data offset (u32),
  data length (u32), parent, object number, checksum. Type 1 = RawData, 0x20 = CameraInfo.
- Each record has its own byte order, chosen so that its first u16 reads 2.
- RawData: width at 2, height at 4, image at 32: either a PNG (most cameras write its 16-bit samples
  little-endian, i.e. byte-swapped for PNG) or width*height raw u16 samples in the record's byte order.
- CameraInfo: floats at fixed offsets (emissivity, distance, temperatures in kelvin, humidity, Planck
  constants, atmospheric-transmission constants), see ``_CAMERA_FLOATS``.

Conversion (FLIR's model as written out by ExifTool's documentation and Thermimage's raw2temp): the
measured signal is the object's radiance attenuated by the atmosphere over the object distance (split
evenly either side of an optional IR window), plus the reflected surroundings, the atmosphere's own emission
and the window's emission. Everything is expressed in raw counts through the camera's Planck curve
``raw = R1 / (R2 * (exp(B / T) - F)) - O`` and the object term is solved for and inverted.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from agent.errors import ProtocolError

KELVIN = 273.15

RECORD_RAW_DATA = 0x01
RECORD_CAMERA_INFO = 0x20

# CameraInfo byte offset -> (field, is a temperature in kelvin)
_CAMERA_FLOATS: dict[int, tuple[str, bool]] = {
    0x20: ("emissivity", False),
    0x24: ("object_distance_m", False),
    0x28: ("reflected_temp_c", True),
    0x2C: ("atmospheric_temp_c", True),
    0x30: ("ir_window_temp_c", True),
    0x34: ("ir_window_transmission", False),
    0x3C: ("relative_humidity", False),
    0x58: ("planck_r1", False),
    0x5C: ("planck_b", False),
    0x60: ("planck_f", False),
    0x70: ("atm_alpha1", False),
    0x74: ("atm_alpha2", False),
    0x78: ("atm_beta1", False),
    0x7C: ("atm_beta2", False),
    0x80: ("atm_x", False),
    0x30C: ("planck_r2", False),
}
_CAMERA_PLANCK_O = 0x308  # int32
_CAMERA_STRINGS = {
    0xD4: ("camera_model", 32),
    0xF4: ("camera_part_number", 16),
    0x104: ("camera_serial", 16),
    0x114: ("camera_software", 16),
    0x170: ("lens_model", 32),
}
_CAMERA_RAW_MEDIAN = 0x338  # u16: median raw value (reported only)
_CAMERA_RAW_RANGE = 0x33C  # u16: raw range of the scene, used to settle the raw image's byte order


# physical ranges of the parameters: (low, high, low is excluded). Temperatures cover what a thermal
# camera can measure (FLIR's widest ranges reach -40..2000 degC); humidity is a fraction after percent
# conversion; distances beyond 10 km are no thermography.
_PARAM_RANGES: dict[str, tuple[float | None, float | None, bool]] = {
    "emissivity": (0.0, 1.0, True),
    "object_distance_m": (0.0, 10_000.0, False),
    "reflected_temp_c": (-273.15, 3000.0, True),
    "atmospheric_temp_c": (-100.0, 200.0, False),
    "ir_window_temp_c": (-273.15, 3000.0, True),
    "ir_window_transmission": (0.0, 1.0, True),
    "relative_humidity": (0.0, 1.0, False),
    "planck_r1": (0.0, None, True),
    "planck_r2": (0.0, None, True),
    "planck_b": (0.0, None, True),
}


@dataclass(frozen=True)
class FlirParams:
    """Everything the raw -> temperature conversion needs. Temperatures in degC, humidity 0..1."""

    emissivity: float = 0.95
    object_distance_m: float = 1.0
    reflected_temp_c: float = 20.0
    atmospheric_temp_c: float = 20.0
    ir_window_temp_c: float = 20.0
    ir_window_transmission: float = 1.0
    relative_humidity: float = 0.5
    planck_r1: float = 21106.77
    planck_r2: float = 0.012545258
    planck_b: float = 1501.0
    planck_f: float = 1.0
    planck_o: float = -7340.0
    atm_alpha1: float = 0.006569
    atm_alpha2: float = 0.01262
    atm_beta1: float = -0.002276
    atm_beta2: float = -0.00667
    atm_x: float = 1.9

    def __post_init__(self) -> None:
        for spec in fields(self):
            value = getattr(self, spec.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{spec.name}: want a number, got {type(value).__name__}")
            if not math.isfinite(value):
                raise ValueError(f"{spec.name}: {value} is not a finite number")
            low, high, low_open = _PARAM_RANGES.get(spec.name, (None, None, False))
            if low is not None and (value < low or (low_open and value == low)):
                raise ValueError(
                    f"{spec.name}: {value:g} is out of range ({'>' if low_open else '>='} {low:g})"
                )
            if high is not None and value > high:
                raise ValueError(f"{spec.name}: {value:g} is out of range (<= {high:g})")

    def overridden(self, **overrides: float | None) -> FlirParams:
        """A copy with the given fields replaced (``None`` keeps the file's value).

        ``relative_humidity`` may be given in percent (> 1.5 is taken as percent), as thermographers
        usually write it.
        """
        known = {f.name for f in fields(self)}
        unknown = set(overrides) - known
        if unknown:
            raise ValueError(f"unknown FLIR parameter(s): {sorted(unknown)}; known: {sorted(known)}")
        changes = {k: float(v) for k, v in overrides.items() if v is not None}
        if "relative_humidity" in changes and changes["relative_humidity"] > 1.5:
            changes["relative_humidity"] /= 100.0
        return replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass
class FlirImage:
    """A decoded radiometric JPEG: raw counts, the file's own parameters, and descriptive fields."""

    raw: np.ndarray  # uint16, (height, width)
    params: FlirParams
    info: dict[str, Any] = field(default_factory=dict)
    raw_format: str = "raw"  # "png" | "raw"

    def temperature(self, **overrides: float | None) -> np.ndarray:
        """Temperature (float32 degC) per pixel with the file's parameters, optionally overridden."""
        return raw_to_temperature(self.raw, self.params.overridden(**overrides))


# ----------------------------------------------------------------------------------------- conversion


def _planck_raw(temp_c: float | np.ndarray, p: FlirParams) -> float | np.ndarray:
    return (
        p.planck_r1 / (p.planck_r2 * (np.exp(p.planck_b / (np.asarray(temp_c) + KELVIN)) - p.planck_f))
        - p.planck_o
    )


def atmospheric_transmission(p: FlirParams, distance_m: float | None = None) -> float:
    """Transmission of the air over ``distance_m`` (default: the object distance) at the set humidity."""
    distance = p.object_distance_m if distance_m is None else distance_m
    t = p.atmospheric_temp_c
    # water vapour content from relative humidity and air temperature (FLIR's polynomial fit)
    h2o = p.relative_humidity * math.exp(1.5587 + 0.06939 * t - 0.00027816 * t**2 + 0.00000068455 * t**3)
    root_d = math.sqrt(max(distance, 0.0))
    sqrt_h2o = math.sqrt(max(h2o, 0.0))
    return p.atm_x * math.exp(-root_d * (p.atm_alpha1 + p.atm_beta1 * sqrt_h2o)) + (1.0 - p.atm_x) * math.exp(
        -root_d * (p.atm_alpha2 + p.atm_beta2 * sqrt_h2o)
    )


def _path_transmissions(p: FlirParams) -> tuple[float, float]:
    """Transmission of the object->window and window->camera air paths.

    FLIR Tools (and IRimage) attenuate over the whole object distance in one go: checked against their
    exports in the shared data, ``tau(d)`` reproduces them to ~0.0003 degC while the two-half-path
    variant ``tau(d/2)**2`` some tools use is off by up to 0.17 degC. With an IR window the whole-path
    attenuation is split evenly either side of it, so the no-window case stays exactly ``tau(d)``.
    """
    half = math.sqrt(atmospheric_transmission(p))
    return half, half


def raw_to_temperature(raw: np.ndarray, p: FlirParams) -> np.ndarray:
    """Convert raw sensor counts to object temperature (float32 degC)."""
    if not 0.0 < p.emissivity <= 1.0:
        raise ValueError(f"emissivity must be in (0, 1], got {p.emissivity}")
    if not 0.0 < p.ir_window_transmission <= 1.0:
        raise ValueError(f"IR window transmission must be in (0, 1], got {p.ir_window_transmission}")
    e, window_t = p.emissivity, p.ir_window_transmission
    tau1, tau2 = _path_transmissions(p)
    raw_reflected = float(_planck_raw(p.reflected_temp_c, p))
    raw_atmosphere = float(_planck_raw(p.atmospheric_temp_c, p))
    raw_window = float(_planck_raw(p.ir_window_temp_c, p))
    # each disturbing source in object-referred raw counts
    reflected_1 = (1.0 - e) / e * raw_reflected
    atmosphere_1 = (1.0 - tau1) / e / tau1 * raw_atmosphere
    window = (1.0 - window_t) / e / tau1 / window_t * raw_window  # window reflection assumed 0
    atmosphere_2 = (1.0 - tau2) / e / tau1 / window_t / tau2 * raw_atmosphere
    raw_object = (
        np.asarray(raw, dtype=np.float64) / (e * tau1 * window_t * tau2)
        - atmosphere_1
        - atmosphere_2
        - window
        - reflected_1
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        temp_k = p.planck_b / np.log(p.planck_r1 / (p.planck_r2 * (raw_object + p.planck_o)) + p.planck_f)
    return (temp_k - KELVIN).astype(np.float32)


def temperature_to_raw(temp_c: np.ndarray, p: FlirParams) -> np.ndarray:
    """The exact inverse of ``raw_to_temperature`` (float64 counts): for synthetic files and tests."""
    e, window_t = p.emissivity, p.ir_window_transmission
    tau1, tau2 = _path_transmissions(p)
    raw_reflected = float(_planck_raw(p.reflected_temp_c, p))
    raw_atmosphere = float(_planck_raw(p.atmospheric_temp_c, p))
    raw_window = float(_planck_raw(p.ir_window_temp_c, p))
    extra = (
        (1.0 - e) / e * raw_reflected
        + (1.0 - tau1) / e / tau1 * raw_atmosphere
        + (1.0 - window_t) / e / tau1 / window_t * raw_window
        + (1.0 - tau2) / e / tau1 / window_t / tau2 * raw_atmosphere
    )
    raw_object = np.asarray(_planck_raw(np.asarray(temp_c, dtype=np.float64), p))
    return (raw_object + extra) * (e * tau1 * window_t * tau2)


# ------------------------------------------------------------------------------------------- parsing


def _jpeg_flir_blob(data: bytes, source: str) -> bytes:
    """Concatenate the APP1 'FLIR' segment payloads of a JPEG in segment-index order."""
    if data[:2] != b"\xff\xd8":
        raise ProtocolError(source, "not a JPEG file (no SOI marker)")
    parts: dict[int, bytes] = {}
    last_index = None
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise ProtocolError(source, f"corrupt JPEG: expected a marker at byte {pos}")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        if marker in (0xDA, 0xD9):  # start of scan: no metadata segments after this
            break
        (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
        payload = data[pos + 4 : pos + 2 + length]
        if marker == 0xE1 and payload[:5] == b"FLIR\x00" and len(payload) >= 8:
            parts[payload[6]] = payload[8:]
            last_index = payload[7]
        pos += 2 + length
    if not parts:
        raise ProtocolError(
            source,
            "JPEG carries no FLIR radiometric data (no APP1 'FLIR' segment); "
            "it is a plain picture, not a radiometric image",
        )
    missing = [i for i in range(0, (last_index or 0) + 1) if i not in parts]
    if missing:
        raise ProtocolError(source, f"FLIR segments {missing} are missing (file truncated or edited)")
    return b"".join(parts[i] for i in sorted(parts))


def _records(blob: bytes, source: str) -> dict[int, bytes]:
    """FFF records by type (first record of each type)."""
    if blob[:4] not in (b"FFF\x00", b"AFF\x00"):
        raise ProtocolError(source, f"FLIR segment does not hold an FFF file (magic {blob[:4]!r})")
    if len(blob) < 64:
        raise ProtocolError(source, "FFF header truncated")
    order = ">"
    (version,) = struct.unpack(">I", blob[0x14:0x18])
    if not 100 <= version < 200:
        order = "<"
    index_offset, count = struct.unpack(order + "II", blob[0x18:0x20])
    if index_offset + 32 * count > len(blob) or count > 4096:
        raise ProtocolError(source, "FFF record index lies outside the data")
    records: dict[int, bytes] = {}
    for k in range(count):
        entry = blob[index_offset + 32 * k : index_offset + 32 * (k + 1)]
        rec_type, _sub, _ver, _ident, offset, length = struct.unpack(order + "HHIIII", entry[:20])
        if rec_type == 0 or rec_type in records:
            continue
        if offset + length > len(blob):
            raise ProtocolError(source, f"FFF record type 0x{rec_type:02x} runs past the end of the data")
        records[rec_type] = blob[offset : offset + length]
    return records


def _record_order(record: bytes) -> str:
    """Byte order of a RawData/CameraInfo record: the one in which its first u16 reads 2."""
    return "<" if struct.unpack("<H", record[:2])[0] == 2 else ">"


def _parse_camera_info(record: bytes, source: str) -> tuple[FlirParams, dict[str, Any]]:
    if len(record) < 0x340:
        raise ProtocolError(source, f"FLIR CameraInfo record too short ({len(record)} bytes)")
    order = _record_order(record)
    values: dict[str, float] = {}
    for offset, (name, kelvin) in _CAMERA_FLOATS.items():
        (value,) = struct.unpack(order + "f", record[offset : offset + 4])
        values[name] = float(value) - KELVIN if kelvin else float(value)
    (values["planck_o"],) = struct.unpack(order + "i", record[_CAMERA_PLANCK_O : _CAMERA_PLANCK_O + 4])
    values["planck_o"] = float(values["planck_o"])
    if values["relative_humidity"] > 2.0:  # some cameras store percent
        values["relative_humidity"] /= 100.0
    # round the float32 storage noise off the user-facing values (0.95 is stored as 0.949999988)
    for name in (
        "emissivity",
        "object_distance_m",
        "reflected_temp_c",
        "atmospheric_temp_c",
        "ir_window_temp_c",
        "ir_window_transmission",
        "relative_humidity",
    ):
        values[name] = round(values[name], 6)
    if not values["planck_r1"] or not values["planck_b"]:
        raise ProtocolError(source, "FLIR CameraInfo has no Planck constants: not a radiometric image")
    info: dict[str, Any] = {}
    for offset, (name, size) in _CAMERA_STRINGS.items():
        info[name] = record[offset : offset + size].split(b"\x00", 1)[0].decode("latin-1").strip()
    info["raw_value_median"] = struct.unpack(
        order + "H", record[_CAMERA_RAW_MEDIAN : _CAMERA_RAW_MEDIAN + 2]
    )[0]
    info["raw_value_range"] = struct.unpack(order + "H", record[_CAMERA_RAW_RANGE : _CAMERA_RAW_RANGE + 2])[0]
    try:
        params = FlirParams(**values)
    except ValueError as exc:
        raise ProtocolError(source, f"FLIR CameraInfo stores an impossible parameter: {exc}") from None
    return params, info


def _png_chunks(png: bytes, source: str) -> tuple[int, int, int, int, int]:
    """Walk the chunks of a PNG and check each one's CRC; returns the IHDR fields (width, height, bit
    depth, colour type, interlace). A flipped byte or a cut file is refused here, in one typed error,
    before the decoder sees it (libpng would also print its own complaint on stderr)."""
    if png[:8] != b"\x89PNG\r\n\x1a\n":
        raise ProtocolError(source, "embedded raw image is not a PNG")
    pos, header, idat = 8, None, False
    while True:
        if pos + 12 > len(png):
            raise ProtocolError(source, "PNG data truncated (no IEND chunk)")
        length, kind = struct.unpack(">I4s", png[pos : pos + 8])
        end = pos + 8 + length
        if end + 4 > len(png):
            raise ProtocolError(source, f"PNG data truncated in its {kind!r} chunk")
        if zlib.crc32(png[pos + 4 : end]) != struct.unpack(">I", png[end : end + 4])[0]:
            raise ProtocolError(source, f"PNG data corrupt: CRC mismatch in its {kind!r} chunk")
        if kind == b"IHDR" and length == 13:
            header = struct.unpack(">IIBBBBB", png[pos + 8 : end])
        idat |= kind == b"IDAT"
        if kind == b"IEND":
            break
        pos = end + 4
    if header is None or not idat:
        raise ProtocolError(source, "PNG has no IHDR or no IDAT chunk")
    width, height, depth, colour, _comp, _filt, interlace = header
    return width, height, depth, colour, interlace


def decode_png_gray16(png: bytes, source: str = "png") -> np.ndarray:
    """Decode an 8/16-bit greyscale PNG (FLIR's embedded raw image) with OpenCV. Returns the samples as
    stored (16-bit samples read big-endian, as the PNG standard says; FLIR's byte swap is handled by
    the caller), as uint16. Anything else, or damaged bytes, raises ``ProtocolError``.

    OpenCV's libpng is 36-53x faster than the pure-Python row filters this replaced, with identical
    output (tests/thermal/test_flir.py; figures: bench/library_bench.py)."""
    width, height, depth, colour, interlace = _png_chunks(png, source)
    if colour != 0 or depth not in (8, 16):
        raise ProtocolError(
            source,
            f"unsupported PNG (colour type {colour}, depth {depth}, interlace {interlace}); expected greyscale",
        )
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.shape != (height, width):
        raise ProtocolError(source, "PNG data corrupt: the image data does not decode")
    return image.astype(np.uint16, copy=False)


def _roughness(image: np.ndarray) -> float:
    """Mean absolute difference of horizontal neighbours, relative to the image's spread: a real thermal
    image is smooth; read with the wrong byte order its noise lands in the high byte and it is not."""
    values = image.astype(np.float64)
    spread = float(np.percentile(values, 99) - np.percentile(values, 1)) or 1.0
    return float(np.mean(np.abs(np.diff(values, axis=1)))) / spread


def pick_byte_order(candidates: tuple[np.ndarray, np.ndarray], range_hint: int | None) -> int:
    """Index of the right reading of the raw samples.

    The camera records the raw range of the scene (CameraInfo 0x33C, ExifTool's RawValueRange); the
    right order's max - min is close to it (within a factor 3 on the public files: the camera measures it
    on a window of the frame) while the swapped one's is scrambled, usually most of 0..65535. When the
    hint does not settle it (absent, zero, or both readings within a factor 4 of each other's fit), the
    smoother image wins. The recorded median is
    not used: cameras write it from a window of the frame, and on one public file it picked the wrong
    order."""
    roughness = [_roughness(image) for image in candidates]
    smoother = int(np.argmin(roughness))
    if range_hint:
        spans = [max(int(image.max()) - int(image.min()), 1) for image in candidates]
        errors = [abs(math.log(span / range_hint)) for span in spans]
        best = int(np.argmin(errors))
        if errors[1 - best] - errors[best] > math.log(4.0):
            return best
    return smoother


def _parse_raw_data(record: bytes, range_hint: int | None, source: str) -> tuple[np.ndarray, str]:
    if len(record) < 32:
        raise ProtocolError(source, "FLIR RawData record too short")
    order = _record_order(record)
    width, height = struct.unpack(order + "HH", record[2:6])
    body = record[32:]
    if body[:8] == b"\x89PNG\r\n\x1a\n":
        image, fmt = decode_png_gray16(body, source), "png"
    else:
        need = 2 * width * height
        if width == 0 or height == 0 or len(body) < need:
            raise ProtocolError(
                source, f"FLIR raw image {width}x{height} needs {need} bytes, record has {len(body)}"
            )
        image = np.frombuffer(body, dtype=order + "u2", count=width * height).reshape(height, width)
        image, fmt = image.astype(np.uint16), "raw"
    if image.shape != (height, width):
        raise ProtocolError(
            source, f"FLIR raw image is {image.shape[1]}x{image.shape[0]}, header says {width}x{height}"
        )
    # the byte order of the samples is not marked reliably (PNG ones are usually little-endian)
    candidates = (image, image.byteswap())
    return np.ascontiguousarray(candidates[pick_byte_order(candidates, range_hint)]), fmt


def read_flir_jpeg(source: str | Path | bytes, *, device: str | None = None) -> FlirImage:
    """Decode a FLIR radiometric JPEG (path or bytes).

    Raises ``ProtocolError`` (an ``agent.errors`` device error named after ``device`` or the file) when
    the JPEG carries no radiometric data or the data are damaged.
    """
    if isinstance(source, (bytes, bytearray, memoryview)):
        data, label = bytes(source), device or "flir"
    else:
        path = Path(source)
        label = device or path.name
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ProtocolError(label, f"cannot read {path}: {exc}") from exc
    blob = _jpeg_flir_blob(data, label)
    records = _records(blob, label)
    if RECORD_CAMERA_INFO not in records:
        raise ProtocolError(label, "FLIR data has no CameraInfo record (no calibration): not radiometric")
    if RECORD_RAW_DATA not in records:
        raise ProtocolError(label, "FLIR data has no RawData record: no raw thermal image")
    params, info = _parse_camera_info(records[RECORD_CAMERA_INFO], label)
    raw, fmt = _parse_raw_data(records[RECORD_RAW_DATA], info.get("raw_value_range"), label)
    return FlirImage(raw=raw, params=params, info=info, raw_format=fmt)


def flir_temperature(source: str | Path | bytes, **overrides: float | None) -> np.ndarray:
    """Shortcut: decode and convert with the file's parameters, each overridable by keyword."""
    return read_flir_jpeg(source).temperature(**overrides)


# ------------------------------------------------------------------------------------------- writing


def encode_flir_jpeg(
    preview_jpeg: bytes,
    raw: np.ndarray,
    params: FlirParams,
    *,
    camera_model: str = "PhenoRig synthetic",
    raw_byte_order: str = "<",
    segment_size: int = 65000,
    samples_byte_order: str | None = None,
    raw_range: int | None = None,
) -> bytes:
    """Embed raw counts and parameters into a JPEG the way FLIR cameras lay them out.

    For simulated FLIR cameras and for tests of the decoder's byte-order and multi-segment handling.
    ``preview_jpeg`` is any baseline JPEG (the visible picture); the FLIR segments go right after SOI.
    ``samples_byte_order`` (default: the record's) writes the raw samples in another order than the
    record header, as some cameras do; ``raw_range`` overrides the recorded raw range (CameraInfo 0x33C).
    """
    if preview_jpeg[:2] != b"\xff\xd8":
        raise ValueError("preview_jpeg is not a JPEG")
    raw16 = np.asarray(raw, dtype=np.uint16)
    height, width = raw16.shape
    order = raw_byte_order
    raw_record = bytearray(32)
    struct.pack_into(order + "HHH", raw_record, 0, 2, width, height)
    raw_record += raw16.astype((samples_byte_order or order) + "u2").tobytes()
    cam = bytearray(0x400)
    struct.pack_into(order + "H", cam, 0, 2)
    for offset, (name, kelvin) in _CAMERA_FLOATS.items():
        value = getattr(params, name)
        struct.pack_into(order + "f", cam, offset, value + KELVIN if kelvin else value)
    struct.pack_into(order + "i", cam, _CAMERA_PLANCK_O, int(round(params.planck_o)))
    model = camera_model.encode("latin-1")[:31]
    cam[0xD4 : 0xD4 + len(model)] = model
    struct.pack_into(order + "H", cam, _CAMERA_RAW_MEDIAN, int(np.median(raw16)))
    span = int(raw16.max()) - int(raw16.min()) if raw_range is None else raw_range
    struct.pack_into(order + "H", cam, _CAMERA_RAW_RANGE, span)
    records = [(RECORD_CAMERA_INFO, bytes(cam)), (RECORD_RAW_DATA, bytes(raw_record))]
    header_size, index_size = 64, 32 * len(records)
    index, body, offset = bytearray(), bytearray(), header_size + index_size
    for ident, (rec_type, data) in enumerate(records, start=1):
        index += struct.pack(">HHIIIIIII", rec_type, 1, 100, ident, offset, len(data), 0, 0, 0)
        body += data
        offset += len(data)
    header = bytearray(header_size)
    header[0:4] = b"FFF\x00"
    struct.pack_into(">III", header, 0x14, 100, header_size, len(records))
    blob = bytes(header) + bytes(index) + bytes(body)
    chunks = [blob[i : i + segment_size] for i in range(0, len(blob), segment_size)]
    segments = b""
    for k, chunk in enumerate(chunks):
        payload = b"FLIR\x00\x01" + bytes([k, len(chunks) - 1]) + chunk
        segments += b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    return preview_jpeg[:2] + segments + preview_jpeg[2:]
