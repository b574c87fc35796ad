"""Stem diameter from a field stereo rig: stem points -> filtered surface -> axis -> circle in a band.

Per stem (``measure_stem``):

1. Local shape: for every point, PCA over its k nearest neighbours (kd-tree) gives eigenvalues
   l1 >= l2 >= l3 and a normal (the l3 eigenvector). Cylindricity (l1 - l2) / (l1 - l3) is high where
   the neighbourhood is stretched along a stem and low on leaves (flat, round patches) and noise.
   Isolated noise goes first (statistical outlier removal, then near-empty voxels); the cloud is
   voxel-thinned to a quarter of the stem's apparent radius and k = 150, so that a neighbourhood
   spans the stem's visible width whatever the diameter.
2. Otsu's threshold on the cylindricity histogram splits stem surface from leaf collars, leaves and
   noise; the points above it estimate the axis. (The section does not use the cut: it also takes
   away the front of a stem, whose patches look flatter than its silhouettes, and leaves one arc on
   each side.)
3. Axis: the direction most orthogonal to the surface normals, i.e. the eigenvector of the smallest
   eigenvalue of sum(n n^T) (least squares), iterated from the ground normal over the normals nearly
   orthogonal to the current axis; oriented to point away from the ground.
4. Rodrigues rotation of the axis onto z; the points whose height above the ground plane lies in the
   band (default 5-10 cm) form the section.
5. Circle in the axis-normal plane: algebraic start (Taubin, SVD form), then Levenberg-Marquardt on
   the geometric distances with Tukey weights (points far outside, such as a collar, get none);
   slices of the band whose points sit well outside the circle (a collar, a leaf base) are dropped and
   the circle refitted. A last Levenberg-Marquardt pass measures the error along each viewing ray,
   where stereo errs: geometric distances take that error as isotropic and read the diameter
   0.4-1.4 mm small at 0.38 m (both the geometric and the final diameter are reported).
6. Diameter with its quality: RMS residual of the kept points, arc coverage (degrees of the circle
   that carry points; a stereo camera sees at most ~180), points used.

``measure_stems_in_cloud`` runs this on a stereo cloud: geometry (``host.stem_finder``) finds the ground
plane and the upright columns above it whatever their colour; colour is only a hint learnt per stem.
Every stem carries its self-checks (``stem_quality``: arc coverage, residual, diameter against its
silhouette width, points used, column persistence) and ``trustworthy: false`` with the reasons when
one fails; a column that cannot be fitted is a failed stem in ``failures``, never a crashed pair.

The package, by step: ``geometry`` (local PCA, Otsu, axis), ``circles`` (the fits), ``fit``
(``measure_stem``), ``cloud`` (``measure_stems_in_cloud``, self-checks, products), ``run`` (recorded
runs, simulated truth), ``cli``. The validation helpers (synthetic scans, the simulated pair) live in
``bench/stems_validation.py``; the names below still resolve, from a source checkout.
"""

from host.stems.circles import (
    arc_coverage_deg,
    circle_radius_sigma,
    fit_circle_kasa,
    fit_circle_taubin,
    refine_circle_along_rays,
    refine_circle_lm,
)
from host.stems.cli import main_stems
from host.stems.cloud import (
    STEM_CSV_FIELDS,
    StemChecks,
    StemScan,
    fit_ground,
    measure_stems_in_cloud,
    save_stem_products,
    stem_quality,
    write_stems_csv,
)
from host.stems.fit import DEFAULT_BAND_M, StemFit, measure_stem
from host.stems.geometry import axis_from_normals, local_pca, otsu_threshold
from host.stems.run import axis_distance_m, match_to_truth, process_stems_run

_VALIDATION = ("synthetic_stem_scan", "render_stems_pair", "stereo_of_pair")


def __getattr__(name: str):
    """The validation helpers, from bench/ (benches and tests import them from here)."""
    if name in _VALIDATION:
        import bench.stems_validation as validation

        return getattr(validation, name)
    raise AttributeError(f"module 'host.stems' has no attribute {name!r}")


__all__ = [
    "DEFAULT_BAND_M",
    "STEM_CSV_FIELDS",
    "StemChecks",
    "StemFit",
    "StemScan",
    "arc_coverage_deg",
    "axis_distance_m",
    "axis_from_normals",
    "circle_radius_sigma",
    "fit_circle_kasa",
    "fit_circle_taubin",
    "fit_ground",
    "local_pca",
    "main_stems",
    "match_to_truth",
    "measure_stem",
    "measure_stems_in_cloud",
    "otsu_threshold",
    "process_stems_run",
    "refine_circle_along_rays",
    "refine_circle_lm",
    "save_stem_products",
    "stem_quality",
    "write_stems_csv",
]
