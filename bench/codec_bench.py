"""Lossless frame codecs for the board's spool and the wire, side by side (one core, as on a board).

For colour, depth and thermal frames, rendered by the simulated rig and taken from real cameras in
../shared/data (Middlebury stereo colour and ground-truth depth, FLIR leaf temperatures), prints per codec:
encode+decode MB/s of raw data on one core and the compression ratio. Raw memcpy is the baseline.

Then the conveyor rig's budget: 30 fps of 1280x720 colour + 16-bit depth into an SD card that sustains
20 MB/s of writes, measured against a throttled writer (a write+fsync loop held to 20 MB/s). For each codec:
the frame sets per second that the card and one core can sustain, and whether 30 fps fits; where it does
not, the engine's spool-rate suspender stops the run with that reason instead of losing frames.

    python bench/codec_bench.py [--repeat 5] [--card-mb-s 20]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402  (before anything that could pull in pycolmap)
import lz4.frame  # noqa: E402
import numpy as np  # noqa: E402
import zstandard  # noqa: E402

from agent import codec  # noqa: E402

cv2.setNumThreads(1)
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _sim_frames() -> dict[str, list[tuple[str, np.ndarray]]]:
    from agent.drivers.sim.scene import default_camera_for, make_scene

    out: dict[str, list[tuple[str, np.ndarray]]] = {"color": [], "depth": [], "thermal": []}
    for name in ("tuber", "potted_plant"):
        scene = make_scene(name, seed=3)
        camera, pose = default_camera_for(name)
        r = scene.render(camera, pose, turntable_deg=20.0, noise_seed=1, depth_noise_m=0.0005)
        out["color"].append((f"sim {name} {r.color.shape[1]}x{r.color.shape[0]}", np.array(r.color)))
        depth_mm = np.clip(np.asarray(r.depth) * 1000.0, 0, 65535).astype(np.uint16)
        out["depth"].append((f"sim {name} depth", depth_mm))
    scene = make_scene("canopy", seed=3)
    camera, pose = default_camera_for("canopy")
    r = scene.render(camera, pose, outputs=("temperature",), noise_seed=1)
    out["thermal"].append(("sim canopy thermal", np.asarray(r.temperature, dtype=np.float32)))
    return out


def _real_frames() -> dict[str, list[tuple[str, np.ndarray]]]:
    out: dict[str, list[tuple[str, np.ndarray]]] = {"color": [], "depth": [], "thermal": []}
    for name in ("teddy", "cones"):
        folder = DATA / "middlebury_stereo" / name
        if not folder.is_dir():
            continue
        img = cv2.cvtColor(cv2.imread(str(folder / "imL.png")), cv2.COLOR_BGR2RGB)
        out["color"].append((f"Middlebury {name}", img))
        scale = float((folder / "info.txt").read_text().split()[0])
        disp = cv2.imread(str(folder / "groundtruth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / scale
        # depth of the real scene as a depth camera would report it (f = 1000 px, baseline 60 mm), in mm
        depth = np.where(disp > 0, 1000.0 * 60.0 / np.maximum(disp, 1e-3), 0)
        out["depth"].append((f"Middlebury {name} depth", np.clip(depth, 0, 65535).astype(np.uint16)))
    texts = sorted(
        (DATA / "flir_thermal_leaves/example_use_case/measurements_leaves_fixed_param/text").glob("*.txt")
    )
    for path in texts[:2]:
        out["thermal"].append((f"FLIR {path.stem}", np.loadtxt(path, dtype=np.float32)))
    return out


def _codecs(image: np.ndarray) -> dict[str, tuple[Callable[[], bytes], Callable[[bytes], np.ndarray]]]:
    raw = np.ascontiguousarray(image)
    zc1, zc3, zd = (
        zstandard.ZstdCompressor(level=1),
        zstandard.ZstdCompressor(level=3),
        zstandard.ZstdDecompressor(),
    )

    def from_bytes(b: bytes) -> np.ndarray:
        return np.frombuffer(b, raw.dtype).reshape(raw.shape)

    ours = codec.choose_encoding(raw, "zstd")
    table = {
        "raw (baseline)": (lambda: raw.tobytes(), from_bytes),
        "zstd-1": (lambda: zc1.compress(raw.tobytes()), lambda b: from_bytes(zd.decompress(b))),
        "zstd-3": (lambda: zc3.compress(raw.tobytes()), lambda b: from_bytes(zd.decompress(b))),
        "lz4": (lambda: lz4.frame.compress(raw.tobytes()), lambda b: from_bytes(lz4.frame.decompress(b))),
        f"ours: zstd-1 + {ours.rsplit(';', 1)[1]}": (
            lambda: codec.encode(raw, ours),
            lambda b: codec.decode(b, ours, str(raw.dtype), raw.shape),
        ),
    }
    if raw.dtype in (np.uint8, np.uint16):
        for level in (1, 3):
            table[f"png-{level}"] = (
                lambda level=level: codec.encode(raw, codec.PNG, level),
                lambda b: codec.decode(b, codec.PNG, str(raw.dtype), raw.shape),
            )
    if raw.dtype == np.uint8 and raw.ndim == 3:
        import qoi

        table["qoi"] = (lambda: qoi.encode(raw), lambda b: qoi.decode(b))
    return table


def measure(image: np.ndarray, repeat: int) -> dict[str, tuple[float, float, float]]:
    """codec -> (MB/s encode+decode of raw data, ratio, encode ms) on one core (CPU time)."""
    out = {}
    for name, (enc, dec) in _codecs(image).items():
        times, enc_times = [], []
        for _ in range(repeat):
            t0 = time.process_time()
            payload = enc()
            t1 = time.process_time()
            back = dec(payload)
            t2 = time.process_time()
            times.append(t2 - t0)
            enc_times.append(t1 - t0)
        if not np.array_equal(np.asarray(back), image):
            raise AssertionError(f"{name} is not lossless on this frame")
        secs = max(statistics.median(times), 1e-6)
        out[name] = (
            image.nbytes / secs / 1e6,
            image.nbytes / len(payload),
            statistics.median(enc_times) * 1e3,
        )
    return out


def throttled_writer_rate(card_mb_s: float, frame_bytes: int, frames: int = 20) -> float:
    """Frames/s that a write+fsync loop held to ``card_mb_s`` sustains for frames of this size."""
    payload = os.urandom(frame_bytes)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.monotonic()
        written = 0
        for i in range(frames):
            with open(Path(tmp) / f"{i}.frame", "wb") as fh:
                fh.write(payload)
                fh.flush()
                os.fsync(fh.fileno())
            written += frame_bytes
            ahead = written / (card_mb_s * 1e6) - (time.monotonic() - start)
            if ahead > 0:
                time.sleep(ahead)  # the card's own limit
        return frames / (time.monotonic() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--card-mb-s", type=float, default=20.0)
    args = ap.parse_args()
    frames = _sim_frames()
    for kind, items in _real_frames().items():
        frames[kind] += items
    summary: dict[str, dict[str, list[tuple[float, float, float]]]] = {}
    for kind, items in frames.items():
        print(f"\n== {kind} ==")
        for label, image in items:
            res = measure(image, args.repeat)
            print(f"{label}: {image.dtype} {image.shape}, {image.nbytes / 1e6:.2f} MB")
            base = res["raw (baseline)"][0]
            for name, (mbs, ratio, enc_ms) in res.items():
                summary.setdefault(kind, {}).setdefault(name, []).append((mbs, ratio, enc_ms))
                print(f"  {name:<28} {mbs:9.1f} MB/s ({mbs / base:6.3f} of raw)  ratio {ratio:5.2f}")

    print(f"\n== conveyor: 30 fps of 1280x720 colour + depth into a {args.card_mb_s:.0f} MB/s card ==")
    raw_set = 1280 * 720 * 3 + 1280 * 720 * 2
    print(f"raw frame set {raw_set / 1e6:.2f} MB -> {30 * raw_set / 1e6:.0f} MB/s at 30 fps")
    for name in summary["color"]:
        if name not in summary["depth"]:
            continue
        c = summary["color"][name]
        d = summary["depth"][name]
        c_ratio = statistics.median(r for _, r, _ in c)
        d_ratio = statistics.median(r for _, r, _ in d)
        set_bytes = int(1280 * 720 * 3 / c_ratio + 1280 * 720 * 2 / d_ratio)
        # one core encodes a set in: colour MB / colour encode rate + depth MB / depth encode rate
        enc_s = statistics.median(e for *_, e in c) / 1e3 * (2.76e6 / frames["color"][0][1].nbytes)
        enc_s += statistics.median(e for *_, e in d) / 1e3 * (1.84e6 / frames["depth"][0][1].nbytes)
        card_fps = throttled_writer_rate(args.card_mb_s, set_bytes)
        fps = min(card_fps, 1.0 / max(enc_s, 1e-6))
        verdict = "fits" if fps >= 30 else "does not fit: the run suspends (spool cannot keep up)"
        print(
            f"  {name:<28} set {set_bytes / 1e6:5.2f} MB, card {card_fps:6.1f} sets/s, "
            f"one core {1 / max(enc_s, 1e-6):6.1f} sets/s -> {fps:5.1f} fps: {verdict}"
        )


if __name__ == "__main__":
    main()
