"""Plant identity: a QR code or ArUco marker in view names the plant; a position map names it without;
the frames carry it and the recorder writes it into the run manifest."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np
import pytest
import segno

from agent.capture import plant_identity
from agent.capture.plans import plan_from_dict
from agent.drivers.base import Frame, FrameSet
from agent.errors import PlanError
from host.catalogue.rows import plant_of
from host.recorder import RunWriter


def _scene(seed: int) -> np.ndarray:
    """A textured, randomly lit background (a plant-room view, not a blank page)."""
    rng = np.random.default_rng(seed)
    base = rng.integers(40, 200, (3,), dtype=np.uint8)
    texture = cv2.GaussianBlur(rng.normal(0, 60, (360, 480, 3)), (0, 0), 4)  # leaves and soil, not snow
    sensor = rng.normal(0, 3, (360, 480, 3))
    return np.clip(base + texture + sensor, 0, 255).astype(np.uint8)


def _paste(image: np.ndarray, label: np.ndarray, x: int, y: int) -> np.ndarray:
    out = image.copy()
    h, w = label.shape[:2]
    out[y : y + h, x : x + w] = label[..., None] if label.ndim == 2 else label
    return out


def _qr(text: str, scale: int = 4) -> np.ndarray:
    buf = io.BytesIO()
    segno.make_qr(text, error="m").save(buf, kind="png", scale=scale, border=4)
    return cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_GRAYSCALE)


def _aruco(marker: int, size: int = 90) -> np.ndarray:
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    return np.pad(cv2.aruco.generateImageMarker(dictionary, marker, size), 12, constant_values=255)


@pytest.mark.parametrize("seed", [3, 11])
def test_labels_are_read_from_the_view(seed):
    rng = np.random.default_rng(seed)
    x, y = int(rng.integers(10, 250)), int(rng.integers(10, 150))
    scene = _scene(seed)
    assert plant_identity.read_label(_paste(scene, _qr("P-0042"), x, y), "qr") == "P-0042"
    assert plant_identity.read_label(_paste(scene, _aruco(7), x, y), "aruco") == "aruco-7"
    assert (
        plant_identity.read_label(scene, "qr") is None and plant_identity.read_label(scene, "aruco") is None
    )
    two = _paste(_paste(scene, _aruco(7), 60, 60), _aruco(9), 300, 200)
    assert plant_identity.read_label(two, "aruco") is None  # ambiguous: no plant, never a guess


def _plan(**extra):
    return plan_from_dict(
        {"kind": "turntable_sweep", "turntable": "turntable", "views": 4, "cameras": ["cam0"], **extra}
    )


class _Run:
    def __init__(self, plan, run_id):
        self.plan, self.run_id = plan, run_id


def _frameset(image: np.ndarray, step: int) -> FrameSet:
    return FrameSet("cam0", f"t{step}", {"color": Frame("color", image, 0, step)}, {})


def test_the_engine_hook_tags_frames_from_a_label_or_the_position_map(tmp_path):
    plan = _plan(plant_label="aruco", plant_ids={"aruco-7": "tomato-07"})
    run = _Run(plan, "run-label")
    steps = plan.steps()
    scene = _scene(5)
    first, second = _frameset(scene, 0), _frameset(_paste(scene, _aruco(7), 100, 100), 1)
    plant_identity.tag(run, steps[0], first)  # label facing away: not yet known
    plant_identity.tag(run, steps[1], second)
    third = _frameset(scene, 2)
    plant_identity.tag(run, steps[2], third)  # known for the rest of the run
    assert "plant_id" not in first.extra
    assert second.extra["plant_id"] == third.extra["plant_id"] == "tomato-07"
    assert "aruco label" in third.extra["plant_id_source"]
    plant_identity.forget(run.run_id)

    gantry = _plan(plant_ids={"0": "bench-1", "1": "bench-2"})
    tagged = _frameset(scene, 1)
    plant_identity.tag(_Run(gantry, "run-map"), gantry.steps()[1], tagged)
    assert tagged.extra == {"plant_id": "bench-2", "plant_id_source": "position map"}

    writer = RunWriter(tmp_path, "rig", "run-map")  # the recorder writes what the frames say
    for step, plant in ((0, "bench-1"), (1, "bench-2")):
        writer._note_plant({"step": step, "plant_id": plant, "plant_id_source": "position map"})
    writer.save()
    manifest = json.loads((tmp_path / "rig" / "run-map" / "manifest.json").read_text())
    assert manifest["plant_ids"] == {"0": "bench-1", "1": "bench-2"} and "plant_id" not in manifest
    assert plant_of(manifest, 1) == "bench-2"
    writer.close()


@pytest.mark.parametrize(
    "extra",
    [
        {"plant_label": "barcode"},
        {"plant_label": 1},
        {"plant_aruco_dictionary": "DICT_4X4_50; rm"},
        {"plant_ids": {"0": ""}},
        {"plant_ids": {"0": 7}},
        {"plant_ids": {"0": "x" * 65}},
    ],
)
def test_bad_identity_settings_are_refused(extra):
    with pytest.raises(PlanError):
        _plan(**extra)
