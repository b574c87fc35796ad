"""Structured logging: console lines on a TTY, JSON lines otherwise; context (rig, run, device, step)
is bound with structlog's contextvars so every line of a run carries it."""

from __future__ import annotations

import logging
import sys

import structlog

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


def setup_logging(level: str = "info", fmt: str = "auto", stream=None, **static: str) -> None:
    """``static`` (e.g. ``rig="sim"``) is added to every line, on every thread (contextvars are
    per-thread: lines from Zenoh or HTTP callback threads would otherwise lose the rig)."""
    stream = stream or sys.stderr

    def add_static(_logger, _name, event_dict):
        for key, value in static.items():
            event_dict.setdefault(key, value)
        return event_dict

    if fmt == "auto":
        fmt = "console" if getattr(stream, "isatty", lambda: False)() else "json"
    renderer = (
        structlog.dev.ConsoleRenderer(colors=False)
        if fmt == "console"
        else structlog.processors.JSONRenderer()
    )
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            add_static,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS[level]),
        logger_factory=structlog.PrintLoggerFactory(file=stream),
        cache_logger_on_first_use=False,
    )
