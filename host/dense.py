"""Dense reconstruction on CPU: a visual hull from object masks and registered cameras.

COLMAP's patch-match stereo needs CUDA, so the dense model of a turntable capture is its visual hull.
Instead of binary voxel carving, the hull is an implicit field on a grid: for each view the mask's
signed distance transform (pixels, positive inside) is sampled at the node's projection and turned into
metres (times depth / focal length); the hull field is the minimum over views. Its zero level set is
the hull surface with sub-voxel accuracy, extracted by marching tetrahedra (scikit-image is not
available) into a closed, consistently oriented mesh: watertight for closed objects such as tubers.

The visual hull contains the object; it is exact where some camera's viewing ray grazes the surface
and too large in concavities and on surfaces no camera sees edge-on.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
import structlog
from tqdm import tqdm

from agent.errors import ReconstructionError

__all__ = ["HullGrid", "HullMesh", "hull_field", "visual_hull", "marching_tetrahedra", "mesh_volume",
           "mesh_area", "vertex_normals", "colour_vertices", "hull_bounds_from_points"]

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
    count = len(u)
    width = 4096
    rows = -(-count // width)
    map_u = np.full(rows * width, -10.0, np.float32)
    map_v = np.full(rows * width, -10.0, np.float32)
    map_u[:count], map_v[:count] = u, v
    values = cv2.remap(image, map_u.reshape(rows, width), map_v.reshape(rows, width), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=OUTSIDE_FRAME_PX)
    return values.reshape(-1)[:count]


def hull_field(points: np.ndarray, masks: Mapping[str, np.ndarray], cam_from_world: Mapping[str, np.ndarray],
               camera_matrix: np.ndarray, chunk: int = 1 << 20) -> np.ndarray:
    """Visual-hull field at ``points`` (N, 3): the smallest metric signed distance to the silhouette
    over all views (> 0 inside every silhouette)."""
    points = np.asarray(points, dtype=np.float64)
    field = np.full(len(points), np.inf, dtype=np.float32)
    distances = {name: _signed_distance_px(mask) for name, mask in masks.items() if name in cam_from_world}
    if len(distances) < 3:
        raise ReconstructionError(f"dense/hull: need masks of >= 3 registered views, got {len(distances)}")
    fx, fy, cx, cy = camera_matrix[0, 0], camera_matrix[1, 1], camera_matrix[0, 2], camera_matrix[1, 2]
    focal = 0.5 * (fx + fy)
    for start in range(0, len(points), chunk):
        block = points[start:start + chunk]
        out = field[start:start + chunk]
        for name, signed in distances.items():
            pose = cam_from_world[name]
            cam = block @ pose[:3, :3].T + pose[:3, 3]
            depth = cam[:, 2]
            ahead = depth > 1e-6
            safe = np.where(ahead, depth, 1.0)
            u = fx * cam[:, 0] / safe + cx
            v = fy * cam[:, 1] / safe + cy
            metric = _sample(signed, u, v) * (safe / focal)
            metric[~ahead] = OUTSIDE_FRAME_PX
            np.minimum(out, metric, out=out)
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


def visual_hull(masks: Mapping[str, np.ndarray], cam_from_world: Mapping[str, np.ndarray],
                camera_matrix: np.ndarray, bounds: tuple[np.ndarray, np.ndarray], voxel_size: float,
                images: Mapping[str, np.ndarray] | None = None, max_grow: int = 3) -> HullMesh:
    """Mesh of the visual hull inside ``bounds`` at ``voxel_size`` (metres).

    A coarse pass first tightens the box to the hull (growing it when the hull touches a face, up to
    ``max_grow`` times), then the fine pass samples the field and extracts the surface. With ``images``
    the vertices are coloured from the view that sees them most frontally.
    """
    low, high = (np.asarray(b, dtype=np.float64) for b in bounds)
    coarse = max(voxel_size * 4, float(np.max(high - low)) / 48)
    for attempt in range(max_grow + 1):
        grid = _grid(low, high, coarse)
        grid.field = hull_field(grid.node_positions(), masks, cam_from_world, camera_matrix).reshape(grid.field.shape)
        inside = grid.field > -coarse
        if not inside.any():
            raise ReconstructionError("dense/hull: the silhouettes do not intersect (cameras or masks wrong)")
        touching = [inside[0].any(), inside[-1].any(), inside[:, 0].any(), inside[:, -1].any(),
                    inside[:, :, 0].any(), inside[:, :, -1].any()]
        if not any(touching) or attempt == max_grow:
            break
        size = high - low
        for axis in range(3):
            if touching[2 * axis]:
                low[axis] -= 0.5 * size[axis]
            if touching[2 * axis + 1]:
                high[axis] += 0.5 * size[axis]
    else:  # pragma: no cover - loop always breaks
        pass
    if any(touching):
        raise ReconstructionError("dense/hull: the hull reaches the edge of the working volume (an object "
                                  "not seen by enough views, or masks that include background?)")
    occupied = np.argwhere(inside)
    low_tight = grid.origin + (occupied.min(axis=0) - 1) * coarse
    high_tight = grid.origin + (occupied.max(axis=0) + 1) * coarse
    fine = _grid(low_tight, high_tight, voxel_size)
    nodes = fine.node_positions()
    values = np.empty(len(nodes), dtype=np.float32)
    chunk = 1 << 19
    for start in tqdm(range(0, len(nodes), chunk), desc="visual hull", unit="block", leave=False):
        values[start:start + chunk] = hull_field(nodes[start:start + chunk], masks, cam_from_world, camera_matrix)
    fine.field = values.reshape(fine.field.shape)
    # close the surface: the outermost layer of nodes is outside by construction
    fine.field[[0, -1]] = -voxel_size
    fine.field[:, [0, -1]] = -voxel_size
    fine.field[:, :, [0, -1]] = -voxel_size
    vertices, faces = marching_tetrahedra(fine.field, fine.origin, fine.spacing)
    if len(faces) == 0:
        raise ReconstructionError("dense/hull: empty hull at the fine resolution")
    colors = None
    if images:
        colors = colour_vertices(vertices, vertex_normals(vertices, faces), images, cam_from_world, camera_matrix)
    mesh = HullMesh(vertices, faces, colors, fine)
    log.info("visual hull", nodes=len(nodes), vertices=len(vertices), faces=len(faces),
             volume_cm3=round(mesh.volume * 1e6, 3), voxel_mm=voxel_size * 1e3)
    return mesh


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
    nx, ny, nz = field.shape
    flat = field.reshape(-1)
    cube = np.stack(np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), np.arange(nz - 1), indexing="ij"),
                    axis=-1).reshape(-1, 3)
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
                    outside_mean = (_node_xyz(sel[:, out_cols], ny, nz).mean(axis=1)
                                    - _node_xyz(sel[:, in_cols], ny, nz).mean(axis=1))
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
    normals = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    flip = np.einsum("ij,ij->i", normals, outward) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    area = np.linalg.norm(normals, axis=1)
    return vertices, faces[area > 0]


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


def colour_vertices(vertices: np.ndarray, normals: np.ndarray, images: Mapping[str, np.ndarray],
                    cam_from_world: Mapping[str, np.ndarray], camera_matrix: np.ndarray) -> np.ndarray:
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
