"""The calibration capture plan: someone shows a chessboard to a stereo camera; the engine keeps only
frame sets with the board in both images that add coverage, stops at N views, reports coverage, faults
a view that never comes (naming the camera and what is missing); recorded end to end over loopback
Zenoh, the host calibrates the run to the reference figures (stereo RMS <= 0.5 px, baseline 83.6 mm).

The camera serves the real OpenCV stereo chessboard pairs (640x480, 9x6 inner corners, 25 mm squares)
with a frame without a board between two pairs, as when the board is carried to its next place."""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh
from pydantic import BaseModel, ConfigDict

from agent.capture.calibration import CoverageTracker, ViewFeatures, find_board
from agent.capture.engine import RunEngine, RunState
from agent.capture.plans import CalibrationCapture, Step
from agent.drivers.base import CameraSettings, Frame, FrameSet, SafeStateMixin, Trigger
from agent.errors import PlanError
from tests.engine.fakes import wait_for

NUMBERS = [f"{i:02d}" for i in [*range(1, 10), *range(11, 15)]]  # there is no pair 10
BASELINE_M = 0.0836


class BoardStereoCamera(SafeStateMixin):
    """A stereo camera (``left``/``right`` streams) cycling through the sample pairs, a blank frame
    before each; each frame says which file it is (``source``)."""

    role = "camera"
    streams = ("left", "right")

    class Options(BaseModel):
        model_config = ConfigDict(extra="forbid")
        folder: str
        right_sees_board: bool = True

    def __init__(self, name: str, options: Options, ctx: Any = None):
        self.name = name
        self.options = options
        folder = Path(options.folder)
        blank = cv2.GaussianBlur(np.random.default_rng(1).integers(0, 255, (480, 640), np.uint8), (0, 0), 6)
        self.sequence: list[tuple[str, np.ndarray, np.ndarray]] = []
        for n in NUMBERS:
            left = cv2.imread(str(folder / f"left{n}.jpg"), cv2.IMREAD_GRAYSCALE)
            right = cv2.imread(str(folder / f"right{n}.jpg"), cv2.IMREAD_GRAYSCALE)
            self.sequence.append(("blank", blank, blank))
            self.sequence.append((n, left, right if options.right_sees_board else blank))
        self.blank = blank
        self.hidden = False  # True: nobody is showing the board
        self.grabs = 0
        self.served: list[str] = []

    def open(self) -> None: ...
    def close(self) -> None: ...
    def probe(self) -> dict[str, Any]:
        return {"frames": len(self.sequence)}

    def health(self) -> dict[str, Any]:
        return {"ok": True}

    def settings(self) -> CameraSettings:
        return CameraSettings(exposure_us=1000.0, gain=1.0)

    def configure(self, settings: CameraSettings) -> CameraSettings:
        return self.settings()

    def grab(self, trigger: Trigger, timeout: float) -> FrameSet:
        source, left, right = self.sequence[self.grabs % len(self.sequence)]
        if self.hidden:
            source, left, right = "blank", self.blank, self.blank
        self.grabs += 1
        self.served.append(source)
        now = time.time_ns()
        frames = {
            stream: Frame(
                stream=stream, image=image, capture_ns=now, sequence=self.grabs, extra={"source": source}
            )
            for stream, image in (("left", left), ("right", right))
        }
        return FrameSet(
            camera=self.name, trigger_id=trigger.trigger_id, frames=frames, settings=self.settings().to_dict()
        )


@pytest.fixture(scope="module")
def folder(shared_data) -> Path:
    return shared_data / "opencv_stereo_calib"


def plan(views: int = 12, **kw: Any) -> CalibrationCapture:
    coverage = {"patience_s": 0.1, **kw.pop("coverage", {})}
    return CalibrationCapture(
        cameras=["stereo"],
        views=views,
        rate_hz=60,
        timeout_s=kw.pop("timeout_s", 20),
        coverage=coverage,
        **kw,
    )


