"""Open ROS 1 bags, ROS 2 bags (sqlite3 or MCAP) and plain MCAP files with rosbags (no ROS needed),
and turn ROS messages into arrays: images RGB/grey, depth uint16 mm, thermal float32."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import structlog

from agent.errors import PhenoRigError, StorageError

log = structlog.get_logger("phenorig.bags")


@contextlib.contextmanager
def open_bag(path: str | Path) -> Iterator[Any]:
    """An open rosbags AnyReader; a missing, unknown, corrupt or truncated bag raises StorageError
    with one line naming the file."""
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error

    path = Path(path)
    if not path.exists():
        raise StorageError(f"{path}: no such bag or MCAP file")
    try:
        reader = _open_reader(path)
    except Exception as exc:  # the readers raise many types for a damaged file; all mean the same here
        raise StorageError(f"{path}: not a readable ROS bag or MCAP file ({_why(exc)})") from None
    try:
        yield reader
    except PhenoRigError:
        raise
    except (Reader1Error, Reader2Error, EOFError, OSError) as exc:
        raise StorageError(f"{path}: the bag is damaged or truncated ({_why(exc)})") from None
    except Exception as exc:  # a damaged chunk surfaces from the decompressors or the CDR decoder
        log.debug("bag read failed", path=str(path), exc_info=True)
        raise StorageError(
            f"{path}: cannot read the bag: damaged or unexpected content ({_why(exc)})"
        ) from None
    finally:
        with contextlib.suppress(Exception):
            reader.close()


def _open_reader(path: Path) -> Any:
    """rosbags for ROS bags and ROS 2 MCAP; the Foxglove JSON reader for other MCAP files."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from host.bags.foxglove import FoxgloveJsonReader, mcap_profile

    if path.is_file() and path.suffix == ".mcap" and mcap_profile(path) not in (None, "ros2"):
        handle = open(path, "rb")  # noqa: SIM115 (the reader owns it; open_bag closes it)
        try:
            return FoxgloveJsonReader(handle)
        except Exception:
            handle.close()
            raise
    # bags without embedded definitions (old ROS 2 sqlite3) fall back to the Humble message types
    reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
    reader.open()
    return reader


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:200]


def stamp_ns(msg: Any) -> int:
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3, "8UC4": 4}
_BAYER = {
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,  # OpenCV names Bayer patterns by the second row's start
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}


def image_array(msg: Any, msgtype: str, stream: str, depth_unit_m: float = 0.001) -> np.ndarray:
    """The message's image as PhenoRig stores it: colour RGB uint8, grey uint8, depth uint16 mm,
    thermal float32 degC (as published); raises StorageError for an encoding it cannot read."""
    if msgtype.endswith("CompressedImage"):
        image = _compressed(msg)
    else:
        image = _raw(msg)
    return _depth_mm(image, depth_unit_m) if stream == "depth" else image


def _raw(msg: Any) -> np.ndarray:
    enc, h, w, step = str(msg.encoding), int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if enc in _CHANNELS or enc in _BAYER:
        ch = _CHANNELS.get(enc, 1)
        rows = _rows(data, h, step, w * ch, enc)
        image = rows[:, : w * ch].reshape(h, w, ch) if ch > 1 else rows[:, :w].reshape(h, w)
        if enc in _BAYER:
            return cv2.cvtColor(np.ascontiguousarray(image), _BAYER[enc])
        if enc in ("bgr8", "bgra8"):
            return cv2.cvtColor(
                np.ascontiguousarray(image), cv2.COLOR_BGRA2RGB if ch == 4 else cv2.COLOR_BGR2RGB
            )
        if ch == 4:
            return np.ascontiguousarray(image[:, :, :3])
        return np.ascontiguousarray(image)
    dtypes = {"mono16": "u2", "16UC1": "u2", "32FC1": "f4", "16SC1": "i2"}
    if enc not in dtypes:
        raise StorageError(f"image encoding {enc!r} is not supported")
    dt = np.dtype(dtypes[enc]).newbyteorder(">" if int(msg.is_bigendian) else "<")
    rows = _rows(data, h, step, w * dt.itemsize, enc)
    image = np.ascontiguousarray(rows[:, : w * dt.itemsize]).view(dt).reshape(h, w)
    return image.astype(dt.newbyteorder("="))


def _rows(data: np.ndarray, h: int, step: int, row_bytes: int, enc: str) -> np.ndarray:
    if step < row_bytes or data.size < h * step:
        raise StorageError(f"{enc} image of {h} rows of {step} bytes has only {data.size} bytes")
    return data[: h * step].reshape(h, step)


def _compressed(msg: Any) -> np.ndarray:
    data = np.asarray(msg.data, dtype=np.uint8).tobytes()
    fmt = str(msg.format)
    if "compressedDepth" in fmt:  # image_transport's compressedDepth: a 12-byte config header first
        start = data.find(b"\x89PNG")
        if start < 0:
            raise StorageError(f"compressedDepth image ({fmt!r}) holds no PNG")
        data = data[start:]
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise StorageError(f"compressed image ({fmt!r}) cannot be decoded")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return image


def _depth_mm(image: np.ndarray, unit_m: float) -> np.ndarray:
    """Depth as PhenoRig stores it (uint16 mm, 0 = none): ROS 16UC1 counts of ``unit_m`` (REP 118:
    mm), 32FC1 metres (NaN = no measurement). Depths beyond 65.535 m become 0 (no measurement)."""
    if image.ndim != 2:
        raise StorageError(f"depth image has shape {image.shape}, not one channel")
    if image.dtype == np.uint16 and unit_m == 0.001:
        return image
    metres = image.astype(np.float64) * (1.0 if np.issubdtype(image.dtype, np.floating) else unit_m)
    mm = np.where(np.isfinite(metres) & (metres > 0), np.rint(metres * 1000.0), 0)
    return np.where(mm <= 65535, mm, 0).astype(np.uint16)


def _field(msg: Any, name: str) -> Any:
    """ROS 2 CameraInfo spells its matrices k, d, r, p; ROS 1 K, D, R, P."""
    return getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.upper())


def intrinsics_of(info: Any) -> dict[str, Any]:
    """PhenoRig intrinsics of a sensor_msgs/CameraInfo, with the stereo baseline of a right camera
    (ROS: ``P[3] = -fx * baseline``)."""
    k = [float(v) for v in _field(info, "k")]
    p = [float(v) for v in _field(info, "p")]
    out: dict[str, Any] = {
        "width": int(info.width),
        "height": int(info.height),
        "fx": k[0],
        "fy": k[4],
        "cx": k[2],
        "cy": k[5],
        "dist": [float(v) for v in _field(info, "d")],
        "distortion_model": str(info.distortion_model) or None,
    }
    if not all(np.isfinite(k)) or k[0] <= 0 or k[4] <= 0:
        raise StorageError(f"camera_info of frame {info.header.frame_id!r} has no valid focal length")
    if p[0] > 0 and abs(p[3]) > 1e-12:
        out["projection_tx"] = p[3]
        out["baseline_m"] = abs(p[3] / p[0])
    return out
