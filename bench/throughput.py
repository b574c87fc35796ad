"""Frame throughput and spool rate, each against its own limit measured in the same run.

    python bench/throughput.py [--frames 200] [--rounds 5] [--width 1280 --height 720]

Two Zenoh sessions on loopback TCP (as agent and host are on a real rig). Every figure is the median of
``--rounds`` interleaved rounds (baseline, then ours, then the next round), because the machine is shared.

Ratios are medians over the rounds of (rate / the baseline's rate in the same round). The frame path is
also measured per CPU second of the process (all threads), which a loaded machine disturbs far less
than wall-clock rates; its goal is judged on that ratio.

Frame path (goal >= 0.95 of the baseline):
- limit: plain ``put`` of one bytes object again and again (no per-frame work at all);
- baseline: what a raw Zenoh program does per new frame: ``ndarray.tobytes()`` and ``put``, and a
  subscriber that only takes the bytes;
- ours: the agent's frame path (``FramePublisher.prepare``: grab buffer as payload without a copy,
  checksum, metadata) and ``send``, with a host that parses the metadata, verifies the checksum
  (``codec.verify``, the algorithm the metadata names) and decodes the array. The goal row uses
  ``[publish] checksum = "xxh3_64"``; the default CRC-32C rows beside it show what that buys, and
  "host no check" what verifying costs at all; PNG (compression 1, the default for Wi-Fi links) on
  fewer frames.

Spool (goal >= 0.8 of the disk's limit), colour (HxWx3 uint8) + depth (HxW uint16) frame sets:
- limit: the disk's own fsynced sequential write rate, a plain ``write`` + ``fsync`` loop of the same
  sizes into one file in the same folder (and, for reference, the same loop with one fsync per set);
- ours: ``Spool.put_set`` (one file per frame, preallocated, one folder fsync per set), acknowledged
  (deleted) between rounds.

Full step: spool + publish + host decode, raw, against the frame-path baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import statistics
import sys
import tempfile
import threading
import time
import zlib
from collections.abc import Callable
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


def photo_like(width: int, height: int, seed: int = 0) -> np.ndarray:
    """Smooth + texture: PNG on pure noise would be unrealistically slow."""
    import cv2

    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (height // 8, width // 8, 3), dtype=np.uint8)
    image = cv2.resize(base, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.clip(image.astype(np.int16) + rng.integers(-6, 6, image.shape), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------- the host side
def _verify(payload: bytes, meta: dict) -> bool:
    if hasattr(codec, "verify"):
        return codec.verify(payload, meta)
    return codec.checksum(payload) == meta["checksum"]  # before issue 21: CRC-32C only


def consume(sub, n: int, decode: bool, verify: bool, result: dict) -> None:
    got = 0
    while got < n:
        sample = recv_timeout(sub.handler, 10.0)
        if sample is None:
            break
        payload = sample.payload.to_bytes()
        if not decode:
            np.frombuffer(payload, np.uint8)
        else:
            meta = json.loads(sample.attachment.to_bytes())
            if verify and not _verify(payload, meta):
                raise SystemExit("checksum mismatch")
            img = codec.decode(payload, meta["encoding"], meta["dtype"], meta["shape"])
            assert img.shape == tuple(meta["shape"])
        got += 1
    result["got"] = got
    result["end"] = time.perf_counter()
    result["cpu_end"] = time.process_time()


def measure(
    host, key: str, n: int, send: Callable[[int], None], decode: bool, verify: bool = True
) -> tuple[float, float]:
    """(frames per wall second, frames per CPU second of the whole process: agent, Zenoh and host
    threads) from the first send to the last frame the host took (and checked)."""
    # a bounded FIFO, not a ring: a ring drops the oldest sample whenever the host thread is starved
    # (a loaded machine), which ends the round; a full FIFO holds Zenoh's receiver back instead, and
    # that back-pressure reaches the agent's BLOCK puts (or, for the SHM rows, its pool)
    sub = host.declare_subscriber(key, zenoh.handlers.FifoChannel(16))
    time.sleep(0.3)  # let the subscription propagate
    result: dict = {}
    thread = threading.Thread(target=consume, args=(sub, n, decode, verify, result), daemon=True)
    thread.start()
    start, cpu_start = time.perf_counter(), time.process_time()
    for i in range(n):
        send(i)
    thread.join(60)
    sub.undeclare()
    if result.get("got") != n:
        raise SystemExit(f"{key}: the host took {result.get('got')} of {n} frames")
    return n / (result["end"] - start), n / max(result["cpu_end"] - cpu_start, 1e-9)


# ------------------------------------------------------------------------------------- frame path
def _grab_buffer(shape, dtype) -> np.ndarray:
    make = getattr(codec, "grab_buffer", None)  # absent before issue 21 (for the before figures)
    return make(shape, dtype) if make else np.zeros(shape, dtype)


def _prepare(publisher: FramePublisher, run, step, fs: FrameSet) -> list:
    if hasattr(publisher, "prepare"):
        return publisher.prepare(run, step, fs, {})
    items = []  # an older publisher: the same steps inline
    for stream, frame in fs.frames.items():
        encoding = codec.choose_encoding(frame.image, publisher.publish_cfg.frame_encoding)
        payload = codec.encode(frame.image, encoding, 1)
        meta = publisher.build_meta(run, step, fs, stream, frame.image, encoding, {})
        meta["checksum"] = codec.checksum(payload)
        items.append((meta, payload))
    return items


def _publisher(agent, keys: Keys, spool: Spool, encoding: str, checksum: str = "crc32c") -> FramePublisher:
    cfg = SimpleNamespace(
        frame_encoding=encoding,
        checksum=checksum,
        png_compression=1,
        preview_width=320,
        preview_quality=70,
        preview_max_fps=0.001,
    )
    return FramePublisher(agent, keys, spool, cfg)


def _run(name: str, frames: int) -> SimpleNamespace:
    return SimpleNamespace(run_id=name, plan_name="bench", steps=[0] * frames, expected_frames=frames)


def frame_path_senders(agent, keys: Keys, spool: Spool, image: np.ndarray, frames: int) -> dict:
    """name -> (key, frames, send(i), decode, verify); the grab buffer stands for the camera's frame."""
    grabbed = _grab_buffer(image.shape, image.dtype)
    grabbed[...] = image  # the camera's own work (the grab), the same in every path, not timed
    raw_pub = agent.declare_publisher("bench/raw", congestion_control=zenoh.CongestionControl.BLOCK)
    once = image.tobytes()
    ours = {enc: _publisher(agent, keys, spool, enc) for enc in ("raw", "png")}
    ours["xxh3"] = _publisher(agent, keys, spool, "raw", "xxh3_64")
    runs = {enc: _run(f"bench-{enc}", frames) for enc in ("raw", "png", "xxh3")}

    def our_send(enc: str) -> Callable[[int], None]:
        def send(i: int) -> None:
            fs = FrameSet("cam0", f"t{i}", {"color": Frame("color", grabbed, time.time_ns(), i)}, {})
            publisher = ours[enc]
            for meta, payload in _prepare(publisher, runs[enc], SimpleNamespace(index=i), fs):
                publisher.send(meta, payload)

        return send

    def full(i: int) -> None:
        fs = FrameSet("cam0", f"f{i}", {"color": Frame("color", grabbed, time.time_ns(), i)}, {})
        ours["raw"].publish_frameset(runs["raw"], SimpleNamespace(index=10_000_000 + i), fs, {})
        ours["raw"].spool.ack(ours["raw"].spool.frame_ids())

    frames_key = f"{keys.base}/frames/**"
    shm_put = _shm_putter(image.nbytes)
    shm_raw = agent.declare_publisher("bench/raw-shm", congestion_control=zenoh.CongestionControl.BLOCK)

    def ours_shm(i: int) -> None:
        fs = FrameSet("cam0", f"s{i}", {"shm": Frame("shm", grabbed, time.time_ns(), i)}, {})
        publisher = ours["xxh3"]
        for meta, payload in _prepare(publisher, runs["xxh3"], SimpleNamespace(index=i), fs):
            meta = {**meta, "publish_ns": time.time_ns()}
            key = publisher.keys.frames(meta["camera"], meta["stream"])
            attachment = json.dumps(meta, separators=(",", ":"), default=str).encode()
            shm_put(publisher._publisher(key), payload, attachment)

    senders = {
        "limit: raw zenoh, one bytes object re-put": ("bench/raw", frames, lambda i: raw_pub.put(once), 0, 0),
        "baseline: raw zenoh, tobytes + put": (
            "bench/raw",
            frames,
            lambda i: raw_pub.put(image.tobytes()),
            0,
            0,
        ),
        GOAL_ROW: (frames_key, frames, our_send("xxh3"), 1, 1),
        "ours: frame path raw, crc32c, host verifies": (frames_key, frames, our_send("raw"), 1, 1),
        "ours: frame path raw, crc32c, host no check": (frames_key, frames, our_send("raw"), 1, 0),
        "ours: spool (fsync) + publish + decode": (frames_key, min(frames, 40), full, 1, 1),
        "ours: frame path png, host verifies CRC": (frames_key, min(frames, 20), our_send("png"), 1, 1),
    }
    if shm_put is not None:
        senders[SHM_RAW] = ("bench/raw-shm", frames, lambda i: shm_put(shm_raw, once, None), 0, 0)
        senders[SHM_OURS] = (f"{keys.base}/frames/cam0/shm", frames, ours_shm, 1, 1)
    closers = [p.close for p in ours.values()] + [raw_pub.undeclare, shm_raw.undeclare]
    return {"senders": senders, "close": closers}