def run_engine(camera: BoardStereoCamera, spec: CalibrationCapture, timeout: float = 30):
    delivered: list[tuple[int, FrameSet]] = []
    events: list[dict[str, Any]] = []

    def sink(run, step, frameset, pose):
        delivered.append((step.index, frameset))
        return len(frameset.frames)

    engine = RunEngine("rig", {"stereo": camera}, sink, events.append, grab_timeout_s=1.0, poll_s=0.01)
    run = engine.start("calibrate", spec)
    return engine, run, delivered, events


def test_only_new_board_views_are_kept_and_the_run_stops_at_n(folder):
    camera = BoardStereoCamera("stereo", BoardStereoCamera.Options(folder=str(folder)))
    engine, run, delivered, events = run_engine(camera, plan(views=12))
    engine.wait(60)
    assert run.state == RunState.COMPLETED, run.error
    assert [s for s, _ in delivered] == list(range(12))
    kept = [fs.frames["left"].extra["source"] for _, fs in delivered]
    assert "blank" in camera.served and "blank" not in kept  # frames without the board were tried, refused
    assert len(set(kept)) == 12  # no view twice
    # pairs 09 and 13 are 0.045 apart (same place, same tilt): one repeats the other at min_distance 0.05
    assert not {"09", "13"} <= set(kept)
    for _, fs in delivered:
        for stream in ("left", "right"):
            cal = fs.frames[stream].extra["calibration"]
            x0, y0, x1, y1 = cal["corners_px_bbox"]
            assert cal["found"] and 0 <= x0 < x1 <= 640 and 0 <= y0 < y1 <= 480
            assert cal["coverage"]["cells_total"] == 36
    steps = [e for e in events if e["type"] == "step"]
    assert [e["coverage"]["views"] for e in steps] == list(range(1, 13))
    covered = [e["coverage"]["cells_covered"] for e in steps]
    assert covered == sorted(covered) and 3 <= covered[-1] <= 12
    assert sum(sum(row) for row in steps[-1]["coverage"]["positions"]) == 12
    attempts = [e for e in events if e["type"] == "attempt"]
    assert any(
        "board not found in stereo/left, stereo/right" in e["reason"] for e in attempts if not e["accepted"]
    )
    assert sum(e["accepted"] for e in attempts) == 12
    assert engine.run.progress()["feedback"].startswith("view 12/12 accepted")


def test_a_view_that_never_comes_faults_the_step_naming_the_camera(folder):
    camera = BoardStereoCamera(
        "stereo", BoardStereoCamera.Options(folder=str(folder), right_sees_board=False)
    )
    engine, run, delivered, events = run_engine(camera, plan(views=5, timeout_s=0.6))
    engine.wait(10)
    assert run.state == RunState.FAULTED and run.error_device == "stereo"
    assert "calibration view 1/5: no frame set accepted within 0.6 s" in run.error
    # blank frames hide the board from both; the right camera never sees it: it is named first
    tries = camera.grabs
    assert f"(of {tries} tries, missing in stereo/right {tries}, stereo/left {(tries + 1) // 2}" in run.error
    assert not delivered
    [fault] = [e for e in events if e["type"] == "state" and e["to"] == "faulted"]
    assert fault["device"] == "stereo"


def test_abort_while_waiting_for_the_board_is_immediate(folder):
    camera = BoardStereoCamera(
        "stereo", BoardStereoCamera.Options(folder=str(folder), right_sees_board=False)
    )
    engine, run, _, _ = run_engine(camera, plan(views=5, timeout_s=600))
    wait_for(lambda: camera.grabs >= 3, 10, "a few tries")
    t = time.monotonic()
    engine.abort("person gave up")
    engine.wait(5)
    assert run.state == RunState.ABORTED and time.monotonic() - t < 1.0


def test_pause_while_waiting_for_the_board_holds_without_timing_out(folder):
    camera = BoardStereoCamera("stereo", BoardStereoCamera.Options(folder=str(folder)))
    camera.hidden = True
    engine, run, delivered, _ = run_engine(camera, plan(views=3, timeout_s=1.0))
    wait_for(lambda: camera.grabs >= 2, 10, "a few tries")
    engine.pause()
    wait_for(lambda: run.state == RunState.PAUSED, 5, "paused while waiting")
    grabs = camera.grabs
    time.sleep(1.2)  # longer than the view's timeout: a paused run neither grabs nor times out
    assert run.state == RunState.PAUSED and camera.grabs == grabs and not delivered
    camera.hidden = False
    engine.resume()
    engine.wait(30)
    assert run.state == RunState.COMPLETED, run.error
    assert len(delivered) == 3


