"""A recorded gantry run fused capture by capture (``process_thermal_run``)."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.stage import stage
from host.thermal.config import ThermalConfig
from host.thermal.fusion import process_capture
from host.thermal.geometry import FusionGeometry
from host.thermal.products import plot_cwsi_timeline, save_capture_products, write_run_csv

log = structlog.get_logger()


def _illumination(meta: dict[str, Any]) -> Any:
    """The light level a sensor recorded with the frame (``environment.<sensor>.illuminance_lux``)."""
    recorded = {k: v for k, v in meta.items() if k != "ground_truth"}
    for key in ("illuminance_lux", "illumination"):
        value = _find_key(recorded, key)
        if value is not None:
            return value
    return None


def _find_key(obj: Any, key: str) -> Any:
    if isinstance(obj, dict):
        if key in obj:
            return obj[key]
        for value in obj.values():
            found = _find_key(value, key)
            if found is not None:
                return found
    return None


def _thermal_degc(matrix: np.ndarray, source: str) -> np.ndarray:
    """A recorded thermal frame must be degC: an 8-bit picture or kelvin values are refused."""
    from host.files.thermal import check_thermal_degc

    return check_thermal_degc(np.asarray(matrix), source)


def _load_calibration_file(path: Path) -> tuple[dict, dict]:
    data = json.loads(Path(path).read_text())
    if "stereo" in data and "thermal" in data:
        return data["stereo"], data["thermal"]
    if "thermal" in data:  # a stereo calibration record with the thermal section saved beside it
        return data, data["thermal"]
    raise ReconstructionError(f"{path}: no thermal calibration in it (expected a 'thermal' section)")


def geometry_from_sim_metadata(left_meta: dict, thermal_meta: dict) -> FusionGeometry:
    """The true geometry a simulated gantry run carries in its metadata (rectified pair)."""
    intr = left_meta.get("intrinsics") or {}
    baseline = _find_key({k: v for k, v in left_meta.items() if k != "ground_truth"}, "baseline_m")
    geometry = _find_key(thermal_meta.get("ground_truth") or {}, "thermal_geometry")
    t_intr = thermal_meta.get("intrinsics") or {}
    if not intr or baseline is None or geometry is None or not t_intr:
        raise ReconstructionError(
            "thermal fusion: no calibration given and the frames carry no simulated "
            "geometry (left intrinsics + baseline_m, thermal intrinsics + "
            "thermal_geometry); pass --calibration"
        )
    stereo = {
        "rectified": True,
        "image_size": [intr["width"], intr["height"]],
        "fx": intr["fx"],
        "fy": intr.get("fy", intr["fx"]),
        "cx": intr["cx"],
        "cy": intr["cy"],
        "baseline_m": baseline,
    }
    t_from_l = np.array(geometry["thermal_from_colour"], float)
    thermal = {
        "K": [[t_intr["fx"], 0, t_intr["cx"]], [0, t_intr["fy"], t_intr["cy"]], [0, 0, 1]],
        "dist": [0, 0, 0, 0, 0],
        "image_size": [t_intr["width"], t_intr["height"]],
        "R": t_from_l[:3, :3].tolist(),
        "T": t_from_l[:3, 3].tolist(),
    }
    return FusionGeometry.from_calibrations(stereo, thermal)


def process_thermal_run(
    run_dir: Path,
    *,
    calibration: Path | None = None,
    air_temp_c: float | None = None,
    config: ThermalConfig | dict | None = None,
) -> dict[str, Any]:
    """Fuse every capture of a recorded gantry run; writes ``products/thermal/`` and returns a summary."""
    from tqdm import tqdm

    from host.runs import load_run, write_json_atomic

    # the options first: a bad one is refused before anything is read or written
    config = config if isinstance(config, ThermalConfig) else ThermalConfig.from_dict(config)
    run = load_run(run_dir)
    captures = _captures_by_step(run.frames)
    if not captures:
        raise ReconstructionError(f"{run_dir}: no thermal frames")
    calibration = calibration or _calibration_beside(Path(run_dir))
    geometry = FusionGeometry.from_calibrations(*_load_calibration_file(calibration)) if calibration else None
    sources = {"geometry": str(calibration) if calibration else None}
    out_dir = run.products / "thermal"
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for step in tqdm(sorted(captures, key=lambda s: (s is None, s)), desc="thermal fusion", unit="capture"):
        with stage("thermal/run", run=str(run_dir), step=step):
            rows.append(_fuse_step(run, step, captures[step], geometry, air_temp_c, config, out_dir, sources))
    csv_path = write_run_csv(rows, out_dir / "thermal_cwsi.csv")
    ok_rows = [r for r in rows if not r.get("error")]
    summary = {
        "run": str(run_dir),
        "captures": rows,
        "csv": str(csv_path),
        "geometry": sources["geometry"],
        "processed": len(ok_rows),
        "failed": len(rows) - len(ok_rows),
        "ok": bool(ok_rows) and len(ok_rows) == len(rows) and not any(r.get("flags") for r in ok_rows),
        "trustworthy": bool(ok_rows) and len(ok_rows) == len(rows) and all(r["trustworthy"] for r in ok_rows),
        "mean_canopy_cwsi": float(np.mean([r["canopy_cwsi"] for r in ok_rows])) if ok_rows else None,
    }
    write_json_atomic(out_dir / "thermal_summary.json", summary)
    if ok_rows:
        plot_cwsi_timeline([Path(run_dir)], out_dir / "cwsi_timeline.png")
    log.info(
        "thermal run processed", run=str(run_dir), processed=summary["processed"], failed=summary["failed"]
    )
    return summary


def _captures_by_step(frames: list[dict[str, Any]]) -> dict[Any, dict[str, dict]]:
    """{step: {stream: frame}} of the steps that have a thermal frame."""
    by_step: dict[Any, dict[str, dict]] = {}
    for frame in frames:
        if frame["stream"] in ("left", "right", "thermal"):
            by_step.setdefault(frame.get("step"), {})[frame["stream"]] = frame
    return {k: v for k, v in by_step.items() if "thermal" in v}


def _calibration_beside(run_dir: Path) -> Path | None:
    """A ``calibration.json`` in the run folder or the folder holding the runs, if there is one."""
    for candidate in (run_dir / "calibration.json", run_dir.parent / "calibration.json"):
        if candidate.exists():
            return candidate
    return None


def _air_temperature(frames: dict[str, dict], given: float | None) -> tuple[float | None, str]:
    """(air temperature, where it came from): the argument, a sensor reading recorded with the frames,
    or a simulated scene's truth."""
    if given is not None:
        return given, "argument"
    for meta in (frames["thermal"], frames["left"]):
        recorded = {k: v for k, v in meta.items() if k != "ground_truth"}
        for key in ("air_temp_c", "air_temperature_c"):  # a sensor reading in the metadata
            air = _find_key(recorded, key)
            if air is not None:
                return air, "frame metadata"
    truth = frames["thermal"].get("ground_truth") or {}
    # the canopy section's air temperature (the scene's top-level value is its background's)
    air = _find_key(truth.get("canopy") or {}, "air_temp_c")
    if air is None:
        air = _find_key(truth, "air_temp_c")
    return air, "simulated ground truth"


