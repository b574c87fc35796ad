"""Dense reconstruction on CPU: a visual hull from object masks and registered cameras.

COLMAP's patch-match stereo needs CUDA, so the dense model of a turntable capture is its visual hull.
Instead of binary voxel carving, the hull is an implicit field on a grid: for each view the mask's
signed distance transform (pixels, positive inside) is sampled at the node's projection and turned into
metres (times depth / focal length); the hull field is the minimum over views. Its zero level set is
the hull surface with sub-voxel accuracy, extracted by marching cubes (``host.mesh``, scikit-image's)
into a closed, consistently oriented mesh: watertight for closed objects such as tubers.

The visual hull contains the object; it is exact where some camera's viewing ray grazes the surface
and too large in concavities and on surfaces no camera sees edge-on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np
import structlog
from tqdm import tqdm

from agent.errors import ReconstructionError
from host.mesh import marching_cubes
from host.sampling import sample_bilinear

__all__ = [
    "HullGrid",
    "HullMesh",
    "hull_field",
    "visual_hull",
    "refine_top_by_photoconsistency",
    "marching_tetrahedra",
    "mesh_volume",
    "mesh_area",
    "vertex_normals",
    "colour_vertices",
    "hull_bounds_from_points",
]

log = structlog.get_logger()

OUTSIDE_FRAME_PX = -1.0e4  # signed distance given to projections that fall outside an image


@dataclass
class HullGrid:
    origin: np.ndarray  # position of node (0, 0, 0)
    spacing: float
    field: np.ndarray  # (nx, ny, nz) metres, > 0 inside the hull

    def node_positions(self) -> np.ndarray:
        nx, ny, nz = self.field.shape
        axes = [self.origin[i] + self.spacing * np.arange(n) for i, n in enumerate((nx, ny, nz))]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        return grid.reshape(-1, 3)


@dataclass
class HullMesh:
    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3) int, counter-clockwise seen from outside
    colors: np.ndarray | None
    grid: HullGrid
    notes: dict = field(default_factory=dict)  # what later steps did to it (host.hull_underside)

    @property
    def volume(self) -> float:
        return mesh_volume(self.vertices, self.faces)

    @property
    def area(self) -> float:
        return mesh_area(self.vertices, self.faces)


def _signed_distance_px(mask: np.ndarray) -> np.ndarray:
    mask = (np.asarray(mask) > 0).astype(np.uint8)
    inside = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    outside = cv2.distanceTransform(1 - mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    # the silhouette edge lies half a pixel from the centres on either side of it
    return np.where(mask > 0, inside - 0.5, 0.5 - outside).astype(np.float32)


def _sample(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float image at pixel coordinates (OpenCV convention), via cv2.remap."""
    return sample_bilinear(image, np.column_stack([u, v]), outside=OUTSIDE_FRAME_PX, exact=False)


def hull_field(
    points: np.ndarray,
    masks: Mapping[str, np.ndarray],
    cam_from_world: Mapping[str, np.ndarray],
    camera_matrix: np.ndarray,
    chunk: int = 1 << 18,
    tolerated_misses: int = 0,
) -> np.ndarray:
    """Visual-hull field at ``points`` (N, 3): the smallest metric signed distance to the silhouette
    over all views (> 0 inside every silhouette). With ``tolerated_misses`` = k the (k+1)-th smallest is
    used instead, so no k views alone can carve a point away (a flat leaf seen edge-on vanishes from
    that view's silhouette)."""
    points = np.asarray(points, dtype=np.float64)
    field = np.full(len(points), np.inf, dtype=np.float32)
    distances = {name: _signed_distance_px(mask) for name, mask in masks.items() if name in cam_from_world}
    if len(distances) < 3 + tolerated_misses:
        raise ReconstructionError(
            f"dense/hull: need masks of >= {3 + tolerated_misses} registered views, got {len(distances)}"
        )
    fx, fy, cx, cy = camera_matrix[0, 0], camera_matrix[1, 1], camera_matrix[0, 2], camera_matrix[1, 2]
    focal = 0.5 * (fx + fy)
    for start in range(0, len(points), chunk):
        block = points[start : start + chunk]
        per_view = np.empty((len(distances), len(block)), np.float32)
        for row, (name, signed) in enumerate(distances.items()):
            pose = cam_from_world[name]
            cam = block @ pose[:3, :3].T + pose[:3, 3]
            depth = cam[:, 2]
            ahead = depth > 1e-6
            safe = np.where(ahead, depth, 1.0)
            u = fx * cam[:, 0] / safe + cx
            v = fy * cam[:, 1] / safe + cy
            metric = _sample(signed, u, v) * (safe / focal)
            metric[~ahead] = OUTSIDE_FRAME_PX
            per_view[row] = metric
        if tolerated_misses == 0:
            field[start : start + chunk] = per_view.min(axis=0)
        else:
            field[start : start + chunk] = np.partition(per_view, tolerated_misses, axis=0)[tolerated_misses]
    return field


