"""``python -m agent run [--config FILE] [PLAN]``, ``python -m agent check [--config FILE]`` and
``python -m agent commands [--config FILE] [--json]`` (each device's own commands).

Exit codes: 0 success (a plan run: completed), 1 plan did not complete, 2 bad config or usage,
3 a device or the bus could not be opened.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from pathlib import Path
from typing import Any

import structlog

from agent.config import DEFAULT_CONFIG, RigConfig, load_config, preflight
from agent.errors import (
    BusError,
    ConfigError,
    DeviceError,
    FolderLocked,
    PhenoRigError,
    PlanError,
    RunStateError,
    StorageError,
)
from agent.logs import setup_logging
from agent.service import Notifier
from agent.validation import quote

log = structlog.get_logger("phenorig.cli")


def _seconds(text: str) -> float:
    """A finite number of seconds, 0 to a day (``inf`` would wait for ever, NaN never)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {quote(text)}") from None
    if not math.isfinite(value) or not 0 <= value <= 86_400:
        raise argparse.ArgumentTypeError(f"{quote(text)} is not 0..86400 seconds")
    return value


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m agent", description="PhenoRig on-board agent")
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the agent daemon, or one plan and exit")
    run.add_argument("--config", default=None, help=f"rig TOML (default: {DEFAULT_CONFIG.name})")
    run.add_argument("plan", nargs="?", help="run this plan once and exit (0 only if it completed)")
    run.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a plan parameter (JSON value), e.g. --param views=12",
    )
    run.add_argument(
        "--wait-for-host",
        type=_seconds,
        default=0.0,
        metavar="S",
        help="with a plan: wait up to S seconds for the host to acknowledge every frame",
    )
    check = sub.add_parser("check", help="validate a config and probe its devices")
    check.add_argument("--config", default=None)
    check.add_argument("--no-probe", action="store_true", help="validate only; touch no hardware")
    cmds = sub.add_parser("commands", help="list each device's own commands (touches no hardware)")
    cmds.add_argument("--config", default=None)
    cmds.add_argument("--json", action="store_true", help="print the catalogue as JSON")
    health = sub.add_parser("health", help="ask the running agent of a config whether it is healthy")
    health.add_argument("--config", default=None)
    health.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the agent (0.1-60)")
    init = sub.add_parser("init", help="write an example rig config to edit (list them with --list)")
    init.add_argument("rig", nargs="?", help="example name, e.g. turntable_pi, gantry_grbl, sim")
    init.add_argument("--out", default=None, help="where to write it (default: ./<rig>.toml)")
    init.add_argument("--force", action="store_true", help="overwrite an existing file")
    init.add_argument("--list", action="store_true", help="list the examples and exit")
    return p


def cmd_health(args: argparse.Namespace) -> int:
    """For a container's HEALTHCHECK or a monitoring probe: 0 healthy, 1 unhealthy or not answering."""
    import math

    import zenoh

    from agent.bus import Keys, call, zenoh_config

    if not (math.isfinite(args.timeout) and 0.1 <= args.timeout <= 60):
        raise ConfigError("--timeout", [(str(args.timeout)[:80], "expected seconds from 0.1 to 60")])
    config = load_config(args.config)
    endpoints = [e.replace("0.0.0.0", "127.0.0.1") for e in config.zenoh.listen] or config.zenoh.connect
    try:
        session = zenoh.open(zenoh_config("client", [], endpoints, False))
    except zenoh.ZError as exc:
        print(f"unhealthy: no agent reachable on {', '.join(endpoints)}: {str(exc).split(' at ')[0]}")
        return 1
    try:
        status = call(session, Keys(config.zenoh.prefix, config.rig.id), "status", timeout=args.timeout)
    except BusError as exc:
        print(f"unhealthy: {exc}")
        return 1
    finally:
        session.close()
    bad = [
        f"{name}: {h.get('error', 'not ok')}"
        for name, h in status.get("devices", {}).items()
        if not h.get("ok")
    ]
    warnings = (status.get("board") or {}).get("warnings", [])
    print(f"{'unhealthy' if bad else 'healthy'}: state {status.get('state')}; " + "; ".join(bad + warnings))
    return 1 if bad else 0


def cmd_init(args: argparse.Namespace) -> int:
    from agent.config import example_configs

    examples = example_configs()
    if args.list or not args.rig:
        for name, path in examples.items():
            first = next((ln for ln in path.read_text().splitlines() if ln.startswith("#")), "#")
            print(f"{name:<16} {first.lstrip('# ')}")
        return 0 if args.list else 2
    if args.rig not in examples:
        raise ConfigError(
            "init", [(args.rig[:80], f"no example rig of that name; examples: {', '.join(examples)}")]
        )
    out = Path(args.out) if args.out else Path.cwd() / f"{args.rig}.toml"
    if out.exists() and not args.force:
        raise ConfigError(str(out), [("", "exists already (--force to overwrite)")])
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(examples[args.rig].read_text())
    except OSError as exc:
        raise ConfigError(str(out), [("", f"cannot write: {exc.strerror}")]) from None
    print(f"wrote {out}: edit it, then `python -m agent check --config {out}`")
    return 0


