"""Tubers in one frame: pixels standing above the belt, split where touching tubers meet.

Geometry decides: a pixel belongs to a tuber when it stands ``min_height_m`` above the belt plane. Colour
is only a hint: the belt's own colour is learnt from the pixels lying on the belt in this frame, and
low, belt-coloured pixels at a blob's rim (depth noise, flying pixels) are dropped. Touching tubers form
one blob whose height map has one dome per tuber: domes are the local maxima of the smoothed height, and
two domes stay separate when the height between them dips by more than ``split_dip`` of the lower one
(a tuber's own bumps dip far less); pixels then go to the dome they reach by the highest path
(watershed on the height, ``scipy.ndimage.watershed_ift``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class SegmentOptions:
    min_height_m: float = 0.006
    min_area_m2: float = 6e-4  # footprint of the smallest tuber considered (~ 25 x 30 mm)
    split_dip: float = 0.12  # a tuber's own top stands this share of its height above a contact ...
    min_prominence_m: float = 0.005  # ... and at least this much (bumps ~2 mm, a pin head 4 mm, too small)
    colour_hint: bool = True


@dataclass
class Segment:
    label: int
    mask: np.ndarray  # bool, full frame
    area_px: int
    touches_border: bool
    peak_height_m: float
    split_from_group: bool


def _belt_colour_reject(color: np.ndarray, heights: np.ndarray, mask: np.ndarray, min_h: float) -> np.ndarray:
    """Low pixels of the mask whose colour is the belt's (learnt from this frame's belt pixels)."""
    belt = np.abs(np.nan_to_num(heights, nan=1.0)) < 0.002
    if belt.sum() < 200:
        return np.zeros_like(mask)
    lab = cv2.cvtColor(color, cv2.COLOR_RGB2LAB).reshape(-1, 3).astype(np.float32)
    sample = lab[np.flatnonzero(belt.ravel())[:: max(1, int(belt.sum()) // 5000)]]
    mean, cov = sample.mean(axis=0), np.cov(sample.T) + np.eye(3) * 4.0
    low = mask & (np.nan_to_num(heights) < 2.0 * min_h)
    idx = np.flatnonzero(low.ravel())
    diff = lab[idx] - mean
    d2 = np.einsum("ij,jk,ik->i", diff, np.linalg.inv(cov), diff)
    out = np.zeros(mask.size, bool)
    out[idx[d2 < 9.0]] = True  # within 3 sigma of the belt's colour
    return out.reshape(mask.shape)


def _flood(
    h: np.ndarray, blob: np.ndarray, seeds: list[np.ndarray], level: float, step: float
) -> list[np.ndarray]:
    """Split a blob among seeds by flooding down from ``level``: at each lower cut every seed grows over
    the pixels above the cut that it reaches first (a watershed by levels); what is left goes to the
    nearest part."""
    lab = np.zeros(blob.shape, np.int32)
    for k, seed in enumerate(seeds, 1):
        lab[seed] = k
    kernel = np.ones((3, 3), np.uint8)
    while True:
        allowed = blob & (h > level) & (lab == 0)
        for _ in range(4 * max(blob.shape)):
            grown = cv2.dilate(lab.astype(np.float32), kernel).astype(np.int32)  # max label nearby
            new = allowed & (grown > 0)
            if not new.any():
                break
            lab[new] = grown[new]
            allowed &= ~new
        if level <= 0:
            break
        level = max(0.0, level - step)
    if (blob & (lab == 0)).any():
        src = np.where(lab > 0, 0, 255).astype(np.uint8)
        _, near = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        zeros = np.flatnonzero(src.ravel() == 0)
        lookup = np.zeros(near.max() + 1, np.int32)
        lookup[near.ravel()[zeros]] = lab.ravel()[zeros]
        lab = np.where(lab > 0, lab, lookup[near])
    return [(lab == k) & blob for k in range(1, len(seeds) + 1)]


def split_touching(
    h: np.ndarray,
    blob: np.ndarray,
    level: float,
    step: float,
    dip: float,
    min_seed_px: int,
    min_prominence: float,
) -> list[np.ndarray]:
    """Parts of a blob, one per tuber: raise a cut level through the height until the blob falls apart
    into pieces of at least ``min_seed_px`` that each still stand ``dip`` of their own height (and
    ``min_prominence``) above the cut (tubers touching below
    their tops; a tuber's bumps and a pin head never qualify), flood the blob from those pieces
    downwards (:func:`_flood`), and split each part again from there."""
    top = float(h[blob].max())
    while level < top:
        level += step
        n, lab, stats, _ = cv2.connectedComponentsWithStats(
            ((h > level) & blob).astype(np.uint8), connectivity=8
        )
        seeds = []
        for k in range(1, n):
            if stats[k, cv2.CC_STAT_AREA] < min_seed_px:
                continue
            piece = lab == k
            peak = float(h[piece].max())
            if peak - level >= max(min_prominence, dip * peak):
                seeds.append(piece)
        if len(seeds) >= 2:
            parts = _flood(h, blob, seeds, level, step)
            return [
                q
                for part in parts
                for q in split_touching(h, part, level, step, dip, min_seed_px, min_prominence)
            ]
    return [blob]


def segment_frame(
    heights: np.ndarray,
    color: np.ndarray,
    px_area_m2: float,
    px_size_m: float,
    o: SegmentOptions = SegmentOptions(),
) -> list[Segment]:
    """Tuber segments of one frame. ``px_area_m2``/``px_size_m``: a pixel's footprint on the belt."""
    h = np.nan_to_num(heights, nan=0.0)
    mask = h > o.min_height_m
    if o.colour_hint:
        mask &= ~_belt_colour_reject(color, heights, mask, o.min_height_m)
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    min_px = o.min_area_m2 / px_area_m2
    smooth = cv2.GaussianBlur(h, (0, 0), max(1.0, 0.002 / px_size_m))
    out: list[Segment] = []
    H, W = h.shape
    for lab in range(1, count):
        x, y, w, hh, area = stats[lab]
        if area < 0.3 * min_px:
            continue
        sl = (slice(y, y + hh), slice(x, x + w))
        blob = labels[sl] == lab
        parts = split_touching(
            smooth[sl],
            blob,
            o.min_height_m,
            0.002,
            o.split_dip,
            max(4, int(0.25 * min_px)),
            o.min_prominence_m,
        )
        for part in parts:
            n = int(part.sum())
            if n < 0.3 * min_px:
                continue
            full = np.zeros((H, W), bool)
            full[sl] = part
            rows, cols = np.nonzero(part)
            border = (
                rows.min() + y <= 1
                or cols.min() + x <= 1
                or rows.max() + y >= H - 2
                or cols.max() + x >= W - 2
            )
            out.append(Segment(len(out) + 1, full, n, bool(border), float(h[sl][part].max()), len(parts) > 1))
    return out