def hull_bounds_from_points(points: np.ndarray, margin: float = 0.25, percentile: float = 1.0):
    """Robust box around sparse SfM points, grown by ``margin`` of its size on every side."""
    points = np.asarray(points)
    if len(points) < 10:
        raise ReconstructionError(f"dense/bounds: only {len(points)} sparse points to bound the object")
    low = np.percentile(points, percentile, axis=0)
    high = np.percentile(points, 100 - percentile, axis=0)
    size = np.maximum(high - low, 1e-3)
    return low - margin * size, high + margin * size


def visual_hull(
    masks: Mapping[str, np.ndarray],
    cam_from_world: Mapping[str, np.ndarray],
    camera_matrix: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    voxel_size: float,
    images: Mapping[str, np.ndarray] | None = None,
    floor_plane: tuple[np.ndarray, float] | None = None,
    max_grow: int = 3,
    inflate: float = 0.0,
    tolerated_misses: int = 0,
) -> HullMesh:
    """Mesh of the visual hull inside ``bounds`` at ``voxel_size`` (metres).

    A coarse pass first tightens the box to the hull (growing it when the hull touches a face, up to
    ``max_grow`` times); the fine pass samples the field only in a band around the coarse surface (the
    sign elsewhere is known) and extracts the surface. ``floor_plane`` (unit normal n, d) keeps only
    ``n.x + d >= 0`` (the object stands on the turntable: nothing is below its top). With ``images`` the
    vertices are coloured from the view that sees them most frontally. ``inflate`` (metres) extracts
    the surface that far outside the hull: thin parts (leaves seen edge-on are a pixel thick) then
    survive the grid sampling; extents grow by ``inflate`` on every side. ``tolerated_misses``: see
    :func:`hull_field`.
    """
    low, high = (np.asarray(b, dtype=np.float64) for b in bounds)
    field_at = _hull_field_function(masks, cam_from_world, camera_matrix, floor_plane, tolerated_misses)
    coarse = max(voxel_size * 4, float(np.max(high - low)) / 48)
    grid, inside = _coarse_hull_grid(field_at, low, high, coarse, max_grow)
    fine, nodes, band = _fine_hull_field(field_at, grid, inside, coarse, voxel_size, inflate)
    vertices, faces = marching_cubes(fine.field, fine.origin, fine.spacing)
    if len(faces) == 0:
        raise ReconstructionError("dense/hull: empty hull at the fine resolution")
    colors = None
    if images:
        colors = colour_vertices(
            vertices, vertex_normals(vertices, faces), images, cam_from_world, camera_matrix
        )
    mesh = HullMesh(vertices, faces, colors, fine)
    log.info(
        "visual hull",
        nodes=len(nodes),
        band_nodes=len(band),
        vertices=len(vertices),
        faces=len(faces),
        volume_cm3=round(mesh.volume * 1e6, 3),
        voxel_mm=voxel_size * 1e3,
    )
    return mesh


def _hull_field_function(masks, cam_from_world, camera_matrix, floor_plane, tolerated_misses):
    """The hull field at given nodes, clipped by the floor plane when one is given."""

    def field_at(nodes: np.ndarray) -> np.ndarray:
        values = hull_field(nodes, masks, cam_from_world, camera_matrix, tolerated_misses=tolerated_misses)
        if floor_plane is not None:
            normal, offset = floor_plane
            np.minimum(
                values, (nodes @ np.asarray(normal, dtype=np.float64) + offset).astype(np.float32), out=values
            )
        return values

    return field_at


