"""``python -m agent run [--config FILE] [PLAN]`` and ``python -m agent check [--config FILE]``.

Exit codes: 0 success (a plan run: completed), 1 plan did not complete, 2 bad config or usage,
3 a device or the bus could not be opened.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from typing import Any

import structlog

from agent.config import DEFAULT_CONFIG, load_config
from agent.errors import BusError, ConfigError, DeviceError, PhenoRigError, RunStateError
from agent.logs import setup_logging
from agent.service import Notifier

log = structlog.get_logger("phenorig.cli")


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
        type=float,
        default=0.0,
        metavar="S",
        help="with a plan: wait up to S seconds for the host to acknowledge every frame",
    )
    check = sub.add_parser("check", help="validate a config and probe its devices")
    check.add_argument("--config", default=None)
    check.add_argument("--no-probe", action="store_true", help="validate only; touch no hardware")
    return p


def _params(pairs: list[str]) -> dict[str, Any]:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ConfigError("--param", [(pair, "expected KEY=VALUE")])
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


def cmd_check(args: argparse.Namespace) -> int:
    config = load_config(args.config)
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

    config = load_config(args.config)
    setup_logging(config.logging.level, config.logging.format, rig=config.rig.id)
    params = _params(args.param)
    if args.plan and args.plan not in config.plans:
        raise ConfigError(
            config.source,
            [(f"plans.{args.plan}", f"no such plan; plans: {', '.join(sorted(config.plans)) or 'none'}")],
        )
    agent = Agent(config)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal received, shutting down", signal=signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    service = Notifier()  # systemd's notify/watchdog protocol; a no-op outside a Type=notify unit
    agent.start()
    service.ready(f"rig {config.rig.id}: {'plan ' + args.plan if args.plan else 'daemon'}")

    def alive() -> None:  # the main loop's heartbeat: pings only while the agent's own loops run
        service.ping(*agent.health_check())

    try:
        if not args.plan:
            while not stop.wait(0.5):
                alive()
            return 0
        run = agent.engine.start(
            args.plan, config.plans[args.plan].with_params(params) if params else config.plans[args.plan]
        )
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
        return cmd_check(args) if args.command == "check" else cmd_run(args)
    except ConfigError as exc:
        print(f"config error:\n{exc}", file=sys.stderr)
        return 2
    except (DeviceError, BusError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 3
    except RunStateError as exc:  # e.g. an interrupted run of another plan is waiting to be resumed
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
