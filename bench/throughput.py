"""Frame throughput and spool rate, each against its own limit measured in the same run.

    nice -n 5 python bench/throughput.py --only frames      # the frame-path goal: 2 min at most
    python bench/throughput.py [--frames 100] [--rounds 12] [--runs 2] [--width 1280 --height 720]

Two Zenoh sessions on loopback TCP (as agent and host are on a real rig), in one process. Every row
has its own key and subscriber, declared once. A warm-up round (not counted), then ``--rounds`` short
rounds: each measures every row once, in a shuffled order, with the baseline measured again between
every two rows (B r1 B r2 ... B), and a row's ratio is its rate over the mean of the two baselines
next to it, so a drift of the machine's speed cancels instead of landing on the rows that ran far
from one baseline. The table prints the median ratio and its spread (the interquartile range), for
``--runs`` independent runs (fresh sessions) and over all of them.

The goal is judged as the issue measures it: frames per second (wall clock), at idle. What limits the
frame rate of a raw frame link is how much of each frame's work lies on its critical path, which is
what a worker changes (a checksum that overlaps the previous frame's put costs CPU but no frames per
second); so the wall ratio is the verdict and the ratio per CPU second of the whole process (agent,
Zenoh and host threads) is printed beside it, labelled, for what the same frames cost in CPU. A wall
rate means something only on an idle machine, so the load average at the start and end and the CPU
the other processes took during the rounds (bench/machine_load.py) are printed, and on a busy
machine the verdict is withheld ("not judged: load X"): run it again when the machine is idle.

Frame path (goal >= 0.95 of the baseline, frames/s):
- limit: plain ``put`` of one bytes object again and again (no per-frame work at all);
- baseline: what a raw Zenoh program does per new frame: ``ndarray.tobytes()`` and ``put``, and a
  subscriber that only takes the bytes;
- ours: the agent's frame path as the product runs it (``FramePublisher.prepare``: grab buffer as the
  payload without a copy, checksum, metadata; ``send``: the put on the caller) and the host's receive
  path as the recorder runs it (host/frame_intake.py: metadata, payload, checksum in place), which
  then decodes the array. Rows for the default CRC-32C (the goal) and ``[publish] checksum =
  "xxh3_64"``; "host no check" is the same agent with a host that verifies nothing (what verifying
  costs at all); "the same, threaded" is the crc32c path with the put on a sender thread and the check
  on a worker one frame ahead (``FramePublisher(send_queue=4)``, ``FrameIntake(workers=1)``), which
  the product does not use by default: at idle on 2 cores it kept 0.85 of the baseline against the
  serial path's 0.96 (the hand-overs cost more than the overlap gains); PNG on a few frames.

Spool (goal >= 0.8 of the disk's limit), colour (HxWx3 uint8) + depth (HxW uint16) frame sets:
- limit: the disk's own fsynced sequential write rate, a plain ``write`` + ``fsync`` loop of the same
  sizes into one file in the same folder (and, for reference, the same loop with one fsync per set);
- ours: ``Spool.put_set`` (one file per frame, preallocated, one folder fsync per set), acknowledged
  (deleted) between rounds.

Full step: spool + publish + host decode, raw, against the frame-path baseline.
"""

from __future__ import annotations

import argparse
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
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent import codec, meta_json  # noqa: E402
from agent.bus import Keys, recv_timeout, zenoh_config  # noqa: E402
from agent.capture.spool import Spool  # noqa: E402
from agent.drivers.base import Frame, FrameSet  # noqa: E402
from agent.publisher import FramePublisher  # noqa: E402
from bench import thread_cpu  # noqa: E402
from bench.frame_profile import cpu_us  # noqa: E402
from bench.machine_load import LoadReport, MachineLoad  # noqa: E402

try:  # the host's receive path (absent before issue 21's worker: the "before" figures inline it)
    from host.frame_intake import FrameIntake, receive_lane
