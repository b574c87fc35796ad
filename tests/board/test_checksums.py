"""Frame checksums as a protocol with two algorithms: the metadata names the one used (crc32c when it
names none: older agents, spools and recorded runs), every reader verifies with that one, and an
unknown or mislabelled one is refused, never stored or acknowledged."""

from __future__ import annotations

import json
import time
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh

from agent import codec
from agent.bus import Keys, recv_timeout, zenoh_config
from agent.capture.spool import Spool
from agent.config import PublishSection
from agent.drivers.base import Frame, FrameSet
from agent.errors import StorageError
from agent.publisher import FramePublisher
from host.recorder import RunWriter
from tests.faults.test_recorder_storage import RIG, RUN
from tests.faults.test_recorder_storage import frame as recorder_frame
from tests.support import free_port


def test_check_values_and_input_kinds():
    assert codec.checksum(b"123456789") == "e3069283"  # CRC-32C check value, the default
    assert codec.checksum(b"123456789", codec.XXH3_64) == "72dcb18b67a17dff"  # XXH3-64, seed 0
    data = bytes(range(256)) * 40
    for algorithm in codec.CHECKSUM_ALGORITHMS:
        expected = codec.checksum(data, algorithm)
        assert codec.checksum(bytearray(data), algorithm) == expected
        assert codec.checksum(memoryview(data), algorithm) == expected
    with pytest.raises(StorageError, match="unknown checksum algorithm 'md5'"):
        codec.checksum(data, "md5")


def test_verify_uses_the_named_algorithm_and_refuses_the_rest():
    data = b"frame bytes" * 100
    crc, xxh = codec.checksum(data), codec.checksum(data, codec.XXH3_64)
    assert codec.verify(data, {"checksum": crc})  # no field: an older agent's frame
    assert codec.verify(data, {"checksum": crc, "checksum_algorithm": "crc32c"})
    assert codec.verify(data, {"checksum": xxh, "checksum_algorithm": "xxh3_64"})
    assert not codec.verify(data, {"checksum": xxh})  # an xxh3 value read as crc32c
    assert not codec.verify(data, {"checksum": crc, "checksum_algorithm": "xxh3_64"})  # mislabelled
    assert not codec.verify(data + b"!", {"checksum": xxh, "checksum_algorithm": "xxh3_64"})
    assert not codec.verify(data, {"checksum": None}) and not codec.verify(data, {})
    for bad in ("sha1", 7, True, None, ["crc32c"]):
        with pytest.raises(StorageError, match="unknown checksum algorithm"):
            codec.verify(data, {"checksum": crc, "checksum_algorithm": bad})


def test_the_config_names_one_of_the_two_algorithms():
    assert PublishSection().checksum == "crc32c"  # what a consumer checks with no package
    assert PublishSection(checksum="xxh3_64").checksum == "xxh3_64"
    for bad in ("md5", "", 1, None):
        with pytest.raises(ValueError, match="checksum"):
            PublishSection(checksum=bad)


def _frame(step: int, **fields) -> tuple[dict, bytes]:
    meta, payload = recorder_frame(step, np.random.default_rng(step))
    meta = {key: value for key, value in meta.items() if key != "checksum"}
    return {**meta, **fields}, payload


def test_the_recorder_stores_old_and_new_frames_and_refuses_mislabelled_ones(tmp_path):
    writer = RunWriter(tmp_path, RIG, RUN)
    try:
        meta, payload = _frame(0)
        assert writer.store({**meta, "checksum": codec.checksum(payload)}, payload)  # an older agent
        meta, payload = _frame(1)
        xxh = codec.checksum(payload, codec.XXH3_64)
        assert writer.store({**meta, "checksum": xxh, "checksum_algorithm": "xxh3_64"}, payload)
        meta, payload = _frame(2, checksum_algorithm="xxh3_64")
        with pytest.raises(StorageError, match="does not match its xxh3_64 checksum"):
            writer.store({**meta, "checksum": codec.checksum(payload)}, payload)
        meta, payload = _frame(3, checksum_algorithm="xxh4")
        with pytest.raises(StorageError, match="unknown checksum algorithm"):
            writer.store({**meta, "checksum": codec.checksum(payload, codec.XXH3_64)}, payload)
        assert writer.stored == {f"{RUN}:0:cam0:color", f"{RUN}:1:cam0:color"} and writer.rejected == 2
        lines = [json.loads(line) for line in (writer.path / "frames.jsonl").read_text().splitlines()]
        assert [line.get("checksum_algorithm") for line in lines] == [None, "xxh3_64"]  # kept as sent
    finally:
        writer.close()


def test_a_spool_reads_back_frames_of_either_algorithm_and_older_files(tmp_path):
    spool = Spool(tmp_path, max_bytes=10**6)
    old = b"o" * 500
    spool.put_set([({"frame_id": "r:0:c:s", "run_id": "r", "step": 0, "camera": "c", "stream": "s"}, old)])
    new = b"n" * 500
    xxh = codec.checksum(new, codec.XXH3_64)
    meta = {"frame_id": "r:1:c:s", "run_id": "r", "step": 1, "camera": "c", "stream": "s"}
    spool.put_set([({**meta, "checksum": xxh, "checksum_algorithm": "xxh3_64"}, new)])
    back = {m["frame_id"]: (m, p) for m, p in Spool(tmp_path, max_bytes=10**6).pending()}
    assert back["r:0:c:s"][1] == old and back["r:0:c:s"][0]["checksum"] == codec.checksum(old)
    assert back["r:1:c:s"][1] == new and back["r:1:c:s"][0]["checksum_algorithm"] == "xxh3_64"


def _publisher(session, spool, algorithm: str) -> FramePublisher:
    cfg = SimpleNamespace(
        frame_encoding="raw",
        png_compression=1,
        preview_width=64,
        preview_quality=70,
        preview_max_fps=0.001,
        checksum=algorithm,
    )
    return FramePublisher(session, Keys("phenorig", RIG), spool, cfg)


@pytest.mark.parametrize("algorithm", codec.CHECKSUM_ALGORITHMS)
def test_frames_on_the_bus_name_their_algorithm_and_verify(tmp_path, algorithm):
    port = free_port()
    agent = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"], [], False))
    host = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    publisher = _publisher(agent, Spool(tmp_path / "spool", 10**7), algorithm)
    try:
        sub = host.declare_subscriber(f"phenorig/{RIG}/frames/**", zenoh.handlers.RingChannel(8))
        time.sleep(0.3)
        grabbed = codec.grab_buffer((24, 32, 3), np.uint8)
        grabbed[...] = np.arange(grabbed.size, dtype=np.uint32).reshape(grabbed.shape) % 249
        frames = {
            "color": Frame("color", grabbed, time.time_ns(), 1),
            "depth": Frame("depth", grabbed[..., 0].astype(np.uint16), 0, 1),
        }
        run = SimpleNamespace(run_id=RUN, plan_name="sweep", steps=[0], expected_frames=2)
        publisher.publish_frameset(run, SimpleNamespace(index=0), FrameSet("cam0", "t0", frames, {}), {})
        seen = {}
        for _ in range(2):
            sample = recv_timeout(sub.handler, 10.0)
            assert sample is not None, "a frame did not arrive"
            meta = json.loads(sample.attachment.to_bytes())
            seen[meta["stream"]] = meta
            assert meta["checksum_algorithm"] == algorithm
            assert codec.verify(sample.payload.to_bytes(), meta)
        assert seen["color"]["checksum"] == codec.checksum(grabbed.tobytes(), algorithm)
        sub.undeclare()
    finally:
        publisher.close()
        agent.close()
        host.close()