def test_coverage_tracker_refuses_repeats_and_covered_cells_until_patience(folder, monkeypatch):
    import agent.capture.calibration as calibration

    # the tracker's own clock, advanced by hand: board detection on a loaded machine can take longer
    # than the patience, which would accept the covered cell early
    clock = [1000.0]
    fake_time = SimpleNamespace(monotonic=lambda: clock[0], perf_counter=time.perf_counter)
    monkeypatch.setattr(calibration, "time", fake_time)
    camera = BoardStereoCamera("stereo", BoardStereoCamera.Options(folder=str(folder)))
    tracker = CoverageTracker(plan(views=5, coverage={"patience_s": 0.3}))
    pair = {}
    for _ in range(len(camera.sequence)):
        fs = camera.grab(Trigger("t", 0), 1.0)
        pair[camera.served[-1]] = fs

    def cell(fs: FrameSet) -> tuple[int, int, int, int]:
        return tracker.cell_of(ViewFeatures.of(find_board(fs.frames["left"].image, tracker.board), 640, 480))

    step = Step(index=0, motion=None, settle_s=0, cameras=("stereo",))
    ok, info = tracker.accept(step, [pair["blank"]])
    assert not ok and info["missing"] == ["stereo/left", "stereo/right"] and info["device"] == "stereo"
    ok, info = tracker.accept(step, [pair["04"]])
    assert ok and info["coverage"]["new_cell"] and info["coverage"]["cells_covered"] == 1
    step = Step(index=1, motion=None, settle_s=0, cameras=("stereo",))
    ok, info = tracker.accept(step, [pair["04"]])
    assert not ok and "repeats accepted view 1" in info["reason"]
    # pair 12: another view in the same cell (centre, large, tilted): only once patience has run out
    assert cell(pair["12"]) == cell(pair["04"])
    ok, info = tracker.accept(step, [pair["12"]])
    assert not ok and "is covered" in info["reason"] and "still wanted" in info["reason"]
    clock[0] += 0.31  # the patience runs out
    ok, info = tracker.accept(step, [pair["12"]])
    assert ok and not info["coverage"]["new_cell"] and info["coverage"]["views"] == 2


def test_plan_checks():
    assert len(plan(views=7).steps()) == 7
    with pytest.raises(ValueError):
        CalibrationCapture(cameras=["a"], board={"kind": "charuco", "columns": 5, "rows": 7, "square_mm": 30})
    with pytest.raises(ValueError):
        CalibrationCapture(cameras=["a", "b"], stereo_pair=["a", "c"])
    with pytest.raises(PlanError, match="coverage"):
        plan().with_params({"coverage": {"size_edges": [0.5, 0.3]}})


