"""Frame throughput: agent-side publish -> host-side decoded frame, against raw zenoh, same run.

    python bench/throughput.py [--frames 200] [--width 1280 --height 720]

Two Zenoh sessions on loopback TCP (as agent and host are on a real rig). Measured:
- baseline: plain ``session.put`` of the same bytes and a subscriber that only takes the bytes;
- phenorig raw: the agent's frame path (metadata, checksum, attachment, publisher) with the raw
  encoding, and a host side that parses the metadata, verifies the checksum and decodes the array;
- phenorig png: the same with PNG (compression 1), the default for Wi-Fi links;
- full step: spool write (fsynced files in a temp folder) + publish + host decode.
Prints frames/s, MB/s (of raw pixel data) and the ratio to the baseline (goal >= 0.8 for raw).
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent import codec  # noqa: E402
from agent.bus import Keys, recv_timeout, zenoh_config  # noqa: E402
from agent.capture.spool import Spool  # noqa: E402
from agent.drivers.base import Frame, FrameSet  # noqa: E402
from agent.publisher import FramePublisher  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def consume(sub, n: int, decode: bool, done: threading.Event, result: dict, verify: bool = True) -> None:
    got = 0
    t_first = None
    while got < n:
        sample = recv_timeout(sub.handler, 10.0)
        if sample is None:
            break
        if t_first is None:
            t_first = time.perf_counter()
        payload = sample.payload.to_bytes()
        if not decode:
            np.frombuffer(payload, np.uint8)
        else:
            meta = json.loads(sample.attachment.to_bytes())
            if verify and codec.checksum(payload) != meta["checksum"]:
                raise SystemExit("checksum mismatch")
            img = codec.decode(payload, meta["encoding"], meta["dtype"], meta["shape"])
            assert img.shape == tuple(meta["shape"])
        got += 1
    result["got"] = got
    result["end"] = time.perf_counter()
    done.set()


def measure(
    pub_session, sub_session, key: str, n: int, send, decode: bool, verify: bool = True
) -> tuple[float, int]:
    sub = sub_session.declare_subscriber(key, zenoh.handlers.FifoChannel(16))
    time.sleep(0.5)  # let the subscription propagate
    done, result = threading.Event(), {}
    t = threading.Thread(target=consume, args=(sub, n, decode, done, result, verify), daemon=True)
    t.start()
    t0 = time.perf_counter()
    for i in range(n):
        send(i)
    done.wait(60)
    sub.undeclare()
    elapsed = result["end"] - t0
    return result["got"] / elapsed, result["got"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    # a photo-like image (smooth + texture): PNG on pure noise would be unrealistically slow
    base = rng.integers(0, 255, (args.height // 8, args.width // 8, 3), dtype=np.uint8)
    import cv2

    image = cv2.resize(base, (args.width, args.height), interpolation=cv2.INTER_CUBIC)
    image = np.clip(image.astype(np.int16) + rng.integers(-6, 6, image.shape), 0, 255).astype(np.uint8)
    mb = image.nbytes / 1e6

    port = free_port()
    agent = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"], [], False))
    host = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    time.sleep(0.5)
    keys = Keys("bench", "rig")
    raw_bytes = codec.encode(image, codec.RAW)

    baseline_pub = agent.declare_publisher("bench/raw", congestion_control=zenoh.CongestionControl.BLOCK)
    rows = []
    fps, got = measure(agent, host, "bench/raw", args.frames, lambda i: baseline_pub.put(raw_bytes), False)
    rows.append(("raw zenoh, one bytes object re-put", fps, got))
    # the fair baseline: a raw zenoh program must turn each new frame into bytes before put
    fps, got = measure(
        agent, host, "bench/raw", args.frames, lambda i: baseline_pub.put(image.tobytes()), False
    )
    rows.append(("raw zenoh, fresh bytes per frame (baseline)", fps, got))
    baseline = fps

    with tempfile.TemporaryDirectory() as tmp:
        spool = Spool(Path(tmp) / "spool", int(50e9))
        for enc in ("raw", "png"):
            cfg = SimpleNamespace(
                frame_encoding=enc,
                png_compression=1,
                preview_width=320,
                preview_quality=70,
                preview_max_fps=0.001,
            )
            publisher = FramePublisher(agent, keys, spool, cfg)
            run = SimpleNamespace(
                run_id=f"bench-{enc}", plan_name="bench", steps=[0] * args.frames, expected_frames=args.frames
            )
            encoding = codec.choose_encoding(image, enc)

            def send(i, publisher=publisher, run=run, encoding=encoding):
                fs = FrameSet(
                    camera="cam0",
                    trigger_id=f"t{i}",
                    frames={"color": Frame("color", image, time.time_ns(), i)},
                    settings={},
                )
                step = SimpleNamespace(index=i)
                payload = codec.encode(image, encoding, 1)
                meta = publisher.build_meta(run, step, fs, "color", image, encoding, {})
                meta["checksum"] = codec.checksum(payload)
                publisher.send(meta, payload)

            fps, got = measure(agent, host, f"{keys.base}/frames/**", args.frames, send, True)
            rows.append((f"phenorig frame path, {enc}, host verifies CRC", fps, got))
            if enc == "raw":
                fps, got = measure(agent, host, f"{keys.base}/frames/**", args.frames, send, True, False)
                rows.append(("phenorig frame path, raw, no host CRC", fps, got))

            if enc == "raw":

                def full(i, publisher=publisher, run=run):
                    fs = FrameSet(
                        camera="cam0",
                        trigger_id=f"f{i}",
                        frames={"color": Frame("color", image, time.time_ns(), i)},
                        settings={},
                    )
                    publisher.publish_frameset(run, SimpleNamespace(index=10_000 + i), fs, {})

                n_full = min(args.frames, 60)
                fps, got = measure(agent, host, f"{keys.base}/frames/**", n_full, full, True)
                rows.append(("spool (fsync) + publish + decode, raw", fps, got))
            publisher.close()

    print(f"frame {args.width}x{args.height}x3 uint8 = {mb:.2f} MB, {args.frames} frames, loopback TCP")
    print(f"{'path':<42} {'frames/s':>9} {'MB/s':>8} {'ratio':>6} {'received':>9}")
    for name, fps, got in rows:
        print(f"{name:<42} {fps:>9.1f} {fps * mb:>8.1f} {fps / baseline:>6.2f} {got:>9}")
    agent.close()
    host.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
