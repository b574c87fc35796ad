"""Run-engine overhead per step, and spool write throughput against camera data rates.

    python bench/engine_bench.py [--steps 200] [--width 1280 --height 720] [--dir DIR]

1. Overhead per step = step time - move - settle - camera grab (what the engine adds: checkpoint,
   suspender checks, pose, strobe timing, encoding, the fsynced spool write, publication on a real
   Zenoh session, the fsynced journal line, events). Measured in the same run for
   - baseline: the engine with a sink that does nothing and no journal (pure bookkeeping);
   - journal: + the fsynced journal line per step;
   - full: the agent's real path (FramePublisher: PNG or raw encoding, spool, Zenoh put) + journal,
     with instant moves (the worst case) and with moves of ``--move-ms``, delivering sequentially or
     pipelined (step k's frames are spooled while step k+1 moves: the engine's default).
   Goal: median < 20 ms on 2 cores.
2. Spool throughput: ``Spool.put`` (two fsynced files + directory fsync per frame) of PNG and raw frames,
   against a plain buffered write of the same bytes (baseline) and against each rig profile's camera
   data rate (how many times faster than needed the spool can absorb frames).
Uses ``--dir`` (default: a temporary folder) for the spool and journal: point it at the SD card.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent import codec  # noqa: E402
from agent.bus import Keys, zenoh_config  # noqa: E402
from agent.capture.engine import RunEngine, SpoolSuspender  # noqa: E402
from agent.capture.journal import Journal  # noqa: E402
from agent.capture.plans import TurntableSweep  # noqa: E402
from agent.capture.spool import Spool  # noqa: E402
from agent.publisher import FramePublisher  # noqa: E402
from tests.engine.fakes import FakeCamera, FakeStrobe, FakeTurntable  # noqa: E402

# bytes per second of raw pixels each rig profile produces (ARCHITECTURE.md's rig table)
CAMERA_RATES = {
    "turntable 2448x2048 RGB, 1 view / 2.5 s": 2448 * 2048 * 3 / 2.5,
    "gantry thermal 384x288 f32 + stereo 1280x720 pair, 1 target / 3 s": (384 * 288 * 4 + 2 * 1280 * 720 * 3)
    / 3,
    "conveyor RGB-D 1280x720 colour + depth @ 30 fps": (1280 * 720 * 3 + 1280 * 720 * 2) * 30,
    "field stereo 2x 2048x1536 RGB @ 12 fps": 2 * 2048 * 1536 * 3 * 12,
}


def scene_image(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A textured image (smooth gradients + noise) that compresses like a real photo, not like zeros."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    base = np.stack([128 + 60 * np.sin(x / 37 + c) * np.cos(y / 23 - c) for c in range(3)], axis=-1)
    return np.clip(base + rng.normal(0, 4, base.shape), 0, 255).astype(np.uint8)


class EncodeClock:
    """Wraps the publisher's ``codec.encode`` to time frame encoding separately from the engine."""

    def __init__(self) -> None:
        import agent.publisher as publisher

        self.module = publisher.codec
        self.original = self.module.encode
        self.total = 0.0

    def __enter__(self) -> EncodeClock:
        def timed(*a, **kw):
            t = time.perf_counter()
            try:
                return self.original(*a, **kw)
            finally:
                self.total += time.perf_counter() - t

        self.module.encode = timed
        return self

    def __exit__(self, *exc) -> None:
        self.module.encode = self.original


def run_engine(
    steps: int,
    sink,
    journal_dir: Path | None,
    image: np.ndarray,
    suspenders=(),
    clock: EncodeClock | None = None,
    move_s: float = 0.0,
    pipeline: bool = True,
) -> dict:
    camera = FakeCamera()
    camera.image = image
    devices = {"turntable": FakeTurntable(move_s=move_s), "cam0": camera, "strobe": FakeStrobe()}
    engine = RunEngine(
        "bench",
        devices,
        sink,
        lambda e: None,
        journal=Journal(journal_dir) if journal_dir else None,
        suspenders=list(suspenders),
        pipeline=pipeline,
    )
    plan = TurntableSweep(
        turntable="turntable", views=steps, settle_s=0.0, cameras=["cam0"], strobe="strobe", return_home=False
    )
    encode_per_step: list[float] = []
    last = {"total": 0.0}

    def on_event(event: dict) -> None:
        if clock is not None and event.get("type") == "step":
            encode_per_step.append(clock.total - last["total"])
            last["total"] = clock.total

    engine.on_event = on_event
    run = engine.start("bench", plan)
    engine.wait(600)
    if run.state.value != "completed":
        raise SystemExit(f"bench run ended {run.state.value}: {run.error}")
    ts = list(run.timings)[5:]  # skip the first steps (imports, first declarations)
    enc = encode_per_step[5:] if clock is not None else [0.0] * len(ts)
    return {
        "overhead": [t.overhead_s for t in ts],
        "deliver": [t.deliver_s for t in ts],
        "journal": [t.journal_s for t in ts],
        "encode": enc,
        "engine": [t.overhead_s - e for t, e in zip(ts, enc, strict=True)],
    }


def ms(values: list[float], q: float = 0.5) -> float:
    return 1000 * (statistics.median(values) if q == 0.5 else float(np.quantile(values, q)))