# ------------------------------------------------------------------------------------- end to end
def test_recorded_calibration_run_calibrates_the_stereo_pair(tmp_path, folder, monkeypatch):
    from agent.bus import zenoh_config
    from agent.config import load_config
    from agent.daemon import Agent
    from agent.drivers import registry
    from host.calibration import load_calibration
    from host.process import process_run
    from host.recorder import Recorder
    from tests.engine.e2e import RIG, free_port

    monkeypatch.setitem(registry.DRIVERS, "test.board_stereo", f"{__name__}:BoardStereoCamera")
    port = free_port()
    rig = tmp_path / "rig.toml"
    rig.write_text(f"""
[rig]
id = "{RIG}"

[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
multicast_scouting = false

[storage]
spool_dir = "spool"
journal_dir = "journal"

[logging]
format = "json"

[devices.stereo]
driver = "test.board_stereo"
folder = "{folder}"

[plans.calibrate]
kind = "calibration"
cameras = ["stereo"]
views = 13
rate_hz = 60
timeout_s = 20
board = {{ columns = 9, rows = 6, square_mm = 25 }}
coverage = {{ patience_s = 0.1, min_distance = 0.04 }}
""")
    config = load_config(rig)
    agent = Agent(config)
    agent.start()
    session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    recorder = Recorder(tmp_path / "runs", session, rig=RIG)
    try:
        run = agent.engine.start("calibrate", config.plans["calibrate"])
        [run_dir] = recorder.wait_complete(1, timeout=60)
        wait_for(lambda: run.state.value == "completed", 20, "the run to complete")
    finally:
        recorder.close()
        session.close()
        agent.shutdown()
    summary = process_run(run_dir)
    assert summary["pipelines"] == ["calibration"]
    [result] = summary["calibration"]["calibrations"]
    assert result["kind"] == "stereo" and result["views_used"] >= 12
    calibration = load_calibration(run_dir / "products" / "calibration.json")
    assert calibration["rms_px"] <= 0.5
    assert abs(calibration["baseline_m"] - BASELINE_M) <= 0.01 * BASELINE_M
    assert (run_dir / "products" / "calibration.png").stat().st_size > 10_000
    from host.runs import load_run

    frames = load_run(run_dir).frames
    assert len(frames) == 26 and {f["source"] for f in frames} == set(NUMBERS)
    assert all(
        f["calibration"]["found"] and f["calibration"]["coverage"]["views_wanted"] == 13 for f in frames
    )


def test_charuco_outline_comes_from_the_markers_even_with_part_of_the_board_hidden():
    from agent.capture.plans import CalibrationBoard

    board = CalibrationBoard(kind="charuco", columns=7, rows=5, square_mm=40, marker_mm=30)
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100)
    texture = cv2.aruco.CharucoBoard((7, 5), 40.0, 30.0, dictionary).generateImage((700, 500), marginSize=0)
    # squares are 100 px in the texture: the inner-corner outline runs from (100, 100) to (600, 400)
    corners = np.float32([[0, 0], [700, 0], [700, 500], [0, 500]])
    placed = np.float32([[300, 200], [1000, 120], [1000, 700], [300, 620]])  # turned: right side nearer
    warp = cv2.getPerspectiveTransform(corners, placed)
    image = cv2.warpPerspective(texture, warp, (1280, 800), borderValue=255)
    truth = cv2.perspectiveTransform(
        np.float32([[[100, 100]], [[600, 100]], [[600, 400]], [[100, 400]]]), warp
    ).reshape(4, 2)
    outline = find_board(image, board, max_px=640)
    assert outline is not None and np.abs(outline - truth).max() < 3.0
    image[:, 800:] = 255  # hide the right third: the homography still places the whole board
    hidden = find_board(image, board, max_px=640)
    assert hidden is not None and np.abs(hidden - truth).max() < 6.0
    features = ViewFeatures.of(outline, 1280, 800)
    assert features.tilt_x < -0.1  # left edge shorter than the right one
    assert find_board(np.full((800, 1280), 255, np.uint8), board) is None


def test_host_targets_pair_streams_or_the_plans_stereo_pair_and_calibrate_the_rest_mono():
    from host.calibration_run import calibration_targets

    def frame(camera, stream, step, dtype="uint8", found=True):
        return {
            "camera": camera,
            "stream": stream,
            "step": step,
            "dtype": dtype,
            "file": f"{camera}{stream}{step}",
            "calibration": {"found": found},
        }

    frames = [
        f
        for s in range(3)
        for f in (
            frame("stereo", "left", s),
            frame("stereo", "right", s),
            frame("stereo", "depth", s, "uint16"),
            frame("cam", "color", s),
            frame("a", "color", s),
            frame("b", "color", s),
            frame("t", "thermal", s, "float32"),
        )
    ]
    assert calibration_targets(frames, ["a", "b"]) == [
        ("stereo", ("a", "color"), ("b", "color")),
        ("stereo", ("stereo", "left"), ("stereo", "right")),
        ("mono", ("cam", "color"), None),
    ]
    assert ("mono", ("a", "color"), None) in calibration_targets(frames)
