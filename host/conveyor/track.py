"""Following tubers along the belt: belt motion per frame, and one track per tuber.

Belt motion is estimated, not assumed: between consecutive frames every pair of segments votes with the
displacement of their caps (the top tenth of each tuber, belt frame, m); the belt's displacement is the densest cluster of votes
(tubers ride together, so their votes agree; pairs of different tubers scatter). Segments clipped by the
image border do not vote (their centroids move with the clipping, not with the belt).

A segment joins the track whose last footprint, moved by the belt's displacement, overlaps it most
(overlap of 2 mm footprint cells relative to the smaller footprint, so a tuber entering or leaving the
view still matches); one segment per track per frame (Hungarian assignment); the rest start new tracks.
A segment covering the predicted footprints of several tracks is split between them first.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

CELL_M = 0.002


@dataclass
class Observation:
    frame: int
    t_s: float
    points: np.ndarray  # (N, 3) belt frame, m
    colors: np.ndarray  # (N, 3) uint8
    touches_border: bool
    split_from_group: bool
    centroid: np.ndarray = field(init=False)
    cap: np.ndarray = field(init=False)
    cells: np.ndarray = field(init=False)
    bounds: np.ndarray = field(init=False)  # (2, 2): plan-view min and max corner

    def __post_init__(self):
        self.centroid = self.points[:, :2].mean(axis=0)
        z = self.points[:, 2]
        # the cap (top tenth of the height) is seen whole from every viewpoint over the belt, so it moves
        # exactly with the belt; the centroid of all visible points lags behind by perspective
        top = float(np.percentile(z, 99))
        self.cap = self.points[z > 0.9 * top, :2].mean(axis=0)
        self.cells = footprint_cells(self.points[:, :2])
        self.bounds = np.stack([self.points[:, :2].min(axis=0), self.points[:, :2].max(axis=0)])


def footprint_cells(xy: np.ndarray, shift=(0.0, 0.0)) -> np.ndarray:
    ij = np.floor((xy + np.asarray(shift)) / CELL_M).astype(np.int64)
    return np.unique(ij[:, 0] * 1_000_003 + ij[:, 1])


@dataclass
class Track:
    id: int
    observations: list[Observation] = field(default_factory=list)
    offsets: list[np.ndarray] = field(default_factory=list)  # belt displacement since the track began
    missed: int = 0

    @property
    def last(self) -> Observation:
        return self.observations[-1]


def belt_displacement(
    prev: list[Observation], curr: list[Observation], max_step_m: float, prior: np.ndarray | None = None
) -> np.ndarray | None:
    """The belt's displacement between two frames from the cap votes, or None without evidence. With a
    ``prior`` (the recent belt speed times the frame interval) only votes within 30 % + 3 mm of it count:
    a belt does not jump, and a lone vote of two different tubers must not steer the tracks."""
    votes = [
        c.cap - p.cap
        for p in prev
        if not p.touches_border
        for c in curr
        if not c.touches_border and np.linalg.norm(c.cap - p.cap) <= max_step_m
    ]
    if not votes:
        return None
    v = np.asarray(votes)
    if prior is not None:
        v = v[np.linalg.norm(v - prior, axis=1) < 0.3 * np.linalg.norm(prior) + 0.003]
        if not len(v):
            return None
    near = np.linalg.norm(v[:, None] - v[None], axis=2) < 0.004
    support = near.sum(axis=1)
    if prior is None and support.max() < 2 and len(v) > 1:
        return None  # votes disagree and nothing says which is the belt
    best = int(np.argmax(support))
    return np.median(v[near[best]], axis=0)


def _apart(a: np.ndarray, b: np.ndarray) -> bool:
    """Two plan-view boxes ((min, max) corners) more than a footprint cell apart on some axis."""
    return bool(np.any(a[0] > b[1] + CELL_M) or np.any(b[0] > a[1] + CELL_M))


def overlap(a_cells: np.ndarray, b_cells: np.ndarray) -> float:
    if not len(a_cells) or not len(b_cells):
        return 0.0
    return len(np.intersect1d(a_cells, b_cells, assume_unique=True)) / min(len(a_cells), len(b_cells))


class Tracker:
    def __init__(self, max_step_m: float, min_overlap: float = 0.3, patience: int = 3):
        self.max_step_m = max_step_m
        self.min_overlap = min_overlap
        self.patience = patience
        self.active: list[Track] = []
        self.finished: list[Track] = []
        self.motions: list[tuple[float, np.ndarray, bool]] = []  # (dt, displacement, measured)
        self._prev: list[Observation] = []
        self._prev_t: float | None = None
        self._next_id = 1

    def _motion(self, obs: list[Observation], t_s: float) -> np.ndarray:
        dt = 0.0 if self._prev_t is None else t_s - self._prev_t
        recent = [m / d for d, m, ok in self.motions[-15:] if ok and d > 0]
        speed = np.median(recent, axis=0) if len(recent) >= 3 else None
        prior = None if speed is None else speed * dt
        step = belt_displacement(self._prev, obs, self.max_step_m, prior) if self._prev else None
        measured = step is not None
        if step is None:  # no evidence in this pair: the belt keeps its recent speed
            step = np.zeros(2) if prior is None else prior
        self.motions.append((dt, step, measured))
        return step

    def _split_merged(self, obs: list[Observation], step: np.ndarray) -> list[Observation]:
        """A segment that covers the predicted footprints of two or more tracks is tubers the segmentation
        could not part (a small tuber leaning on a big one): its points go to the nearest prediction."""
        from scipy.spatial import cKDTree

        out = []
        for o in obs:
            owners, sizes, cell_sets = [], [], []
            for track in self.active:
                shift = step * (1 + track.missed)
                if _apart(track.last.bounds + shift, o.bounds):
                    continue  # footprints that cannot share a cell (the costly part is the cells)
                moved = track.last.points[:, :2] + shift
                cells = footprint_cells(moved)
                if len(cells) and len(np.intersect1d(cells, o.cells, assume_unique=True)) >= 0.6 * len(cells):
                    if all(overlap(cells, other) < 0.3 for other in cell_sets):  # two tubers, not one twice
                        owners.append(moved)
                        sizes.append(len(cells))
                        cell_sets.append(cells)
            # a merge is about as big as its tubers together
            if (
                len(owners) < 2
                or len(o.cells) < max(sizes) + 0.5 * min(sizes)
                or sum(sizes) < 0.7 * len(o.cells)
            ):
                out.append(o)
                continue
            nearest = np.full(len(o.points), np.inf)
            which = np.zeros(len(o.points), int)
            for k, moved in enumerate(owners):
                d, _ = cKDTree(moved[::2]).query(o.points[:, :2])
                closer = d < nearest
                nearest[closer], which[closer] = d[closer], k
            for k in range(len(owners)):
                part = which == k
                if part.sum() >= 50:
                    out.append(
                        Observation(o.frame, o.t_s, o.points[part], o.colors[part], o.touches_border, True)
                    )
        return out

    def update(self, obs: list[Observation], t_s: float) -> list[Track]:
        """Add one frame's observations; returns the tracks that ended with it."""
        step = self._motion(obs, t_s)
        obs = self._split_merged(obs, step)
        self._prev, self._prev_t = obs, t_s
        score = np.zeros((len(self.active), len(obs)))
        for i, track in enumerate(self.active):
            shift = step + track.missed * step  # frames it was not seen: the belt moved on anyway
            moved = footprint_cells(track.last.points[:, :2], shift)
            for j, o in enumerate(obs):
                miss = np.linalg.norm(o.cap - track.last.cap - shift)
                if miss < 0.05 or (o.touches_border or track.last.touches_border) and miss < 0.1:
                    score[i, j] = overlap(moved, o.cells) - miss  # overlap first, then the nearer cap
        matched_tracks, matched_obs = set(), set()
        if score.size:
            rows, cols = linear_sum_assignment(-score)
            for i, j in zip(rows, cols, strict=True):
                if score[i, j] >= self.min_overlap:
                    track = self.active[i]
                    track.offsets.append(track.offsets[-1] + step * (1 + track.missed))
                    track.observations.append(obs[j])
                    track.missed = 0
                    matched_tracks.add(i)
                    matched_obs.add(j)
        ended = []
        for i, track in enumerate(self.active):
            if i not in matched_tracks:
                track.missed += 1
                if track.missed > self.patience:
                    ended.append(track)
        self.active = [t for t in self.active if t not in ended]
        for j, o in enumerate(obs):
            if j not in matched_obs:
                self.active.append(Track(self._next_id, [o], [np.zeros(2)]))
                self._next_id += 1
        self.finished += ended
        return ended

    def close(self) -> list[Track]:
        ended, self.active = self.active, []
        self.finished += ended
        return ended

    def speed_mps(self) -> tuple[float | None, float | None, np.ndarray | None]:
        """Median belt speed, its spread (MAD, m/s), and direction (belt frame xy) from measured steps."""
        v = np.array([m / d for d, m, ok in self.motions if ok and d > 0])
        if not len(v):
            return None, None, None
        med = np.median(v, axis=0)
        speeds = np.linalg.norm(v, axis=1)
        speed = float(np.linalg.norm(med))
        direction = med / speed if speed > 0 else None
        return speed, float(np.median(np.abs(speeds - np.median(speeds)))), direction
