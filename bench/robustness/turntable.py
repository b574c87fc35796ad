"""Turntable traits on randomised scenes: tuber volume and axes, plant height above the table and above
the pot's rim, and the pose-less scale from the pot prior; per result, whether it was flagged.

    python bench/robustness/turntable.py             # tuning seeds, then the report seeds
    python bench/robustness/turntable.py --quick     # 16 views, fewer seeds
    python bench/robustness/turntable.py --tuning-seeds --report-seeds 3000 3001 --parts plant

The tables of the issue (distribution, flags) come from ``bench/robustness_bench.py --only turntable``.

Each seed renders the ``tuber`` and ``potted_plant`` scenes with ``varied=True`` (skins pale yellow to
red and purple with soil patches; pots of any colour; any light box, table shade, key-light direction
and strength; the object off centre or held on a pin above the table) from a camera whose height,
distance and aim are drawn from the seed (``varied_camera_for``), 24 views (``--quick``: 16), tubers and
plants at full size 1280x720 (at half size SfM on a tuber is fragile even on the default look, and a
dim varied plant keeps ~100 SIFT features a view), and runs ``process_turntable_run``: the tuber and
the plant with the camera pose (parts ``tuber``, ``plant_posed``), the plant again without it, scaled by
its pot (rim diameter and height from the truth, as a user would type them; ``plant_poseless``);
``plant`` is both plant parts. The plant part was tuned on 3000-3003 and refuses them. Goals: volume 3 %, axes 1.5 mm, heights and the posed plant's width 3 mm, scale 2 %;
a result outside its goal must carry ``trustworthy: false`` (the run's quality says why), or the run
must be refused with a reason. A posed plant's row is flagged by its own trait's trust (``trait_trust``,
host.turntable_trait_trust: a flag of the plant's top leaves its width), the others by the run's.
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap, see host.sfm)
import numpy as np

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from agent.drivers.sim.scene import varied_camera_for  # noqa: E402
from agent.errors import ReconstructionError  # noqa: E402
from bench.robustness.rows import result_row  # noqa: E402
from host.scale import ScalePrior  # noqa: E402
from host.turntable import TurntableOptions, process_turntable_run, write_simulated_run  # noqa: E402

PIPELINE = "turntable"
# 100-105: tuned on by the first turntable work; 2000-2019 were its report seeds, and the checks of the
# tuber's underside and outline were designed after its misses there: the report moved on to 3000-3019
TUNING_SEEDS = [*range(100, 106), *range(2000, 2020)]
REPORT_SEEDS = list(range(3000, 3020))
# the plant's width: 3 mm as its heights (2 % of the default plant's 179 mm would be 3.6 mm)
GOALS = {"volume_rel": 0.03, "axis_m": 0.0015, "height_m": 0.003, "scale_rel": 0.02, "width_m": 0.003}
# the plant part: 3000-3003 were looked at while the known-pose triangulation, the contrast stretch
# and the full-size plant views were worked out (SfM refused them all before), so the plant reports
# on 3004-3023
# The pot's wall finder (host.pot) was worked out on the hulls of 3004 and 3013 (rims lost there) and
# the pose-less table refit on 3007 and 3010 (a centred pot's rim taken for the table): those four are
# seen for those parts; the other report seeds were only measured
PLANT_TUNING_SEEDS = [*TUNING_SEEDS, *range(3000, 3004)]
PLANT_REPORT_SEEDS = list(range(3004, 3024))
# the tuber part: 3000-3019 were looked at (3006-3008, 3017-3019, their misses) while the posed SfM's
# prior-kept adjustment and the lower-outline snap were worked out, so the tuber reports on 3100-3119
# (--only tuber --seeds 3100-3119) and 3000-3019 only show the state on the seeds it was changed on
# 3100-3119 were looked at in turn (3102, 3107, 3114, 3117: their misses, and 3105) while the local
# mask growth, the relearnt colours of a wild mask and the closures' fit were worked out: the tuber
# reports on 3200-3219 (--only tuber --seeds 3200-3219)
# 3200-3219 were looked at in turn (3200: its unflagged axes, the outline peeled to the image's edge;
# 3201, 3202, 3205, 3216) while the peel and its check were worked out: the tuber reports on 3220-3239
TUBER_TUNING_SEEDS = [*TUNING_SEEDS, *range(3000, 3020), *range(3100, 3120), *range(3200, 3220)]
TUBER_REPORT_SEEDS = list(range(3220, 3240))
PLANT_IMAGE_SCALE = 1.0  # half size leaves ~100 SIFT features a view on a dim varied scene


def _row(seed, metric, value, truth, goal, flagged, reason, relative=False) -> dict:
    return result_row(PIPELINE, seed, metric, value, truth, goal, flagged, reason, relative)


def _process(run: Path, options: TurntableOptions | None) -> tuple[dict | None, bool, str]:
    """(summary or None, flagged, reason): a refused run is flagged by its refusal."""
    try:
        summary = process_turntable_run(run, options)
    except ReconstructionError as error:
        return None, True, f"refused: {error}"
    return summary, not summary["trustworthy"], "; ".join(summary["quality"])[:300]


def _truth(run: Path) -> dict:
    with (run / "frames.jsonl").open() as lines:
        return json.loads(lines.readline())["ground_truth"]


def _tuber_rows(seed: int, out: Path, views: int, scale: float) -> list[dict]:
    # full size: the tuber is a third of the plant's size in the image, and SfM needs its texture
    run = write_simulated_run(out, "tuber", seed=seed, views=views, image_scale=1.0, varied=True)
    truth = _truth(run)["tuber"]
    summary, flagged, reason = _process(run, None)
    traits = (summary or {}).get("traits", {})
    rows = [
        _row(
            seed,
            "tuber volume",
            traits.get("volume_m3"),
            truth["volume_m3"],
            GOALS["volume_rel"],
            flagged,
            reason,
            True,
        )
    ]
    rows[0]["figures"] = _tuber_figures(summary)
    measured = traits.get("axis_lengths_m") or [None] * 3
    for index, (value, true) in enumerate(zip(measured, truth["axis_lengths_m"], strict=True)):
        rows.append(_row(seed, f"tuber axis {index}", value, true, GOALS["axis_m"], flagged, reason))
    return rows


def _tuber_figures(summary: dict | None) -> dict:
    """What the tuber's checks read (to see them on good and wrong results alike): the hull's poses,
    its silhouettes against the masks, the underside closure's two fits."""
    if summary is None:
        return {}
    closure = summary.get("underside_closure") or {}
    poses = summary.get("hull_poses") or {}
    return {
        "hull_poses": poses.get("source"),
        "worst_view_bias_px": poses.get("worst_view_bias_px"),
        "silhouette_iou_min": (summary.get("silhouettes") or {}).get("iou_min"),
        "silhouette_iou_median": (summary.get("silhouettes") or {}).get("iou_median"),
        "carved_band_px": (summary.get("carved_silhouettes") or {}).get("median_px"),
        "bites_filled_px": ((summary.get("masks") or {}).get("bites") or {}).get("median_px"),
        "deep_growth_held": ((summary.get("masks") or {}).get("bites") or {}).get("deep_growth_held_share"),
        "closure_resting": closure.get("resting"),
        "closure_doubt_mm": None if closure.get("doubt_m") is None else round(closure["doubt_m"] * 1e3, 2),
        "closure_depth_mm": None if closure.get("depth_m") is None else round(closure["depth_m"] * 1e3, 2),
        "closure_lowered_mm": round(closure.get("touch_shift_m", 0.0) * 1e3, 2),  # held: to the planes
        "closure_spike_mm": round(closure.get("spike_lift_m", 0.0) * 1e3, 2),  # held: stub / ridges lifted
    }


