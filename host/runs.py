"""The recorded-run layout on the host, and helpers to read it back.

<out>/<rig>/<run_id>/
    manifest.json     plan, steps, config digest, status, start/end, expected and received counts
    frames.jsonl      one metadata line per stored frame (the agent's metadata + "file")
    frames/           the frames: colour PNG (RGB), depth 16-bit PNG (mm), thermal float32 TIFF (degC)
    products/         clouds (PLY), traits (CSV, JSON), pictures (PNG)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from agent.errors import StorageError
from agent.fsutil import atomic_write

MANIFEST = "manifest.json"
FRAMES_INDEX = "frames.jsonl"


def file_safe(text: object) -> str:
    """Trigger ids hold ':'; product file names must open on any file system (FAT, SMB, Windows)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(text))


def write_json_atomic(path: Path, obj: Any) -> None:
    atomic_write(path, json.dumps(obj, indent=2, default=str))


@dataclass
class RecordedRun:
    path: Path
    manifest: dict[str, Any]
    frames: list[dict[str, Any]]

    @property
    def products(self) -> Path:
        p = self.path / "products"
        p.mkdir(exist_ok=True)
        return p

    def frames_of(self, stream: str | None = None, camera: str | None = None) -> list[dict[str, Any]]:
        out = [
            f
            for f in self.frames
            if (stream is None or f["stream"] == stream) and (camera is None or f["camera"] == camera)
        ]
        return sorted(out, key=lambda f: (f["step"], f["camera"], f["stream"]))

    def image(self, frame: dict[str, Any]) -> np.ndarray:
        return read_frame_file(self.path / frame["file"])


def read_frame_file(path: Path) -> np.ndarray:
    """Read a stored frame: colour comes back RGB, depth uint16 mm, thermal float32 degC."""
    if path.suffix == ".npy":
        return np.load(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise StorageError(f"cannot read frame file {path}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def load_run(run_dir: str | Path) -> RecordedRun:
    run_dir = Path(run_dir)
    try:
        manifest = json.loads((run_dir / MANIFEST).read_text())
    except FileNotFoundError:
        raise StorageError(f"{run_dir} is not a recorded run (no {MANIFEST})") from None
    except ValueError as exc:
        raise StorageError(f"{run_dir / MANIFEST} is corrupt: {exc}") from None
    from host.files.schemas import validate  # docs/schemas/: field types named on error

    validate(manifest, "run_manifest", str(run_dir / MANIFEST))
    frames = []
    index = run_dir / FRAMES_INDEX
    if index.exists():
        for n, line in enumerate(index.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                frames.append(json.loads(line))
            except ValueError:
                # a line torn by a power cut is the last one; anything else is corruption
                raise StorageError(f"{index}:{n}: corrupt metadata line") from None
            validate(frames[-1], "frame_line", f"{index}:{n}")
    return RecordedRun(path=run_dir, manifest=manifest, frames=frames)


def find_runs(out_dir: str | Path) -> list[Path]:
    return sorted(p.parent for p in Path(out_dir).glob(f"*/*/{MANIFEST}"))
