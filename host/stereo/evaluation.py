"""Middlebury scenes and the disparity accuracy measures, with the textbook SGBM baseline."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import structlog

from agent.errors import StorageError

log = structlog.get_logger()


@dataclass
class MiddleburyScene:
    name: str
    left: np.ndarray  # BGR
    right: np.ndarray
    truth: np.ndarray  # float32 disparity, 0 = unknown
    nonocc: np.ndarray  # bool evaluation mask
    num_disparities: int  # the solver's disparity count from info.txt (max disparity + 1)


def load_middlebury_scene(folder: str | Path) -> MiddleburyScene:
    """A Middlebury v2 scene as laid out in shared data (imL, imR, groundtruth x scale, nonocc)."""
    folder = Path(folder)
    lines = (folder / "info.txt").read_text().split()
    scale, count = float(lines[0]), int(lines[1])
    left, right = cv2.imread(str(folder / "imL.png")), cv2.imread(str(folder / "imR.png"))
    truth = cv2.imread(str(folder / "groundtruth.png"), cv2.IMREAD_GRAYSCALE)
    nonocc = cv2.imread(str(folder / "nonocc.png"), cv2.IMREAD_GRAYSCALE)
    if left is None or right is None or truth is None or nonocc is None:
        raise StorageError(f"{folder}: incomplete Middlebury scene")
    return MiddleburyScene(
        folder.name, left, right, truth.astype(np.float32) / scale, (nonocc == 255) & (truth > 0), count
    )


def evaluate_disparity(
    disparity: np.ndarray, valid: np.ndarray, truth: np.ndarray, mask: np.ndarray, bad_threshold: float = 1.0
) -> dict:
    """Bad-pixel rate (|error| > bad_threshold) and mean absolute error over ``mask`` where ``valid``;
    density = share of the mask that has a valid estimate."""
    evaluated = mask & valid & np.isfinite(disparity)
    error = np.abs(disparity[evaluated] - truth[evaluated])
    return {
        "bad_rate": float(np.mean(error > bad_threshold)) if error.size else float("nan"),
        "mae": float(error.mean()) if error.size else float("nan"),
        "density": float(evaluated.sum() / max(mask.sum(), 1)),
    }


def textbook_sgbm(
    left: np.ndarray, right: np.ndarray, num_disparities: int, block_size: int = 5
) -> np.ndarray:
    """A plain cv2.StereoSGBM with the parameters of OpenCV's stereo_match sample (the baseline);
    returns float disparity, NaN where SGBM marks it invalid."""
    channels = 1 if left.ndim == 2 else left.shape[2]
    matcher = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=int(np.ceil(num_disparities / 16)) * 16,
        blockSize=block_size,
        P1=8 * channels * block_size**2,
        P2=32 * channels * block_size**2,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=32,
    )
    disparity = matcher.compute(left, right).astype(np.float32) / 16.0
    disparity[disparity < 0] = np.nan
    return disparity