def _plant_rows(seed: int, out: Path, views: int, scale: float) -> list[dict]:
    run = write_simulated_run(
        out, "potted_plant", seed=seed, views=views, image_scale=PLANT_IMAGE_SCALE, varied=True
    )
    truth = _truth(run)
    plant = truth["plant"]
    summary, flagged, reason = _process(run, None)
    traits = (summary or {}).get("traits", {})
    height, rim, width = (
        _trait_flag(summary, name, flagged, reason)
        for name in ("height_above_turntable_m", "height_above_rim_m", "width_m")
    )
    rows = [
        _row(seed, "plant height above table", traits.get("height_above_turntable_m"),
             plant["height_above_turntable_m"], GOALS["height_m"], *height) | _top_figures(summary),
        _row(seed, "plant height above rim", traits.get("height_above_rim_m"), plant["height_above_rim_m"],
             GOALS["height_m"], rim[0] or "height_above_rim_m" not in traits, rim[1]),
        _row(seed, "plant width", traits.get("width_m"), plant["width_m"], GOALS["width_m"], *width)
        | _width_figures(summary, plant["width_m"]),
    ]  # fmt: skip
    look = _plant_look(seed, truth)
    return [row | look for row in rows]


def _trait_flag(summary: dict | None, name: str, flagged: bool, reason: str) -> tuple[bool, str]:
    """(flagged, reason) of one posed-plant trait: its own trust (host.turntable_trait_trust), the
    run's when the run was refused or the trait is missing."""
    trust = (summary or {}).get("trait_trust", {}).get(name)
    if trust is None:
        return flagged, reason
    return not trust["trustworthy"], "; ".join(trust["reasons"])[:300]


