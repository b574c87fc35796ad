"""The pot under a plant, found by its shape whatever its colour.

A pot is a surface of revolution standing on the table: in the visual hull of everything on the table
(pot, soil, plant), its horizontal slices from the foot upwards are filled discs whose radius grows
linearly (a cone frustum, or stays put: a cylinder) up to the rim. Above the rim the hull closes into
the cone over the opening that no camera can carve, so the radius falls; leaves come higher up and
are neither discs nor on the line. ``find_pot`` walks the slices from the bottom, takes the run of
disc-like slices on one line, and puts the rim at its top. Its confidence figures (how round, how
straight, how tall the run) go into the result's quality; a run that is not a pot is refused.

Works in any unit (pose-less models are scaled by the pot itself).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.errors import ReconstructionError
from host.dense import HullMesh

__all__ = ["PotFit", "find_pot"]

MIN_ROUNDNESS = 0.8  # slice area / area of the circle through its farthest node
MAX_LINE_RMS = 0.03  # radius residual of the frustum line, relative to the rim radius
MIN_SLICES = 6


@dataclass(frozen=True)
class PotFit:
    rim_z: float
    foot_z: float
    top_diameter: float
    centre_xy: tuple[float, float]
    roundness: float  # mean over the pot's slices
    line_rms_rel: float
    slices: int
    problems: tuple[str, ...]

    @property
    def confident(self) -> bool:
        return not self.problems

    def summary(self) -> dict:
        return {
            "rim_z": self.rim_z,
            "foot_z": self.foot_z,
            "top_diameter": self.top_diameter,
            "centre_xy": list(self.centre_xy),
            "roundness": round(self.roundness, 4),
            "line_rms_rel": round(self.line_rms_rel, 4),
            "slices": self.slices,
            "confident": self.confident,
            "problems": list(self.problems),
        }


def _slices(hull: HullMesh):
    grid = hull.grid
    inside = grid.field > 0
    xy = grid.origin[:2] + grid.spacing * np.stack(
        np.meshgrid(np.arange(inside.shape[0]), np.arange(inside.shape[1]), indexing="ij"), axis=-1
    )
    z = grid.origin[2] + grid.spacing * np.arange(inside.shape[2])
    rows = []
    for k in range(inside.shape[2]):
        layer = inside[:, :, k]
        n = int(layer.sum())
        if n < 4:
            rows.append((z[k], 0.0, 0.0, np.zeros(2)))
            continue
        members = xy[layer]
        centre = members.mean(axis=0)
        r_far = float(np.linalg.norm(members - centre, axis=1).max()) + 0.5 * grid.spacing
        area = n * grid.spacing**2
        rows.append((z[k], float(np.sqrt(area / np.pi)), area / (np.pi * r_far**2), centre))
    return rows


def find_pot(hull: HullMesh) -> PotFit:
    """The pot at the bottom of ``hull`` (z up, the table below it). Raises ``ReconstructionError``
    when the bottom of the hull is not a round, straight-sided run of slices."""
    rows = _slices(hull)
    start = next((k for k, row in enumerate(rows) if row[1] > 0 and row[2] >= MIN_ROUNDNESS), None)
    if start is None:
        raise ReconstructionError("pot: no round slice at the bottom of the hull (no pot under the plant?)")
    best = start
    end = start
    for k in range(start + 1, len(rows)):
        _, radius, roundness, _ = rows[k]
        if roundness < MIN_ROUNDNESS or radius < 0.96 * rows[best][1]:
            break
        end = k
        if radius >= rows[best][1]:
            best = k
    run = rows[start : best + 1]
    if len(run) < MIN_SLICES:
        raise ReconstructionError(
            f"pot: only {len(run)} round slices at the bottom of the hull (need {MIN_SLICES}); no pot?"
        )
    z = np.array([r[0] for r in run])
    radius = np.array([r[1] for r in run])
    body = slice(1, len(run)) if len(run) > MIN_SLICES else slice(0, len(run))  # the foot slice is cut
    coeffs = np.polyfit(z[body], radius[body], 1)
    line_rms = float(np.sqrt(np.mean((np.polyval(coeffs, z[body]) - radius[body]) ** 2)))
    rim_radius = float(np.polyval(coeffs, z[-1]))
    rim_z = _rim_height(hull, run[-1], rim_radius)
    roundness = float(np.mean([r[2] for r in run]))
    problems = []
    if line_rms / rim_radius > MAX_LINE_RMS:
        problems.append(f"pot: sides not straight (radius rms {line_rms / rim_radius:.1%} of the rim radius)")
    if roundness < 0.88:
        problems.append(f"pot: slices not round (roundness {roundness:.2f} < 0.88)")
    if end > best + 2 and rows[end][1] > rows[best][1] * 0.99:
        problems.append("pot: no clear rim (the hull stays as wide above it)")
    return PotFit(
        rim_z=rim_z,
        foot_z=float(z[0] - 0.5 * hull.grid.spacing),
        top_diameter=2 * rim_radius,
        centre_xy=tuple(float(c) for c in run[-1][3]),
        roundness=roundness,
        line_rms_rel=line_rms / rim_radius,
        slices=len(run),
        problems=tuple(problems),
    )


def _rim_height(hull: HullMesh, rim_row, rim_radius: float) -> float:
    """Sub-voxel rim height: the highest hull vertex near the rim's radius close to the rim slice."""
    z, _, _, centre = rim_row
    spacing = hull.grid.spacing
    near = hull.vertices[np.abs(hull.vertices[:, 2] - z) < 2 * spacing]
    if len(near):
        ring = near[np.linalg.norm(near[:, :2] - centre, axis=1) > rim_radius - 0.5 * spacing]
        if len(ring):  # the top of the outer wall, not a stray vertex of the cone over the opening
            return float(np.percentile(ring[:, 2], 90))
    return float(z)


def pot_surface(hull: HullMesh, pot: PotFit) -> np.ndarray:
    """Hull vertices of the pot alone (at or below its rim, within its radius)."""
    v = hull.vertices
    within = np.linalg.norm(v[:, :2] - np.asarray(pot.centre_xy), axis=1) <= 0.5 * pot.top_diameter * 1.05
    return v[(v[:, 2] <= pot.rim_z) & within]
