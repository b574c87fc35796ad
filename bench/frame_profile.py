"""Where a raw frame's CPU goes on each side of the link, piece by piece, against raw Zenoh's.

    nice -n 5 python bench/frame_profile.py            # ~1 min; --width/--height, --reps

Each piece is timed on the thread that runs it, in CPU microseconds (``time.thread_time_ns``; the
best of 5 rounds of the mean over ``--reps`` calls), which a loaded machine hardly changes (the
wall-clock frames/s of bench/throughput.py it does). The pieces are the lines of the product's own
functions (agent/publisher.py ``prepare``, ``send`` -> ``_put``; host/frame_intake.py ``take``,
``IncomingFrame.matches``; agent/codec.py ``decode``), each called as the product calls it, on a
frame with realistic metadata (settings, intrinsics, pose). The whole functions are timed too, so
the table shows what the pieces leave out. The puts go over loopback TCP to a host session whose
subscriber is drained, as on a rig; the host pieces run on samples that came over that link.

Raw Zenoh's frame (the baseline of bench/throughput.py) costs ``ndarray.tobytes`` + ``put`` on the
agent and ``ZBytes.to_bytes`` on the host; "beyond raw Zenoh" is ours minus that, per side.
The checksum packages are measured apart (GB/s on this frame, cache-warm and from memory), since
the checksum is most of what lies beyond.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from tempfile import TemporaryDirectory
from types import SimpleNamespace

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent import codec  # noqa: E402
from agent.bus import Keys, recv_timeout, zenoh_config  # noqa: E402
from agent.capture.spool import Spool  # noqa: E402
from agent.drivers.base import Frame, FrameSet  # noqa: E402
from agent.publisher import FramePublisher  # noqa: E402
from host.frame_intake import FrameIntake, payload_of  # noqa: E402

try:  # the metadata JSON the product writes and reads (before issue 21g: the standard library's)
    from agent import meta_json  # noqa: E402
except ImportError:  # pragma: no cover - the "before" figures, run on the older code
    meta_json = SimpleNamespace(
        dumps=lambda meta: json.dumps(meta, separators=(",", ":"), default=str).encode(), loads=json.loads
    )

AGENT, HOST = "agent", "host"
# the host subscribes to this prefix only: the agent pieces put where no one listens, so they time the
# caller's own work (the copy into Zenoh included); a subscriber's transport work (serialising into
# batches on the TX threads, waiting for room) is the same for raw Zenoh's frame and ours
HOST_PREFIX = "benchhost"


def cpu_us(run: Callable[[], object], reps: int, rounds: int = 5) -> float:
    """Best over ``rounds`` of the mean CPU microseconds of one ``run()`` on this thread."""
    best = float("inf")
    for _ in range(rounds):
        start = time.thread_time_ns()
        for _ in range(reps):
            run()
        best = min(best, (time.thread_time_ns() - start) / reps)
    return best / 1e3


def realistic_frameset(image: np.ndarray, i: int) -> FrameSet:
    """What a colour camera's driver hands the engine: settings in effect, intrinsics, extras."""
    settings = {"exposure_us": 8000.0, "gain": 2.0, "white_balance_k": 5200.0, "fps": 30.0, "auto": False}
    h, w = image.shape[:2]
    intrinsics = {
        "fx": 910.2,
        "fy": 909.8,
        "cx": w / 2 - 0.4,
        "cy": h / 2 + 0.7,
        "width": w,
        "height": h,
        "distortion": [0.012, -0.034, 0.0004, -0.0002, 0.0071],
        "model": "opencv",
    }
    frame = Frame("color", image, time.time_ns(), i, device_ts_ns=123_456_789 + i)
    return FrameSet("cam0", f"trigger-{i}", {"color": frame}, settings, intrinsics)


