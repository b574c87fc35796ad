"""``python -m host record|process|calibrate|stereo|sfm|thermal ...``: a thin CLI over plain functions."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import structlog

from agent.errors import PhenoRigError

log = structlog.get_logger("phenorig.host")


def _record_parser(sub: Any) -> None:
    p = sub.add_parser("record", help="record what agents publish into recorded runs")
    p.add_argument("--out", required=True, type=Path, help="output folder (runs go to OUT/<rig>/<run_id>)")
    p.add_argument("--config", default=None, help="the rig TOML: the recorder connects to its agent")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint of an agent (repeatable)")
    p.add_argument("--rig", default=None, help="record this rig only (default: the config's rig, or all)")
    p.add_argument("--prefix", default=None, help="key prefix (default: the config's, or phenorig)")
    p.add_argument("--runs", type=int, default=0, help="exit after this many complete runs (0: run forever)")
    p.add_argument("--timeout", type=float, default=0.0, help="with --runs: give up after S seconds")
    p.add_argument(
        "--exit-on-storage-error",
        action="store_true",
        help="exit 4 when OUT cannot store (default: withdraw from agents, retry until space returns)",
    )


def cmd_record(args: argparse.Namespace) -> int:
    from agent.bus import open_session
    from agent.config import ZenohSection, load_config
    from host.recorder import Recorder

    prefix, rig, connect = args.prefix, args.rig, list(args.connect)
    if args.config:
        cfg = load_config(args.config)
        prefix = prefix or cfg.zenoh.prefix
        rig = rig or cfg.rig.id
        connect = connect or [e.replace("0.0.0.0", "127.0.0.1") for e in cfg.zenoh.listen]
    zs = ZenohSection(mode="peer", connect=connect, listen=[], multicast_scouting=False)
    session = open_session(zs)
    recorder = Recorder(
        args.out,
        session,
        prefix=prefix or "phenorig",
        rig=rig or "*",
        exit_on_storage_error=args.exit_on_storage_error,
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    start = time.monotonic()
    try:
        while not stop.is_set():
            if args.runs and len(recorder.completed) >= args.runs:
                break
            if recorder.fatal:  # --exit-on-storage-error: nothing was acknowledged that is not stored
                print(f"storage error: {recorder.storage_error}", file=sys.stderr)
                return 4
            if args.runs and args.timeout and time.monotonic() - start > args.timeout:
                print(f"timeout: {len(recorder.completed)} of {args.runs} runs complete", file=sys.stderr)
                return 1
            stop.wait(0.1)
        # the last frame can beat the agent's final state event: give it a moment to land in the manifest
        end = time.monotonic() + 3.0
        while time.monotonic() < end and not all(_agent_finished(p) for p in recorder.completed):
            time.sleep(0.05)
        time.sleep(0.2)  # let the last acknowledgements go out
        for path in recorder.completed:
            print(json.dumps({"complete": str(path)}), flush=True)
        return 0
    finally:
        recorder.close()
        session.close()


def _agent_finished(run_dir: Path) -> bool:
    try:
        state = json.loads((run_dir / "manifest.json").read_text()).get("agent_state")
    except (OSError, ValueError):
        return False
    return state in ("completed", "aborted", "faulted")


def cmd_process(args: argparse.Namespace) -> int:
    from host.process import process_run
    from host.scale import parse_scale_prior

    pipelines = args.pipelines.split(",") if args.pipelines else None
    prior = parse_scale_prior(args.scale_prior) if args.scale_prior else None
    summary = process_run(Path(args.run_dir), pipelines, scale_prior=prior)
    print(json.dumps(summary, indent=2, default=str))
    return 0 if summary.get("ok", True) else 1


def _delegate(module: str, func: str) -> Any:
    def run(args: argparse.Namespace) -> int:
        import importlib

        return getattr(importlib.import_module(module), func)(args.rest)

    return run


DELEGATED = {
    "demo": ("host.demo", "main", "the main job: a sweep of the simulated rig, recorded and processed"),
    "calibrate": (
        "host.calibration",
        "main_calibrate",
        "calibrate a camera or stereo pair from board images",
    ),
    "stereo": ("host.stereo", "main_stereo", "stereo disparity, cloud and pictures from an image pair"),
    "sfm": ("host.sfm", "main_sfm", "structure from motion on a folder of turntable images"),
    "thermal": ("host.thermal", "main_thermal", "thermal decoding, thermal-colour fusion and CWSI"),
    "stems": ("host.stems", "main_stems", "stem diameters from a stereo pair or a recorded field run"),
}


def main(argv: list[str] | None = None) -> int:
    from agent.logs import setup_logging

    setup_logging("info", "auto")  # logs go to stderr: stdout carries only results (JSON)
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in DELEGATED:  # the pipeline's own parser takes every argument after its name
        module, func, _ = DELEGATED[argv[0]]
        try:
            return _delegate(module, func)(argparse.Namespace(rest=argv[1:]))
        except PhenoRigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    parser = argparse.ArgumentParser(prog="python -m host", description="PhenoRig host")
    sub = parser.add_subparsers(dest="command", required=True)
    _record_parser(sub)
    p = sub.add_parser("process", help="produce the products of a recorded run")
    p.add_argument("run_dir")
    p.add_argument(
        "--pipelines",
        default=None,
        help="comma-separated subset of stereo,stems,thermal,turntable (default: detected)",
    )
    p.add_argument(
        "--scale-prior",
        default=None,
        metavar="SPEC",
        help="turntable runs without a camera pose: metric scale from the pot and/or printed "
        "markers, e.g. pot=0.12x0.10 (diameter x height, m) or marker=0.03:DICT_4X4_50",
    )
    for name, (_module, _func, help_text) in DELEGATED.items():
        d = sub.add_parser(name, help=help_text, add_help=False)
        d.add_argument("rest", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    try:
        if args.command == "record":
            return cmd_record(args)
        return cmd_process(args)
    except PhenoRigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
