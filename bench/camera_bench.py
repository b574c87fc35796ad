"""Sustained frame sets per second of the simulated RGB-D camera at 1280x720 through grab -> publish.

    python bench/camera_bench.py [--seconds 10] [--width 1280 --height 720] [--fps 30] [--scene tuber]

The camera free-runs at ``--fps`` (a real depth camera does not wait for its reader): a grab returns the
newest frame, and any frame the loop was too slow to fetch is counted as dropped by the camera. Each
frame set (colour + depth) goes through ``agent.publisher.FramePublisher.publish_frameset`` — spool
(fsynced files in a temporary folder) then Zenoh — to a host session in a separate process on loopback
TCP whose subscriber counts (and checks the checksums of) what arrives. Measured in the same run:

- baseline: grab only (the camera's own rate, no publishing);
- grab -> publish on one thread, and pipelined (grab thread + publish thread, two-slot queue),
  with the raw encoding, spool on disk (fsync per file: the board's real cost) and on
  tmpfs (/dev/shm: the CPU cost of the frame path alone), and PNG (compression 1) on tmpfs.

Printed: frame sets/s, ratio to the baseline, frames dropped by the camera, frames lost on the bus.
Goal: 30 frame sets/s with zero drops. Run it on the rig's core count (default: pinned to 2 cores).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent import codec  # noqa: E402
from agent.bus import Keys, zenoh_config  # noqa: E402
from agent.capture.spool import Spool  # noqa: E402
from agent.drivers.base import Trigger  # noqa: E402
from agent.drivers.sim.camera import SimRGBDCamera, SimRGBDOptions  # noqa: E402
from agent.publisher import FramePublisher  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def host_process(port: int, key: str, commands, results) -> None:
    """The host, in its own process as on a real rig: counts frames and checks each payload's checksum.
    Commands: "reset" -> zero the counters; "report" -> send (count, bad) back."""
    session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    state = {"count": 0, "bad": 0}
    lock = threading.Lock()

    def on_frame(sample: zenoh.Sample) -> None:
        meta = json.loads(sample.attachment.to_bytes())
        ok = codec.verify(sample.payload.to_bytes(), meta)
        with lock:
            state["count"] += 1
            state["bad"] += not ok

    sub = session.declare_subscriber(key, on_frame)
    results.put("ready")
    while True:
        cmd = commands.get()
        if cmd == "stop":
            break
        with lock:
            if cmd == "reset":
                state["count"] = state["bad"] = 0
                results.put("ok")
            elif cmd == "report":
                results.put((state["count"], state["bad"]))
    sub.undeclare()
    session.close()


def host_report(commands, results, expected: int, wait_s: float = 5.0) -> tuple[int, int]:
    """(received, bad) once the host has everything or ``wait_s`` has passed."""
    end = time.monotonic() + wait_s
    while True:
        commands.put("report")
        count, bad = results.get(timeout=10)
        if count >= expected or time.monotonic() > end:
            return count, bad
        time.sleep(0.05)


def make_camera(args) -> SimRGBDCamera:
    cam = SimRGBDCamera(
        "rgbd",
        SimRGBDOptions(
            scene=args.scene, width=args.width, height=args.height, fps=args.fps, trigger_mode="free_run"
        ),
    )
    cam.open()
    return cam


def run_loop(cam, seconds: float, publish=None) -> tuple[int, float, int]:
    """Grab (and publish) for ``seconds``; returns (frame sets, elapsed s, frames dropped by the camera)."""
    cam.grab(Trigger("warm", time.time_ns()), timeout=5.0)  # start from a delivered frame
    dropped0 = cam.dropped
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fs = cam.grab(Trigger(f"t{n}", time.time_ns()), timeout=2.0)
        if publish is not None:
            publish(n, fs)
        n += 1
    return n, time.perf_counter() - t0, cam.dropped - dropped0


def run_pipelined(cam, seconds: float, publish) -> tuple[int, float, int]:
    """Grab on one thread, publish on another, joined by a two-slot queue (one frame set in flight while
    the next is exposed), so spool/bus work overlaps the wait for the sensor."""
    import queue

    slots: queue.Queue = queue.Queue(maxsize=2)
    published = [0]

    def publisher_loop():
        while True:
            item = slots.get()
            if item is None:
                return
            publish(*item)
            published[0] += 1

    worker = threading.Thread(target=publisher_loop, daemon=True)
    worker.start()
    cam.grab(Trigger("warm", time.time_ns()), timeout=5.0)
    dropped0 = cam.dropped
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        slots.put((n, cam.grab(Trigger(f"p{n}", time.time_ns()), timeout=2.0)))
        n += 1
    slots.put(None)
    worker.join(30)
    return published[0], time.perf_counter() - t0, cam.dropped - dropped0


VARIANTS = [  # (encoding, spool parent: None = disk, pipelined)
    ("raw", None, False),
    ("raw", None, True),
    ("raw", "shm", False),
    ("raw", "shm", True),
    ("png", "shm", False),
]


def bench_variant(agent, keys: Keys, cam, seconds: float, variant, row: int, host) -> tuple:
    """One row: the camera through ``publish_frameset`` to the host process, for ``seconds``."""
    enc, where, pipelined = variant
    commands, results = host
    shm = "/dev/shm" if Path("/dev/shm").is_dir() else None  # noqa: S108 (tmpfs on purpose)
    spool_parent = shm if where == "shm" else None
    commands.put("reset")
    results.get(timeout=10)
    with tempfile.TemporaryDirectory(dir=spool_parent) as tmp:
        spool = Spool(Path(tmp) / "spool", int(50e9))
        cfg = SimpleNamespace(
            frame_encoding=enc, png_compression=1, preview_width=320, preview_quality=70, preview_max_fps=2.0
        )
        publisher = FramePublisher(agent, keys, spool, cfg)
        run = SimpleNamespace(
            run_id=f"bench-{enc}-{row}", plan_name="bench", steps=[0] * 1_000_000, expected_frames=0
        )
        sent = [0]

        def publish(i, fs, publisher=publisher, run=run, sent=sent):
            sent[0] += publisher.publish_frameset(run, SimpleNamespace(index=i), fs, {})

        loop = run_pipelined if pipelined else run_loop
        n, elapsed, dropped = loop(cam, seconds, publish)
        publisher.flush()  # the sender thread's queue on the bus before the host is asked
        received, bad = host_report(commands, results, sent[0])
        publisher.close()
    where = "tmpfs spool" if spool_parent else "disk spool"
    how = "2 threads" if pipelined else "1 thread"
    return (f"grab -> publish ({enc}, {where}, {how})", n / elapsed, dropped, sent[0] - received, bad)


def print_rows(args, cores: int, rows: list[tuple]) -> None:
    baseline = rows[0][1]
    print(
        f"sim RGB-D {args.width}x{args.height} colour + depth, camera at {args.fps:g} fps, scene {args.scene}, "
        f"{args.seconds:g} s per row, {cores} cores, loopback TCP, load average {os.getloadavg()[0]:.1f}"
    )
    print(f"{'path':<50} {'sets/s':>7} {'ratio':>6} {'camera drops':>13} {'bus lost':>9} {'bad':>4}")
    for name, fps, dropped, lost, bad in rows:
        print(f"{name:<50} {fps:>7.1f} {fps / baseline:>6.2f} {dropped:>13} {lost:>9} {bad:>4}")
    for name, fps, dropped, lost, _ in rows[1:]:
        verdict = "met" if fps >= 0.98 * args.fps and dropped == 0 and lost == 0 else "NOT met"
        print(f"goal {args.fps:g} sets/s with zero drops, {name}: {verdict}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--scene", default="tuber")
    ap.add_argument(
        "--cores", type=int, default=2, help="pin the process to this many cores (0 = no pinning)"
    )
    args = ap.parse_args()
    if args.cores and hasattr(os, "sched_setaffinity"):
        available = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, set(available[: args.cores]))
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()

    cam = make_camera(args)
    n, elapsed, dropped = run_loop(cam, args.seconds)
    rows = [("grab only (baseline)", n / elapsed, dropped, 0, 0)]
    port = free_port()
    agent = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"], [], False))
    keys = Keys("bench", "rig")
    ctx = multiprocessing.get_context("spawn")
    commands, results = ctx.Queue(), ctx.Queue()
    host = ctx.Process(
        target=host_process, args=(port, keys.frames("rgbd", "*"), commands, results), daemon=True
    )
    host.start()
    try:
        results.get(timeout=30)
        time.sleep(1.0)  # let the subscription propagate to the agent session
        for variant in VARIANTS:
            rows.append(
                bench_variant(agent, keys, cam, args.seconds, variant, len(rows), (commands, results))
            )
    finally:
        commands.put("stop")
        host.join(10)
        agent.close()
        cam.close()
    print_rows(args, cores, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
