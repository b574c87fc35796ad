"""Products of a conveyor run: per-tuber CSV, one PLY per tuber, the summary JSON and a picture."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from host.cloud import write_ply
from host.runs import write_json_atomic

CSV_COLUMNS = (
    "tuber",
    "track_id",
    "trustworthy",
    "length_mm",
    "width_mm",
    "visible_height_mm",
    "thickness_mm",
    "volume_ml",
    "volume_ellipsoid_ml",
    "top_coverage",
    "views",
    "frames_seen",
    "first_t_s",
    "reasons",
    "truth_id",
    "truth_volume_ml",
    "truth_length_mm",
    "truth_width_mm",
    "truth_height_mm",
)


def truth_columns(truth: dict[str, Any] | None) -> dict[str, Any]:
    if not truth:
        return {}
    return {
        "truth_id": truth["id"],
        "truth_volume_ml": round(truth["volume_m3"] * 1e6, 2),
        "truth_length_mm": round(truth["axis_lengths_m"][0] * 1000, 2),
        "truth_width_mm": round(truth["axis_lengths_m"][1] * 1000, 2),
        "truth_height_mm": round(truth["height_m"] * 1000, 2),
    }


def rows_of(result: Any) -> list[dict[str, Any]]:
    rows = []
    for k, t in enumerate(result.tubers, 1):
        row = {
            "tuber": k,
            "track_id": t.track_id,
            "trustworthy": t.trustworthy,
            "reasons": "; ".join(t.reasons),
        }
        row.update({c: t.traits.get(c) for c in CSV_COLUMNS if c in t.traits})
        row.update(truth_columns(t.truth))
        rows.append(row)
    return rows


def summary_of(result: Any, rows: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "pipeline": "conveyor",
        "frames": result.frames,
        "duration_s": round(result.duration_s, 3),
        "tuber_count": len(result.tubers),
        "trustworthy_count": sum(t.trustworthy for t in result.tubers),
        "short_tracks_ignored": result.short_tracks,
        "belt": {
            "normal_cam": result.belt.normal.round(6).tolist(),
            "camera_height_m": round(result.belt.d, 5),
            "plane_rms_mm": round(result.belt.rms_m * 1000, 3),
            "speed_mps": None if result.speed_mps is None else round(result.speed_mps, 4),
            "speed_spread_mps": None
            if result.speed_spread_mps is None
            else round(result.speed_spread_mps, 4),
            "direction_belt_xy": result.direction,
        },
        "trustworthy": result.trustworthy,
        "quality": result.quality,
        "tubers": [{**row, "quality": t.quality} for row, t in zip(rows, result.tubers, strict=True)],
        "timings_s": {k: round(v, 3) for k, v in result.timings_s.items()},
        "method": {
            "segmentation": "height above the fitted belt plane; touching tubers split by a rising cut level",
            "motion": "belt displacement from the tubers' caps, frame to frame (estimated, not assumed)",
            "volume": "central-symmetry completion of the seen top, bottom on the belt (host/conveyor/measure.py)",
        },
    }


def picture(result: Any, path: Path) -> Path:
    """The busiest frame with every segment outlined, and a bar per tuber: measured volume (and truth)."""
    prev = result.preview
    frame = prev.get("frame")
    if frame is None:
        canvas = np.zeros((360, 640, 3), np.uint8)
    else:
        canvas = cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR)
        for k, mask in enumerate(prev["masks"]):
            contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            colour = tuple(
                int(c) for c in cv2.applyColorMap(np.uint8([[37 * k % 255]]), cv2.COLORMAP_TURBO)[0, 0]
            )
            cv2.drawContours(canvas, contours, -1, colour, 2)
    h, w = canvas.shape[:2]
    chart = np.full((max(160, h // 2), w, 3), 255, np.uint8)
    vols = [t.traits.get("volume_ml") or 0 for t in result.tubers]
    top = max([*vols, *[(t.truth or {}).get("volume_m3", 0) * 1e6 for t in result.tubers], 1.0])
    n = max(1, len(vols))
    bar = max(2, (w - 20) // n)
    for k, t in enumerate(result.tubers):
        x = 10 + k * bar
        v = vols[k]
        y = int((chart.shape[0] - 20) * v / top)
        colour = (60, 160, 60) if t.trustworthy else (40, 40, 220)
        cv2.rectangle(
            chart, (x, chart.shape[0] - 10 - y), (x + max(1, bar - 3), chart.shape[0] - 10), colour, -1
        )
        if t.truth:
            ty = int((chart.shape[0] - 20) * t.truth["volume_m3"] * 1e6 / top)
            cv2.line(
                chart,
                (x, chart.shape[0] - 10 - ty),
                (x + max(1, bar - 3), chart.shape[0] - 10 - ty),
                (0, 0, 0),
                2,
            )
    cv2.putText(
        chart,
        f"{len(vols)} tubers: volume (green trustworthy, red flagged; black line = truth)",
        (10, 18),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    cv2.imwrite(str(path), np.vstack([canvas, chart]))
    return path


def write_products(result: Any, out: Path) -> dict[str, Any]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = rows_of(result)
    csv_path = out / "tubers.csv"
    with open(csv_path, "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    plys = []
    for row, t in zip(rows, result.tubers, strict=True):
        if len(t.points):
            path = out / f"tuber_{row['tuber']:03d}.ply"
            write_ply(path, t.points, t.colors)
            plys.append(str(path.name))
    summary = summary_of(result, rows)
    summary["files"] = {
        "csv": csv_path.name,
        "plys": plys,
        "picture": picture(result, out / "conveyor.png").name,
    }
    write_json_atomic(out / "conveyor.json", summary)
    return summary
