"""A third-party consumer written only from docs/protocol.md, run as its own process with nothing but
the standard library, eclipse-zenoh and numpy importable (PhenoRig, crc32c, OpenCV are blocked).

Usage: python doc_consumer.py PORT RIG PROTOCOL_MD  -> prints one JSON summary line.
It starts the rig's ``sweep`` plan, verifies and acknowledges every frame, checks an error reply
arrives as ``reply.err``, and waits until the agent's status says its spool is empty."""

from __future__ import annotations

import importlib.abc
import sys

BLOCKED = {"agent", "host", "crc32c", "cv2", "PIL", "pydantic", "structlog", "tests"}


class _Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} is not available to a third-party consumer")
        return None


sys.meta_path.insert(0, _Blocker())

import json  # noqa: E402
import re  # noqa: E402
import struct  # noqa: E402
import time  # noqa: E402
import zlib  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import zenoh  # noqa: E402


def png_shape(data: bytes) -> tuple[int, ...]:
    """(height, width[, channels]) from a PNG's IHDR; the pixel data must inflate to that size."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    channels = {0: 1, 2: 3, 4: 2, 6: 4}[colour]
    idat = b"".join(
        data[i + 8 : i + 8 + struct.unpack(">I", data[i : i + 4])[0]]
        for i in _chunks(data)
        if data[i + 4 : i + 8] == b"IDAT"
    )
    assert len(zlib.decompress(idat)) == height * (1 + width * channels * depth // 8)
    return (height, width, channels) if channels > 1 else (height, width)


def _chunks(data: bytes):
    i = 8
    while i < len(data):
        yield i
        i += 12 + struct.unpack(">I", data[i : i + 4])[0]


def main(port: int, rig: str, doc: Path) -> dict:
    code = re.search(r"```python\n(# CRC-32C.*?)```", doc.read_text(), re.S).group(1)
    ns: dict = {}
    exec(code, ns)  # the doc's own pure-Python CRC-32C
    crc32c_hex = ns["crc32c_hex"]

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    base = f"phenorig/{rig}"
    try:
        frames = session.declare_subscriber(f"{base}/frames/**", zenoh.handlers.FifoChannel(64))
        events = session.declare_subscriber(f"{base}/events", zenoh.handlers.FifoChannel(256))
        status = session.declare_subscriber(f"{base}/status", zenoh.handlers.RingChannel(4))
        ack = session.declare_publisher(f"{base}/ack")

        def command(name: str, args: dict) -> tuple[dict | None, dict | None]:
            for reply in session.get(f"{base}/cmd/{name}", payload=json.dumps(args).encode(), timeout=2):
                if reply.ok is not None:
                    return json.loads(reply.ok.payload.to_bytes()), None
                return None, json.loads(reply.err.payload.to_bytes())
            return None, None

        deadline = time.monotonic() + 30
        started = None
        while started is None and time.monotonic() < deadline:
            started, _ = command("start", {"plan": "sweep"})
            time.sleep(0.2)
        run_id = started["result"]["run_id"]
        ok, err = command("move", {"device": "no_such_table", "angle_deg": 10.0})  # refused: no such device
        summary = {"run_id": run_id, "error_reply": err, "ok_reply_to_refused": ok, "frames": {}}

        end = time.monotonic() + 60
        while len(summary["frames"]) < 3 and time.monotonic() < end:
            sample = frames.try_recv()
            if sample is None:
                time.sleep(0.01)
                continue
            meta = json.loads(sample.attachment.to_bytes())
            data = sample.payload.to_bytes()
            assert str(sample.key_expr) == f"{base}/frames/{meta['camera']}/{meta['stream']}"
            assert str(sample.encoding).startswith(meta["encoding"])
            if meta.get("checksum_algorithm", "crc32c") != "crc32c" or crc32c_hex(data) != meta["checksum"]:
                continue
            shape = (
                png_shape(data)
                if meta["encoding"] == "image/png"
                else np.frombuffer(data, meta["dtype"]).shape
            )
            assert list(shape) == meta["shape"], (shape, meta["shape"])
            assert meta["frame_id"] == f"{run_id}:{meta['step']}:{meta['camera']}:{meta['stream']}"
            summary["frames"][meta["frame_id"]] = meta["step"]
            ack.put(json.dumps({"frame_ids": [meta["frame_id"]]}).encode())

        states = []
        while "completed" not in states and time.monotonic() < end:
            sample = events.try_recv()
            if sample is None:
                time.sleep(0.01)
                continue
            event = json.loads(sample.payload.to_bytes())
            if event["type"] == "state" and event["run_id"] == run_id:
                states.append(event["to"])
                if event["from"] == "idle":
                    summary["manifest_expected_frames"] = event["manifest"]["expected_frames"]
        summary["states"] = states

        while time.monotonic() < end:  # acknowledged frames leave the board's spool
            sample = status.try_recv()
            if sample is not None:
                summary["spool_frames"] = json.loads(sample.payload.to_bytes())["spool"]["frames"]
                if summary["spool_frames"] == 0:
                    break
            time.sleep(0.05)
        return summary
    finally:
        session.close()


if __name__ == "__main__":
    print(json.dumps(main(int(sys.argv[1]), sys.argv[2], Path(sys.argv[3]))), flush=True)
