"""Where the fruit radius error comes from: the keyframe-depth sphere fit (host.mapping.fruit_depth) on
the simulator's TRUE fruit at TRUE poses, with the depth exact or D435i-like and the fruit's pixels picked
by its object id (oracle) or by the pipeline's colour gate, and the colour-outline radius beside it.

    PYTHONPATH=. python bench/fruit_radius_study.py --seeds 1 --row-length 2

Per condition: mean signed radius error (bias), its SD and mean |error| over the fruit seen, in mm, and
the mean |volume error| it implies. Keyframes are rendered every ``--keyframe-m`` along the true path
(the pipeline's 0.10 m), so only the measurement and the fit differ from the pipeline, not the poses.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _oracle_views(fruit, k_frames, ids, K, others):
    """Views of one fruit whose pixels are its own (object id), range-gated as the pipeline does."""
    from host.mapping.fruit_depth import View, pixels_of

    views = []
    fid = 100_000 + fruit["id"]
    for k, (kf, id_img) in enumerate(zip(k_frames, ids, strict=True)):
        row_to_cam = np.linalg.inv(kf.pose)
        got = pixels_of(kf, K, row_to_cam, np.asarray(fruit["centre_m"]), fruit["radius_m"],
                        id_img[..., None].astype(float), 0.01, others)  # fmt: skip
        if got is None:
            continue
        rays, ranges, lab = got
        mine = lab[:, 0] == fid
        if mine.sum() >= 12:
            views.append(View(k, rays[mine], ranges[mine], row_to_cam))
    return views


def _colour_models(fruit, k_frames, ids):
    """The fruit's and the foliage's CIELAB models from their true pixels (what the map learns)."""
    import cv2

    from agent.drivers.sim.greenhouse import KIND_FRUIT  # noqa: F401 (the id scheme: 100000 + fruit id)

    fid = 100_000 + fruit["id"]
    f_px, leaf_px = [], []
    for kf, id_img in zip(k_frames, ids, strict=True):
        m = id_img == fid
        if m.sum() < 12:
            continue
        lab = cv2.cvtColor(kf.color, cv2.COLOR_RGB2LAB).astype(float)
        f_px.append(lab[m])
        leaf_px.append(lab[(id_img >= 1) & (id_img < 1000)][::50])
    if not f_px:
        return None
    f, leaf = np.concatenate(f_px), np.concatenate(leaf_px)
    return (f.mean(0), np.cov(f.T) + np.eye(3)), (leaf.mean(0), np.cov(leaf.T) + np.eye(3))


def study_seed(seed: int, args) -> dict[str, list[float]]:
    from agent.drivers.sim.greenhouse import GreenhouseScene
    from host.mapping import fruit_depth as fd
    from host.mapping.frames import greenhouse_true_keyframes
    from host.mapping.fruit_outline import outline_radius

    errors: dict[str, list[float]] = {}
    for exact in (True, False):
        scene = GreenhouseScene(seed, row_length_m=args.row_length, exact_depth=exact)
        kfs, ids, K = greenhouse_true_keyframes(scene, args.width, args.height, args.keyframe_m)
        truth = scene.truth()["fruits"]
        depth = "exact" if exact else "D435i"
        for f in truth:
            c, r = np.asarray(f["centre_m"]), f["radius_m"]
            others = (np.array([g["centre_m"] for g in truth if g["id"] != f["id"]]).reshape(-1, 3),
                      np.array([g["radius_m"] for g in truth if g["id"] != f["id"]]))  # fmt: skip
            near = np.linalg.norm(others[0] - c, axis=1) < 0.07
            others = (others[0][near], others[1][near])
            views = _oracle_views(f, kfs, ids, K, others)
            models = _colour_models(f, kfs, ids)
            cases = {f"{depth} depth, id mask": views}
            if models is not None:
                from host.mapping.fruit import RADIUS_BOUNDS_M  # noqa: F401

                fake = type("F", (), {"centre": c, "radius_m": r})()
                cases[f"{depth} depth, colour gate"] = fd.gather_views(
                    [fake], kfs, K, np.eye(4), [models[0]], models[1]
                )[0]
            for name, vs in cases.items():
                fit = fd.fit_rays(vs, c, r, None, bounds=(0.015, 0.040)) if vs else None
                if fit is not None and fit.points >= fd.MIN_POINTS:
                    errors.setdefault(name + " (true poses)", []).append(1000 * (fit.radius_m - r))
                # the pipeline's fit: a translation per pass under PASS_SIGMA_M, the radius to the bounds
                fit = fd.fit_rays(vs, c, r, fd.PASS_SIGMA_M, group=fd.view_groups(vs)) if vs else None
                if fit is not None and fit.points >= fd.MIN_POINTS:
                    errors.setdefault(name + ", pass offsets", []).append(1000 * (fit.radius_m - r))
            if True:
                got = outline_radius(kfs, K, np.eye(4), c, r, others)
                if got is not None:
                    errors.setdefault(f"{depth} depth, colour outline (true poses)", []).append(
                        1000 * (got["radius_m"] - r)
                    )
    return errors


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--row-length", type=float, default=2.0)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--keyframe-m", type=float, default=0.10)
    args = ap.parse_args(argv)
    total: dict[str, list[float]] = {}
    for seed in args.seeds:
        for k, v in study_seed(seed, args).items():
            total.setdefault(k, []).extend(v)
        print(f"seed {seed} done", file=sys.stderr, flush=True)
    print(f"\nfruit radius error, seeds {args.seeds}, {args.width}x{args.height}, row {args.row_length} m\n")
    print(f"{'condition':<44} {'fruit':>5} {'bias mm':>8} {'SD mm':>7} {'|err| mm':>8} {'|dV|/V %':>9}")
    for name, v in total.items():
        e = np.asarray(v)
        print(f"{name:<44} {len(e):>5} {e.mean():>8.2f} {e.std():>7.2f} {np.abs(e).mean():>8.2f} "
              f"{100 * 3 * np.abs(e).mean() / 26.5:>9.1f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
