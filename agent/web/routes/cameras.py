"""Camera settings, test triggers, the latest preview and the live MJPEG preview."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Body, Path
from fastapi.responses import Response, StreamingResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from agent.commands import CameraSettingsValues, TriggerArgs
from agent.drivers.base import Role
from agent.errors import CommandError
from agent.web.live import Picture
from agent.web.routes.deps import NAME, Web, auth, trigger_limit, write

router = APIRouter()
Camera = Annotated[str, Path(pattern=NAME)]


@router.get("/api/cameras", tags=["cameras"], dependencies=auth, summary="Cameras and their settings")
def cameras(web: Web) -> dict[str, Any]:
    return {
        name: web.call("camera_settings", {"camera": name})
        for name in web.agent.config.devices_with_role(Role.CAMERA)
    }


@router.get("/api/cameras/{camera}/settings", tags=["cameras"], dependencies=auth)
def camera_settings(web: Web, camera: Camera) -> dict[str, Any]:
    return web.call("camera_settings", {"camera": camera})


@router.put(
    "/api/cameras/{camera}/settings",
    tags=["cameras"],
    dependencies=write,
    summary="Apply settings live (from the next frame)",
)
def set_camera_settings(web: Web, camera: Camera, body: CameraSettingsValues) -> dict[str, Any]:
    return web.call("camera_settings", {"camera": camera, **body.model_dump(exclude_none=True)})


@router.post(
    "/api/trigger",
    tags=["cameras"],
    dependencies=[*write, trigger_limit],
    summary="A test capture (previewed, not recorded); rate-limited",
)
def trigger(web: Web, body: Annotated[TriggerArgs | None, Body()] = None) -> dict[str, Any]:
    return web.call("trigger", (body or TriggerArgs()).model_dump())


@router.get(
    "/api/cameras/{camera}/latest.jpg",
    tags=["cameras"],
    dependencies=auth,
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}},
    summary="The latest preview picture",
)
def latest(web: Web, camera: Camera) -> Response:
    known_camera(web, camera)
    pic = web.hub.latest.get(camera)
    if pic is None:
        raise StarletteHTTPException(404, f"no preview of {camera} yet")
    return Response(pic.jpeg, media_type="image/jpeg", headers=picture_headers(pic))


@router.get(
    "/api/cameras/{camera}/preview.mjpg",
    tags=["cameras"],
    dependencies=auth,
    response_class=StreamingResponse,
    responses={200: {"content": {"multipart/x-mixed-replace; boundary=frame": {}}}},
    summary="Live MJPEG preview (grabs at a low rate while idle; a run's own previews while running)",
)
async def preview(web: Web, camera: Camera) -> StreamingResponse:
    known_camera(web, camera)
    return StreamingResponse(mjpeg(web.hub, camera), media_type="multipart/x-mixed-replace; boundary=frame")


def known_camera(web: Any, camera: str) -> None:
    names = web.agent.config.devices_with_role(Role.CAMERA)
    if camera not in names:
        raise CommandError(f"no camera named {camera!r}; cameras: {', '.join(names) or 'none'}")


def picture_headers(pic: Picture) -> dict[str, str]:
    headers = {"X-Picture-Id": str(pic.id), "X-Received-Ns": str(pic.received_ns)}
    if pic.meta.get("capture_ns"):
        headers["X-Capture-Ns"] = str(pic.meta["capture_ns"])
    return headers


def part(pic: Picture) -> bytes:
    head = "".join(f"{k}: {v}\r\n" for k, v in picture_headers(pic).items())
    return (
        f"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: {len(pic.jpeg)}\r\n{head}\r\n".encode()
        + pic.jpeg
        + b"\r\n"
    )


async def mjpeg(hub: Any, camera: str) -> AsyncIterator[bytes]:
    queue = hub.pictures.subscribe()
    hub.watch(camera)
    try:
        sent = 0
        current = hub.latest.get(camera)
        if current is not None:
            sent = current.id
            yield part(current)
        while not hub.closed:
            try:
                pic = await asyncio.wait_for(queue.get(), timeout=0.5)
            except TimeoutError:
                continue
            if pic.camera == camera and pic.id > sent:
                sent = pic.id
                yield part(pic)
    finally:
        hub.unwatch(camera)
        hub.pictures.unsubscribe(queue)
