"""Products of fused captures: PLY and PNG per capture, the run CSV, the CWSI timeline."""

from __future__ import annotations

import csv
import datetime as dt
import json
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.thermal.fusion import CaptureResult

log = structlog.get_logger()


def save_capture_products(result: CaptureResult, out_dir: Path, stem: str) -> dict[str, str]:
    """PLY (colour, temperature, cwsi per point), a PNG heat map, and the thermal overlay PNG."""
    from host.cloud import write_ply
    from host.pictures import _pyplot

    out_dir.mkdir(parents=True, exist_ok=True)
    ply = write_ply(
        out_dir / f"{stem}_cwsi.ply",
        result.points,
        result.colors,
        {"temperature": result.temperature_c.astype(np.float32), "cwsi": result.cwsi.astype(np.float32)},
    )
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2))
    axes[0].imshow(result.left_rect)
    overlay = result.thermal_on_left
    axes[0].imshow(np.ma.masked_invalid(overlay), cmap="inferno", alpha=0.45)
    axes[0].set_title(
        f"thermal on left (offset {result.registration.offset_px[0]:+.2f}, "
        f"{result.registration.offset_px[1]:+.2f} px, SSIM {result.registration.ssim:.3f})"
    )
    pts = result.points
    order = np.argsort(-pts[:, 2])  # draw the highest points (nearest the camera) last
    for ax, values, label, cmap, span in (
        (axes[1], result.temperature_c, "temperature (degC)", "inferno", None),
        (axes[2], result.cwsi, "CWSI", "RdYlBu_r", (0.0, 1.0)),
    ):
        sc = ax.scatter(
            pts[order, 0],
            -pts[order, 1],
            c=values[order],
            s=0.5,
            cmap=cmap,
            vmin=None if span is None else span[0],
            vmax=None if span is None else span[1],
        )
        ax.set_aspect("equal")
        ax.set_xlabel("x (m, left camera)")
        ax.set_ylabel("-y (m)")
        fig.colorbar(sc, ax=ax, label=label, shrink=0.8)
    s = result.summary
    axes[2].set_title(
        f"canopy CWSI {s['canopy_cwsi']:.3f} (T_wet {s['t_wet_c']:.2f}, T_dry {s['t_dry_c']:.2f} degC)"
    )
    axes[1].set_title(f"{s['points']} canopy points")
    fig.tight_layout()
    png = out_dir / f"{stem}_cwsi.png"
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return {"ply": str(ply), "png": str(png)}


CSV_COLUMNS = (
    "step",
    "trigger_id",
    "capture_time",
    "points",
    "canopy_cwsi",
    "canopy_mean_temp_c",
    "t_wet_c",
    "t_dry_c",
    "air_temp_c",
    "illumination",
    "cwsi_clipped_low",
    "cwsi_clipped_high",
    "registration_offset_x_px",
    "registration_offset_y_px",
    "registration_ssim",
    "homography_transfer_rms_px",
    "control_point_error_px",
    "kmeans_removed",
    "kmeans_leaf_groups",
    "outliers_removed",
    "flags",
    "trustworthy",
    "reasons",
    "error",
)


def write_run_csv(rows: list[dict[str, Any]], path: Path) -> Path:
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow(row)
    return path


def plot_cwsi_timeline(run_dirs: list[Path], out_png: Path) -> Path:
    """CWSI versus time across the runs of a day, with air temperature and illumination."""
    from host.pictures import _pyplot

    times, cwsi, air, light = [], [], [], []
    for run_dir in run_dirs:
        summary_path = Path(run_dir) / "products" / "thermal" / "thermal_summary.json"
        if not summary_path.exists():
            log.warning("run has no thermal summary; skipped", run=str(run_dir))
            continue
        for row in json.loads(summary_path.read_text()).get("captures", []):
            if row.get("error") or row.get("capture_ns") is None:
                continue
            times.append(row["capture_ns"] / 1e9)
            cwsi.append(row["canopy_cwsi"])
            air.append(row.get("air_temp_c"))
            light.append(row.get("illumination"))
    if not times:
        raise ReconstructionError("CWSI timeline: none of the runs has a processed thermal capture")
    order = np.argsort(times)
    stamps = [dt.datetime.fromtimestamp(times[i], tz=dt.UTC) for i in order]
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4.5))
    ax.plot(stamps, [cwsi[i] for i in order], "o-", color="tab:blue", label="canopy CWSI")
    ax.set_ylabel("CWSI")
    ax.set_ylim(0, 1)
    ax.set_xlabel("time (UTC)")
    twin = ax.twinx()
    if any(a is not None for a in air):
        twin.plot(stamps, [air[i] for i in order], "s--", color="tab:red", label="air temperature (degC)")
        twin.set_ylabel("air temperature (degC)")
    if any(v is not None for v in light):
        third = ax.twinx()
        third.spines["right"].set_position(("axes", 1.12))
        third.plot(stamps, [light[i] for i in order], "^:", color="tab:orange", label="illumination")
        third.set_ylabel("illumination")
    fig.legend(loc="upper left")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    return out_png
