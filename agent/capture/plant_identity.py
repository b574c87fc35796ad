"""Which plant a run (or a step of it) shows: a label read in view, or the rig's position map.

A plan may name ``plant_label = "qr"`` (a QR code on the pot or a tag: its text is the plant id) or
``"aruco"`` (an ArUco marker of ``plant_aruco_dictionary``: the id ``aruco-<n>``, or the name
``plant_ids`` gives ``aruco-<n>``), and ``plant_ids`` maps positions to plant ids: a step's label (a
gantry target's name), its index, or ``"*"`` for every step (a turntable station holds one plant).
The engine calls ``tag`` for every frame set before it is published: the frames carry ``plant_id``
and ``plant_id_source`` in their metadata, and the recorder writes them into the run manifest.

A label is read from colour streams only, until it is found (the label may face away in some views);
two different labels in one view are ambiguous and name no plant, which is logged, never guessed.
"""

from __future__ import annotations

import threading
from typing import Any

import cv2
import numpy as np
import structlog

log = structlog.get_logger("phenorig.plant_identity")

LABEL_KINDS = ("qr", "aruco")
COLOUR_STREAMS = ("color", "left", "rgb")
MAX_ID_CHARS = 64

_found: dict[str, tuple[str, str]] = {}  # run id -> (plant id, source); one entry per run, dropped at end
_lock = threading.Lock()


def clean_label(text: str) -> str | None:
    """A decoded label as a plant id: printable, one line, at most 64 characters; else None."""
    text = text.strip()
    if not text or len(text) > MAX_ID_CHARS or not text.isprintable():
        return None
    return text


def read_qr(gray: np.ndarray) -> list[str]:
    detector = cv2.QRCodeDetector()
    try:
        ok, texts, _points, _ = detector.detectAndDecodeMulti(gray)
    except cv2.error:
        return []
    return [t for t in (clean_label(x) for x in (texts if ok else [])) if t]


def read_aruco(gray: np.ndarray, dictionary: str = "DICT_4X4_50") -> list[str]:
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), cv2.aruco.DetectorParameters()
    )
    _corners, ids, _ = detector.detectMarkers(gray)
    return [] if ids is None else [f"aruco-{int(i)}" for i in ids.ravel()]


def read_label(image: np.ndarray, kind: str, dictionary: str = "DICT_4X4_50") -> str | None:
    """The one plant label in ``image`` (RGB or grey), or None when there is none or more than one."""
    if kind not in LABEL_KINDS:
        raise ValueError(f"plant label {kind!r}: expected one of {', '.join(LABEL_KINDS)}")
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    if gray.dtype != np.uint8:
        return None
    found = set(read_qr(gray) if kind == "qr" else read_aruco(gray, dictionary))
    if len(found) > 1:
        log.warning("several plant labels in one view: none taken", labels=sorted(found))
        return None
    return found.pop() if found else None


def mapped(plan: Any, step: Any) -> str | None:
    """The position map's plant for this step: by its label, its index, or ``*``."""
    ids = plan.plant_ids
    for key in (step.label or None, str(step.index), "*"):
        if key is not None and key in ids:
            return ids[key]
    return None


def tag(run: Any, step: Any, frameset: Any) -> None:
    """Put the step's plant id into the frame set's metadata (the engine's hook, before publishing)."""
    plan = run.plan
    position = mapped(plan, step)
    if position is not None:
        frameset.extra.update(plant_id=position, plant_id_source="position map")
        return
    kind = plan.plant_label
    if kind is None:
        return
    with _lock:
        known = _found.get(run.run_id)
    if known is None:
        known = _read_frameset(frameset, kind, plan.plant_aruco_dictionary)
        if known is None:
            return
        ids = plan.plant_ids
        known = (ids.get(known[0], known[0]), known[1])  # aruco-7 -> the name the rig gives it
        with _lock:
            if len(_found) > 64:  # runs that ended without forget(): keep the table small
                _found.clear()
            _found[run.run_id] = known
        log.info("plant identified", run=run.run_id, step=step.index, plant_id=known[0], source=known[1])
    frameset.extra.update(plant_id=known[0], plant_id_source=known[1])


def _read_frameset(frameset: Any, kind: str, dictionary: str) -> tuple[str, str] | None:
    for stream, frame in frameset.frames.items():
        if stream in COLOUR_STREAMS:
            label = read_label(np.asarray(frame.image), kind, dictionary)
            if label is not None:
                return label, f"{kind} label in {frameset.camera}/{stream}"
    return None


def forget(run_id: str) -> None:
    with _lock:
        _found.pop(run_id, None)
