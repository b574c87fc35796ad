"""``python -m host record|process|calibrate|stereo|sfm|thermal|turntable|thermal-fuse|cloud-traits ...``.

A thin CLI over plain functions, with one error boundary (``main``): every bad input ends in one line
``error: <command>: <why>`` on stderr and exit code 2, never a traceback (``PHENORIG_TRACEBACK=1``
shows it, for developers).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import structlog

from agent.errors import PhenoRigError
from host.cli_types import bounded_int, finite_float
from host.stage import stage_of

log = structlog.get_logger("phenorig.host")


def _rig_id(text: str) -> str:
    """A rig id as agent configs allow it (it is a Zenoh key chunk: no '/', '*' or spaces)."""
    import re

    if not re.fullmatch(r"[a-z0-9][a-z0-9_-]{0,62}", text):
        raise argparse.ArgumentTypeError(f"{text[:70]!r}: a rig id is 1-63 of a-z 0-9 _ - (as in [rig] id)")
    return text


def _record_parser(sub: Any) -> None:
    p = sub.add_parser("record", help="record what agents publish into recorded runs")
    p.add_argument("--out", required=True, type=Path, help="output folder (runs go to OUT/<rig>/<run_id>)")
    p.add_argument("--config", default=None, help="the rig TOML: the recorder connects to its agent")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint of an agent (repeatable)")
    p.add_argument(
        "--rig",
        action="append",
        type=_rig_id,
        default=None,
        help="record this rig (repeatable; default: the config's rig, or every rig under the prefix)",
    )
    p.add_argument("--prefix", default=None, help="key prefix (default: the config's, or phenorig)")
    p.add_argument(
        "--runs",
        type=bounded_int(0, 1_000_000),
        default=0,
        help="exit after this many complete runs (0: forever)",
    )
    p.add_argument(
        "--timeout",
        type=finite_float(0.0, 7 * 86400.0),
        default=0.0,
        help="with --runs: give up after S seconds",
    )
    p.add_argument(
        "--exit-on-storage-error",
        action="store_true",
        help="exit 4 when OUT cannot store (default: withdraw from agents, retry until space returns)",
    )


def cmd_record(args: argparse.Namespace) -> int:
    from agent.bus import open_session
    from agent.config import ZenohSection, load_config
    from host.recorder import Recorder

    prefix, rigs, connect = args.prefix, args.rig, list(args.connect)
    if args.config:
        cfg = load_config(args.config)
        prefix = prefix or cfg.zenoh.prefix
        rigs = rigs or [cfg.rig.id]
        connect = connect or [e.replace("0.0.0.0", "127.0.0.1") for e in cfg.zenoh.listen]
    zs = ZenohSection(mode="peer", connect=connect, listen=[], multicast_scouting=False)
    session = open_session(zs)
    recorder = Recorder(
        args.out,
        session,
        prefix=prefix or "phenorig",
        rigs=rigs,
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

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: not a recorded-run folder (a folder with manifest.json and frames/)")
    pipelines = args.pipelines.split(",") if args.pipelines else None
    prior = parse_scale_prior(args.scale_prior) if args.scale_prior else None
    summary = process_run(run_dir, pipelines, scale_prior=prior)
    print(json.dumps(summary, indent=2, default=str))
    return 0 if summary.get("ok", True) else 1


class InputError(ValueError):
    """Bad input found by the CLI itself (the message says what and why)."""


def _delegate(module: str, func: str) -> Any:
    def run(args: argparse.Namespace) -> int:
        import importlib

        return getattr(importlib.import_module(module), func)(args.rest)

    return run


# Subcommands whose own parser takes every argument after the name: name -> (module, function, help).
# A new pipeline registers here with one line (or with ``register``).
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
    "import": ("host.bags.cli", "main_import", "a ROS 1/ROS 2 bag or MCAP file into a recorded run"),
    "export": ("host.export.cli", "main_export", "a recorded run to MCAP, Rerun and plain files"),
    "turntable": (
        "host.files.turntable",
        "main_turntable",
        "the turntable pipeline on a plain folder of images + intrinsics + table angles",
    ),
    "thermal-fuse": (
        "host.files.thermal",
        "main_thermal_fuse",
        "thermal-colour fusion and CWSI of one left/right/thermal triple + a calibration file",
    ),
    "conveyor": (
        "host.conveyor.__main__",
        "main",
        "the conveyor pipeline on a folder of colour + 16-bit depth PNGs with intrinsics",
    ),
    "register-twin": (
        "host.registration.cli",
        "main",
        "a partial RGB-D tuber cloud onto its complete twin (mesh or cloud): transform, RMSE, Chamfer",
    ),
    "mapping": (
        "host.mapping.__main__",
        "main",
        "UGV mapping of a greenhouse row from colour + depth PNGs (+ IMU)",
    ),
    "cloud-traits": (
        "host.files.cloud_traits",
        "main_cloud_traits",
        "plant traits of a point cloud from any scanner (.ply, .pcd, .xyz)",
    ),
    "serve": ("host.facility.cli", "main_serve", "process recorded runs as they land, on a Dask cluster"),
    "traits": ("host.catalogue.cli", "main_traits", "the trait catalogue: list, export, plot per plant"),
}


def register(name: str, module: str, func: str, help_text: str) -> None:
    """Add a subcommand whose ``module.func(argv)`` parses its own arguments."""
    DELEGATED[name] = (module, func, help_text)


def _why(exc: BaseException) -> str:
    """One line saying why, without Python's decoration."""
    if isinstance(exc, OSError) and exc.strerror:
        name = exc.filename if exc.filename is not None else ""
        return f"{name}: {exc.strerror}" if name else exc.strerror
    if isinstance(exc, UnicodeDecodeError):
        return "not a text file (UTF-8 expected): binary or another encoding"
    if isinstance(exc, json.JSONDecodeError):
        return f"not valid JSON ({exc})"
    if type(exc).__name__ == "error" and type(exc).__module__.startswith("cv2"):
        # OpenCV's own words say which check failed: keep that part
        text = str(exc)
        detail = text.split("error: ", 2)[-1].strip() if "error: " in text else text
        return f"OpenCV refused the input: {' '.join(detail.split())}"
    if isinstance(exc, KeyError):
        return f"missing field {exc.args[0]!r}" if exc.args else "missing field"
    text = " ".join(str(exc).split())  # one line
    if isinstance(exc, (PhenoRigError, InputError, ValueError)) or not text:
        return text or type(exc).__name__
    return f"{type(exc).__name__}: {text}"


