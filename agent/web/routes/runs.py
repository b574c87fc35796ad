"""Starting, pausing, resuming and aborting runs; run manifests; re-sending; schedules."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Path
from starlette.exceptions import HTTPException as StarletteHTTPException

from agent.commands import AbortArgs, ResendArgs, ScheduleToggle, StartArgs
from agent.errors import CommandError, RunStateError
from agent.web.routes.deps import RUN_ID, Web, auth, write

router = APIRouter()


@router.post("/api/runs", tags=["runs"], dependencies=write, summary="Start a plan (with parameters)")
def start(web: Web, body: StartArgs) -> dict[str, Any]:
    return web.call("start", body.model_dump())


@router.get("/api/runs/current", tags=["runs"], dependencies=auth, summary="Manifest of the current run")
def current_run(web: Web) -> dict[str, Any]:
    try:
        return web.call("run_info", {})
    except (CommandError, RunStateError) as exc:  # no run yet, or not known: nothing to show
        raise StarletteHTTPException(404, str(exc)) from None


@router.get("/api/runs/{run_id}", tags=["runs"], dependencies=auth, summary="Manifest of a run")
def run_info(web: Web, run_id: Annotated[str, Path(pattern=RUN_ID)]) -> dict[str, Any]:
    try:
        return web.call("run_info", {"run_id": run_id})
    except CommandError as exc:
        raise StarletteHTTPException(404, str(exc)) from None


@router.post("/api/run/pause", tags=["runs"], dependencies=write, summary="Pause at the next checkpoint")
def pause(web: Web) -> dict[str, Any]:
    return web.call("pause", {})


@router.post("/api/run/resume", tags=["runs"], dependencies=write)
def resume(web: Web) -> dict[str, Any]:
    return web.call("resume", {})


@router.post("/api/run/abort", tags=["runs"], dependencies=write, summary="Abort now; motion stops")
def abort(web: Web, body: Annotated[AbortArgs | None, Body()] = None) -> dict[str, Any]:
    return web.call("abort", (body or AbortArgs()).model_dump())


@router.post("/api/resend", tags=["runs"], dependencies=write, summary="Publish unacknowledged frames again")
def resend(web: Web, body: Annotated[ResendArgs | None, Body()] = None) -> dict[str, Any]:
    return web.call("resend", (body or ResendArgs()).model_dump())


@router.put(
    "/api/schedules/{name}",
    tags=["runs"],
    dependencies=write,
    summary="Turn a schedule on or off (kept across reboots)",
)
def schedule(web: Web, name: str, body: Annotated[ScheduleToggle, Body()]) -> dict[str, Any]:
    return web.call("schedule", {"name": name, "active": body.active})