except ImportError:  # pragma: no cover
    FrameIntake = receive_lane = None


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
# what a row's host does with a frame: take the bytes; the product's lane; check inline; no check
PLAIN, CHECKED, INLINE, UNCHECKED = "plain", "checked", "inline", "unchecked"


def _decode(meta: dict, payload) -> None:
    img = codec.decode(payload, meta["encoding"], meta["dtype"], meta["shape"])
    assert img.shape == tuple(meta["shape"])


def consume_plain(sub, n: int, host: str, result: dict, stop: threading.Event) -> None:
    """The baseline's subscriber (takes the bytes), or ours without a check ("host no check"), or,
    before host/frame_intake.py existed, ours with the check inline."""
    got = 0
    while got < n and not stop.is_set():
        sample = recv_timeout(sub.handler, 0.2)
        if sample is None:
            continue
        payload = sample.payload.to_bytes()
        if host == PLAIN:
            np.frombuffer(payload, np.uint8)
        else:
            meta = meta_json.loads(sample.attachment.to_bytes())
            if host in (CHECKED, INLINE) and not codec.verify(payload, meta):
                result["error"] = "checksum mismatch"
                return
            _decode(meta, payload)
        got += 1
    _done(result, got)


def _done(result: dict, got: int) -> None:
    """The consumer's own clock at its last frame (a thread join would add the scheduler's delay)."""
    result["got"], result["end"], result["cpu_end"] = got, time.perf_counter(), time.process_time()
    result["threads"] = thread_cpu.snapshot()  # while this thread is still alive


def consume_product(sub, n: int, intake, result: dict, stop: threading.Event) -> None:
    """The recorder's receive path (``receive_lane``: one frame ahead, checksum on the intake's
    worker), then the decode a consumer does; the recorder writes files where this decodes."""
    got = [0]

    def handle(frame) -> None:
        if not frame.matches():
            result["error"] = "checksum mismatch"
            stop.set()
            return
        _decode(frame.meta, frame.payload)
        got[0] += 1

    def refuse(sample, exc: Exception) -> None:
        result["error"] = f"frame refused: {exc}"
        stop.set()

    receive_lane(sub.handler, intake, handle, refuse, stop, poll_s=0.2, until=lambda: got[0] >= n)
    _done(result, got[0])


@dataclass
class Row:
    key: str
    frames: int
    send: Callable[[int], None]
    host: str  # PLAIN, CHECKED or UNCHECKED
    sub: object = None


def measure(
    row: Row, intakes: dict, n: int | None = None, threads: dict | None = None
) -> tuple[float, float]:
    """(frames per wall second, frames per CPU second of the whole process: agent, Zenoh and host
    threads) from the first send to the last frame the host took (and checked). ``threads``: CPU
    seconds by thread group are added to it."""
    n = row.frames if n is None else n
    result: dict = {}
    stop = threading.Event()
    intake = intakes.get(row.host)  # the product's receive path (None before host/frame_intake.py)
    if intake is not None:
        target, args = consume_product, (row.sub, n, intake, result, stop)
    else:
        target, args = consume_plain, (row.sub, n, row.host, result, stop)
    thread = threading.Thread(target=target, args=args, name="host-lane", daemon=True)
    before = thread_cpu.snapshot()
    thread.start()
    start, cpu_start = time.perf_counter(), time.process_time()
    for i in range(n):
        row.send(i)
    thread.join(60)
    stop.set()
    if result.get("got") != n:
        raise SystemExit(
            f"{row.key}: the host took {result.get('got')} of {n} frames {result.get('error', '')}"
        )
    if threads is not None:
        for group, cpu in thread_cpu.spent(before, result["threads"]).items():
            threads[group] = threads.get(group, 0.0) + cpu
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


def _publisher(
    agent, keys: Keys, spool: Spool, encoding: str, checksum: str = "crc32c", threaded: bool = False
) -> FramePublisher:
    cfg = SimpleNamespace(
        frame_encoding=encoding,
        checksum=checksum,
        png_compression=1,
        preview_width=320,
        preview_quality=70,
        preview_max_fps=0.001,
    )
    if threaded:  # the product's default is the put on the caller (agent.publisher.SEND_QUEUE_FRAMES)
        return FramePublisher(agent, keys, spool, cfg, send_queue=4)
    return FramePublisher(agent, keys, spool, cfg)


