"""A small tf tree: /tf and /tf_static transforms, looked up at a time (nearest sample per edge)."""

from __future__ import annotations

import bisect
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation


def transform_matrix(transform: Any) -> np.ndarray:
    """4x4 of a geometry_msgs/Transform: maps points of the child frame into the parent frame."""
    t, q = transform.translation, transform.rotation
    out = np.eye(4)
    out[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    out[:3, 3] = [t.x, t.y, t.z]
    return out


class TfTree:
    def __init__(self) -> None:
        self.parent: dict[str, str] = {}
        self._samples: dict[str, tuple[list[int], list[np.ndarray]]] = {}  # child -> (times, parent_T_child)
        self.static: set[str] = set()

    def add(self, msg: Any, static: bool) -> None:
        for tr in msg.transforms:
            child, parent = tr.child_frame_id.strip("/"), tr.header.frame_id.strip("/")
            if not child or not parent or child == parent:
                continue
            self.parent[child] = parent
            t_ns = int(tr.header.stamp.sec) * 1_000_000_000 + int(tr.header.stamp.nanosec)
            times, mats = self._samples.setdefault(child, ([], []))
            if static:
                self.static.add(child)
                times[:], mats[:] = [0], [transform_matrix(tr.transform)]
                continue
            i = bisect.bisect(times, t_ns)
            times.insert(i, t_ns)
            mats.insert(i, transform_matrix(tr.transform))

    def root_of(self, frame: str) -> str:
        seen = set()
        while frame in self.parent and frame not in seen:
            seen.add(frame)
            frame = self.parent[frame]
        return frame

    def _at(self, child: str, t_ns: int, tolerance_ns: int) -> np.ndarray | None:
        times, mats = self._samples[child]
        if child in self.static:
            return mats[0]
        i = bisect.bisect(times, t_ns)
        best = min((j for j in (i - 1, i) if 0 <= j < len(times)), key=lambda j: abs(times[j] - t_ns))
        return mats[best] if abs(times[best] - t_ns) <= tolerance_ns else None

    def lookup(self, target: str, source: str, t_ns: int, tolerance_ns: int) -> np.ndarray | None:
        """``target_T_source`` at ``t_ns`` (points of ``source`` into ``target``), None when the chain is
        broken or a moving edge has no sample within the tolerance."""
        source, target = source.strip("/"), target.strip("/")
        chain = np.eye(4)
        frame, seen = source, set()
        while frame != target:
            if frame not in self.parent or frame in seen:
                return None
            seen.add(frame)
            edge = self._at(frame, t_ns, tolerance_ns)
            if edge is None:
                return None
            chain = edge @ chain
            frame = self.parent[frame]
        return chain