SHM_RAW = "same machine only: raw zenoh, payload in SHM"
SHM_OURS = "same machine only: ours xxh3_64, payload in SHM"


def _shm_putter(size: int):
    """put(publisher, payload, attachment) through a Zenoh shared-memory buffer, or None where this
    zenoh-python has no SHM. zenoh-python 1.10's ``ZShmMut`` is writable only by ``__setitem__`` from a
    bytes/bytearray (no buffer protocol: neither a grab nor a checksum can work in it), so the payload
    is copied in once, as ``ZBytes`` copies it; what SHM removes is the transport's copies, and only
    between sessions on one machine (a rig's host is across a network, where Zenoh sends the bytes)."""
    try:
        from zenoh import shm
    except ImportError:
        return None
    provider = shm.ShmProvider.default_backend(size * 40)  # the host's ring holds 16 in flight
    policy = shm.BlockOn(shm.GarbageCollect())  # waits for the host to drop a sample (measure() bounds it)

    def put(publisher, payload, attachment) -> None:
        buffer = provider.alloc(size, policy)
        buffer[0:size] = payload
        publisher.put(zenoh.ZBytes(buffer), attachment=attachment)

    return put


def bench_frame_path(args, image: np.ndarray, tmp: Path) -> list[tuple[str, float, float]]:
    port = free_port()
    agent = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"], [], False))
    host = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    time.sleep(0.5)
    spool = Spool(tmp / "spool-frame-path", int(50e9))
    made = frame_path_senders(agent, Keys("bench", "rig"), spool, image, args.frames)
    rates: dict[str, list[float]] = {name: [] for name in made["senders"]}
    per_cpu: dict[str, list[float]] = {name: [] for name in made["senders"]}
    order = list(made["senders"])
    rng = random.Random(0)
    try:
        for _ in range(args.rounds):
            rng.shuffle(order)  # no path always runs right after the slow PNG one
            for name in order:
                key, n, send, decode, verify = made["senders"][name]
                wall, cpu = measure(host, key, n, send, bool(decode), bool(verify))
                rates[name].append(wall)
                per_cpu[name].append(cpu)
    finally:
        for close in made["close"]:
            close()
        agent.close()
        host.close()
    wall = ratio_rows(rates, BASELINE)
    cpu = ratio_rows(per_cpu, BASELINE)
    return [(*w, c[1], c[2]) for w, c in zip(wall, cpu, strict=True)]