def _run(name: str, frames: int) -> SimpleNamespace:
    return SimpleNamespace(run_id=name, plan_name="bench", steps=[0] * frames, expected_frames=frames)


LIMIT_ROW = "limit: raw zenoh, one bytes object re-put"
BASELINE = "baseline: raw zenoh, tobytes + put"
GOAL_ROW = "ours: frame path raw, crc32c, host verifies"
XXH3_ROW = "ours: frame path raw, xxh3_64, host verifies"
NO_CHECK_ROW = "ours: frame path raw, crc32c, host no check"
THREADED_ROW = "  the same, threaded: put on a sender, check on a worker"  # what the threads would buy
FULL_ROW = "ours: spool (fsync) + publish + decode"
PNG_ROW = "ours: frame path png, host verifies CRC"
SHM_RAW = "same machine only: raw zenoh, payload in SHM"
SHM_OURS = "same machine only: ours xxh3_64, payload in SHM"
ROW_ORDER = (
    LIMIT_ROW,
    BASELINE,
    GOAL_ROW,
    THREADED_ROW,
    XXH3_ROW,
    NO_CHECK_ROW,
    FULL_ROW,
    PNG_ROW,
    SHM_RAW,
    SHM_OURS,
)
JUDGED = (GOAL_ROW, XXH3_ROW)  # the default checksum is the goal; xxh3_64 judged beside it


