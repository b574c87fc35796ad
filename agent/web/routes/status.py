"""Status, plans, recent events, the last frames and their thumbnails."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Query
from fastapi.responses import Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from agent.web.routes.deps import Web, auth

router = APIRouter()


@router.get("/api/status", tags=["status"], dependencies=auth, summary="Rig state, devices, current run")
def status(web: Web) -> dict[str, Any]:
    return web.call("status", {})


@router.get("/api/plans", tags=["runs"], dependencies=auth, summary="Plans of the rig file, with parameters")
def plans(web: Web) -> dict[str, Any]:
    return web.call("plans", {})


@router.get("/api/events/recent", tags=["status"], dependencies=auth, summary="Recent run events")
def recent_events(web: Web, limit: Annotated[int, Query(ge=1, le=200)] = 50) -> list[dict[str, Any]]:
    return web.call("events", {"limit": limit})


@router.get(
    "/api/frames",
    tags=["status"],
    dependencies=auth,
    summary="Metadata of the last frame of each camera and the thumbnail list",
)
def frames(web: Web) -> dict[str, Any]:
    return web.hub.snapshot()


@router.get(
    "/api/thumbnails/{thumb_id}.jpg",
    tags=["status"],
    dependencies=auth,
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}},
)
def thumbnail(web: Web, thumb_id: Annotated[int, Path(ge=1, le=2**62)]) -> Response:
    pic = web.hub.thumbnail(thumb_id)
    if pic is not None:
        return Response(pic.jpeg, media_type="image/jpeg")
    raise StarletteHTTPException(404, f"thumbnail {thumb_id} is no longer kept")
