"""A plant label in the simulated view: a white card with an ArUco marker or a QR code, on a stake in
the pot, so a plan's ``plant_label`` (agent/capture/plant_identity.py) has something real to read.

The card is drawn into the rendered image, not the scene's geometry: its place (in the lower part of
the view, where pots stand), size, tilt and brightness are drawn from the camera's seed, its shading
follows the scene's own brightness around it (a card in a dark corner is dark), and sensor noise goes
over it. On a turntable it faces the camera only within ``facing_deg`` of 0 (it turns away with the
plant, as a real pot tag does). A stereo camera draws it into the right view shifted by the
disparity of the depth rendered behind it, so the pair stays consistent there.
"""

from __future__ import annotations

import io
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class PlantTagOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)
    kind: Literal["aruco", "qr"]
    aruco_id: int | None = Field(default=None, ge=0, le=49, description="marker id in DICT_4X4_50")
    text: str | None = Field(default=None, min_length=1, max_length=64, description="the QR code's text")
    size_frac: float = Field(default=0.22, gt=0.05, le=0.6, description="card height / image height")
    facing_deg: float = Field(default=70.0, gt=0, le=180, description="visible while |turntable| < this")

    @model_validator(mode="after")
    def _value_for_kind(self) -> PlantTagOptions:
        if self.kind == "aruco" and (self.aruco_id is None or self.text is not None):
            raise ValueError("an aruco plant tag names aruco_id (0..49) and no text")
        if self.kind == "qr" and (self.text is None or self.aruco_id is not None):
            raise ValueError("a qr plant tag names its text and no aruco_id")
        return self


QR_PX_PER_MODULE = 3  # a printed QR code is sized so the camera sees >= 3 px per module


def card_image(tag: PlantTagOptions, pixels: int) -> np.ndarray:
    """The card (uint8 grey, about ``pixels`` square; a QR card grows until its modules are readable):
    the code with its white quiet zone."""
    if tag.kind == "aruco":
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
        code = cv2.aruco.generateImageMarker(dictionary, int(tag.aruco_id), max(12, int(pixels * 0.7)))
    else:
        import segno

        qr = segno.make_qr(tag.text, error="m")
        buf = io.BytesIO()
        qr.save(buf, kind="png", scale=1, border=0)
        code = cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_GRAYSCALE)
        pixels = max(pixels, int(np.ceil(code.shape[0] * QR_PX_PER_MODULE / 0.7)))
    code = cv2.resize(code, (int(pixels * 0.7),) * 2, interpolation=cv2.INTER_NEAREST)
    card = np.full((pixels, pixels), 255, np.uint8)
    o = (pixels - code.shape[0]) // 2
    card[o : o + code.shape[0], o : o + code.shape[1]] = code
    return card


class TagPlacement:
    """Where and how the card sits in this camera's view (drawn once from the seed)."""

    def __init__(self, tag: PlantTagOptions, width: int, height: int, seed: int):
        rng = np.random.default_rng(seed + 7919)
        self.tag = tag
        self.pixels = max(24, int(height * tag.size_frac * rng.uniform(0.85, 1.15)))
        self.card = card_image(tag, self.pixels)
        self.pixels = self.card.shape[0]
        if self.pixels > min(width, height) - 2:
            raise ValueError(f"a {self.pixels} px plant tag does not fit a {width}x{height} view")
        self.x = int(rng.uniform(0.05, 0.95) * (width - self.pixels))
        self.y = int(rng.uniform(0.55, 0.98) * (height - self.pixels))
        self.tilt_deg = float(rng.uniform(-12.0, 12.0))

    def visible(self, turntable_deg: float) -> bool:
        wrapped = (turntable_deg + 180.0) % 360.0 - 180.0
        return abs(wrapped) < self.tag.facing_deg

    def draw(self, image: np.ndarray, shift_px: float = 0.0, noise_seed: int = 0) -> np.ndarray:
        """``image`` (RGB uint8) with the card drawn ``shift_px`` left of its place; a copy."""
        h, w = image.shape[:2]
        p = self.pixels
        x = int(round(self.x - shift_px))
        if x < 0 or x + p > w:
            return image
        rot = cv2.getRotationMatrix2D((p / 2, p / 2), self.tilt_deg, 1.0)
        card = cv2.warpAffine(self.card, rot, (p, p), flags=cv2.INTER_LINEAR, borderValue=255)
        shape = cv2.warpAffine(np.full((p, p), 255, np.uint8), rot, (p, p), flags=cv2.INTER_NEAREST)
        out = image.copy()
        patch = out[self.y : self.y + p, x : x + p].astype(np.float32)
        light = float(np.clip(patch.mean() / 110.0, 0.45, 1.0))  # the scene's light where the card is
        rng = np.random.default_rng(noise_seed)
        shaded = card.astype(np.float32) * light + rng.normal(0.0, 2.0, card.shape)
        inside = (shape > 0)[..., None]
        patch = np.where(inside, np.clip(shaded, 0, 255)[..., None], patch)
        out[self.y : self.y + p, x : x + p] = patch.astype(np.uint8)
        return out

    def centre(self) -> tuple[int, int]:
        return self.x + self.pixels // 2, self.y + self.pixels // 2