class FramePathRows:
    """Every row's sender and host, each on its own key (subscribers declared once, up front);
    the grab buffer stands for the camera's frame."""

    def __init__(self, agent, host, spool: Spool, image: np.ndarray, frames: int):
        self.agent, self.host = agent, host
        self.grabbed = _grab_buffer(image.shape, image.dtype)
        self.grabbed[...] = image  # the camera's own work (the grab), the same in every path, not timed
        self.image, self.once = image, image.tobytes()
        self.publishers: dict[str, FramePublisher] = {}
        self.raw_pubs: list = []
        self.rows: dict[str, Row] = {}
        self._raw_rows(frames)
        self._our_rows(spool, frames)
        self._shm_rows(frames)
        for row in self.rows.values():
            # a bounded FIFO, not a ring: a ring drops the oldest sample whenever the host thread is
            # starved (a loaded machine), which ends the round; a full FIFO holds Zenoh's receiver back
            # instead, and that back-pressure reaches the agent's BLOCK puts (or the SHM rows' pool)
            row.sub = host.declare_subscriber(row.key, zenoh.handlers.FifoChannel(16))
        time.sleep(0.5)  # let the subscriptions propagate

    def _raw_pub(self, key: str):
        pub = self.agent.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        self.raw_pubs.append(pub)
        return pub

    def _raw_rows(self, frames: int) -> None:
        limit, base = self._raw_pub("bench/limit"), self._raw_pub("bench/baseline")
        self.rows[LIMIT_ROW] = Row("bench/limit", frames, lambda i: limit.put(self.once), PLAIN)
        self.rows[BASELINE] = Row("bench/baseline", frames, lambda i: base.put(self.image.tobytes()), PLAIN)

    def _ours(self, name: str, spool: Spool, encoding: str, checksum: str, frames: int, host: str) -> None:
        rig = f"row{len(self.publishers)}"
        threaded = host == CHECKED
        publisher = _publisher(self.agent, Keys("bench", rig), spool, encoding, checksum, threaded)
        self.publishers[name] = publisher
        run = _run(f"bench-{rig}", frames)

        def send(i: int) -> None:
            fs = FrameSet("cam0", f"t{i}", {"color": Frame("color", self.grabbed, time.time_ns(), i)}, {})
            for meta, payload in _prepare(publisher, run, SimpleNamespace(index=i), fs):
                publisher.send(meta, payload)

        self.rows[name] = Row(f"bench/{rig}/frames/**", frames, send, host)

    def _our_rows(self, spool: Spool, frames: int) -> None:
        self._ours(GOAL_ROW, spool, "raw", "crc32c", frames, INLINE)
        self._ours(XXH3_ROW, spool, "raw", "xxh3_64", frames, INLINE)
        self._ours(NO_CHECK_ROW, spool, "raw", "crc32c", frames, UNCHECKED)
        self._ours(THREADED_ROW, spool, "raw", "crc32c", frames, CHECKED)
        self._ours(PNG_ROW, spool, "png", "crc32c", min(frames, 4), INLINE)
        self._ours(FULL_ROW, spool, "raw", "crc32c", min(frames, 40), INLINE)
        publisher, run = self.publishers[FULL_ROW], _run("bench-full", frames)

        def full(i: int) -> None:
            fs = FrameSet("cam0", f"f{i}", {"color": Frame("color", self.grabbed, time.time_ns(), i)}, {})
            publisher.publish_frameset(run, SimpleNamespace(index=10_000_000 + i), fs, {})
            publisher.spool.ack(publisher.spool.frame_ids())

        self.rows[FULL_ROW].send = full

    def _shm_rows(self, frames: int) -> None:
        shm_put = _shm_putter(self.image.nbytes)
        if shm_put is None:
            return
        shm_raw = self._raw_pub("bench/shm")
        self.rows[SHM_RAW] = Row("bench/shm", frames, lambda i: shm_put(shm_raw, self.once, None), PLAIN)
        self._ours(SHM_OURS, None, "raw", "xxh3_64", frames, CHECKED)
        publisher, run = self.publishers[SHM_OURS], _run("bench-shm", frames)

        def ours_shm(i: int) -> None:  # the product's prepare, then the payload through SHM
            fs = FrameSet("cam0", f"s{i}", {"color": Frame("color", self.grabbed, time.time_ns(), i)}, {})
            for meta, payload in _prepare(publisher, run, SimpleNamespace(index=i), fs):
                meta = {**meta, "publish_ns": time.time_ns()}
                key = publisher.keys.frames(meta["camera"], meta["stream"])
                attachment = meta_json.dumps(meta)
                shm_put(publisher._publisher(key), payload, attachment)

        self.rows[SHM_OURS].send = ours_shm

    def close(self) -> None:
        for row in self.rows.values():
            row.sub.undeclare()
        for publisher in self.publishers.values():
            publisher.close()
        for pub in self.raw_pubs:
            pub.undeclare()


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
    provider = shm.ShmProvider.default_backend(size * 40)  # the host's FIFO holds 16 in flight
    policy = shm.BlockOn(shm.GarbageCollect())  # waits for the host to drop a sample (measure() bounds it)

    def put(publisher, payload, attachment) -> None:
        buffer = provider.alloc(size, policy)
        buffer[0:size] = payload
        publisher.put(zenoh.ZBytes(buffer), attachment=attachment)

    return put


@dataclass
class FrameRun:
    wall: dict[str, list[float]]  # row -> its rate (frames per wall second) in each measurement
    cpu: dict[str, list[float]]  # row -> frames per CPU second of the process
    wall_ratio: dict[str, list[float]]  # row -> its rate over the baselines measured next to it
    cpu_ratio: dict[str, list[float]]
    load: LoadReport
    threads: dict[str, dict[str, float]]  # row -> thread group -> CPU seconds over the rounds

    def add(self, name: str, rates: tuple[float, float], ratio: tuple[float, float] = (1.0, 1.0)) -> None:
        for series, value in zip(
            (self.wall, self.cpu, self.wall_ratio, self.cpu_ratio), (*rates, *ratio), strict=True
        ):
            series.setdefault(name, []).append(value)

    def extend(self, other: FrameRun) -> None:
        for mine, theirs in zip(
            (self.wall, self.cpu, self.wall_ratio, self.cpu_ratio),
            (other.wall, other.cpu, other.wall_ratio, other.cpu_ratio),
            strict=True,
        ):
            for name, values in theirs.items():
                mine.setdefault(name, []).extend(values)
        for name, groups in other.threads.items():
            for group, cpu in groups.items():
                self.threads.setdefault(name, {})[group] = self.threads.get(name, {}).get(group, 0.0) + cpu