class Link:
    """Agent and host sessions on loopback TCP, a host subscriber drained by its own thread (the
    puts never wait for room), and a few samples kept for the host pieces."""

    def __init__(self) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.agent = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"], [], False))
        self.host = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
        time.sleep(0.5)
        self.sub = self.host.declare_subscriber(f"{HOST_PREFIX}/**", zenoh.handlers.FifoChannel(64))
        self.kept: dict[str, list] = {}
        self.keep_for: dict[str, int] = {}
        self._stop = threading.Event()
        self._drain = threading.Thread(target=self._drain_loop, name="drain", daemon=True)
        self._drain.start()
        time.sleep(0.5)

    def _drain_loop(self) -> None:
        while not self._stop.is_set():
            sample = recv_timeout(self.sub.handler, 0.1)
            if sample is None:
                continue
            prefix = str(sample.key_expr).split("/")[1]  # the rig
            kept = self.kept.setdefault(prefix, [])
            if len(kept) < self.keep_for.get(prefix, 0):
                kept.append(sample)

    def samples(self, prefix: str, n: int, timeout_s: float = 20.0) -> list:
        end = time.monotonic() + timeout_s
        while len(self.kept.get(prefix, [])) < n and time.monotonic() < end:
            time.sleep(0.01)
        if len(self.kept.get(prefix, [])) < n:
            raise SystemExit(f"only {len(self.kept.get(prefix, []))} of {n} samples of {prefix} arrived")
        return self.kept[prefix]

    def close(self) -> None:
        self._stop.set()
        self._drain.join(2.0)
        self.sub.undeclare()
        self.agent.close()
        self.host.close()


# ------------------------------------------------------------------------------------- agent side
def _publisher(session, rig: str, spool: Spool, checksum: str, prefix: str = "bench") -> FramePublisher:
    cfg = SimpleNamespace(
        frame_encoding="raw",
        checksum=checksum,
        png_compression=1,
        preview_width=320,
        preview_quality=70,
        preview_max_fps=0.001,
    )
    return FramePublisher(session, Keys(prefix, rig), spool, cfg)


def agent_rows(link: Link, image: np.ndarray, spool: Spool, checksum: str, reps: int) -> list[tuple]:
    """(side, piece, ours µs, raw Zenoh µs) of the agent: ``prepare`` and ``send`` line by line."""
    grabbed = codec.grab_buffer(image.shape, image.dtype)
    grabbed[...] = image
    publisher = _publisher(link.agent, f"agent-{checksum}", spool, checksum)
    fs = realistic_frameset(grabbed, 0)
    run = SimpleNamespace(run_id="profile", plan_name="bench", steps=[0] * 10, expected_frames=10)
    step = SimpleNamespace(index=3)
    meta, payload = publisher.prepare(run, step, fs, {"turntable_deg": 15.0})[0]
    key = publisher.keys.frames("cam0", "color")
    pub = publisher._publisher(key)
    attachment = meta_json.dumps(meta)
    encoding = zenoh.Encoding(meta["encoding"])
    raw_pub = link.agent.declare_publisher(
        "bench/raw/frames", congestion_control=zenoh.CongestionControl.BLOCK
    )
    once = image.tobytes()
    pieces = [
        (
            "build_meta (the metadata dict)",
            lambda: publisher.build_meta(run, step, fs, "color", grabbed, codec.RAW, {}),
        ),
        (
            "choose_encoding + encode (grab buffer: no copy)",
            lambda: codec.encode(grabbed, codec.choose_encoding(grabbed, "raw")),
        ),
        (f"checksum {checksum} of the payload", lambda: codec.checksum(payload, checksum)),
        ("_put: meta copy + publish_ns", lambda: {**meta, "publish_ns": time.time_ns()}),
        (
            "_put: key + declared publisher",
            lambda: publisher._publisher(publisher.keys.frames("cam0", "color")),
        ),
        ("_put: zenoh.Encoding(meta['encoding'])", lambda: zenoh.Encoding(meta["encoding"])),
        ("_put: metadata JSON (the attachment)", lambda: meta_json.dumps(meta)),
        (
            "_put: zenoh put (copy into Zenoh), + attachment",
            lambda: pub.put(payload, encoding=encoding, attachment=attachment),
        ),
    ]
    rows = [(AGENT, name, cpu_us(fn, reps), None) for name, fn in pieces]
    rows.insert(0, (AGENT, "ndarray.tobytes (raw Zenoh's copy)", 0.0, cpu_us(image.tobytes, reps)))
    rows.append((AGENT, "zenoh put, payload only (raw Zenoh)", None, cpu_us(lambda: raw_pub.put(once), reps)))

    def whole() -> None:
        for m, p in publisher.prepare(run, step, fs, {"turntable_deg": 15.0}):
            publisher.send(m, p)

    rows.append((AGENT, "WHOLE: prepare + send (the product)", cpu_us(whole, reps), None))
    rows.append(
        (AGENT, "WHOLE: tobytes + put (raw Zenoh)", None, cpu_us(lambda: raw_pub.put(image.tobytes()), reps))
    )
    publisher.close()
    raw_pub.undeclare()
    return rows


