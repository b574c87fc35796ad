"""Input and result checks: image sizes, focal consistency, the trustworthy/quality verdict."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2  # noqa: F401  (must be imported before pycolmap, see host.sfm)
import pycolmap
import structlog

from agent.errors import ReconstructionError
from host.sfm.colmap import _colmap_warnings_only
from host.sfm.model import Intrinsics, SfmOptions, SfmResult

log = structlog.get_logger()


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file; ``ReconstructionError`` when it cannot be read."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ReconstructionError(f"sfm/input: {path} is not a readable image")
    return int(image.shape[1]), int(image.shape[0])


def check_image_sizes(image_dir: Path, names: Sequence[str], intrinsics: Intrinsics) -> None:
    """One camera, one resolution: name the images whose size differs from the intrinsics'."""
    sizes = {n: image_size(image_dir / n) for n in names}
    expected = (intrinsics.width, intrinsics.height)
    odd = {n: size for n, size in sizes.items() if size != expected}
    if odd:
        shown = ", ".join(f"{n} is {w}x{h}" for n, (w, h) in list(odd.items())[:4])
        raise ReconstructionError(
            f"sfm/input: image sizes differ from the intrinsics' {expected[0]}x{expected[1]} "
            f"({len(odd)} of {len(names)}: {shown}); one camera at one resolution is expected "
            f"(resize the images or give the intrinsics of that size)"
        )


def focal_consistency(result: SfmResult) -> tuple[float, float]:
    """(focal the matches prefer, given focal), px: a copy of the model bundle-adjusted with the focal
    length free. Fixed wrong intrinsics still give a tidy model (focal trades against distance), but
    the free focal drifts back towards the true one (1.5x wrong on the temple ring: 29 % away)."""
    model = pycolmap.Reconstruction(result.reconstruction)
    adjustment = pycolmap.BundleAdjustmentOptions()
    adjustment.refine_focal_length = True
    adjustment.refine_principal_point = False
    adjustment.refine_extra_params = False
    adjustment.print_summary = False
    adjustment.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    with _colmap_warnings_only():
        pycolmap.bundle_adjustment(model, adjustment)
    camera = next(iter(model.cameras.values()))
    given = 0.5 * (result.intrinsics.fx + result.intrinsics.fy)
    return float(0.5 * (camera.params[0] + camera.params[1])), float(given)


def assess_sfm(result: SfmResult, options: SfmOptions | None = None, max_focal_error: float = 0.10) -> dict:
    """``trustworthy``, ``checks`` (every check with its figure and limit) and ``quality`` (the failed
    ones, plus what the pipeline itself flagged) of an SfM result, as ``host process`` reports them."""
    options = options or SfmOptions()
    checks = []

    def check(name: str, passed: bool, figure: float, limit: str, detail: str) -> None:
        checks.append(
            {
                "check": name,
                "passed": bool(passed),
                "figure": round(figure, 4),
                "limit": limit,
                "detail": detail,
            }
        )

    share = len(result.cam_from_world) / max(len(result.image_names), 1)
    check(
        "registered_share",
        share >= 0.999,
        share,
        "all images",
        f"{len(result.cam_from_world)} of {len(result.image_names)} images registered",
    )
    check(
        "reprojection_px",
        result.mean_reprojection_px <= options.max_mean_reprojection_px,
        result.mean_reprojection_px,
        f"<= {options.max_mean_reprojection_px}",
        "mean reprojection error",
    )
    preferred, given = focal_consistency(result)
    error = preferred / given - 1.0
    check(
        "focal_consistency",
        abs(error) <= max_focal_error,
        error,
        f"|error| <= {max_focal_error:.0%}",
        f"with the focal length free the model prefers {preferred:.0f} px, {error:+.0%} from the given "
        f"{given:.0f} px"
        + ("" if abs(error) <= max_focal_error else ": wrong intrinsics (or resized images)?"),
    )
    if result.alignment is not None:
        check(
            "scale",
            True,
            result.alignment.rms,
            "pose priors fitted (else refused)",
            f"metric by the pose priors, rms camera-centre residual {result.alignment.rms * 1e3:.2f} mm",
        )
    failed = [f"{c['check']}: {c['detail']}" for c in checks if not c["passed"]]
    # the registered share is already in the pipeline's own list when images were left out
    quality = list(result.quality) + [
        q
        for q in failed
        if not (q.startswith("registered_share") and any("registered" in r for r in result.quality))
    ]
    metric = result.alignment is not None
    return {
        "trustworthy": not quality,
        "quality": quality,
        "checks": checks,
        "metric": metric,
        "units": "m" if metric else "arbitrary (no pose or scale prior: the model is up to scale)",
    }