def adjacent_ratio(rate: float, before: float, after: float) -> float:
    """A row's rate over the mean of the baseline measured just before it and just after it: a drift
    of the machine's speed during the round cancels out (to first order) instead of landing on
    whichever rows ran far from the round's one baseline."""
    return rate / (0.5 * (before + after))


def _rounds(made: FramePathRows, intake: dict, rounds: int, run: FrameRun) -> None:
    """Each round: the baseline, then every other row in a shuffled order, each followed by the
    baseline again (B r1 B r2 B ... rk B)."""
    base = made.rows[BASELINE]
    order = [name for name in made.rows if name != BASELINE]
    rng = random.Random(0)
    for _ in range(rounds):
        rng.shuffle(order)  # no path always runs right after the slow PNG one
        before = measure(base, intake, threads=run.threads.setdefault(BASELINE, {}))
        run.add(BASELINE, before)
        for name in order:
            rates = measure(made.rows[name], intake, threads=run.threads.setdefault(name, {}))
            after = measure(base, intake, threads=run.threads[BASELINE])
            run.add(BASELINE, after)
            ratio = tuple(adjacent_ratio(r, b, a) for r, b, a in zip(rates, before, after, strict=True))
            run.add(name, rates, ratio)
            before = after


def bench_frame_path(args, image: np.ndarray, tmp: Path) -> FrameRun:
    port = free_port()
    agent = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"], [], False))
    host = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    # the recorder's intake (every check in place), and the same with a check worker (the threaded row)
    intake = {CHECKED: FrameIntake(), INLINE: FrameIntake(workers=0)} if FrameIntake is not None else {}
    time.sleep(0.5)
    made = FramePathRows(agent, host, Spool(tmp / "spool-frame-path", int(50e9)), image, args.frames)
    run = FrameRun({}, {}, {}, {}, None, {})
    try:
        for row in made.rows.values():  # warm-up: first frames pay for allocations and routes
            measure(row, intake, min(row.frames, 20))
        with MachineLoad() as load:
            _rounds(made, intake, args.rounds, run)
        run.load = load.report
    finally:
        made.close()
        for each in intake.values():
            each.close()
        agent.close()
        host.close()
    return run


def ratios(rates: dict[str, list[float]], baseline: str) -> dict[str, list[float]]:
    """Per row, its rate over the baseline's rate in the same round, round by round (the spool)."""
    base = rates[baseline]
    return {name: [x / b for x, b in zip(r, base, strict=True)] for name, r in rates.items()}


def spread(values: list[float]) -> tuple[float, float, float]:
    """(median, first quartile, third quartile)."""
    if len(values) < 2:
        return values[0], values[0], values[0]
    q1, q2, q3 = statistics.quantiles(values, n=4, method="inclusive")
    return q2, q1, q3


def ratio_rows(rates: dict[str, list[float]], baseline: str) -> list[tuple[str, float, float]]:
    """(name, median rate, median over rounds of rate / that round's baseline rate)."""
    return [
        (name, statistics.median(rates[name]), statistics.median(r))
        for name, r in ratios(rates, baseline).items()
    ]


# ------------------------------------------------------------------------------------- profile
def _cpu_ms(run: Callable[[], object], repeat: int = 40, rounds: int = 5) -> float:
    """Best over ``rounds`` of the mean CPU milliseconds of ``run`` on this thread."""
    return cpu_us(run, repeat, rounds) / 1e3