# ------------------------------------------------------------------------------------- host side
def host_rows(link: Link, image: np.ndarray, spool: Spool, checksum: str, reps: int) -> list[tuple]:
    """(side, piece, ours µs, raw Zenoh µs) of the host: ``take`` and the check, line by line, on
    samples that came over the link (the same few, again and again)."""
    n = 8
    prefix = f"host-{checksum}"
    link.keep_for[prefix] = n
    publisher = _publisher(link.agent, prefix, spool, checksum, HOST_PREFIX)
    grabbed = codec.grab_buffer(image.shape, image.dtype)
    grabbed[...] = image
    run = SimpleNamespace(run_id="profile", plan_name="bench", steps=[0] * n, expected_frames=n)
    for i in range(n):
        for m, p in publisher.prepare(run, SimpleNamespace(index=i), realistic_frameset(grabbed, i), {}):
            publisher.send(m, p)
    samples = link.samples(prefix, n)
    intake = FrameIntake(workers=0)
    frames = [intake.take(s) for s in samples]
    cycle = _cycler(samples)
    raw = [f.payload for f in frames]
    rawcycle = _cycler(raw)
    meta = frames[0].meta
    attachment = samples[0].attachment.to_bytes()
    pieces = [
        ("take: str(key_expr)", lambda: str(next(cycle).key_expr)),
        ("take: attachment.to_bytes", lambda: next(cycle).attachment.to_bytes()),
        ("take: metadata JSON parse", lambda: meta_json.loads(attachment)),
        ("take: payload out of Zenoh (to_bytes)", lambda: payload_of(next(cycle))),
        # on one frame, again and again: cache-warm, as right after its copy out of Zenoh in the product
        ("check: verify (checksum + compare)", frames[0].matches),
        (
            "decode: raw bytes -> ndarray view",
            lambda: codec.decode(next(rawcycle), meta["encoding"], meta["dtype"], meta["shape"]),
        ),
    ]
    rows = [(HOST, name, cpu_us(fn, reps), None) for name, fn in pieces]
    rows[3] = (*rows[3][:3], cpu_us(lambda: next(cycle).payload.to_bytes(), reps))

    def whole() -> None:
        f = intake.take(next(cycle))
        f.matches()
        codec.decode(f.payload, f.meta["encoding"], f.meta["dtype"], f.meta["shape"])

    def raw_whole() -> None:
        np.frombuffer(next(cycle).payload.to_bytes(), np.uint8)

    rows.append((HOST, "WHOLE: take + verify + decode (the product)", cpu_us(whole, reps), None))
    rows.append((HOST, "WHOLE: to_bytes + frombuffer (raw Zenoh)", None, cpu_us(raw_whole, reps)))
    publisher.close()
    intake.close()
    return rows


def _cycler(items: list):
    while True:
        yield from items