def _fuse_step(
    run,
    step: Any,
    frames: dict[str, dict],
    geometry: FusionGeometry | None,
    air_temp_c: float | None,
    config: ThermalConfig,
    out_dir: Path,
    sources: dict[str, Any],
) -> dict[str, Any]:
    """One capture of a run fused and saved; its CSV row (with ``error`` when it could not be fused)."""
    row: dict[str, Any] = {
        "step": step,
        "trigger_id": frames["thermal"].get("trigger_id"),
        "capture_ns": frames["thermal"].get("capture_ns"),
    }
    if row["capture_ns"]:
        row["capture_time"] = dt.datetime.fromtimestamp(row["capture_ns"] / 1e9, tz=dt.UTC).isoformat()
    try:
        if "left" not in frames or "right" not in frames:
            raise ReconstructionError(f"step {step}: thermal frame without its left/right colour pair")
        if geometry is None:
            geometry = geometry_from_sim_metadata(frames["left"], frames["thermal"])
            sources["geometry"] = "simulated ground truth in the frame metadata"
        air, air_source = _air_temperature(frames, air_temp_c)
        if air is None:
            raise ReconstructionError(
                f"step {step}: no air temperature (no sensor reading in the metadata); pass --air-temp"
            )
        result = process_capture(
            run.image(frames["left"]),
            run.image(frames["right"]),
            _thermal_degc(run.image(frames["thermal"]), frames["thermal"].get("file", "thermal")),
            geometry,
            float(air),
            config,
            frames_meta=frames,
        )
    except ReconstructionError as exc:
        log.error("thermal capture failed", run=str(run.path), step=step, error=str(exc))
        row["error"] = str(exc)
        return row
    files = save_capture_products(result, out_dir, f"step{step:04d}" if isinstance(step, int) else str(step))
    row.update(_row_of(result.summary))
    row.update({"air_temp_source": air_source, "illumination": _illumination(frames["left"]), "files": files})
    return row


def _row_of(s: dict[str, Any]) -> dict[str, Any]:
    """The run-table columns of one fused capture's summary."""
    reg = s["registration"]
    return {
        "points": s["points"],
        "canopy_cwsi": s["canopy_cwsi"],
        "canopy_mean_temp_c": s["canopy_mean_temp_c"],
        "t_wet_c": s["t_wet_c"],
        "t_dry_c": s["t_dry_c"],
        "air_temp_c": s["air_temp_c"],
        "cwsi_clipped_low": s["cwsi_clipped_low"],
        "cwsi_clipped_high": s["cwsi_clipped_high"],
        "registration_offset_x_px": reg["offset_px"][0],
        "registration_offset_y_px": reg["offset_px"][1],
        "registration_ssim": reg["ssim"],
        "homography_transfer_rms_px": reg["transfer_rms_px"],
        "control_point_error_px": reg["control_point_error_px"],
        "kmeans_removed": s["kmeans_removed"],
        "kmeans_leaf_groups": s["kmeans_leaf_groups"],
        "outliers_removed": s["outliers_removed"],
        "flags": "; ".join(s["flags"]),
        "trustworthy": s["trustworthy"],
        "reasons": "; ".join(s["reasons"]),
        "quality": s["quality"],
        "plants": s["plants"],
        "timings_s": s["timings_s"],
    }