def profile_frame(image: np.ndarray) -> list[tuple[str, str, float]]:
    """(thread, piece, CPU ms) of each piece of work a frame costs on its way, on this frame: where
    the gap between the baseline and ours goes, and on which thread it lies. A checksum pass costs
    about what a copy of the frame costs (both are bound by memory bandwidth)."""
    grabbed = _grab_buffer(image.shape, image.dtype)
    grabbed[...] = image
    payload = codec.raw_payload(grabbed)
    once = image.tobytes()
    session = zenoh.open(zenoh_config("peer", [], [], False))
    try:
        publisher = session.declare_publisher("bench/profile")
        carried = zenoh.ZBytes(once)
        python = _python_rows(session, grabbed, payload)
        rows = [
            (AGENT, "copy: ndarray.tobytes (baseline only)", _cpu_ms(image.tobytes)),
            (AGENT, python[0][0], python[0][1]),
            (AGENT, "CRC-32C of the payload (crc32c)", _cpu_ms(lambda: codec.checksum(payload))),
            (AGENT, "XXH3-64 of the payload (xxh3_64)", _cpu_ms(lambda: _xxh3(payload))),
            (PUT, "zenoh put (copy into ZBytes), no subscriber", _cpu_ms(lambda: publisher.put(payload))),
            (HOST, "copy: ZBytes.to_bytes (both hosts)", _cpu_ms(carried.to_bytes)),
            (HOST, python[1][0], python[1][1]),
            (OLD, "zlib CRC-32 of the payload (before issue 21)", _cpu_ms(lambda: zlib.crc32(payload), 10)),
        ]
        publisher.undeclare()
    finally:
        session.close()
    return rows


# the thread each piece runs on in ours (the host's check worker runs the agent's checksum again)
AGENT, PUT, HOST, OLD = "agent caller", "agent sender", "host lane", "reference"


def _python_rows(session, grabbed: np.ndarray, payload) -> list[tuple[str, float]]:
    """The frame path's own Python work per frame, without any pass over the payload."""
    with tempfile.TemporaryDirectory() as tmp:
        publisher = _publisher(session, Keys("bench", "rig"), Spool(Path(tmp) / "s", int(1e9)), "raw")
        fs = FrameSet("cam0", "p", {"color": Frame("color", grabbed, time.time_ns(), 0)}, {})
        run, step = _run("profile", 10), SimpleNamespace(index=0)
        meta = publisher.build_meta(run, step, fs, "color", grabbed, codec.RAW, {})
        meta["checksum"] = codec.checksum(payload)
        attachment = meta_json.dumps(meta)
        carried = bytes(payload)

        def agent_side() -> None:
            built = publisher.build_meta(run, step, fs, "color", grabbed, codec.RAW, {})
            codec.encode(grabbed, codec.RAW)
            meta_json.dumps({**built, "publish_ns": 0})

        def host_side() -> None:
            got = meta_json.loads(attachment)
            codec.decode(carried, got["encoding"], got["dtype"], got["shape"])

        rows = [
            ("python: metadata + payload + JSON", _cpu_ms(agent_side, 400)),
            ("python: JSON + decode (no copy)", _cpu_ms(host_side, 400)),
        ]
        publisher.close()
    return rows


def _xxh3(payload) -> str:
    import xxhash  # noqa: PLC0415 (an optional figure before issue 21 made it a dependency)

    return f"{xxhash.xxh3_64_intdigest(payload):016x}"


