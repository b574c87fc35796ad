"""Circle fits of a stem section: Kasa, Taubin, robust Levenberg-Marquardt, along the viewing rays."""

from __future__ import annotations

import numpy as np

from agent.errors import ReconstructionError


def fit_circle_kasa(xy: np.ndarray) -> tuple[float, float, float]:
    """Algebraic (Kasa) circle: least squares of x^2 + y^2 + D x + E y + F = 0."""
    if len(xy) < 3:
        raise ReconstructionError(f"circle fit: {len(xy)} points, need 3")
    x, y = xy[:, 0], xy[:, 1]
    design = np.column_stack([x, y, np.ones_like(x)])
    (d, e, f), *_ = np.linalg.lstsq(design, -(x**2 + y**2), rcond=None)
    cx, cy = -d / 2, -e / 2
    return float(cx), float(cy), float(np.sqrt(max(cx**2 + cy**2 - f, 0.0)))


def fit_circle_taubin(xy: np.ndarray) -> tuple[float, float, float]:
    """Taubin's algebraic circle fit (SVD form): nearly unbiased on short arcs, unlike Kasa's."""
    if len(xy) < 3:
        raise ReconstructionError(f"circle fit: {len(xy)} points, need 3")
    centroid = xy.mean(axis=0)
    x, y = (xy - centroid).T
    z = x**2 + y**2
    z_mean = z.mean()
    if z_mean <= 0:
        raise ReconstructionError("circle fit: all points coincide")
    z0 = (z - z_mean) / (2 * np.sqrt(z_mean))
    _, _, vt = np.linalg.svd(np.column_stack([z0, x, y]), full_matrices=False)
    a = vt[2]
    a0 = a[0] / (2 * np.sqrt(z_mean))
    if abs(a0) < 1e-15:
        raise ReconstructionError("circle fit: points lie on a line")
    a3 = -z_mean * a0
    cx, cy = -a[1] / (2 * a0), -a[2] / (2 * a0)
    radius = np.sqrt(a[1] ** 2 + a[2] ** 2 - 4 * a0 * a3) / (2 * abs(a0))
    return float(cx + centroid[0]), float(cy + centroid[1]), float(radius)


def _tukey_weights(residuals: np.ndarray) -> np.ndarray:
    scale = max(1.4826 * float(np.median(np.abs(residuals - np.median(residuals)))), 1e-5)
    u = residuals / (4.685 * scale)
    return np.where(np.abs(u) < 1, (1 - u**2) ** 2, 0.0)


def _levenberg_marquardt(model, params: np.ndarray, iterations: int, robust: bool):
    """Damped Gauss-Newton on ``model(params) -> (residuals, jacobian)``, reweighted (Tukey) each step."""
    damping = 1e-3
    residuals, jacobian = model(params)
    weights = _tukey_weights(residuals) if robust else np.ones_like(residuals)
    for _ in range(iterations):
        weighted = jacobian * weights[:, None]
        normal = jacobian.T @ weighted
        gradient = weighted.T @ residuals
        cost = float(np.sum(weights * residuals**2))
        step = np.zeros_like(params)
        improved = False
        for _ in range(10):
            step = np.linalg.solve(normal + damping * np.diag(np.diag(normal) + 1e-12), -gradient)
            trial_residuals, trial_jacobian = model(params + step)
            if np.sum(weights * trial_residuals**2) < cost:
                params, residuals, jacobian = params + step, trial_residuals, trial_jacobian
                damping = max(damping / 10, 1e-9)
                improved = True
                break
            damping *= 10
        if robust:
            weights = _tukey_weights(residuals)
        if not improved or np.linalg.norm(step) < 1e-10:
            break
    return params, residuals, weights


def refine_circle_lm(
    xy: np.ndarray, start: tuple[float, float, float], iterations: int = 50, robust: bool = True
) -> tuple[tuple[float, float, float], np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on geometric distances |p - c| - r, with Tukey biweights when ``robust``
    (scale from the residuals' MAD). Returns ((cx, cy, r), residuals, weights)."""

    def model(p):
        offset = xy - p[:2]
        distance = np.maximum(np.hypot(offset[:, 0], offset[:, 1]), 1e-12)
        jacobian = np.column_stack([-offset[:, 0] / distance, -offset[:, 1] / distance, -np.ones(len(xy))])
        return distance - p[2], jacobian

    params, residuals, weights = _levenberg_marquardt(model, np.array(start, float), iterations, robust)
    return (float(params[0]), float(params[1]), float(abs(params[2]))), residuals, weights


def refine_circle_along_rays(
    xy: np.ndarray, start: tuple[float, float, float], iterations: int = 50, robust: bool = True
) -> tuple[tuple[float, float, float], np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on the error along each point's viewing ray, the direction in which stereo
    errs (the camera sits at the origin of the section plane): residual = |q| - s, s the range at which
    the ray through q meets the circle. Geometric distances treat that error as isotropic and pull the
    radius low by ~sigma^2/R (0.2-0.7 mm at 0.38 m with a 38 mm baseline). Returns as ``refine_circle_lm``."""
    ranges = np.hypot(xy[:, 0], xy[:, 1])
    rays = xy / np.maximum(ranges, 1e-12)[:, None]

    def model(p):
        centre, radius = p[:2], p[2]
        along = rays @ centre
        root = np.sqrt(np.maximum(along**2 - centre @ centre + radius**2, 0.0))
        hit_range = along - root
        # near the silhouette the range changes infinitely fast with the circle; a floor on the
        # root keeps those few rays from swamping the normal equations
        steep = np.maximum(root, 0.1 * abs(radius))
        d_centre = rays - (along[:, None] * rays - centre) / steep[:, None]
        jacobian = -np.column_stack([d_centre, -radius / steep])
        return ranges - hit_range, jacobian

    params, residuals, weights = _levenberg_marquardt(model, np.array(start, float), iterations, robust)
    return (float(params[0]), float(params[1]), float(abs(params[2]))), residuals, weights


def circle_radius_sigma(xy: np.ndarray, circle: tuple[float, float, float]) -> float:
    """Standard error of a fitted circle's radius from the Gauss-Newton covariance s^2 (J^T J)^-1 of
    the geometric distances (as if every point were independent; stereo points are not, see
    ``FIT_SIGMA_INFLATION``)."""
    cx, cy, radius = circle
    offset = xy - [cx, cy]
    distance = np.maximum(np.hypot(offset[:, 0], offset[:, 1]), 1e-12)
    jacobian = np.column_stack([-offset / distance[:, None], -np.ones(len(xy))])
    residuals = distance - radius
    if len(xy) <= 3:
        return float("inf")
    variance = float(residuals @ residuals) / (len(xy) - 3)
    try:
        covariance = variance * np.linalg.inv(jacobian.T @ jacobian)
    except np.linalg.LinAlgError:
        return float("inf")
    return float(np.sqrt(max(covariance[2, 2], 0.0)))


def arc_coverage_deg(
    xy: np.ndarray, center: tuple[float, float], bin_deg: float = 10.0, min_points: int = 2
) -> float:
    """Degrees of the circle that carry points (10-degree sectors with at least ``min_points``)."""
    angles = np.degrees(np.arctan2(xy[:, 1] - center[1], xy[:, 0] - center[0])) % 360
    counts = np.bincount((angles // bin_deg).astype(int), minlength=int(360 / bin_deg))
    return float((counts >= min_points).sum() * bin_deg)