BASELINE = "baseline: raw zenoh, tobytes + put"
GOAL_ROW = "ours: frame path raw, xxh3_64, host verifies"


def ratio_rows(rates: dict[str, list[float]], baseline: str) -> list[tuple[str, float, float]]:
    """(name, median rate, median over rounds of rate / that round's baseline rate)."""
    base = rates[baseline]
    return [
        (name, statistics.median(r), statistics.median(x / b for x, b in zip(r, base, strict=True)))
        for name, r in rates.items()
    ]


# ------------------------------------------------------------------------------------- profile
def _cpu_ms(run: Callable[[], object], repeat: int = 40, rounds: int = 5) -> float:
    """Best over ``rounds`` of the mean CPU milliseconds of ``run``."""
    best = float("inf")
    for _ in range(rounds):
        start = time.process_time()
        for _ in range(repeat):
            run()
        best = min(best, (time.process_time() - start) / repeat)
    return best * 1e3


def profile_frame(image: np.ndarray) -> list[tuple[str, float]]:
    """CPU milliseconds of each piece of work a frame costs on its way, on this frame: where the gap
    between the baseline and ours goes. A CRC-32C pass costs as much as a copy of the frame (both
    are bound by memory bandwidth), so a checksum on each side is what ours pays beyond the baseline."""
    grabbed = _grab_buffer(image.shape, image.dtype)
    grabbed[...] = image
    payload = codec.raw_payload(grabbed)
    once = image.tobytes()
    session = zenoh.open(zenoh_config("peer", [], [], False))
    try:
        publisher = session.declare_publisher("bench/profile")
        carried = zenoh.ZBytes(once)
        rows = [
            ("copy: ndarray.tobytes (baseline agent)", _cpu_ms(image.tobytes)),
            ("copy: zenoh put, no subscriber (both)", _cpu_ms(lambda: publisher.put(once))),
            ("copy: ZBytes.to_bytes (both hosts)", _cpu_ms(carried.to_bytes)),
            ("CRC-32C of the payload (crc32c, each side)", _cpu_ms(lambda: codec.checksum(payload))),
            ("XXH3-64 of the payload (xxh3_64, each side)", _cpu_ms(lambda: _xxh3(payload))),
            ("zlib CRC-32 of the payload (before issue 21)", _cpu_ms(lambda: zlib.crc32(payload), 10)),
            *_python_rows(session, grabbed, payload),
        ]
        publisher.undeclare()
    finally:
        session.close()
    return rows


