"""UGV mapping bench: the simulated greenhouse row looped round (20 m) by a D435i-like camera + IMU at 15 fps,
mapped by host.mapping, every acceptance figure of issue 18 printed against the seed system's.

    PYTHONPATH=. python bench/mapping_bench.py                 # seeds 11 12, 640x480, 20 m loop (~15 min idle)
    PYTHONPATH=. python bench/mapping_bench.py --seeds 21 --row-length 2 --width 320 --height 240   # quick

Seeds 11 and up were never used while tuning (tuning used 1 and 3). Speed is the mapping time (rendering
the simulator's frames excluded) as a ratio to the sequence's real time at the stream's fps, with the share
of each step. OctoMap memory (``OcTree::memoryUsage`` at 1 cm) and the stored ``.bt`` are ratios to the dense
cloud (the TSDF's zero crossing, 15 bytes a point); the memory also to the raw keyframe clouds (what a dense
SLAM map without fusion keeps).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ACCEPT = {  # issue 18 acceptance (seed system's field figures in brackets)
    "trajectory_rmse_m": (0.05, "0.21 m"),
    "fruit_count_error_pct": (5.0, "14.36 %"),
    "fruit_volume_error_pct": (8.0, "14.25 %"),
    "plant_height_error_pct": (2.0, "3.86 %"),
    "canopy_width_error_pct": (7.0, "14.34 %"),
    "plant_volume_error_pct": (15.0, "27.14 %"),
    "octomap_memory_ratio": (0.03, "3.3 % (-96.7 %)"),  # OcTree in memory / dense cloud
    "octomap_bt_ratio": (0.03, "3.3 % (-96.7 %)"),  # the stored .bt / dense cloud
}


_TRAJ = ["tracking", "loop_closure_drift", "cross_pass", "trajectory_passes"]
FLAGGED_BY = {  # the run's own checks that stand behind each figure: a failed one flags the figure
    "trajectory_rmse_m": _TRAJ,
    "fruit_count_error_pct": _TRAJ + ["fruit_support", "fruit_count_complete"],
    "fruit_volume_error_pct": _TRAJ + ["fruit_volume", "fruit_volume_precision"],
    "plant_height_error_pct": _TRAJ,
    "canopy_width_error_pct": _TRAJ,
    "plant_volume_error_pct": _TRAJ,  # (per plant: the figures are scored on the trusted plants only)
}


def flagged(summary: dict) -> dict[str, bool]:
    """Per acceptance figure: does the run itself say it is not to be trusted?"""
    failed = {c["check"] for c in summary["quality"]["checks"] if not c["passed"]}
    return {key: bool(failed & set(checks)) for key, checks in FLAGGED_BY.items()}


def run_seed(seed: int, args) -> dict:
    from agent.drivers.sim.greenhouse import GreenhouseScene
    from host.mapping import MappingOptions, map_frames
    from host.mapping.frames import greenhouse_stream
    from host.mapping.products import write_products

    scene = GreenhouseScene(
        seed,
        row_length_m=args.row_length,
        speed_mps=args.speed,
        depth_noise_scale=args.depth_noise_scale,
        gyro_bias_step_dps=args.gyro_bias_step_dps,
    )
    count = int(scene.duration_s() * args.fps)
    t0 = time.perf_counter()
    result = map_frames(
        greenhouse_stream(scene, args.fps, args.width, args.height), count, MappingOptions(seed=seed),
        run=f"bench-seed{seed}", truth=scene.truth(),
    )  # fmt: skip
    wall = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:  # products always written: the .bt's size is a figure
        write_products(Path(args.out or tmp) / f"seed{seed}", result)
    s, truth = result.summary, result.summary["truth"]
    return {
        "seed": seed,
        "loop_m": truth["trajectory"]["path_m"],
        "frames": s["frames"],
        "trustworthy": s["trustworthy"],
        "reasons": s["reasons"],
        "trajectory_rmse_m": truth["trajectory"]["rmse_m"],
        "trajectory_mean_m": truth["trajectory"]["ape_m"]["mean"],
        "loop_drift_m": next((c.get("drift_m") for c in s["quality"]["checks"] if c["check"] == "loop_closure_drift"), None),
        "fruit": truth["fruit"],
        "fruit_count_error_pct": truth["fruit"]["count_error_pct"],
        "fruit_volume_error_pct": truth["fruit"]["volume_error_pct"],
        "plants": truth["plants"],
        "plant_height_error_pct": truth["plants"]["height_error_pct"],
        "canopy_width_error_pct": truth["plants"]["canopy_width_error_pct"],
        "plant_volume_error_pct": truth["plants"]["volume_error_pct"],
        "octomap_memory_ratio": s["octomap"]["memory_ratio_to_dense"],
        "octomap_bt_ratio": round(s["octomap"]["bt_bytes"] / s["octomap"]["dense_cloud_bytes"], 4),
        "octomap_ratio_to_raw": s["octomap"]["memory_ratio_to_raw_keyframes"],
        "octomap": s["octomap"],
        "speed": s["speed"],
        "speed_cpu": s["speed_cpu"],
        "trajectory_check": _trajectory_check(s),
        "timing_s": s["timing_s"],
        "fruit_model": s["colour_model"],
        "flagged": flagged(s),
        "count_check": _count_check(s, result.fruits),
        "wall_s": round(wall, 1),
    }  # fmt: skip


def _trajectory_check(summary: dict) -> dict:
    """The pipeline's own verdict on its trajectory (the two passes' stems against each other)."""
    check = next((c for c in summary["quality"]["checks"] if c["check"] == "trajectory_passes"), {})
    return {k: v for k, v in check.items() if k != "offsets"}


def _count_check(summary: dict, fruits: list) -> dict:
    """The count's own check (host.mapping.fruit_misses) and, from the truth, how many of the fruit it
    recovered are real."""
    check = next((c for c in summary["quality"]["checks"] if c["check"] == "fruit_count_complete"), {})
    rec = [f for f in fruits if f.found_by == "leftover"]
    return {k: v for k, v in check.items() if k != "left"} | {
        "recovered_true": sum(1 for f in rec if f.truth is not None),
        "recovered_false": sum(1 for f in rec if f.truth is None),
    }


def _count_line(r: dict) -> None:
    c = r["count_check"]
    err = r["fruit_count_error_pct"]
    right = (err is not None and err > ACCEPT["fruit_count_error_pct"][0]) == (not c.get("passed", True))
    print(f"  count check: {c.get('probable_misses_left')} probable misses left + {c.get('merged_apart')} fits merged "
        f"apart + {c.get('hidden_by_colour')} likely hidden by the colour gate (counted fruit under "
        f"{_fmt(100 * c.get('colour_edge_share', 0.0), 0)} % fruit colour; least share {c.get('least_share')}, "
        f"p5/p25/p50 {c.get('share_p5_p25_p50')}), of {r['fruit']['fruit_found']} counted "
          f"({_fmt(100 * c.get('probable_missed_fraction', 0.0), 1)} %, limit {_fmt(100 * c.get('limit', 0.0), 0)} %); "
          f"{c.get('recovered')} recovered from {c.get('probable_misses')} probable misses ({c['recovered_true']} real, "
          f"{c['recovered_false']} false); true count error {_fmt(err, 2)} %: "
          f"{'right' if right else 'WRONG'} verdict")  # fmt: skip


def _trajectory_lines(r: dict) -> None:
    c, cpu = r["trajectory_check"], r["speed_cpu"]
    err = r["trajectory_rmse_m"]
    verdict = "flagged" if not c.get("passed", True) else "passed"
    right = (err is not None and err > ACCEPT["trajectory_rmse_m"][0]) == (not c.get("passed", True))
    print(f"  trajectory check: half the passes' stem offset {_fmt(c.get('half_offset_m'))} m (limit {c.get('limit_m')} m), "
          f"{c.get('matched_stems')} stems seen from both passes, {c.get('mismatched_stems')} mismatched (all stems: "
          f"{_fmt(c.get('half_offset_all_m'))} m): {verdict}; true RMSE {_fmt(err)} m: "
          f"{'right' if right else 'WRONG'} verdict")  # fmt: skip
    steps = ", ".join(f"{k} {v:.1f} s" for k, v in cpu["cpu_s_by_step"].items())
    print(f"  CPU: {cpu['cpu_s']} s (all threads) = {cpu['realtime_ratio_cpu']:.3f}x real time; {steps}")


def _cell(r: dict, key: str, target: float) -> str:
    v, flag = r[key], r.get("flagged", {}).get(key, False)
    mark = "F" if flag else ("!" if v is not None and v > target else " ")
    return f"{_fmt(v):>9}{mark}"


def _fmt(v, nd=3):
    return "n/a" if v is None else f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def _print_fruit_trust(f: dict, model: dict) -> None:
    """Volume error split by the run's own per-fruit verdict (issue 18f): what it vouches for vs flags;
    the keyframe-depth fit's run-level evidence (the two sides' radii) against the true volume error."""
    d = model.get("depth_fit") or {}
    if d:
        print(f"  fruit radius from keyframe depth: {d.get('fruit_refitted')} of {d.get('fruit')} refitted; "
              f"{d.get('outline_fruit')} with an outline radius; one side's radius error {_fmt(d.get('depth_side_sd_mm'), 2)} "
              f"mm (depth, {d.get('fruit_seen_from_both_sides')} fruit), {_fmt(d.get('outline_side_sd_mm'), 2)} mm "
              f"(outline, {d.get('outline_seen_from_both_sides')}), depth - outline {_fmt(d.get('depth_minus_outline_mm'), 2)} mm: expected volume error "
              f"{_fmt(d.get('expected_volume_error_pct'), 2)} % + {_fmt(d.get('expected_volume_error_se_pct'), 2)} % "
              f"({d.get('fruit_radii_disagreeing')} fruit's radii disagree) = {_fmt(d.get('expected_volume_error_bound_pct'), 2)} %, "
              f"true {_fmt(f['volume_error_pct'], 2)} %")  # fmt: skip
    if "fruit_matched_trustworthy" in f:
        print(f"  fruit volume: {_fmt(f['volume_error_trustworthy_pct'], 1)} % on the {f['fruit_matched_trustworthy']} "
              f"trustworthy matched fruit, {_fmt(f['volume_error_flagged_pct'], 1)} % on the "
              f"{f['fruit_matched'] - f['fruit_matched_trustworthy']} flagged")  # fmt: skip


def report(rows: list[dict], args) -> None:
    print(f"\nUGV mapping bench: {len(rows)} unseen seeds, {args.width}x{args.height} at {args.fps:g} fps, "
          f"{args.speed} m/s, row {args.row_length} m\n")  # fmt: skip
    for r in rows:
        f = r["fruit"]
        print(f"seed {r['seed']}: loop {r['loop_m']} m, {r['frames']} frames, trustworthy {r['trustworthy']}"
              + (f" ({'; '.join(r['reasons'])})" if r["reasons"] else ""))  # fmt: skip
        print(f"  fruit: {f['fruit_found']} found / {f['fruit_visible']} visible / {f['fruit_true']} true; "
              f"{f['fruit_matched']} matched, {f['fruit_false']} false, {f['fruit_missed_visible']} missed; "
              f"radius error {_fmt(f['radius_error_mm'], 2)} mm")  # fmt: skip
        _print_fruit_trust(f, r["fruit_model"])
        p = r["plants"]
        print(f"  plants: {p['plants_found']} found / {p['plants_true']} true, {p['plants_scored']} scored")
        o = r["octomap"]
        print(f"  octomap: {o['memory_bytes']} B in memory ({o['leaf_nodes']} leaves at {o['resolution_m']} m) vs "
              f"dense cloud {o['dense_cloud_bytes']} B ({o['dense_cloud_points']} points): "
              f"{100 * o['memory_ratio_to_dense']:.1f} %; vs raw keyframe clouds "
              f"{100 * o['memory_ratio_to_raw_keyframes']:.2f} %; stored .bt {o['bt_bytes']} B = "
              f"{100 * r['octomap_bt_ratio']:.2f} % of the dense cloud")  # fmt: skip
        sp, t = r["speed"], r["timing_s"]
        shares = ", ".join(f"{k} {v:.1f} s ({100 * v / max(sp['processing_s'], 1e-9):.0f} %)" for k, v in t.items()
                           if k != "reading_frames")  # fmt: skip
        print(f"  speed: {sp['processing_s']} s for {sp['sequence_s']} s of stream = {sp['realtime_ratio']:.3f}x "
              f"real time ({sp['ms_per_frame']} ms/frame); {shares}; sim rendering {t['reading_frames']} s "
              "(not counted)")  # fmt: skip
        _trajectory_lines(r)
        _count_line(r)
    print("\nfigure                      target     seed system   " + "  ".join(f"seed {r['seed']:>5}" for r in rows)
          + "      mean  met   (F: the run flags it; !: over the goal and not flagged)")  # fmt: skip
    for key, (target, seed_fig) in ACCEPT.items():
        vals = [r[key] for r in rows]
        good = [v for v in vals if v is not None]
        mean = float(np.mean(good)) if good else None
        met = mean is not None and mean <= target and len(good) == len(vals)
        print(f"{key:<27} <= {target:<7g} {seed_fig:<13} " + "  ".join(_cell(r, key, target) for r in rows)
              + f"  {_fmt(mean):>8}  {'yes' if met else 'NO'}")  # fmt: skip
    _costs(rows)
    speeds = [r["speed"]["realtime_ratio"] for r in rows]
    print(f"{'speed (x real time)':<27} {'report':<10} {'-':<13} " + "  ".join(f"{v:>9.3f}" for v in speeds))
    cpu = [r["speed_cpu"]["realtime_ratio_cpu"] for r in rows]
    print(
        f"{'speed, CPU time (x real)':<27} {'report':<10} {'-':<13} " + "  ".join(f"{v:>9.3f}" for v in cpu)
    )


def _costs(rows: list[dict]) -> None:
    """The checks' two kinds of mistake over the seeds: good figures flagged (a cost: a good run sent
    back) and figures over the goal not flagged (the worst defect)."""
    print("checks' mistakes over these seeds:")
    for key, (target, _seed) in ACCEPT.items():
        if key not in FLAGGED_BY:
            continue
        vals = [(r["seed"], r[key], r["flagged"][key]) for r in rows]
        good_flagged = [s for s, v, f in vals if v is not None and v <= target and f]
        bad_unflagged = [s for s, v, f in vals if v is not None and v > target and not f]
        print(f"  {key}: good but flagged {len(good_flagged)} {good_flagged or ''}; over the goal and not flagged "
              f"{len(bad_unflagged)} {bad_unflagged or ''}")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 12])
    ap.add_argument("--row-length", type=float, default=6.2, help="6.2 m gives a 20 m loop")
    ap.add_argument("--speed", type=float, default=0.3)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--out", type=Path, default=None, help="write each seed's products here")
    ap.add_argument("--depth-noise-scale", type=float, default=1.0, help="a bad case: a noisier depth unit")
    ap.add_argument("--gyro-bias-step-dps", type=float, default=0.0,
                    help="a bad case: the gyro's yaw offset steps by this once the vehicle moves")  # fmt: skip
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = ap.parse_args(argv)
    rows = []
    for seed in args.seeds:
        rows.append(run_seed(seed, args))
        print(f"seed {seed} done in {rows[-1]['wall_s']} s", file=sys.stderr, flush=True)
    report(rows, args)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