def _coarse_hull_grid(field_at, low: np.ndarray, high: np.ndarray, coarse: float, max_grow: int):
    """Coarse pass: sample the field on a grid, growing the box while the hull touches a face."""
    touching = [True]
    for _ in range(max_grow + 1):
        grid = _grid(low, high, coarse)
        grid.field = field_at(grid.node_positions()).reshape(grid.field.shape)
        inside = grid.field > -coarse
        if not inside.any():
            raise ReconstructionError("dense/hull: the silhouettes do not intersect (cameras or masks wrong)")
        touching = [
            inside[0].any(),
            inside[-1].any(),
            inside[:, 0].any(),
            inside[:, -1].any(),
            inside[:, :, 0].any(),
            inside[:, :, -1].any(),
        ]
        if not any(touching):
            break
        size = high - low
        for axis in range(3):
            if touching[2 * axis]:
                low[axis] -= 0.5 * size[axis]
            if touching[2 * axis + 1]:
                high[axis] += 0.5 * size[axis]
    if any(touching):
        raise ReconstructionError(
            "dense/hull: the hull reaches the edge of the working volume (an object "
            "not seen by enough views, or masks that include background?)"
        )
    return grid, inside


def field_volume(grid: HullGrid) -> float:
    """Volume inside the grid's field by each node's share of its cell (0.5 + value / spacing, clipped
    to 0..1): the marching-cubes mesh cuts the chords of the hull's ridges, where the cones of two
    views meet, and comes out below the solid its field describes (seed 0 with exact masks and poses:
    0.28 % of the volume under the nodes' count, moving each vertex onto the field's own zero along its
    edge recovered 0.03 %); the share of each cell is unbiased for any surface orientation."""
    share = np.clip(0.5 + grid.field.astype(np.float64) / grid.spacing, 0.0, 1.0)
    return float(share.sum() * grid.spacing**3)


def _fine_hull_field(
    field_at, grid: HullGrid, inside: np.ndarray, coarse: float, voxel_size: float, inflate: float
):
    """Fine pass on the tightened box: the real field only in a band around the coarse surface, closed."""
    occupied = np.argwhere(inside)
    low_tight = grid.origin + (occupied.min(axis=0) - 1) * coarse
    high_tight = grid.origin + (occupied.max(axis=0) + 1) * coarse
    fine = _grid(low_tight, high_tight, voxel_size)
    nodes = fine.node_positions()
    # coarse field interpolated to the fine nodes; only nodes near its zero level need the real field
    from scipy.ndimage import map_coordinates

    coords = ((nodes - grid.origin) / coarse).T
    values = map_coordinates(grid.field, coords, order=1, mode="nearest").astype(np.float32)
    band = np.flatnonzero(np.abs(values) < 2.5 * coarse)
    chunk = 1 << 18
    for start in tqdm(range(0, len(band), chunk), desc="visual hull", unit="block", leave=False):
        pick = band[start : start + chunk]
        values[pick] = field_at(nodes[pick])
    fine.field = values.reshape(fine.field.shape)
    if inflate > 0:
        fine.field += np.float32(inflate)
    # close the surface: the outermost layer of nodes is outside by construction
    fine.field[[0, -1]] = -voxel_size
    fine.field[:, [0, -1]] = -voxel_size
    fine.field[:, :, [0, -1]] = -voxel_size
    return fine, nodes, band


def _grid(low: np.ndarray, high: np.ndarray, spacing: float) -> HullGrid:
    counts = np.maximum(np.ceil((high - low) / spacing).astype(int) + 1, 2)
    return HullGrid(np.asarray(low, dtype=np.float64), float(spacing), np.zeros(tuple(counts), np.float32))


# Kuhn's split of a cube into 6 tetrahedra along its main diagonal (corner bits: x=1, y=2, z=4);
# neighbouring cubes split their shared faces the same way, so the surface closes up.
_TETS = np.array([[0, a, a | b, 7] for a, b in [(1, 2), (1, 4), (2, 1), (2, 4), (4, 1), (4, 2)]])