def _python_rows(session, grabbed: np.ndarray, payload) -> list[tuple[str, float]]:
    """The frame path's own Python work per frame, without any pass over the payload."""
    with tempfile.TemporaryDirectory() as tmp:
        publisher = _publisher(session, Keys("bench", "rig"), Spool(Path(tmp) / "s", int(1e9)), "raw")
        fs = FrameSet("cam0", "p", {"color": Frame("color", grabbed, time.time_ns(), 0)}, {})
        run, step = _run("profile", 10), SimpleNamespace(index=0)
        meta = publisher.build_meta(run, step, fs, "color", grabbed, codec.RAW, {})
        meta["checksum"] = codec.checksum(payload)
        attachment = json.dumps(meta, separators=(",", ":"), default=str).encode()
        carried = bytes(payload)

        def agent_side() -> None:
            built = publisher.build_meta(run, step, fs, "color", grabbed, codec.RAW, {})
            codec.encode(grabbed, codec.RAW)
            json.dumps({**built, "publish_ns": 0}, separators=(",", ":"), default=str).encode()

        def host_side() -> None:
            got = json.loads(attachment)
            codec.decode(carried, got["encoding"], got["dtype"], got["shape"])

        rows = [
            ("python: agent metadata + payload + JSON", _cpu_ms(agent_side, 400)),
            ("python: host JSON + decode (no copy)", _cpu_ms(host_side, 400)),
        ]
        publisher.close()
    return rows


