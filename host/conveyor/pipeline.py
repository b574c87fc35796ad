"""The conveyor pipeline on a stream of RGB-D frames: belt, segments, tracks, one result per tuber.

Frames are processed as they come (a recorded run or a folder is read lazily): the belt plane is fitted on
the first frames, then every frame is segmented and its tubers are added to the tracks; a track that has
left the view is fused and measured at once and its points are dropped, so memory stays bounded on a long
belt. Timings per step are kept for the bench.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.conveyor.belt import BeltPlane, backproject, fit_belt
from host.conveyor.frames import RGBDFrame
from host.conveyor.measure import MeasureOptions, TuberResult, measure_track
from host.conveyor.segment import SegmentOptions, segment_frame
from host.conveyor.track import Observation, Tracker

log = structlog.get_logger("phenorig.conveyor")


@dataclass(frozen=True)
class ConveyorOptions:
    belt_frames: int = 3
    max_speed_mps: float = 3.0
    point_stride: int = 1  # keep every n-th pixel (per axis) of a tuber in its views
    segment: SegmentOptions = field(default_factory=SegmentOptions)
    measure: MeasureOptions = field(default_factory=MeasureOptions)
    min_track_frames: int = 3
    flying_jump_mm: float = 6.0


@dataclass
class ConveyorResult:
    belt: BeltPlane
    tubers: list[TuberResult]
    frames: int
    duration_s: float
    speed_mps: float | None
    speed_spread_mps: float | None
    direction: list[float] | None
    timings_s: dict[str, float]
    short_tracks: int
    quality: dict[str, Any]
    trustworthy: bool
    preview: dict[str, Any] = field(default_factory=dict)


def flying_pixels(depth_mm: np.ndarray, jump_mm: float) -> np.ndarray:
    """Pixels on a depth jump: a stereo camera mixes the two surfaces there ("flying pixels", placed in
    the air beside the silhouette); their 3x3 neighbourhood spans more than ``jump_mm``."""
    d = depth_mm.astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    high = cv2.dilate(d, kernel)
    low = -cv2.dilate(-np.where(depth_mm > 0, d, 65535.0).astype(np.float32), kernel)
    return (high - low) > jump_mm


class ConveyorRun:
    """Feed frames one by one (``add``), then ``finish()``."""

    def __init__(self, options: ConveyorOptions = ConveyorOptions()):
        self.o = options
        self.belt: BeltPlane | None = None
        self.pending: list[RGBDFrame] = []
        self.tracker: Tracker | None = None
        self.results: list[TuberResult] = []
        self.short_tracks = 0
        self.timings = {
            "belt": 0.0,
            "heights": 0.0,
            "segment": 0.0,
            "points": 0.0,
            "track": 0.0,
            "measure": 0.0,
        }
        self.frames = 0
        self.t_first: float | None = None
        self.t_last = 0.0
        self.preview: dict[str, Any] = {}
        self._rays = None
        self._last_t: float | None = None

    def add(self, frame: RGBDFrame) -> None:
        frame.check()
        if self._last_t is not None and frame.t_s <= self._last_t:
            raise ReconstructionError(f"frame {frame.index}: time {frame.t_s:.4f} s does not advance")
        self._last_t = frame.t_s
        if self.belt is None:
            self.pending.append(frame)
            if len(self.pending) < self.o.belt_frames:
                return
            t0 = time.perf_counter()
            self.belt = fit_belt(self.pending)
            self.timings["belt"] += time.perf_counter() - t0
            self._rays = frame.intrinsics.rays()
            self.tracker = Tracker(self.o.max_speed_mps / 10.0)  # >= 10 fps
            queued, self.pending = self.pending, []
            for f in queued:
                self._process(f)
            return
        self._process(frame)

    def _process(self, frame: RGBDFrame) -> None:
        belt, intr = self.belt, frame.intrinsics
        self.frames += 1
        self.t_first = frame.t_s if self.t_first is None else self.t_first
        self.t_last = frame.t_s
        t0 = time.perf_counter()
        heights = belt.height_map(frame.depth_mm, intr, self._rays)
        t1 = time.perf_counter()
        px = belt.d / intr.fx  # a pixel's size on the belt (m)
        segments = segment_frame(heights, frame.color, px * px * intr.fx / intr.fy, px, self.o.segment)
        t2 = time.perf_counter()
        to_belt = belt.cam_to_belt()
        stride = np.zeros(frame.depth_mm.shape, bool)
        stride[:: self.o.point_stride, :: self.o.point_stride] = True
        stride &= ~flying_pixels(frame.depth_mm, self.o.flying_jump_mm)
        obs = []
        for seg in segments:
            pts, idx = backproject(frame.depth_mm, intr, seg.mask & stride, self._rays)
            if len(pts) < 50:
                continue
            pts = pts @ to_belt[:3, :3].T + to_belt[:3, 3]
            colors = frame.color.reshape(-1, 3)[idx]
            obs.append(
                Observation(frame.index, frame.t_s, pts, colors, seg.touches_border, seg.split_from_group)
            )
        t3 = time.perf_counter()
        ended = self.tracker.update(obs, frame.t_s)
        t4 = time.perf_counter()
        self._measure(ended)
        t5 = time.perf_counter()
        if not self.preview or len(segments) > self.preview["count"]:
            self.preview = {"frame": frame, "masks": [s.mask for s in segments], "count": len(segments)}
        for key, dt in zip(
            ("heights", "segment", "points", "track", "measure"),
            (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4),
            strict=True,
        ):
            self.timings[key] += dt

    def _measure(self, tracks) -> None:
        for track in tracks:
            if len(track.observations) < self.o.min_track_frames:
                self.short_tracks += 1  # noise blobs and tubers glimpsed at the very start/end
                continue
            result = measure_track(track, self.o.measure)
            result.traits["first_frame"] = track.observations[0].frame
            result.traits["last_frame"] = track.observations[-1].frame
            result.traits["first_t_s"] = track.observations[0].t_s
            result.reference = track.observations[
                int(
                    np.argmin([abs(o.centroid[0]) if not o.touches_border else 9 for o in track.observations])
                )
            ]
            result.offset_at = dict(zip([o.frame for o in track.observations], track.offsets, strict=True))
            self.results.append(result)
            log.info(
                "tuber measured",
                step="measure",
                track=track.id,
                trustworthy=result.trustworthy,
                volume_ml=result.traits.get("volume_ml"),
            )

    def finish(self) -> ConveyorResult:
        if self.belt is None:
            raise ReconstructionError(
                f"only {len(self.pending)} frames: need {self.o.belt_frames} to find the belt"
            )
        t0 = time.perf_counter()
        self._measure(self.tracker.close())
        self.timings["measure"] += time.perf_counter() - t0
        self.results.sort(key=lambda r: r.traits.get("first_t_s", 0.0) if r.traits else 0.0)
        speed, spread, direction = self.tracker.speed_mps()
        checks = {
            "belt_plane_rms_mm": {
                "ok": self.belt.rms_m < 0.002,
                "value": round(self.belt.rms_m * 1000, 3),
                "limit": "< 2 mm (3 mm inlier gate)",
            },
            "belt_inliers": {
                "ok": self.belt.inlier_fraction > 0.4,
                "value": round(self.belt.inlier_fraction, 3),
                "limit": "> 0.4",
            },
            "belt_speed_measured": {
                "ok": speed is not None,
                "value": None if speed is None else round(speed, 4),
                "limit": "measured",
            },
        }
        if speed is not None:
            checks["belt_speed_steady"] = {
                "ok": spread <= 0.1 * speed + 0.01,
                "value": round(spread, 4),
                "limit": "MAD <= 10 % of the speed",
            }
        return ConveyorResult(
            belt=self.belt,
            tubers=self.results,
            frames=self.frames,
            duration_s=self.t_last - (self.t_first or 0.0),
            speed_mps=speed,
            speed_spread_mps=spread,
            direction=None if direction is None else direction.tolist(),
            timings_s=dict(self.timings),
            short_tracks=self.short_tracks,
            quality=checks,
            trustworthy=all(c["ok"] for c in checks.values()),
            preview=self.preview,
        )


def analyse_stream(
    frames: Iterable[RGBDFrame], options: ConveyorOptions = ConveyorOptions(), progress=None
) -> ConveyorResult:
    run = ConveyorRun(options)
    for frame in frames:
        run.add(frame)
        if progress is not None:
            progress.update(1)
    return run.finish()