def _plant_look(seed: int, truth: dict) -> dict:
    """What the seed drew for the pot, for the row: its colour, its Lab distance to the table's (a pot
    of the table's colour: 3032, 4.5) and how far off the table's centre it stands."""
    from agent.drivers.sim.scene import make_scene

    scene = make_scene("potted_plant", seed=seed, varied=True)
    pot = next(p for p in scene.primitives if p.role == "pot").material.rgb
    table = next(p for p in scene.primitives if p.role == "turntable").material.rgb
    lab = cv2.cvtColor(np.array([[pot, table]], np.float32), cv2.COLOR_RGB2Lab)[0]
    return {
        "pot_rgb": [round(float(c), 2) for c in pot],
        "pot_white": bool(min(pot) > 0.75),
        "pot_table_delta_e": round(float(np.linalg.norm(lab[0] - lab[1])), 1),
        "off_centre_mm": round(float(np.hypot(*truth["pot"]["centre_xy_m"])) * 1e3, 1),
    }


def _top_figures(summary: dict | None) -> dict:
    """The hull's top and where the silhouettes placed it, for the row (host.turntable_top)."""
    top = (summary or {}).get("top")
    if not top:
        return {}
    return {
        "hull_top_mm": top["hull_top_mm"],
        "top_mm": top.get("placed_top_mm"),
        "placed": top.get("placed"),
        "top_doubt_mm": top.get("doubt_mm"),
        "top_in_masks": (summary or {}).get("top_in_masks"),
    }


def _width_figures(summary: dict | None, truth: float) -> dict:
    """The hull-alone width's error and the width's own check, for the row (host.turntable_width)."""
    width = (summary or {}).get("width")
    if not width:
        return {}
    support = width["support"]
    return {
        "hull_width_error_m": width["hull_width_mm"] / 1e3 - truth,
        "width_doubt_m": support["doubt_mm"] / 1e3,
        "width_flagged": any(q.startswith("width:") for q in summary["quality"]),
    }


# the pose-less rig from the matches (Cauchy loss, starts every 10 deg), its adjustment on the tracks
# and the table fitted from under the object were worked out on 3005 and 3006 (SfM refused, no table):
# those two are seen for the pose-less part; of fresh 3064-3083, 3068/3081/3082 (misses) and 3069/3077
# (false flags) were looked at while the lower table fits' ranking and the rim path's note were worked
# out: the pose-less part reports on 3104-3123 (--only plant_poseless --seeds 3104-3123); fresh 3144-3163
# measured the checks added after it, and 3144/3147 (refused for matches) were looked at while pose-less
# plants got the contrast stretch: it reports on 3184-3193
def _poseless_rows(seed: int, out: Path, views: int, scale: float) -> list[dict]:
    run = write_simulated_run(
        out, "potted_plant", seed=seed, views=views, image_scale=PLANT_IMAGE_SCALE, varied=True,
        camera_pose=False, run_id=f"potted_plant-{seed}-noprior",
    )  # fmt: skip
    truth = _truth(run)
    pot = truth["pot"]
    options = TurntableOptions(
        scale_prior=ScalePrior(pot_diameter_m=pot["top_diameter_m"], pot_height_m=pot["height_m"])
    )
    summary, flagged, reason = _process(run, options)
    _, world_to_cam = varied_camera_for("potted_plant", seed)
    centre = -world_to_cam[:3, :3].T @ world_to_cam[:3, 3]
    true_distance = math.hypot(centre[0], centre[1])
    distance = None
    if summary is not None and "scale" in summary:
        distance = summary["scale"]["scale"] * summary["sfm"]["turntable_rig"]["nominal_distance"]
    traits = (summary or {}).get("traits", {})
    return [
        _row(seed, "pose-less scale", distance, true_distance, GOALS["scale_rel"], flagged, reason, True)
        | _poseless_figures(summary),
        _row(seed, "pose-less height above table", traits.get("height_above_turntable_m"),
             truth["plant"]["height_above_turntable_m"], GOALS["height_m"], flagged, reason),
        _row(seed, "pose-less height above rim", traits.get("height_above_rim_m"),
             truth["plant"]["height_above_rim_m"], GOALS["height_m"],
             flagged or "height_above_rim_m" not in traits, reason),
    ]  # fmt: skip