def _case_table() -> list[list[tuple[tuple[int, int], ...]]]:
    table = []
    for code in range(16):
        inside = [i for i in range(4) if code >> i & 1]
        outside = [i for i in range(4) if not code >> i & 1]
        if len(inside) in (0, 4):
            table.append([])
        elif len(inside) == 1 or len(outside) == 1:
            lone, rest = (inside[0], outside) if len(inside) == 1 else (outside[0], inside)
            table.append([tuple((lone, j) for j in rest)])
        else:
            (i, j), (k, m) = inside, outside
            table.append([((i, k), (i, m), (j, m)), ((i, k), (j, m), (j, k))])
    return table


_CASES = _case_table()


def marching_tetrahedra(field: np.ndarray, origin: np.ndarray, spacing: float, level: float = 0.0):
    """Triangle mesh of ``{field == level}`` on a regular grid; faces are oriented so that their normals
    point towards lower field values (outwards when the field is positive inside). Vertices on shared
    grid edges are merged, so a closed level set gives a watertight mesh."""
    field = np.asarray(field, dtype=np.float64) - level
    # a node exactly on the level would give coincident vertices on several edges: nudge it outside
    field = np.where(field == 0.0, -1e-12 * spacing, field)
    nx, ny, nz = field.shape
    flat = field.reshape(-1)
    cube = np.stack(
        np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), np.arange(nz - 1), indexing="ij"), axis=-1
    ).reshape(-1, 3)
    base = (cube[:, 0] * ny + cube[:, 1]) * nz + cube[:, 2]
    corner_offset = np.array([((k & 1) * ny + (k >> 1 & 1)) * nz + (k >> 2 & 1) for k in range(8)])
    corners = base[:, None] + corner_offset[None, :]
    signs = flat[corners] > 0
    crossing = signs.any(axis=1) & ~signs.all(axis=1)
    corners = corners[crossing]
    edge_a, edge_b, tri_out = [], [], []
    for tet in _TETS:
        nodes = corners[:, tet]  # (M, 4) flat node indices
        inside = flat[nodes] > 0
        codes = inside @ (1 << np.arange(4))
        for code in range(1, 15):
            rows = np.flatnonzero(codes == code)
            if len(rows) == 0:
                continue
            sel = nodes[rows]
            outside_mean = None
            for triangle in _CASES[code]:
                a = np.stack([sel[:, e[0]] for e in triangle], axis=1)
                b = np.stack([sel[:, e[1]] for e in triangle], axis=1)
                edge_a.append(a)
                edge_b.append(b)
                if outside_mean is None:
                    out_cols = [i for i in range(4) if not code >> i & 1]
                    in_cols = [i for i in range(4) if code >> i & 1]
                    outside_mean = _node_xyz(sel[:, out_cols], ny, nz).mean(axis=1) - _node_xyz(
                        sel[:, in_cols], ny, nz
                    ).mean(axis=1)
                tri_out.append(outside_mean)
    if not edge_a:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    edge_a = np.concatenate(edge_a)
    edge_b = np.concatenate(edge_b)
    outward = np.concatenate(tri_out)
    low_end, high_end = np.minimum(edge_a, edge_b), np.maximum(edge_a, edge_b)
    keys = low_end.astype(np.int64) * flat.size + high_end
    unique_keys, faces = np.unique(keys.reshape(-1), return_inverse=True)
    faces = faces.reshape(-1, 3)
    p, q = unique_keys // flat.size, unique_keys % flat.size
    fp, fq = flat[p], flat[q]
    t = fp / (fp - fq)
    xyz_p, xyz_q = _node_xyz(p, ny, nz), _node_xyz(q, ny, nz)
    vertices = np.asarray(origin) + spacing * (xyz_p + t[:, None] * (xyz_q - xyz_p))
    normals = np.cross(
        vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
    )
    flip = np.einsum("ij,ij->i", normals, outward) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return vertices, faces