# ------------------------------------------------------------------------------------- checksums
def checksum_rows(image: np.ndarray, reps: int) -> list[tuple[str, float, float]]:
    """(package, warm µs, from-memory µs) of each CRC-32C package importable here, and XXH3-64."""
    data = bytearray(image.tobytes())
    cold = [bytearray(np.random.default_rng(k).bytes(len(data))) for k in range(16)]  # > a 32 MB L3
    ref = codec.checksum(data, codec.CRC32C)
    rows = []
    for name, fn in _checksum_candidates():
        if name != "xxh3_64 (xxhash)" and f"{fn(data):08x}" != ref:
            rows.append((name + ": WRONG VALUE, not CRC-32C", float("nan"), float("nan")))
            continue
        warm = cpu_us(lambda fn=fn: fn(data), reps)
        it = _cycler(cold)
        cold_us = cpu_us(lambda fn=fn, it=it: fn(next(it)), max(reps // 4, 16))
        rows.append((name, warm, cold_us))
    return rows


def _checksum_candidates() -> list[tuple[str, Callable]]:
    found = []
    if hasattr(codec, "crc32c_value"):  # the package codec.checksum uses (absent before issue 21g)
        found.append((f"codec.checksum's CRC-32C ({codec.CRC32C_BACKEND})", codec.crc32c_value))
    for module, attr, label in (
        ("crc32c_rs", "crc32c", "crc32c-rs"),
        ("crc32c", "crc32c", "crc32c (ICRAR)"),
        ("google_crc32c", "value", "google-crc32c"),
        ("xxhash", "xxh3_64_intdigest", "xxh3_64 (xxhash)"),
    ):
        try:
            found.append((label, getattr(__import__(module), attr)))
        except ImportError:
            pass
    return found


# ------------------------------------------------------------------------------------- report
def print_rows(title: str, rows: list[tuple]) -> None:
    """The pieces of each side, the rest of its whole function (the whole minus its pieces: calls,
    locks, and how the passes over the payload evict each other's cache lines, which timing each piece
    alone on a warm payload leaves out) and what lies beyond raw Zenoh's whole: the checksum, the
    copy raw Zenoh makes and ours does not, and everything else."""
    print(f"\n{title}")
    print(f"  {'piece (CPU µs per frame, on the thread that runs it)':<56} {'ours':>8} {'raw zenoh':>9}")
    for side in (AGENT, HOST):
        print(f"  {side}")
        mine = [r for r in rows if r[0] == side]
        for _, name, ours, raw in mine:
            if not name.startswith("WHOLE"):
                print(f"    {name:<54} {_us(ours):>8} {_us(raw):>9}")
        whole = next(r[2] for r in mine if r[1].startswith("WHOLE") and r[2] is not None)
        raw_whole = next(r[3] for r in mine if r[1].startswith("WHOLE") and r[3] is not None)
        pieces = sum(r[2] for r in mine if r[2] is not None and not r[1].startswith("WHOLE"))
        check = next(r[2] for r in mine if r[1].startswith(("checksum", "check:")))
        print(f"    {'the rest of the whole (calls, locks, cache interplay)':<54} {whole - pieces:>8.1f}")
        for _, name, ours, raw in mine:
            if name.startswith("WHOLE"):
                print(f"    {name:<54} {_us(ours):>8} {_us(raw):>9}")
        saved = sum(r[3] for r in mine if r[2] == 0.0 and r[3] is not None)  # raw Zenoh's, not ours
        beyond = whole - raw_whole
        other = beyond - check + saved
        print(
            f"    beyond raw Zenoh: {beyond:.1f} = checksum {check:.1f} - raw Zenoh's own copy {saved:.1f}"
            f" + everything else {other:.1f}"
        )
        print(
            f"SUMMARY {title.split()[-1]} {side} beyond={beyond:.1f} checksum={check:.1f} other={other:.1f}"
        )


def _us(value: float | None) -> str:
    return "" if value is None else f"{value:.1f}"


def pin_allocator() -> None:
    """Keep freed frame-sized blocks on glibc's heap (no trim, no mmap below 32 MB): otherwise whether
    a fresh 2.8 MB ``bytes`` costs page faults (~3 ms of CPU here) depends on what else happens to lie
    on the heap, and the same piece reads 0.2 or 3 ms from one run to the next. It applies to raw
    Zenoh's pieces and ours alike. No-op where there is no glibc."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    libc.mallopt(m_trim_threshold, 1 << 30)
    libc.mallopt(m_mmap_threshold, 32 << 20)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--reps", type=int, default=200, help="calls per round of each piece (5 rounds)")
    args = ap.parse_args()
    if min(args.width, args.height, args.reps) < 1:
        ap.error("--width, --height and --reps must be at least 1")
    pin_allocator()
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (args.height, args.width, 3), dtype=np.uint8)
    load = os.getloadavg()[0]
    print(f"frame {args.width}x{args.height}x3 uint8 = {image.nbytes / 1e6:.2f} MB; load average {load:.1f}")
    link = Link()
    try:
        with TemporaryDirectory() as tmp:
            spool = Spool(Path(tmp) / "spool", int(1e9))
            for algorithm in codec.CHECKSUM_ALGORITHMS:
                rows = agent_rows(link, image, spool, algorithm, args.reps)
                rows += host_rows(link, image, spool, algorithm, args.reps)
                print_rows(f"checksum {algorithm}", rows)
    finally:
        link.close()
    print(f"\nChecksum packages on this frame ({image.nbytes / 1e6:.2f} MB), CPU µs and GB/s")
    print(f"  {'package':<44} {'warm':>8} {'GB/s':>6} {'memory':>8} {'GB/s':>6}")
    for name, warm, cold in checksum_rows(image, args.reps):
        print(
            f"  {name:<44} {warm:>8.1f} {image.nbytes / warm / 1e3:>6.1f} {cold:>8.1f} {image.nbytes / cold / 1e3:>6.1f}"
        )
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