def _params(pairs: list[str]) -> dict[str, Any]:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ConfigError("--param", [(quote(pair), "expected KEY=VALUE")])
        try:
            out[key] = json.loads(value)  # NaN/Infinity parse here and are refused by the plan model
        except (ValueError, RecursionError):
            out[key] = value  # a plain word: the plan model says whether a string fits
    return out


def _plan_with_params(config: RigConfig, plan: str | None, pairs: list[str]) -> Any:
    """The plan to run, its ``--param`` values validated like the rig file (or ``None``: daemon)."""
    params = _params(pairs)
    if plan is None:
        if params:
            raise ConfigError("--param", [("", "parameters need a PLAN to apply to")])
        return None
    spec = config.plans.get(plan)
    if spec is None:
        known = ", ".join(sorted(config.plans)) or "none"
        raise ConfigError(config.source, [(f"plans.{quote(plan)}", f"no such plan; plans: {known}")])
    if not params:
        return spec
    try:
        return spec.with_params(params)
    except PlanError as exc:
        raise ConfigError("--param", [(plan, str(exc))]) from None


def _load_ready(path: str | None) -> RigConfig:
    """The rig file, valid, and the machine able to give ``run`` what it needs (folders, TLS files)."""
    config = load_config(path)
    missing = preflight(config)
    if missing:
        raise ConfigError(config.source, missing)
    return config


def cmd_check(args: argparse.Namespace) -> int:
    config = _load_ready(args.config)
    print(
        f"{config.source}: valid (rig {config.rig.id}, {len(config.devices)} devices, "
        f"{len(config.plans)} plans)"
    )
    if args.no_probe:
        return 0
    from agent.drivers.registry import build_devices

    failures = 0
    devices = build_devices(config)
    for name, dev in devices.items():
        try:
            dev.open()
            info = dev.probe()
            print(f"  {name:<14} {config.devices[name].driver:<18} ok    {json.dumps(info, default=str)}")
        except PhenoRigError as exc:
            failures += 1
            print(f"  {name:<14} {config.devices[name].driver:<18} FAIL  {exc}")
        finally:
            dev.safe()
            try:
                dev.close()
            except Exception:
                pass
    return 3 if failures else 0


def cmd_run(args: argparse.Namespace) -> int:
    from agent.daemon import Agent

    config = _load_ready(args.config)
    spec = _plan_with_params(config, args.plan, args.param)
    setup_logging(config.logging.level, config.logging.format, rig=config.rig.id)
    agent = Agent(config)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal received, shutting down", signal=signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    service = Notifier()  # systemd's notify/watchdog protocol; a no-op outside a Type=notify unit

    def alive() -> None:  # the main loop's heartbeat: pings only while the agent's own loops run
        service.ping(*agent.health_check())

    try:
        agent.start()  # a failure half-way (web server, scheduler) still goes through shutdown()
        service.ready(f"rig {config.rig.id}: {'plan ' + args.plan if args.plan else 'daemon'}")
        if not args.plan:
            while not stop.wait(0.5):
                alive()
            return 0
        run = agent.engine.start(args.plan, spec)
        while agent.engine.busy() and not stop.wait(0.2):
            alive()
        if stop.is_set() and agent.engine.busy():
            # interrupted, not aborted: shutdown() keeps the run journaled, and the next start resumes it
            print(json.dumps({"run": run.progress(), "interrupted": True}), flush=True)
            return 1
        agent.engine.wait(30.0)
        if args.wait_for_host > 0 and run.state.value == "completed":
            agent.wait_acknowledged(run.run_id, args.wait_for_host)
        progress = run.progress()
        print(json.dumps({"run": progress, "spool": agent.spool.status()}), flush=True)
        return 0 if run.state.value == "completed" else 1
    finally:
        service.stopping()
        agent.shutdown()
        service.close()


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "commands":
            from agent.device_commands import print_catalogue

            return print_catalogue(load_config(args.config), as_json=args.json)
        commands = {"check": cmd_check, "run": cmd_run, "init": cmd_init, "health": cmd_health}
        return commands[args.command](args)
    except ConfigError as exc:  # one line per problem: "config error: FILE: key: why"
        for path, why in exc.problems:
            print(f"config error: {exc.file}: {path or '<top>'}: {why}", file=sys.stderr)
        return 2
    except (
        FolderLocked
    ) as exc:  # another agent runs on these folders: nothing here failed, the plan did not run
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except (DeviceError, BusError, StorageError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 3
    except (RunStateError, PhenoRigError) as exc:  # e.g. an interrupted run of another plan waits
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
