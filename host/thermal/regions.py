"""Per-object temperatures over a colour-coded mask (IRimage's measurement tables)."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np


def mask_region_stats(
    temperature: np.ndarray, mask_bgr: np.ndarray, colours: dict[int, tuple[int, int, int]]
) -> dict[int, dict[str, float]]:
    """Per-object temperature statistics over a colour-coded mask (ImageJ/IRimage convention).

    ``colours`` maps object number -> BGR colour of its pixels in ``mask_bgr``. Returns, per object,
    area (pixels), mean, min, max and sample standard deviation (degC).
    """
    if mask_bgr.shape[:2] != temperature.shape:
        raise ValueError(f"mask is {mask_bgr.shape[:2]}, temperature image is {temperature.shape}")
    out: dict[int, dict[str, float]] = {}
    for number, bgr in colours.items():
        selected = np.all(mask_bgr[..., :3] == np.asarray(bgr, dtype=mask_bgr.dtype), axis=-1)
        values = temperature[selected].astype(np.float64)
        if values.size == 0:
            out[number] = {"area": 0, "mean": math.nan, "min": math.nan, "max": math.nan, "std": math.nan}
            continue
        out[number] = {
            "area": int(values.size),
            "mean": float(values.mean()),
            "min": float(values.min()),
            "max": float(values.max()),
            "std": float(values.std(ddof=1)) if values.size > 1 else 0.0,
        }
    return out


def flir_region_table(
    jpegs: list[Path],
    mask_bgr: np.ndarray,
    colours: dict[int, tuple[int, int, int]],
    params_by_image: dict[str, dict[str, float]] | None = None,
    overrides: dict[str, float | None] | None = None,
) -> list[dict[str, Any]]:
    """Per-object statistics of FLIR radiometric JPEGs over a colour-coded mask (one row per image and
    object, as IRimage's measurement tables): each image decoded with its own parameters, then
    ``params_by_image[stem]`` (a session's object parameters), then ``overrides``."""
    from agent.drivers.flir import read_flir_jpeg

    rows = []
    for path in jpegs:
        path = Path(path)
        image = read_flir_jpeg(path)
        params = {
            **((params_by_image or {}).get(path.stem) or {}),
            **{k: v for k, v in (overrides or {}).items() if v is not None},
        }
        stats = mask_region_stats(image.temperature(**params), mask_bgr, colours)
        for number, st in stats.items():
            rows.append(
                {
                    "Image": path.stem,
                    "Object": number,
                    "Obj_area": st["area"],
                    "Obj_mean_temp": round(st["mean"], 3),
                    "Obj_min_temp": round(st["min"], 3),
                    "Obj_max_temp": round(st["max"], 3),
                    "Obj_st_dev_temp": round(st["std"], 3),
                }
            )
    return rows


def read_irimage_parameters(path: Path) -> dict[str, dict[str, float]]:
    """IRimage's ``parameters.csv`` (Obj_emissivity, Obj_distance, Air_temp, Air_rel_hum, App_refl_temp)."""
    from agent.drivers.flir import FlirParams

    columns = {
        "emissivity": "Obj_emissivity",
        "object_distance_m": "Obj_distance",
        "atmospheric_temp_c": "Air_temp",
        "relative_humidity": "Air_rel_hum",
        "reflected_temp_c": "App_refl_temp",
    }
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        missing = [c for c in ("Image", *columns.values()) if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: IRimage parameters lack the column(s) {', '.join(missing)}")
        table = {}
        for line, row in enumerate(reader, start=2):
            values = {name: _finite_cell(path, line, row[column]) for name, column in columns.items()}
            try:  # the FLIR conversion's own physical ranges, named with the file and line
                FlirParams().overridden(**values)
            except ValueError as exc:
                raise ValueError(f"{path} line {line}: {exc}") from None
            table[row["Image"]] = values
        return table


def _finite_cell(path: Path, line: int, text: str | None) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"{path} line {line}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{path} line {line}: {text!r} is not a finite number")
    return value