def print_bounds(profile: dict[str, float], frames: list[tuple] | None) -> None:
    """The best ratio any frame path can reach with zenoh-python 1.10's API: the baseline's CPU per
    frame, minus the one copy ours avoids (tobytes), plus a checksum pass on each side and our own
    Python work (ZBytes has no buffer protocol, so no checksum can ride on Zenoh's copies)."""
    if not frames:
        return
    base_ms = 1e3 / next(row[3] for row in frames if row[0] == BASELINE)
    python_ms = sum(ms for name, ms in profile.items() if name.startswith("python:"))
    tobytes_ms = profile["copy: ndarray.tobytes (baseline agent)"]
    print(f"\nBest reachable ratio per CPU second (baseline {base_ms:.3f} ms CPU a frame in this run)")
    for label, key in (("crc32c", "CRC-32C"), ("xxh3_64", "XXH3-64")):
        pass_ms = next(ms for name, ms in profile.items() if name.startswith(key))
        ours_ms = base_ms - tobytes_ms + 2 * pass_ms + python_ms
        print(
            f"  {label:8s}: {base_ms:.3f} - {tobytes_ms:.3f} (tobytes) + 2 x {pass_ms:.3f} (checksum)"
            f" + {python_ms:.3f} (python) = {ours_ms:.3f} ms -> at best {base_ms / ours_ms:.3f}"
        )


def _xxh3(payload) -> str:
    import xxhash  # noqa: PLC0415 (an optional figure before issue 21 made it a dependency)

    return f"{xxhash.xxh3_64_intdigest(payload):016x}"


def print_profile(rows: list[tuple[str, float]]) -> None:
    print("\nWhere a frame's CPU goes (ms per frame, best of 5 rounds)")
    for name, ms in rows:
        print(f"  {name:<46} {ms:>7.3f}")


# ------------------------------------------------------------------------------------- spool
def frame_set_items(image: np.ndarray, run_id: str, step: int) -> list[tuple[dict, bytes | bytearray]]:
    depth = _grab_buffer(image.shape[:2], np.uint16)
    depth[...] = image[..., 0].astype(np.uint16) * 7
    colour = _grab_buffer(image.shape, np.uint8)
    colour[...] = image
    items = []
    for stream, arr in (("color", colour), ("depth", depth)):
        payload = codec.encode(arr, codec.RAW)
        meta = {
            "frame_id": f"{run_id}:{step}:cam0:{stream}",
            "run_id": run_id,
            "step": step,
            "camera": "cam0",
            "stream": stream,
            "checksum": codec.checksum(payload),
        }
        items.append((meta, payload))
    return items


def disk_limit(
    folder: Path, sets: list[list[tuple[dict, bytes | bytearray]]], per_set: bool = False
) -> float:
    """Frame sets/s of a plain write + fsync loop of the same sizes into one file: an fsync after
    every frame, or with ``per_set`` after the frames of each set (as the spool flushes)."""
    path = folder / "disk-limit.bin"
    start = time.perf_counter()
    with open(path, "wb", buffering=0) as fh:
        for items in sets:
            for _, payload in items:
                fh.write(payload)
                if not per_set:
                    os.fsync(fh.fileno())
            if per_set:
                os.fsync(fh.fileno())
    rate = len(sets) / (time.perf_counter() - start)
    path.unlink()
    return rate


