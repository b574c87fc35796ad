"""The main job on the simulated rig: agent and host as two processes on loopback Zenoh.

``python -m host demo [--out DIR] [--config FILE] [--plan NAME] [--no-process]``

1. starts the host recorder (``python -m host record``) and the agent (``python -m agent run PLAN``),
2. the agent performs the sweep and publishes every frame; the recorder stores and acknowledges them,
3. the run is processed (``python -m host process``): reconstruction and traits against ground truth,
4. prints where the run is and a short summary.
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


def run_demo(out: Path, config_path: Path, plan: str, process: bool, timeout_s: float) -> dict[str, Any]:
    config = load_config(config_path)
    if plan not in config.plans:
        raise SystemExit(f"{config_path}: no plan {plan!r}")
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    t0 = time.monotonic()
    recorder = subprocess.Popen(
        _python("-m", "host", "record", "--config", str(config_path), "--out", str(out), "--runs", "1",
                "--timeout", str(timeout_s)),
        stdout=subprocess.PIPE, stderr=open(out / "recorder.log", "w"), text=True, env=env)
    try:
        agent = subprocess.run(
            _python("-m", "agent", "run", "--config", str(config_path), plan, "--wait-for-host", "30"),
            stdout=subprocess.PIPE, stderr=open(out / "agent.log", "w"), text=True, env=env,
            timeout=timeout_s)
        rec_out, _ = recorder.communicate(timeout=60)
    finally:
        if recorder.poll() is None:
            recorder.terminate()
            recorder.wait(10)
    capture_s = time.monotonic() - t0
    if agent.returncode != 0:
        raise SystemExit(f"agent exited {agent.returncode}; see {out / 'agent.log'}")
    if recorder.returncode != 0:
        raise SystemExit(f"recorder exited {recorder.returncode}; see {out / 'recorder.log'}")
    run_dirs = [Path(json.loads(line)["complete"]) for line in rec_out.splitlines() if line.startswith("{")]
    if not run_dirs:
        raise SystemExit(f"no complete run recorded; see {out / 'recorder.log'}")
    run_dir = run_dirs[0]
    manifest = json.loads((run_dir / "manifest.json").read_text())
    summary: dict[str, Any] = {
        "run_dir": str(run_dir), "status": manifest["status"],
        "frames": f"{manifest['received_frames']} of {manifest['expected_frames']}",
        "capture_s": round(capture_s, 1),
    }
    if process:
        t1 = time.monotonic()
        proc = subprocess.run(_python("-m", "host", "process", str(run_dir)), stdout=subprocess.PIPE,
                              stderr=open(out / "process.log", "w"), text=True, env=env)
        summary["process_s"] = round(time.monotonic() - t1, 1)
        summary["process_exit"] = proc.returncode
        try:
            summary["products"] = json.loads(proc.stdout)
        except ValueError:
            summary["products"] = f"see {out / 'process.log'}"
    return summary


def _print_summary(summary: dict[str, Any]) -> None:
    print()
    print(f"Recorded run: {summary['run_dir']}")
    print(f"  status {summary['status']}, frames {summary['frames']}, capture {summary['capture_s']} s")
    products = summary.get("products")
    if isinstance(products, dict):
        tt = products.get("turntable") or {}
        comparison = tt.get("comparison") or tt.get("truth_comparison")
        if comparison:
            print("  trait                      measured      truth     error")
            for row in comparison:
                print(f"  {row['trait']:<24} {row['measured']:>10.4g} {row['truth']:>10.4g} "
                      f"{row['error_pct']:>8.2f} %")
        for key in ("cloud", "traits_csv", "picture"):
            if tt.get(key):
                print(f"  {key}: {tt[key]}")
        print(f"  processing {summary.get('process_s')} s (exit {summary.get('process_exit')})")
    elif products:
        print(f"  products: {products}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m host demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("runs"))
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    p.add_argument("--plan", default="sweep24")
    p.add_argument("--no-process", action="store_true", help="record only")
    p.add_argument("--timeout", type=float, default=300.0)
    args = p.parse_args(argv)
    summary = run_demo(args.out, args.config, args.plan, not args.no_process, args.timeout)
    _print_summary(summary)
    (args.out / "demo_summary.json").write_text(json.dumps(summary, indent=2, default=str))
    ok = summary["status"] == "complete" and summary.get("process_exit", 0) == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