def _dispatch(argv: list[str]) -> int:
    if argv and argv[0] in DELEGATED:  # the pipeline's own parser takes every argument after its name
        module, func, _ = DELEGATED[argv[0]]
        return _delegate(module, func)(argparse.Namespace(rest=argv[1:]))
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
    if args.command == "record":
        return cmd_record(args)
    return cmd_process(args)


class _CurrentStderr:
    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()

    def isatty(self) -> bool:
        return sys.stderr.isatty()


def main(argv: list[str] | None = None) -> int:
    """The one error boundary of the host CLI: bad input ends in ``error: <what>: <why>`` and exit 2."""
    from agent.logs import setup_logging

    # logs go to stderr: stdout carries only results (JSON); looked up per line, so a caller that swaps
    # sys.stderr (tests, an embedding program) never leaves the logger on a closed stream
    setup_logging("info", "auto", stream=_CurrentStderr())
    argv = list(sys.argv[1:] if argv is None else argv)
    what = argv[0] if argv and not argv[0].startswith("-") else "host"
    try:
        return _dispatch(argv)
    except SystemExit as exc:  # argparse has printed its usage line and "error: ..."
        code = exc.code
        if isinstance(code, str):  # SystemExit("why") from a pipeline
            print(f"error: {what}: {' '.join(code.split())}", file=sys.stderr)
            return 2
        return code if isinstance(code, int) else 0
    except KeyboardInterrupt:
        print(f"error: {what}: interrupted", file=sys.stderr)
        return 130
    except RecursionError as exc:
        print(f"error: {what}: input nested too deeply ({exc})", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001  (the boundary: whatever the input broke, one clean line)
        if os.environ.get("PHENORIG_TRACEBACK"):  # for developers: the whole story
            raise
        where = f"[{stage_of(exc)}] " if stage_of(exc) else ""  # the host.stage it failed in
        print(f"error: {what}: {where}{_why(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
