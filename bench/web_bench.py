"""Phone page cost: capture frame rate with the live preview open versus closed, and preview latency.

    python bench/web_bench.py [--frames 60] [--rounds 8] [--width 640 --height 360]

One agent on the simulated rig with the web server on loopback runs a ``stream`` plan (no motion, no
settle: the engine captures as fast as the camera, the spool and the bus allow; the spool is on tmpfs
when there is one, so a shared disk's fsync times do not hide the web's cost). Rounds alternate:
- closed: nobody is connected to the web server (the baseline, measured in the same run);
- open: a client process plays the MJPEG preview and the SSE stream, as the phone page does.
Prints frames/s of each round, the median of each mode, the ratio open/closed, also paired round by
round (which cancels the slow drifts of a shared machine; goal: at most 5 % lower), and the preview
latency (frame capture -> JPEG part received by the HTTP client), median and 95th percentile, during
runs and while idle, and the agent process's CPU time per frame in both modes (what the web server
costs on a CPU-bound board, independent of other load on the machine).
"""

from __future__ import annotations

import argparse
import multiprocessing
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent.config import load_config  # noqa: E402
from agent.daemon import Agent  # noqa: E402
from agent.logs import setup_logging  # noqa: E402

RIG = """
[rig]
id = "webbench"
[zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:{port}"]
multicast_scouting = false
[publish]
preview_max_fps = 5
[storage]
spool_dir = "{tmp}/spool"
journal_dir = "{tmp}/journal"
spool_max_mb = 100000
[logging]
level = "warning"
[web]
enabled = true
host = "127.0.0.1"
port = 0
[devices.cam0]
driver = "sim.camera"
scene = "tuber"
seed = 1
width = {width}
height = {height}
[plans.burst]
kind = "stream"
rate_hz = 240
frames = {frames}
cameras = ["cam0"]
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PhoneClient:
    """Plays the MJPEG preview and the SSE stream on threads; records when each picture arrived."""

    def __init__(self, url: str, token: str, ready: Any = None):
        self.url, self.headers = url, {"Authorization": f"Bearer {token}"}
        self.ready = ready
        self.stop = threading.Event()
        self.pictures: list[tuple[int, float]] = []  # (received ns, capture -> received ms)
        self.messages = 0
        self.threads = [
            threading.Thread(target=self._mjpeg, daemon=True),
            threading.Thread(target=self._sse, daemon=True),
        ]

    def __enter__(self) -> PhoneClient:
        for t in self.threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(5)

    def _mjpeg(self) -> None:
        with (
            httpx.Client(base_url=self.url, headers=self.headers, timeout=30) as c,
            c.stream("GET", "/api/cameras/cam0/preview.mjpg") as s,
        ):
            buf = b""
            for chunk in s.iter_bytes():
                now = time.time_ns()
                buf += chunk
                while b"\r\n\r\n" in buf:
                    head, rest = buf.split(b"\r\n\r\n", 1)
                    fields = dict(line.split(": ", 1) for line in head.decode().split("\r\n")[1:])
                    n = int(fields["Content-Length"])
                    if len(rest) < n + 2:
                        break
                    buf = rest[n + 2 :]
                    if "X-Capture-Ns" in fields:
                        self.pictures.append((now, (now - int(fields["X-Capture-Ns"])) / 1e6))
                    if self.ready is not None:
                        self.ready.set()
                if self.stop.is_set():
                    return

    def _sse(self) -> None:
        with (
            httpx.Client(base_url=self.url, headers=self.headers, timeout=30) as c,
            c.stream("GET", "/api/events") as s,
        ):
            for line in s.iter_lines():
                if line.startswith("data: "):
                    self.messages += 1
                if self.stop.is_set():
                    return


def phone_process(url: str, token: str, ready: Any, stop: Any, results: Any) -> None:
    """The phone runs in its own process, as a real phone is its own device (no shared GIL)."""
    with PhoneClient(url, token, ready) as phone:
        stop.wait()
    results.put({"pictures": phone.pictures, "messages": phone.messages})


class Phone:
    def __init__(self, url: str, token: str):
        ctx = multiprocessing.get_context("spawn")
        self.ready, self.stop, self.results = ctx.Event(), ctx.Event(), ctx.Queue()
        self.proc = ctx.Process(
            target=phone_process, args=(url, token, self.ready, self.stop, self.results), daemon=True
        )

    def __enter__(self) -> Phone:
        self.proc.start()
        if not self.ready.wait(30):
            raise SystemExit("the phone client got no preview picture")
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.data = self.results.get(timeout=30)
        self.proc.join(10)


def run_once(agent: Agent) -> tuple[float, float, int, int]:
    """Frames/s and agent CPU ms per frame of one run, and its wall-clock start and end (ns)."""
    cpu0 = time.process_time()
    run = agent.engine.start("burst", agent.config.plans["burst"])
    agent.engine.wait(300)
    cpu = time.process_time() - cpu0
    if run.state.value != "completed":
        raise SystemExit(f"bench run ended {run.state.value}: {run.error}")
    fps = run.frames_sent / ((run.ended_ns - run.started_ns) / 1e9)
    return fps, cpu * 1000 / run.frames_sent, run.started_ns, run.ended_ns


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))] if s else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    args = ap.parse_args()
    setup_logging("warning", "console")
    # the spool goes to tmpfs when there is one: fsync times of a shared disk would drown the web's cost
    shm = "/dev/shm" if Path("/dev/shm").is_dir() else None
    with tempfile.TemporaryDirectory(dir=shm) as tmp:
        rig = Path(tmp) / "rig.toml"
        rig.write_text(
            RIG.format(port=free_port(), tmp=tmp, width=args.width, height=args.height, frames=args.frames)
        )
        agent = Agent(load_config(rig))
        agent.start()
        try:
            run_once(agent)  # warm-up: first renders build the scene's caches
            fps: dict[str, list[float]] = {"closed": [], "open": []}
            cpu: dict[str, list[float]] = {"closed": [], "open": []}
            run_lat: list[float] = []
            for r in range(args.rounds):
                for mode in ("closed", "open") if r % 2 == 0 else ("open", "closed"):
                    if mode == "closed":
                        f, c, _, _ = run_once(agent)
                    else:
                        with Phone(agent.web.url, agent.web.token) as phone:
                            f, c, t0, t1 = run_once(agent)
                        during = [lat for t, lat in phone.data["pictures"] if t0 <= t <= t1 + 50_000_000]
                        run_lat += during
                    fps[mode].append(f)
                    cpu[mode].append(c)
                    extra = (
                        (
                            f"  (preview pictures during the run: {len(during)}, "
                            f"SSE messages: {phone.data['messages']})"
                        )
                        if mode == "open"
                        else ""
                    )
                    print(f"round {r + 1}: {mode:<6} {f:6.1f} frames/s, agent CPU {c:5.1f} ms/frame{extra}")
            with Phone(agent.web.url, agent.web.token) as phone:
                time.sleep(3.0)
            idle_lat = [lat for _, lat in phone.data["pictures"]]
        finally:
            agent.shutdown()
    closed, opened = statistics.median(fps["closed"]), statistics.median(fps["open"])
    # rounds are paired (adjacent open/closed runs), so slow drifts of a shared machine cancel out
    paired = statistics.median(o / c for o, c in zip(fps["open"], fps["closed"], strict=True))
    print()
    print(f"capture, {args.width}x{args.height}, {args.frames} frames/run, {args.rounds} rounds each:")
    print(f"  preview closed (baseline): {closed:7.1f} frames/s (median)")
    print(f"  preview open:              {opened:7.1f} frames/s (median)")
    print(f"  ratio open/closed:         {opened / closed:7.3f}   (of the medians)")
    print(f"  paired ratio open/closed:  {paired:7.3f}   ({(1 - paired) * 100:+.1f} % lower; goal < 5 %)")
    cpu_closed, cpu_open = statistics.median(cpu["closed"]), statistics.median(cpu["open"])
    print(
        f"  agent CPU per frame:       closed {cpu_closed:.1f} ms, open {cpu_open:.1f} ms "
        f"({(cpu_open / cpu_closed - 1) * 100:+.1f} %; the load-independent view of the same cost)"
    )
    print("preview latency, capture -> JPEG received by the client:")
    print(
        f"  during runs: median {pct(run_lat, 0.5):6.1f} ms, p95 {pct(run_lat, 0.95):6.1f} ms "
        f"({len(run_lat)} pictures)"
    )
    print(
        f"  idle:        median {pct(idle_lat, 0.5):6.1f} ms, p95 {pct(idle_lat, 0.95):6.1f} ms "
        f"({len(idle_lat)} pictures)"
    )


if __name__ == "__main__":
    main()