def _poseless_figures(summary: dict | None) -> dict:
    """The evidence the pose-less scale is judged on, for the row: the pot prior's spread (rim diameter
    against height), the rig's support on the tracks and the share of sparse points the light box
    refuted (host.turntable_poseless, host.sfm.rig_adjust)."""
    if not summary or "scale" not in summary:
        return {}
    sfm = summary["sfm"]
    adjusted, dropped = sfm.get("rig_adjustment", {}), sfm.get("refuted_dropped", {})
    return {
        "scale_spread": summary["scale"]["relative_spread"],
        "rig_within_2px": adjusted.get("within_2px_after"),
        "rig_rms_px": adjusted.get("rms_after_px"),
        "refuted_share": dropped.get("refuted_share"),
        "top_in_masks": summary.get("top_in_masks"),
    }


ROWS = {"tuber": _tuber_rows, "plant_posed": _plant_rows, "plant_poseless": _poseless_rows}


def _task(part: str, seed: int, views: int, scale: float) -> list[dict]:
    with tempfile.TemporaryDirectory(prefix=f"robust-{part}-{seed}-") as tmp:
        rows = ROWS[part](seed, Path(tmp), views, scale)
    for row in rows:  # progress: a long bench that is stopped still leaves its rows
        print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def run(seeds: list[int], quick: bool = False, workers: int = 2, parts=("tuber", "plant")) -> list[dict]:
    """One row per (seed, metric): the bench contract (bench/robustness_bench.py). Tubers and plants
    run in ``workers`` processes."""
    from concurrent.futures import ProcessPoolExecutor

    views, scale = (16, 0.5) if quick else (24, 0.5)
    _refuse_plant_tuning_seeds(seeds, parts)
    # "plant" is its posed and its pose-less run, each a task (all posed ones first: the shorter)
    parts = [p for part in parts for p in (("plant_posed", "plant_poseless") if part == "plant" else (part,))]
    tasks = [(part, seed) for part in parts for seed in seeds]
    with ProcessPoolExecutor(workers) as pool:
        futures = [pool.submit(_task, part, seed, views, scale) for part, seed in tasks]
        rows = [row for future in futures for row in future.result()]
    return sorted(rows, key=lambda r: (r["metric"].split()[0], r["seed"]))


def _refuse_plant_tuning_seeds(seeds: list[int], parts) -> None:
    plant = any(part.startswith("plant") for part in parts)
    overlap = sorted(set(seeds) & set(PLANT_TUNING_SEEDS) - set(TUNING_SEEDS)) if plant else []
    if overlap:
        raise SystemExit(
            f"error: seeds {overlap} were used to tune the plant part; report it on others "
            f"(e.g. --only plant --seeds {PLANT_REPORT_SEEDS[0]}-{PLANT_REPORT_SEEDS[-1]})"
        )


def main(argv: list[str] | None = None) -> int:
    import argparse

    from bench.robustness.seeds import add_seed_arguments, chosen_seeds

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_seed_arguments(parser, "16 views, 2 tuning and 5 report seeds")
    parser.add_argument("--parts", default="tuber,plant", help="tuber, plant (the plant includes pose-less)")
    args = parser.parse_args(argv)
    parts = tuple(p.strip() for p in args.parts.split(","))
    if not set(parts) <= {"tuber", "plant", *ROWS}:
        raise SystemExit(
            f"error: --parts {args.parts!r}: tuber and/or plant (or plant_posed, plant_poseless)"
        )
    tuning, report = chosen_seeds(args, TUNING_SEEDS, REPORT_SEEDS, 2, 5)
    for title, seeds in (("tuning", tuning), ("report", report)):
        print(f"{title} seeds {seeds}")
        for row in run(seeds, args.quick, parts=parts):
            error = "-" if row["error"] is None else f"{row['error']:+.4f}"
            print(
                f"{row['seed']:>5} {row['metric']:<32} {error:>9} ok={row['within_goal']} "
                f"flagged={row['flagged']}"
            )
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
