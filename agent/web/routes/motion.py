"""Moving and homing turntables and stages (rate-limited); the drivers' own commands are added by
``agent.device_commands.add_routes``."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path

from agent.commands import MoveTarget
from agent.web.routes.deps import NAME, Web, motion_limit, write

router = APIRouter()


@router.post(
    "/api/devices/{device}/move",
    tags=["motion"],
    dependencies=[*write, motion_limit],
    summary="Rotate a turntable or jog a stage, within its configured limits; rate-limited",
)
def move(web: Web, device: Annotated[str, Path(pattern=NAME)], body: MoveTarget) -> dict[str, Any]:
    return web.call("move", {"device": device, **body.model_dump(exclude_none=True)})


@router.post("/api/devices/{device}/home", tags=["motion"], dependencies=[*write, motion_limit])
def home(web: Web, device: Annotated[str, Path(pattern=NAME)]) -> dict[str, Any]:
    return web.call("home", {"device": device})
