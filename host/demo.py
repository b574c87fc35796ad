"""The main job on the simulated rig: agent and host as two processes on loopback Zenoh.

``python -m host demo [--out DIR] [--config FILE] [--plan NAME] [--no-process]``

1. starts the host recorder (``python -m host record``) and the agent (``python -m agent run PLAN``),
2. the agent performs the sweep and publishes every frame; the recorder stores and acknowledges them,
3. the run is processed (``python -m host process``): reconstruction and traits against ground truth,
4. prints where the run is and a short summary,
5. a short conveyor belt run (simulated D405 stream as a PNG folder, ``--no-belt`` skips it): tubers
   counted and measured, per-tuber traits next to the truth.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from agent.config import DEFAULT_CONFIG, load_config


def _python(*args: str) -> list[str]:
    return [sys.executable, *args]


def run_demo(
    out: Path, config_path: Path, plans: list[str], process: bool, timeout_s: float
) -> list[dict[str, Any]]:
    """Record one run of each plan (one recorder, one agent process per plan), then process each."""
    config = load_config(config_path)
    missing = [p for p in plans if p not in config.plans]
    if missing:
        raise SystemExit(
            f"{config_path}: no plan {', '.join(map(repr, missing))}; "
            f"plans: {', '.join(sorted(config.plans))}"
        )
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    recorder = subprocess.Popen(
        _python(
            "-m",
            "host",
            "record",
            "--config",
            str(config_path),
            "--out",
            str(out),
            "--runs",
            str(len(plans)),
            "--timeout",
            str(timeout_s),
        ),
        stdout=subprocess.PIPE,
        stderr=open(out / "recorder.log", "w"),
        text=True,
        env=env,
    )
    capture_s = {}
    try:
        for plan in plans:
            t0 = time.monotonic()
            agent = subprocess.run(
                _python("-m", "agent", "run", "--config", str(config_path), plan, "--wait-for-host", "30"),
                stdout=subprocess.PIPE,
                stderr=open(out / "agent.log", "a"),
                text=True,
                env=env,
                timeout=timeout_s,
            )
            if agent.returncode != 0:
                raise SystemExit(f"agent exited {agent.returncode} on plan {plan}; see {out / 'agent.log'}")
            capture_s[json.loads(agent.stdout.strip().splitlines()[-1])["run"]["run_id"]] = round(
                time.monotonic() - t0, 1
            )
        rec_out, _ = recorder.communicate(timeout=60)
    finally:
        if recorder.poll() is None:
            recorder.terminate()
            recorder.wait(10)
    if recorder.returncode != 0:
        raise SystemExit(f"recorder exited {recorder.returncode}; see {out / 'recorder.log'}")
    run_dirs = [Path(json.loads(line)["complete"]) for line in rec_out.splitlines() if line.startswith("{")]
    if len(run_dirs) != len(plans):
        raise SystemExit(f"{len(run_dirs)} of {len(plans)} runs complete; see {out / 'recorder.log'}")
    return [_summarise(run_dir, capture_s.get(run_dir.name), process, out, env) for run_dir in run_dirs]


def _summarise(
    run_dir: Path, capture_s: float | None, process: bool, out: Path, env: dict[str, str]
) -> dict[str, Any]:
    manifest = json.loads((run_dir / "manifest.json").read_text())
    summary: dict[str, Any] = {
        "run_dir": str(run_dir),
        "plan": manifest.get("plan_name"),
        "status": manifest["status"],
        "frames": f"{manifest['received_frames']} of {manifest['expected_frames']}",
        "capture_s": capture_s,
    }
    if process:
        t1 = time.monotonic()
        proc = subprocess.run(
            _python("-m", "host", "process", str(run_dir)),
            stdout=subprocess.PIPE,
            stderr=open(out / "process.log", "a"),
            text=True,
            env=env,
        )
        summary["process_s"] = round(time.monotonic() - t1, 1)
        summary["process_exit"] = proc.returncode
        try:
            summary["products"] = json.loads(proc.stdout)
        except ValueError:
            summary["products"] = f"processing failed; see {out / 'process.log'}"
        else:
            turntable = summary["products"].get("turntable")
            if turntable:
                summary["truth_table"] = truth_table(run_dir, turntable)
    return summary


TUBER_ROWS = (
    ("length (mm)", "length_m", ("axis_lengths_m", 0), 1e3),
    ("width (mm)", "width_m", ("axis_lengths_m", 1), 1e3),
    ("thickness (mm)", "thickness_m", ("axis_lengths_m", 2), 1e3),
    ("volume (cm3)", "volume_m3", ("volume_m3", None), 1e6),
    ("surface area (cm2)", "surface_area_m2", ("surface_area_m2", None), 1e4),
)
PLANT_ROWS = (
    ("height above rim (mm)", "height_above_rim_m", ("height_above_rim_m", None), 1e3),
    ("height (mm)", "height_m", ("height_m", None), 1e3),
    ("width (mm)", "width_m", ("width_m", None), 1e3),
)


def truth_table(run_dir: Path, turntable: dict[str, Any]) -> list[dict[str, Any]]:
    """Measured traits next to the simulated scene's ground truth (carried in every frame)."""
    first = json.loads((run_dir / "frames.jsonl").read_text().splitlines()[0])
    truth = first.get("ground_truth") or {}
    traits = turntable.get("traits") or {}
    kind = turntable.get("kind")
    section, rows = (truth.get("tuber"), TUBER_ROWS) if kind == "tuber" else (truth.get("plant"), PLANT_ROWS)
    out = []
    for label, key, (tkey, index), unit in rows:
        if not section or key not in traits or tkey not in section:
            continue
        t = section[tkey] if index is None else section[tkey][index]
        m = traits[key]
        out.append(
            {
                "trait": label,
                "measured": m * unit,
                "truth": t * unit,
                "error": (m - t) * unit,
                "error_pct": 100.0 * (m - t) / t,
            }
        )
    return out