def _node_xyz(index: np.ndarray, ny: int, nz: int) -> np.ndarray:
    index = np.asarray(index)
    return np.stack([index // (ny * nz), index // nz % ny, index % nz], axis=-1).astype(np.float64)


def mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume of a closed, outward-oriented mesh (divergence theorem)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def mesh_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    face_normals = np.cross(b - a, c - a)  # area-weighted
    normals = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(normals, faces[:, i], face_normals)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-15)


def colour_vertices(
    vertices: np.ndarray,
    normals: np.ndarray,
    images: Mapping[str, np.ndarray],
    cam_from_world: Mapping[str, np.ndarray],
    camera_matrix: np.ndarray,
) -> np.ndarray:
    """RGB per vertex from the view whose ray meets the surface most head-on (no occlusion test, so
    meant for convex-ish objects and pictures)."""
    best_score = np.full(len(vertices), -np.inf)
    colors = np.zeros((len(vertices), 3), np.uint8)
    for name, image in images.items():
        if name not in cam_from_world:
            continue
        pose = cam_from_world[name]
        cam = vertices @ pose[:3, :3].T + pose[:3, 3]
        centre = -pose[:3, :3].T @ pose[:3, 3]
        to_camera = centre - vertices
        to_camera /= np.maximum(np.linalg.norm(to_camera, axis=1, keepdims=True), 1e-12)
        score = np.einsum("ij,ij->i", normals, to_camera)
        depth = np.maximum(cam[:, 2], 1e-9)
        u = camera_matrix[0, 0] * cam[:, 0] / depth + camera_matrix[0, 2]
        v = camera_matrix[1, 1] * cam[:, 1] / depth + camera_matrix[1, 2]
        ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
        height, width = image.shape[:2]
        valid = (ui >= 0) & (ui < width) & (vi >= 0) & (vi < height) & (score > best_score)
        colors[valid] = image[vi[valid], ui[valid]]
        best_score[valid] = score[valid]
    return colors


def _top_surface(field: np.ndarray, origin: np.ndarray, spacing: float) -> np.ndarray:
    """Height of the highest zero crossing of each (x, y) column of the field (NaN: empty column)."""
    inside = field > 0
    nz = field.shape[2]
    has = inside.any(axis=2)
    top = nz - 1 - np.argmax(inside[:, :, ::-1], axis=2)  # highest inside node per column
    top = np.minimum(top, nz - 2)
    rows, cols = np.indices(top.shape)
    below, above = field[rows, cols, top], field[rows, cols, top + 1]
    fraction = np.where(below - above > 0, below / np.maximum(below - above, 1e-12), 0.0)
    height = origin[2] + spacing * (top + np.clip(fraction, 0.0, 1.0))
    return np.where(has, height, np.nan)


def _zncc(a: np.ndarray, b: np.ndarray, window: int) -> np.ndarray:
    box = (window, window)
    mean_a, mean_b = cv2.boxFilter(a, -1, box), cv2.boxFilter(b, -1, box)
    var_a = cv2.boxFilter(a * a, -1, box) - mean_a**2
    var_b = cv2.boxFilter(b * b, -1, box) - mean_b**2
    cov = cv2.boxFilter(a * b, -1, box) - mean_a * mean_b
    return cov / np.sqrt(np.maximum(var_a * var_b, 1e-6))


def refine_top_by_photoconsistency(
    hull: HullMesh,
    images: Mapping[str, np.ndarray],
    cam_from_world: Mapping[str, np.ndarray],
    camera_matrix: np.ndarray,
    *,
    max_depth: float = 0.008,
    depth_step: float = 0.0001,
    oversample: int = 2,
    window: int = 7,
    max_slope_deg: float = 60.0,
    min_score: float = 0.4,
    min_pairs: int = 4,
    pair_offsets: tuple[int, ...] = (1, 2),
    smooth: int = 3,
    rescore_band: float = 0.001,
    rescore_step: float = 0.00005,
) -> HullMesh:
    """Carve the top of a visual hull down to the photo-consistent surface.

    Cameras on one ring above the object never see its top edge-on, so the hull overshoots there (a
    roof of cone intersections). The top is a height field over the table: for every column of the
    hull grid, heights from the hull top down to ``max_depth`` below it are tested by the windowed
    ZNCC of the views (neighbours on the ring) that face that spot; where a height wins clearly, the
    column is cut there. Views must be given in ring order (as SfM names them).

    The windows of that first pass lie on the hull's roof lowered, which is peaked where the roof
    overshoots most (its apex): there the best window holds its centre high and the cut falls short
    (demo tuber: its highest points 0.26-0.38 mm above the true top, where the first pass's median
    error is 0.03 mm). The heights are therefore scored a second time, within ``rescore_band`` of the
    first pass's smoothed surface, whose windows have the surface's own shape. Heights, not cuts, are
    smoothed: a cut is deepest at the roof's ridge and averaging it there undercuts the apex. Demo
    tuber: highest point +0.35 -> +0.04 mm, thickness +0.31 -> -0.00 mm.
    """
    grid = hull.grid
    field = grid.field.copy()
    top = _top_surface(field, grid.origin, grid.spacing)
    valid_columns = np.isfinite(top)
    if valid_columns.sum() < 10:
        return hull
    nx, ny = top.shape
    fine_shape, step, fine_top, fine_valid, gx, gy = _fine_top_grid(top, valid_columns, grid, oversample)
    names = [n for n in cam_from_world if n in images]
    views = _TopViews(
        names=names,
        grey={n: cv2.cvtColor(images[n], cv2.COLOR_RGB2GRAY).astype(np.float32) for n in names},
        cam_from_world=cam_from_world,
        camera_matrix=camera_matrix,
        pairs=_ring_pairs(names, pair_offsets),
        min_pairs=min_pairs,
        window=window,
        min_score=min_score,
        max_slope_deg=max_slope_deg,
        fine_valid=fine_valid,
        gx=gx,
        gy=gy,
        step=step,
    )
    # first pass: from the hull's roof down to max_depth below it
    first, confident = _photo_heights(views, fine_top, fine_valid, max_depth, depth_step)
    if first is None:
        return hull
    surface, support = _smoothed_heights(first, fine_top, smooth)
    # second pass: around the first pass's surface, whose windows have the surface's own shape; it may
    # start over the roof (the cap only lowers), so where the roof is tight (the sides) the estimates
    # are not held at the roof and err downwards only
    start = surface + rescore_band
    second, confident_again = _photo_heights(views, start, support > 0.5, 2 * rescore_band, rescore_step)
    if second is not None:  # where no height wins clearly the second time, the first pass's stands
        again, support_again = _smoothed_heights(second, fine_top, smooth)
        surface = np.where(support_again > 0.5, again, surface)
        support = np.maximum(support, support_again)
    column_top = surface[::oversample, ::oversample][:nx, :ny]
    column_ok = (support[::oversample, ::oversample][:nx, :ny] > 0.5) & valid_columns
    column_cut = np.maximum(top - column_top, 0.0)
    _cap_columns(field, grid, top, column_ok, column_cut)
    vertices, faces = marching_cubes(field, grid.origin, grid.spacing)
    refined = HullMesh(vertices, faces, None, HullGrid(grid.origin, grid.spacing, field))
    log.info(
        "top refinement",
        columns_cut=int(column_ok.sum()),
        mean_cut_mm=round(float(np.nanmean(np.where(column_ok, column_cut, np.nan))) * 1e3, 3),
        confident_fraction=round(float(confident), 3),
        confident_again_fraction=round(float(confident_again), 3),
        volume_before_cm3=round(hull.volume * 1e6, 3),
        volume_after_cm3=round(refined.volume * 1e6, 3),
    )
    return refined


def _ring_pairs(names: list[str], pair_offsets: tuple[int, ...]) -> list[tuple[str, str]]:
    """View pairs ``k`` apart on the ring for every offset ``k`` the ring is long enough for."""
    return [
        (names[i], names[(i + k) % len(names)])
        for k in pair_offsets
        for i in range(len(names))
        if len(names) > 2 * k
    ]


def _cap_columns(field, grid: HullGrid, top, column_ok, column_cut) -> None:
    """Lower the field's top in place to the cut height of every column with a confident cut.

    The cap is a distance across the new top, not down the column: the height over the node times the
    top's normal's z. The field is metric (host.dense.hull_field) and the surface is where its linear
    interpolation crosses zero; a vertical cap outside (1 / cos(slope) too large) beside the metric
    field inside pulled that crossing inwards on the sides: capped at the true heights, the demo
    tuber's sides at 35-60 degrees stood 0.12 mm inside the truth, at 60-80 degrees 0.30 mm."""
    new_top = top - np.where(column_ok, column_cut, 0.0)
    filled = np.where(np.isfinite(new_top), new_top, np.nanmin(new_top))
    # clamped: beside an empty column the slope is the grid's edge, not the top's
    across = np.maximum(_height_field_normals(filled, grid.spacing)[..., 2], 0.25)
    z_nodes = grid.origin[2] + grid.spacing * np.arange(field.shape[2])
    cap = (np.where(column_ok, new_top, np.inf)[:, :, None] - z_nodes[None, None, :]) * across[:, :, None]
    np.minimum(field, cap.astype(np.float32), out=field)


def _fine_top_grid(top: np.ndarray, valid_columns: np.ndarray, grid: HullGrid, oversample: int):
    """The hull top resampled on a grid ``oversample`` times finer than the columns, with its x/y nodes:
    fine node ``k * oversample`` is column ``k`` (cv2.resize aligns pixel centres, not corners, which
    put the heights up to a quarter column off their x/y: on a 45-degree side a quarter millimetre);
    a fine node is valid where every column it is interpolated from is."""
    filled = np.where(valid_columns, top, np.nanmin(top))
    fine_top = _upsampled(filled.astype(np.float64), oversample)
    fine_valid = _upsampled(valid_columns.astype(np.float64), oversample) > 1.0 - 1e-9
    fine_shape = fine_top.shape
    step = grid.spacing / oversample
    xs = grid.origin[0] + step * np.arange(fine_shape[0])
    ys = grid.origin[1] + step * np.arange(fine_shape[1])
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return fine_shape, step, fine_top, fine_valid, gx, gy


def _upsampled(values: np.ndarray, oversample: int) -> np.ndarray:
    """Bilinear interpolation of a 2D array at every ``1 / oversample`` of its spacing, ends included."""
    for axis in (0, 1):
        count = values.shape[axis]
        position = np.arange((count - 1) * oversample + 1) / oversample
        low = np.minimum(np.floor(position).astype(int), max(count - 2, 0))
        high = np.minimum(low + 1, count - 1)
        weight = np.expand_dims(position - low, 1 - axis)
        values = np.take(values, low, axis=axis) * (1.0 - weight) + np.take(values, high, axis=axis) * weight
    return values


def _height_field_normals(fine_top: np.ndarray, step: float) -> np.ndarray:
    """Unit upward normals of a height field sampled every ``step`` metres."""
    slope_x, slope_y = np.gradient(fine_top.astype(np.float64), step)
    normals = np.stack([-slope_x, -slope_y, np.ones_like(slope_x)], axis=-1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    return normals


def _facing_views(names, cam_from_world, points_xy, top_active, normals_active) -> dict[str, np.ndarray]:
    """Per view, which top points face it (the top is convex-ish: a normal test stands in for visibility)."""
    facing = {}
    for name in names:
        pose = cam_from_world[name]
        centre = -pose[:3, :3].T @ pose[:3, 3]
        ray = centre - np.column_stack([points_xy, top_active])
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        facing[name] = np.einsum("ij,ij->i", ray, normals_active) > 0.3
    return facing


def _photoconsistency_scores(
    depths,
    points_xy,
    top_active,
    names,
    grey,
    cam_from_world,
    camera_matrix,
    active,
    shape,
    facing,
    pairs,
    window,
    min_pairs,
) -> np.ndarray:
    """Mean windowed ZNCC of the facing view pairs at every tested depth below every active top point."""
    fx, fy, cx, cy = camera_matrix[0, 0], camera_matrix[1, 1], camera_matrix[0, 2], camera_matrix[1, 2]
    scores = np.full((len(depths), len(top_active)), -1.0, np.float32)
    image_of = np.zeros(shape, np.float32)
    for level, depth in enumerate(tqdm(depths, desc="top refinement", unit="level", leave=False)):
        z = top_active - depth
        points = np.column_stack([points_xy, z])
        ortho = {}
        for name in names:
            pose = cam_from_world[name]
            cam = points @ pose[:3, :3].T + pose[:3, 3]
            u = fx * cam[:, 0] / cam[:, 2] + cx
            v = fy * cam[:, 1] / cam[:, 2] + cy
            image_of[:] = 0.0
            image_of[active] = _sample_image(grey[name], u, v)
            ortho[name] = image_of.copy()
        total = np.zeros(len(top_active), np.float32)
        count = np.zeros(len(top_active), np.float32)
        for a, b in pairs:
            both = facing[a] & facing[b]
            if not both.any():
                continue
            similarity = _zncc(ortho[a], ortho[b], window)[active]
            total[both] += similarity[both]
            count[both] += 1
        scores[level] = np.where(count >= min_pairs, total / np.maximum(count, 1), -1.0)
    return scores


def _best_cut_depths(scores: np.ndarray, depths: np.ndarray, depth_step: float, min_score: float):
    """Best-scoring cut depth per point (parabolic sub-step) and whether its score is confident."""
    best = np.argmax(scores, axis=0)
    best_score = scores[best, np.arange(len(best))]
    # parabola through the neighbours of the best level for a sub-step depth
    left = scores[np.maximum(best - 1, 0), np.arange(len(best))]
    right = scores[np.minimum(best + 1, len(depths) - 1), np.arange(len(best))]
    curvature = left - 2 * best_score + right
    offset = np.where(
        (best > 0) & (best < len(depths) - 1) & (curvature < 0),
        0.5 * (left - right) / np.where(curvature < 0, curvature, -1.0),
        0.0,
    )
    cut = (best + np.clip(offset, -0.5, 0.5)) * depth_step
    confident = best_score >= min_score
    return cut, confident


def _smoothed_heights(height_map: np.ndarray, fallback: np.ndarray, smooth: int):
    """(robustly smoothed heights, share of confident points around each point): the mean of the
    confident heights in a ``smooth`` box, then a 5x5 median; ``fallback`` where none is near."""
    weight = np.isfinite(height_map).astype(np.float32)
    heights = np.where(weight > 0, height_map, 0.0).astype(np.float32)
    box = (smooth, smooth)
    near = cv2.boxFilter(weight, -1, box, normalize=False)
    mean = cv2.boxFilter(heights, -1, box, normalize=False) / np.maximum(near, 1e-6)
    mean = np.where(near > 0, mean, fallback).astype(np.float32)
    smoothed = cv2.medianBlur(mean, 5)
    return smoothed.astype(np.float64), cv2.boxFilter(weight, -1, (5, 5))


@dataclass
class _TopViews:
    """What the photo-consistency passes over the top share: the views, their pairs and the fine grid."""

    names: list[str]
    grey: dict[str, np.ndarray]
    cam_from_world: Mapping[str, np.ndarray]
    camera_matrix: np.ndarray
    pairs: list[tuple[str, str]]
    min_pairs: int
    window: int
    min_score: float
    max_slope_deg: float
    fine_valid: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    step: float


def _photo_heights(views: _TopViews, surface: np.ndarray, usable: np.ndarray, span: float, depth_step: float):
    """(height map of the photo-consistent top, NaN where no height won clearly; confident share) from
    ``surface`` down to ``span`` below it, on the usable points not too steep to be a top; (None, 0)
    when fewer than ten points are left."""
    normals = _height_field_normals(surface, views.step)
    steep = normals[..., 2] < math.cos(math.radians(views.max_slope_deg))
    active = views.fine_valid & usable & ~steep
    if active.sum() < 10:
        return None, 0.0
    points_xy = np.stack([views.gx[active], views.gy[active]], axis=1)
    start = surface[active].astype(np.float64)
    facing = _facing_views(views.names, views.cam_from_world, points_xy, start, normals[active])
    depths = np.arange(0.0, span + 1e-12, depth_step)
    scores = _photoconsistency_scores(
        depths,
        points_xy,
        start,
        views.names,
        views.grey,
        views.cam_from_world,
        views.camera_matrix,
        active,
        surface.shape,
        facing,
        views.pairs,
        views.window,
        views.min_pairs,
    )
    cut, confident = _best_cut_depths(scores, depths, depth_step, views.min_score)
    heights = np.full(surface.shape, np.nan)
    heights[active] = np.where(confident, start - cut, np.nan)
    return heights, float(confident.mean())


def _sample_image(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return sample_bilinear(image, np.column_stack([u, v]), outside="replicate", exact=False)