def bench_overhead(args: argparse.Namespace, root: Path) -> None:
    import zenoh

    image = scene_image(args.width, args.height)
    print(
        f"engine overhead per step beyond move, settle and grab ({args.steps} steps, "
        f"{args.width}x{args.height} RGB, spool and journal in {root})"
    )
    base = run_engine(args.steps, lambda run, step, fs, pose: len(fs.frames), None, image)
    jour = run_engine(args.steps, lambda run, step, fs, pose: len(fs.frames), root / "journal-a", image)
    session = zenoh.open(zenoh_config("peer", [], [], False))
    try:
        rows = []
        move_s = args.move_ms / 1000
        variants = [
            ("png", 0.0, True),
            ("raw", 0.0, True),
            ("png", move_s, False),
            ("png", move_s, True),
            ("raw", move_s, False),
            ("raw", move_s, True),
        ]
        for k, (encoding, move, pipeline) in enumerate(variants):
            spool = Spool(root / f"spool-{k}", 10**11)
            publish = SimpleNamespace(
                frame_encoding=encoding,
                png_compression=1,
                preview_width=320,
                preview_quality=70,
                preview_max_fps=5.0,
            )
            pub = FramePublisher(session, Keys("bench", "bench"), spool, publish)
            with EncodeClock() as clock:
                full = run_engine(
                    args.steps,
                    pub.publish_frameset,
                    root / f"journal-{k}",
                    image,
                    [SpoolSuspender(spool)],
                    clock,
                    move_s=move,
                    pipeline=pipeline,
                )
            pub.close()
            name = f"{encoding}" + (
                f" mv{args.move_ms:g} {'pipe' if pipeline else 'seq'}" if move else " mv0"
            )
            rows.append((name, full))
    finally:
        session.close()
    b = ms(base["overhead"])
    print(
        f"  load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (other work on the machine inflates all)"
    )
    print(
        "  variants: baseline = null sink, no journal; journal = + fsynced journal line; png/raw = the agent's"
    )
    print(
        f"  full path; mv0 = instant moves (nothing to overlap), mv{args.move_ms:g} = {args.move_ms:g} ms moves, "
        "seq = deliver after the grab, pipe = deliver while the next step moves (the default)"
    )
    print(
        f"  {'variant':<16} {'overhead':>9} {'p90':>7} {'encoding':>9} {'deliver':>8} {'journal':>8}   (medians, ms)"
    )
    for name, r in [("baseline", base), ("journal", jour), *rows]:
        print(
            f"  {name:<16} {ms(r['overhead']):>9.2f} {ms(r['overhead'], 0.9):>7.2f} {ms(r['encode']):>9.2f} "
            f"{ms(r['deliver']):>8.2f} {ms(r['journal']):>8.2f}"
        )
    print(
        f"  baseline (bookkeeping only) {b:.3f} ms; full raw mv0 / baseline = "
        f"{ms(rows[1][1]['overhead']) / max(b, 1e-6):.0f} x"
    )
    piped = [(n, ms(r["overhead"])) for n, r in rows if n.endswith("pipe")]
    worst = max(v for _, v in piped)
    print(
        f"  goal: overhead < 20 ms median with moves to overlap -> {'met' if worst < 20 else 'NOT met'} "
        f"(worst pipelined {worst:.2f} ms); with instant moves the step pays encode + fsync in full"
    )


def bench_spool(args: argparse.Namespace, root: Path) -> None:
    image = scene_image(args.width, args.height, seed=1)
    payloads = {"png": codec.encode(image, codec.PNG, 1), "raw": codec.encode(image, codec.RAW)}
    raw_bytes = image.nbytes
    print(
        f"\nspool write throughput ({args.frames} frames of {args.width}x{args.height} RGB = "
        f"{raw_bytes / 1e6:.2f} MB raw pixels each; PNG payload {len(payloads['png']) / 1e6:.2f} MB)"
    )
    results = {}
    for name, payload in payloads.items():
        spool = Spool(root / f"tp-{name}", 10**11)
        t0 = time.perf_counter()
        for i in range(args.frames):
            spool.put(
                {
                    "frame_id": f"r:{i}:cam0:color",
                    "run_id": "r",
                    "step": i,
                    "camera": "cam0",
                    "stream": "color",
                    "checksum": None,
                },
                payload,
            )
        dt = time.perf_counter() - t0
        plain = root / f"plain-{name}"
        plain.mkdir()
        t1 = time.perf_counter()
        for i in range(args.frames):  # baseline: the same bytes, buffered, no fsync
            with open(plain / f"{i}.bin", "wb") as fh:
                fh.write(payload)
        dt_plain = time.perf_counter() - t1
        results[name] = args.frames / dt
        print(
            f"  {name:<4} spool.put: {args.frames / dt:7.1f} frames/s, {len(payload) * args.frames / dt / 1e6:7.1f} MB/s "
            f"written ({raw_bytes * args.frames / dt / 1e6:7.1f} MB/s of pixels); plain write "
            f"{args.frames / dt_plain:7.1f} frames/s -> fsynced spool at {dt_plain / dt:.2f} x the plain write"
        )
    print("  against each rig's camera data rate (raw pixel bytes/s; >1 means the spool keeps up):")
    for rig, rate in CAMERA_RATES.items():
        fps_needed = rate / raw_bytes
        cells = ", ".join(f"{n} {results[n] / fps_needed:6.2f}x" for n in results)
        print(f"    {rig:<66} {rate / 1e6:7.1f} MB/s: {cells}")
    print("  (the PNG column includes no encoding time: the engine encodes before the spool; see overhead)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument(
        "--move-ms",
        type=float,
        default=150.0,
        help="move time of the moving variants (a 15 deg turntable step at 90 deg/s takes ~170 ms)",
    )
    ap.add_argument("--dir", type=Path, default=None, help="where to put spool and journal (the SD card)")
    args = ap.parse_args()
    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(40))  # quiet: errors only
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        root = Path(tmp)
        print(f"cores: {os.cpu_count()}")
        bench_overhead(args, root)
        bench_spool(args, root)


if __name__ == "__main__":
    main()
