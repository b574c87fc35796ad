"""The spool/wire codec for boards: lossless for every frame kind, refuses corrupt payloads, recorded as usual."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agent import codec
from agent.errors import StorageError
from host.runs import load_run
from tests.support import free_port, sim_rig_toml, spawn

FRAME_KINDS = st.one_of(
    arrays(np.uint8, st.tuples(st.integers(1, 24), st.integers(1, 24), st.just(3))),  # colour
    arrays(np.uint8, st.tuples(st.integers(1, 24), st.integers(1, 24))),  # mono
    arrays(np.uint16, st.tuples(st.integers(1, 24), st.integers(1, 24))),  # depth (mm)
    arrays(
        np.float32, st.tuples(st.integers(1, 24), st.integers(1, 24)), elements=st.floats(-40, 150, width=32)
    ),
)


@settings(max_examples=150, deadline=None)
@given(FRAME_KINDS)
def test_zstd_codec_is_lossless(image):
    enc = codec.choose_encoding(image, "zstd")
    assert enc.startswith(codec.ZSTD + ";")
    back = codec.decode(codec.encode(image, enc), enc, str(image.dtype), image.shape)
    assert back.dtype == image.dtype and back.shape == image.shape
    assert np.array_equal(back.view(np.uint8), image.view(np.uint8))  # bit-exact, NaN payloads included


def test_filters_are_chosen_by_frame_kind():
    assert codec.choose_encoding(np.zeros((2, 2, 3), np.uint8), "zstd").endswith(";planar")
    assert codec.choose_encoding(np.zeros((2, 2), np.uint16), "zstd").endswith(";none")
    assert codec.choose_encoding(np.zeros((2, 2), np.float32), "zstd").endswith(";shuffle")


def test_corrupt_or_lying_payloads_are_refused():
    image = np.arange(64 * 48, dtype=np.uint16).reshape(48, 64)
    enc = codec.choose_encoding(image, "zstd")
    payload = codec.encode(image, enc)
    with pytest.raises(StorageError, match="does not decompress"):
        codec.decode(payload[: len(payload) // 2], enc, "uint16", image.shape)
    with pytest.raises(StorageError, match="metadata says"):
        codec.decode(payload, enc, "uint16", (24, 64))  # the payload holds more than the metadata claims
    with pytest.raises(StorageError, match="unknown frame filter"):
        codec.decode(payload, codec.ZSTD + ";rot13", "uint16", image.shape)
    bomb = codec.encode(np.zeros((4096, 4096), np.uint8), codec.ZSTD + ";planar")  # 16 MB of zeros
    with pytest.raises(StorageError, match="claims 16777216 bytes"):
        codec.decode(bomb, codec.ZSTD + ";planar", "uint8", (8, 8))  # refused from its header, not inflated


@pytest.mark.slow
def test_zstd_frames_are_recorded_like_png_ones(tmp_path):
    port = free_port()
    rig = sim_rig_toml(tmp_path, port, views=3)
    rig.write_text(rig.read_text().replace("[storage]", '[publish]\nframe_encoding = "zstd"\n\n[storage]', 1))
    out = tmp_path / "runs"
    recorder = spawn(
        ["-m", "host", "record", "--config", str(rig), "--out", str(out), "--runs", "1", "--timeout", "90"],
        tmp_path / "recorder.log",
    )
    try:
        agent = spawn(
            ["-m", "agent", "run", "--config", str(rig), "sweep", "--wait-for-host", "30"],
            tmp_path / "agent.log",
        )
        agent.communicate(timeout=120)
        assert agent.returncode == 0, (tmp_path / "agent.log").read_text()[-3000:]
        rec_out, _ = recorder.communicate(timeout=60)
        assert recorder.returncode == 0, (tmp_path / "recorder.log").read_text()[-3000:]
    finally:
        if recorder.poll() is None:
            recorder.kill()
    run = load_run(json.loads(rec_out.strip().splitlines()[-1])["complete"])
    assert run.manifest["received_frames"] == 3
    frames = run.frames_of("color")
    assert {f["encoding"] for f in frames} == {codec.ZSTD + ";planar"}
    # the host's clock minus the board's, plus transit: both clocks are this machine's, so near zero
    assert all(0 <= f["clock_offset_ns"] == f["received_ns"] - f["publish_ns"] < 30e9 for f in frames)
    images = [run.image(f) for f in frames]
    assert images[0].shape == (180, 320, 3) and images[0].dtype == np.uint8
    assert np.abs(images[0].astype(int) - images[1].astype(int)).mean() > 1.0


@pytest.mark.parametrize("shape", [[2.0, 3], [True, 6], ["2", 3], [-2, -3]])
def test_a_raw_frame_whose_shape_is_not_sizes_is_refused(shape):
    with pytest.raises(StorageError, match="shape"):
        codec.decode(bytes(6), codec.RAW, "uint8", shape)


def test_only_a_grab_buffer_in_full_is_its_own_payload():
    grabbed = codec.grab_buffer((6, 8, 3), np.uint8)
    grabbed[...] = np.arange(grabbed.size).reshape(grabbed.shape) % 251
    own = codec.raw_payload(grabbed)
    assert isinstance(own, bytearray) and np.shares_memory(np.frombuffer(own, np.uint8), grabbed)
    for view in (grabbed[::-1], grabbed[1:], grabbed[:, :, ::-1], grabbed.transpose(1, 0, 2)):
        payload = codec.raw_payload(view)  # not the buffer's bytes in their order: copied
        assert isinstance(payload, bytes) and payload == np.ascontiguousarray(view).tobytes()