def print_profile(rows: list[tuple[str, str, float]], base_cpu_ms: float | None) -> None:
    """The pieces by thread, then what lies on each side's critical path before (one thread does
    it all, in turn) and after (the sender and the check worker take their part off it)."""
    print("\nWhere a frame's CPU goes (ms per frame, best of 5 rounds), by the thread it runs on")
    for thread, name, ms in rows:
        print(f"  {thread:<13} {name:<46} {ms:>7.3f}")
    ms = {name: value for _, name, value in rows}
    python_agent, python_host = (
        next(v for n, v in ms.items() if n.startswith(k)) for k in ("python: m", "python: J")
    )
    put, to_bytes = (
        ms["zenoh put (copy into ZBytes), no subscriber"],
        ms["copy: ZBytes.to_bytes (both hosts)"],
    )
    print("Critical path per frame (CPU ms; the put also waits for the transport, the same in every row)")
    print(f"  baseline agent: tobytes + put = {ms['copy: ndarray.tobytes (baseline only)'] + put:.3f}")
    for label, key in (
        ("crc32c", "CRC-32C of the payload (crc32c)"),
        ("xxh3_64", "XXH3-64 of the payload (xxh3_64)"),
    ):
        check = ms[key]
        caller = python_agent + check
        print(
            f"  ours {label:<8} agent: serial (the default) {caller + put:.3f} (python + checksum + put) ->"
            f" threaded max({caller:.3f} caller, {put:.3f} sender) = {max(caller, put):.3f};"
            f" host: {to_bytes + python_host + check:.3f} in place (the default) -> with a worker"
            f" max({to_bytes + python_host:.3f} lane, {check:.3f} worker) = {max(to_bytes + python_host, check):.3f}"
        )
    if base_cpu_ms:
        tobytes = ms["copy: ndarray.tobytes (baseline only)"]
        print(f"Best ratio per CPU second (the baseline took {base_cpu_ms:.3f} ms CPU a frame in this run)")
        for label, key in (("crc32c", "CRC-32C"), ("xxh3_64", "XXH3-64")):
            check = next(v for n, v in ms.items() if n.startswith(key))
            ours = base_cpu_ms - tobytes + 2 * check + python_agent + python_host
            print(
                f"  {label:8s}: {base_cpu_ms:.3f} - {tobytes:.3f} (tobytes) + 2 x {check:.3f} (checksum) +"
                f" {python_agent + python_host:.3f} (python) = {ours:.3f} ms -> at best {base_cpu_ms / ours:.3f}"
            )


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
    """Rows (name, median rate, median ratio): the spool's table (wall clock, its own disk limit)."""
    print(f"\n{title}")
    print(f"{'path':<46} {unit:>9} {'MB/s':>8} {'ratio':>6}")
    for name, rate, ratio in rows:
        print(f"{name:<46} {rate:>9.1f} {rate * mb:>8.1f} {ratio:>6.2f}")
    ours = rows[2]
    print(
        f"goal {ours[0]} >= {goal:.2f} of the limit (wall clock): {'met' if ours[2] >= goal else 'NOT met'}"
    )


def _cell(values: list[float]) -> str:
    median, q1, q3 = spread(values)
    return f"{median:>5.2f} [{q1:.2f}-{q3:.2f}]"


def print_frame_table(title: str, mb: float, run: FrameRun) -> None:
    """Median rate, median ratio to the baseline [interquartile range], per wall and per CPU second."""
    print(f"\n{title}")
    print(
        f"{'path':<48} {'frames/s':>8} {'MB/s':>7} {'ratio [IQR]':>17} {'per CPU-s':>9} {'ratio [IQR]':>17}"
    )
    for name in [n for n in ROW_ORDER if n in run.wall]:
        rate = statistics.median(run.wall[name])
        print(
            f"{name:<48} {rate:>8.1f} {rate * mb:>7.0f} {_cell(run.wall_ratio[name]):>17}"
            f" {statistics.median(run.cpu[name]):>9.1f} {_cell(run.cpu_ratio[name]):>17}"
        )


def print_verdict(wall_ratio: dict[str, list[float]], loads: list[LoadReport], goal: float) -> None:
    """The goal on frames/s (wall clock), judged only when every run had the machine to itself."""
    busy = [load for load in loads if not load.idle]
    for name in JUDGED:
        median, q1, q3 = spread(wall_ratio[name])
        head = f"goal {name} >= {goal:.2f} of the baseline (frames/s): median {median:.3f} [IQR {q1:.3f}-{q3:.3f}]"
        if busy:
            print(f"{head}: not judged: {busy[0].busy_reason()} (run it again at idle)")
        else:
            print(f"{head}: {'met' if median >= goal else 'NOT met'}")