def _print_summary(summary: dict[str, Any]) -> None:
    print()
    print(f"Recorded run of plan {summary.get('plan')}: {summary['run_dir']}")
    print(f"  status {summary['status']}, frames {summary['frames']}, capture {summary['capture_s']} s")
    products = summary.get("products")
    if not isinstance(products, dict):
        if products:
            print(f"  products: {products}")
        return
    tt = products.get("turntable") or {}
    if tt:
        sfm = tt.get("sfm") or {}
        print(
            f"  {tt.get('kind')}: {sfm.get('registered')} of {sfm.get('images')} views registered, "
            f"reprojection {sfm.get('mean_reprojection_px')} px, trustworthy {tt.get('trustworthy')}"
        )
        rows = summary.get("truth_table") or []
        if rows:
            print(f"  {'trait':<24} {'measured':>10} {'truth':>10} {'error':>9} {'':>8}")
            for row in rows:
                print(
                    f"  {row['trait']:<24} {row['measured']:>10.2f} {row['truth']:>10.2f} "
                    f"{row['error']:>+9.2f} {row['error_pct']:>+7.2f}%"
                )
        print(f"  products in {summary['run_dir']}/products: {', '.join(tt.get('products', []))}")
    stems = products.get("stems") or {}
    if stems:
        check = stems.get("truth_check") or {}
        print(
            f"  stems: {stems.get('stems')} diameters from {stems.get('pairs')} stereo pairs, "
            f"{check.get('matched')} matched to truth: MAE {check.get('mae_mm')} mm, "
            f"RMSE {check.get('rmse_mm')} mm"
        )
        print(f"  diameters (mm): {', '.join(f'{d:.1f}' for d in stems.get('diameters_mm', []))}")
        print(
            f"  products in {summary['run_dir']}/products: stems.csv, stereo clouds (PLY), disparity "
            f"and section pictures (PNG)"
        )
    print(f"  processing {summary.get('process_s')} s")