def spool_rate(spool: Spool, sets: list[list[tuple[dict, bytes | bytearray]]]) -> float:
    put_set = getattr(spool, "put_set", None)
    start = time.perf_counter()
    for items in sets:
        if put_set is not None:
            put_set(items)
        else:  # an older spool: one frame at a time
            for meta, payload in items:
                spool.put(meta, payload)
    rate = len(sets) / (time.perf_counter() - start)
    spool.ack(spool.frame_ids())
    return rate


def bench_spool(args, image: np.ndarray, tmp: Path) -> list[tuple[str, float, float]]:
    spool = Spool(tmp / "spool", int(50e9))
    n_sets = max(args.frames // 4, 10)
    rates: dict[str, list[float]] = {LIMIT: [], LIMIT_PER_SET: [], OURS_SPOOL: []}
    for r in range(args.rounds):
        sets = [frame_set_items(image, f"spool-{r}", i) for i in range(n_sets)]
        runs = [
            (LIMIT, lambda sets=sets: disk_limit(tmp, sets)),
            (LIMIT_PER_SET, lambda sets=sets: disk_limit(tmp, sets, per_set=True)),
            (OURS_SPOOL, lambda sets=sets: spool_rate(spool, sets)),
        ]
        for name, run in runs[r % 3 :] + runs[: r % 3]:  # rotate who goes first (writeback, cache)
            rates[name].append(run())
    return ratio_rows(rates, LIMIT)


LIMIT = "limit: disk write + fsync loop, same sizes"
LIMIT_PER_SET = "  the same, one fsync per frame set"
OURS_SPOOL = "ours: Spool.put_set, colour + depth"


def print_table(title: str, unit: str, mb: float, rows: list[tuple], goal: float) -> None:
    """Rows (name, rate, ratio[, per CPU-s, ratio per CPU-s]); the goal is judged on the ratio per
    CPU second when there is one: on a machine loaded past its cores, wall-clock rates follow the
    neighbours, while the CPU a frame costs is what bounds the rate on an idle board."""
    print(f"\n{title}")
    cpu = len(rows[0]) > 3
    extra = f" {'per CPU-s':>10} {'ratio':>6}" if cpu else ""
    print(f"{'path':<46} {unit:>9} {'MB/s':>8} {'ratio':>6}{extra}")
    for name, rate, ratio, *per_cpu in rows:
        tail = f" {per_cpu[0]:>10.1f} {per_cpu[1]:>6.2f}" if per_cpu else ""
        print(f"{name:<46} {rate:>9.1f} {rate * mb:>8.1f} {ratio:>6.2f}{tail}")
    ours = next((row for row in rows if row[0] == GOAL_ROW), rows[2])
    judged = ours[4] if cpu else ours[2]
    basis = "per CPU second" if cpu else "wall clock"
    print(f"goal {ours[0]} >= {goal:.2f} of the baseline ({basis}): {'met' if judged >= goal else 'NOT met'}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--dir", type=Path, default=None, help="folder on the disk to test (default: temp)")
    ap.add_argument("--only", choices=("frames", "spool", "profile"), default=None)
    args = ap.parse_args()
    image = photo_like(args.width, args.height)
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        frames = bench_frame_path(args, image, Path(tmp)) if args.only in (None, "frames") else None
        spool = bench_spool(args, image, Path(tmp)) if args.only in (None, "spool") else None
    profile = profile_frame(image) if args.only in (None, "frames", "profile") else None
    mb = image.nbytes / 1e6
    print(
        f"frame {args.width}x{args.height}x3 uint8 = {mb:.2f} MB, {args.frames} frames, loopback TCP, "
        f"median of {args.rounds} interleaved rounds, load average {os.getloadavg()[0]:.1f}"
    )
    if frames:
        print_table("Frame path (ratio to the baseline)", "frames/s", mb, frames, 0.95)
    if profile:
        print_profile(profile)
        print_bounds(dict(profile), frames)
    if spool:
        print_table("Spool (ratio to the disk limit)", "sets/s", mb * 5 / 3, spool, 0.8)
    return 0


if __name__ == "__main__":
    sys.exit(main())