THREAD_ROWS = {
    BASELINE: "baseline",
    THREADED_ROW: "crc32c threaded",
    GOAL_ROW: "ours crc32c",
    XXH3_ROW: "ours xxh3_64",
}
THREAD_LABELS = {
    "MainThread": "agent: caller (the engine's thread)",
    "frame-send": "agent: sender thread (put)",
    "host-lane": "host: lane (receive loop)",
    "frame-check": "host: check worker",
}


def print_thread_table(threads: dict[str, dict[str, float]], frames: dict[str, int], wall: dict) -> None:
    """Where the time goes per frame, measured in the rounds themselves: CPU ms by thread."""
    print("\nWhere the time goes per frame in these rounds (CPU ms by thread; wall ms = 1 / median rate)")
    names = [n for n in THREAD_ROWS if n in threads]
    print(f"{'thread':<38}" + "".join(f" {THREAD_ROWS[n]:>13}" for n in names))
    groups = sorted({g for n in names for g in threads[n]}, key=lambda g: (g.startswith("zenoh"), g))
    for group in groups:
        per_frame = [1e3 * threads[n].get(group, 0.0) / frames[n] for n in names]
        if max(per_frame) >= 0.0005:  # idle threads (callbacks, watchdogs) left out
            print(f"{THREAD_LABELS.get(group, group):<38}" + "".join(f" {ms:>13.3f}" for ms in per_frame))
    total = "".join(f" {1e3 * sum(threads[n].values()) / frames[n]:>13.3f}" for n in names)
    print(f"{'all threads (CPU)':<38}{total}")
    print(f"{'wall per frame':<38}" + "".join(f" {1e3 / statistics.median(wall[n]):>13.3f}" for n in names))


def frame_path_report(args, image: np.ndarray, tmp: Path) -> FrameRun:
    """``--runs`` runs of the frame path, each printed, then all rounds together with the verdict."""
    mb = image.nbytes / 1e6
    pooled = FrameRun({}, {}, {}, {}, None, {})
    loads = []
    for k in range(args.runs):
        run = bench_frame_path(args, image, tmp)
        loads.append(run.load)
        title = f"Frame path, run {k + 1} of {args.runs}: {args.rounds} rounds of {args.frames} frames; {run.load.describe()}"
        print_frame_table(title, mb, run)
        pooled.extend(run)
    if args.runs > 1:
        rounds = args.runs * args.rounds
        print_frame_table(f"Frame path, all {args.runs} runs ({rounds} rounds)", mb, pooled)
    print_verdict(pooled.wall_ratio, loads, 0.95)
    frames = {name: args.frames * len(pooled.wall[name]) for name in pooled.wall}
    print_thread_table(pooled.threads, frames, pooled.wall)
    return pooled


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100, help="frames per row and round (spool: sets / 4)")
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--runs", type=int, default=2, help="independent frame-path runs (fresh sessions)")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--dir", type=Path, default=None, help="folder on the disk to test (default: temp)")
    ap.add_argument("--only", choices=("frames", "spool", "profile"), default=None)
    args = ap.parse_args()
    if min(args.frames, args.rounds, args.runs) < 1:
        ap.error("--frames, --rounds and --runs must be at least 1")
    image = photo_like(args.width, args.height)
    mb = image.nbytes / 1e6
    print(f"frame {args.width}x{args.height}x3 uint8 = {mb:.2f} MB, loopback TCP, {os.cpu_count()} cores")
    frames = None
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        if args.only in (None, "frames"):
            frames = frame_path_report(args, image, Path(tmp))
        spool = bench_spool(args, image, Path(tmp)) if args.only in (None, "spool") else None
    if args.only in (None, "frames", "profile"):
        base_cpu_ms = 1e3 / statistics.median(frames.cpu[BASELINE]) if frames else None
        print_profile(profile_frame(image), base_cpu_ms)
    if spool:
        print_table("Spool (ratio to the disk limit)", "sets/s", mb * 5 / 3, spool, 0.8)
    return 0


if __name__ == "__main__":
    sys.exit(main())