def belt_demo(out: Path, seed: int = 17, tubers: int = 4) -> dict[str, Any]:
    """A short conveyor run: the simulated belt (D405 view at 30 fps) written as a plain folder of colour +
    depth PNGs with its intrinsics (``python -m host.conveyor`` reads it back), processed by the conveyor
    pipeline, per-tuber traits next to the simulator's truth."""
    import cv2

    from agent.drivers.sim.conveyor import ConveyorScene
    from host.conveyor.pipeline import ConveyorRun
    from host.conveyor.products import write_products
    from host.conveyor.simstream import attach_truth, belt_stream

    folder = out / "belt"
    for sub in ("color", "depth"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    scene = ConveyorScene(seed, n_tubers=tubers, touching_fraction=0.4, pin_fraction=0.6)
    run, metas = ConveyorRun(), {}
    t0 = time.monotonic()
    for f in belt_stream(scene, width=424, height=240):
        cv2.imwrite(str(folder / "color" / f"{f.index:05d}.png"), cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(folder / "depth" / f"{f.index:05d}.png"), f.depth_mm)
        metas[f.index] = f.meta
        run.add(f)
        k = f.intrinsics
    result = run.finish()
    (folder / "intrinsics.json").write_text(json.dumps(k.__dict__))
    attach_truth(metas, result.tubers, result.belt)
    summary = write_products(result, folder / "products" / "conveyor")
    summary["folder"] = str(folder)
    summary["seconds"] = round(time.monotonic() - t0, 1)
    summary["true_count"] = tubers
    summary["true_speed_mps"] = scene.speed
    return summary


def _pair(row: dict[str, Any], key: str, truth_key: str, fmt: str = "{:6.1f}") -> str:
    m, tr = row.get(key), row.get(truth_key)
    return (
        (fmt.format(m) if m is not None else "   -  ")
        + " / "
        + (fmt.format(tr) if tr is not None else "  -   ")
    )


def _print_belt(summary: dict[str, Any]) -> None:
    print()
    print(f"Belt run (simulated D405 over a conveyor, 30 fps): {summary['folder']}")
    belt = summary["belt"]
    print(
        f"  {summary['tuber_count']} tubers counted (truth {summary['true_count']}), belt speed "
        f"{belt['speed_mps']} m/s estimated (truth {summary['true_speed_mps']}), {summary['frames']} frames, "
        f"{summary['seconds']} s"
    )
    print(f"  {'tuber':>5} {'ok':>3} {'length mm':>15} {'width mm':>15} {'height mm':>15} {'volume ml':>17}")
    for t in summary["tubers"]:
        print(
            f"  {t['tuber']:>5} {'yes' if t['trustworthy'] else 'no':>3} {_pair(t, 'length_mm', 'truth_length_mm')} "
            f"{_pair(t, 'width_mm', 'truth_width_mm')} {_pair(t, 'visible_height_mm', 'truth_height_mm')} "
            f"{_pair(t, 'volume_ml', 'truth_volume_ml', '{:7.1f}')}"
        )
    print("  (measured / truth; the same folder: python -m host conveyor " + summary["folder"] + ")")


def main(argv: list[str] | None = None) -> int:
    from host.cli_types import finite_float

    p = argparse.ArgumentParser(prog="python -m host demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("runs"))
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    p.add_argument(
        "--plan", action="append", default=None, help="plan to run (repeatable; default: sweep24 and stems)"
    )
    p.add_argument("--no-process", action="store_true", help="record only")
    p.add_argument("--timeout", type=finite_float(1.0, 86400.0, unit="s"), default=300.0)
    p.add_argument("--no-belt", action="store_true", help="skip the short conveyor belt run")
    args = p.parse_args(argv)
    t0 = time.monotonic()
    summaries = run_demo(
        args.out, args.config, args.plan or ["sweep24", "stems"], not args.no_process, args.timeout
    )
    for summary in summaries:
        _print_summary(summary)
    if not args.no_belt and not args.no_process:
        belt = belt_demo(args.out)
        _print_belt(belt)
        summaries.append({"belt": {k: v for k, v in belt.items() if k != "tubers"}, "tubers": belt["tubers"]})
    print(f"\ndemo finished in {time.monotonic() - t0:.0f} s; summary in {args.out / 'demo_summary.json'}")
    (args.out / "demo_summary.json").write_text(json.dumps(summaries, indent=2, default=str))
    # the belt entry is a plain-folder run, not a recorded one: its failures raise, it has no status
    recorded = [s for s in summaries if "belt" not in s]
    ok = all(s["status"] == "complete" and s.get("process_exit", 0) == 0 for s in recorded)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
