"""Thermal-colour fusion and the crop water stress index (issue 9), as plain functions."""

from __future__ import annotations

import numpy as np


def mask_region_stats(temperature: np.ndarray, mask_bgr: np.ndarray,
                      colours: dict[int, tuple[int, int, int]]) -> dict[int, dict[str, float]]:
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
            out[number] = {"area": 0, "mean": float("nan"), "min": float("nan"), "max": float("nan"),
                           "std": float("nan")}
            continue
        out[number] = {"area": int(values.size), "mean": float(values.mean()), "min": float(values.min()),
                       "max": float(values.max()),
                       "std": float(values.std(ddof=1)) if values.size > 1 else 0.0}
    return out
