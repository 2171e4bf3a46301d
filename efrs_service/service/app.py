"""The FastAPI app: REST and WebSocket for the prosthesis, the status page for clinicians.

One worker. The lifespan builds the `ServiceRuntime` (model, sensors, loop) and stops it.
Read endpoints are open; anything that changes state needs the bearer token, and with no token
configured those endpoints are disabled (403), never open.

No `from __future__ import annotations` here: FastAPI reads the routes' annotations at run
time, and some close over the configuration.
"""


import asyncio
import base64
import hmac
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import Depends, FastAPI, Header, HTTPException, Query, Request, Response, WebSocket
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, ConfigDict, Field

from efrs_service.config import Config
from efrs_service.sensing.factory import SensorPair
from efrs_service.service.calibration import CalibrationRequestError
from efrs_service.service.loop import Clock
from efrs_service.service.message import EstimateMessage, Reason, Renderer, as_sent, without_frame
from efrs_service.service.recorder import RecordingRequestError
from efrs_service.service.runtime import ServiceRuntime
from efrs_service.service.status import readiness, status_report
from efrs_service.service.stream import serve_stream, text_frame

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parent / "static"
JSON = "application/json"


class RecordingRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str | None = Field(None, min_length=1, max_length=100, description="file name without .mcap (default: a timestamp)")
    duration_s: float | None = Field(None, gt=0, description="stop by itself after this long")
    viewable: bool | None = Field(
        None, description="write the Foxglove-viewable channels beside the lossless ones (default: service.viewable.enabled)"
    )


class CalibrationRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    seconds: float = Field(3.0, ge=0.5, le=30.0, description="how long to stand still on level ground")


class ReplayControl(BaseModel):
    model_config = ConfigDict(extra="forbid")

    paused: bool


class EstimateFastPath:
    """`GET /api/v1/estimate` with no query: the shared rendering of the latest message, straight
    to the socket. A 200 Hz poller is the hottest path; FastAPI's per-request machinery (routing,
    dependencies, validation) would be most of its cost. Anything else goes through FastAPI."""

    def __init__(self, app: Any, render: Renderer, clock: Clock) -> None:
        self.app, self.render, self.clock = app, render, clock

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if (scope["type"] == "http" and scope["path"] == "/api/v1/estimate" and scope["method"] == "GET"
                and not scope["query_string"]):  # fmt: skip
            latest = scope["app"].state.runtime.hub.latest
            if latest is not None:
                body = self.render(latest, self.clock()).encode()
                await send({"type": "http.response.start", "status": 200, "headers": [
                    (b"content-type", JSON.encode()), (b"content-length", str(len(body)).encode())]})
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)


MAX_BODY_BYTES = 16 * 1024  # the largest request body is a recording request of a few dozen bytes


class BodyLimit:
    """Refuses request bodies over MAX_BODY_BYTES with 413 before any route reads them."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        declared = headers.get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > MAX_BODY_BYTES):
            await self._refuse(send)
            return
        chunks, size = [], 0
        while True:  # buffer it (it is small or refused): a chunked body has no length to check first
            message = await receive()
            if message["type"] != "http.request":
                await self.app(scope, receive, send)
                return
            size += len(message.get("body", b""))
            if size > MAX_BODY_BYTES:
                await self._refuse(send)
                return
            chunks.append(message.get("body", b""))
            if not message.get("more_body"):
                break
        replay = [{"type": "http.request", "body": b"".join(chunks), "more_body": False}]

        async def replayed() -> dict:
            return replay.pop() if replay else await receive()

        await self.app(scope, replayed, send)

    @staticmethod
    async def _refuse(send: Any) -> None:
        body = f'{{"detail":"request body over {MAX_BODY_BYTES} bytes"}}'.encode()
        await send({"type": "http.response.start", "status": 413, "headers": [
            (b"content-type", JSON.encode()), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


def create_app(config: Config, *, sensors: SensorPair | None = None, runtime: ServiceRuntime | None = None,
               clock: Clock = time.monotonic_ns) -> FastAPI:  # fmt: skip
    """The app for `config`. `sensors` or a whole `runtime` replace the factory's (tests)."""
    service = config.service

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        rt = runtime if runtime is not None else ServiceRuntime(config, sensors=sensors, clock=clock)
        rt.hub.bind(asyncio.get_running_loop(), lambda m: text_frame(render(m, clock())))
        app.state.runtime = rt
        rt.start()
        try:
            yield
        finally:
            await rt.calibration.aclose()
            await asyncio.to_thread(rt.stop)
            # Every WebSocket's tasks end with its connection; any still here is a leak, said out loud.
            leftover = [t.get_name() for t in asyncio.all_tasks() if t.get_name().startswith("ws-") and not t.done()]
            app.state.leftover_tasks = leftover
            log.log(logging.WARNING if leftover else logging.INFO, "%d WebSocket tasks left at shutdown%s",
                    len(leftover), f": {leftover}" if leftover else "")  # fmt: skip

    app = FastAPI(
        title="EFRS service", version="1", lifespan=lifespan,
        description="Terrain class and geometry ahead of a powered lower-limb prosthesis. "
        "Read endpoints are open; state-changing ones need `Authorization: Bearer <token>`.",
    )  # fmt: skip
    render = Renderer(service.max_age_ms)
    app.add_middleware(EstimateFastPath, render=render, clock=clock)  # added first: inside CORS
    app.add_middleware(BodyLimit)
    if service.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=list(service.cors_origins), allow_methods=["GET"])

    def rt_of(request: Request) -> ServiceRuntime:
        return request.app.state.runtime

    def now_message(rt: ServiceRuntime) -> EstimateMessage:
        latest = rt.hub.latest
        now = clock()
        if latest is None:  # nothing published yet: an explicit invalid state, not an empty body
            latest = without_frame(0, now, rt.loop.health(now), Reason.STARTING)
        return as_sent(latest, now, service.max_age_ms)

    def require_token(request: Request, authorization: Annotated[str | None, Header()] = None) -> None:
        token = rt_of(request).token
        if not token:
            raise HTTPException(403, "disabled: no API token configured (service.api_token or EFRS_API_TOKEN)")
        scheme, _, given = (authorization or "").partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), token.encode()):
            raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})

    # -- for the prosthesis ----------------------------------------------------------------

    @app.get("/api/v1/estimate", response_model=EstimateMessage, tags=["estimates"],
             summary="the latest estimate; with after_seq, long-poll for the next one")  # fmt: skip
    async def get_estimate(
        request: Request,
        after_seq: Annotated[int | None, Query(ge=0, description="wait for a message with seq above this")] = None,
        timeout_ms: Annotated[int, Query(ge=0, le=service.long_poll_max_ms, description="long-poll limit")] = 1000,
    ) -> Response:
        rt = rt_of(request)
        if after_seq is not None:
            await rt.hub.wait_after(after_seq, timeout_ms / 1000)
        latest = rt.hub.latest
        if latest is None:
            return Response(now_message(rt).model_dump_json(by_alias=True), media_type=JSON)
        return Response(render(latest, clock()), media_type=JSON)

    @app.websocket("/api/v1/stream")
    async def stream(websocket: WebSocket) -> None:
        rt: ServiceRuntime = websocket.app.state.runtime
        await serve_stream(websocket, rt.hub, lambda m: render(m, clock()))

    @app.get("/api/v1/schema/estimate", tags=["estimates"], summary="the message's JSON Schema")
    async def schema() -> dict[str, Any]:
        return EstimateMessage.model_json_schema(by_alias=True)

    # -- for the page and for operators -------------------------------------------------------

    @app.get("/api/v1/view", tags=["status"], summary="the latest image the CNN saw and the side view (<= 10 Hz)")
    async def view(request: Request) -> dict[str, Any]:
        live = rt_of(request).loop.view
        if live is None:
            return {"available": False}
        return {
            "available": True, "seq": live.seq, "capture_host_ns": live.capture_host_ns,
            "image": {"size": live.image_size, "bits": base64.b64encode(live.image_bits).decode()},
            "window": {"x_min": live.window[0], "z_min": live.window[1], "side_m": live.window[2]},
            "slab": np.asarray(live.slab).tolist(),
        }  # fmt: skip

    @app.get("/api/v1/status", tags=["status"])
    async def status(request: Request) -> dict[str, Any]:
        return status_report(rt_of(request))

    @app.get("/healthz", tags=["status"], summary="the process is alive")
    async def healthz() -> dict[str, str]:
        return {"status": "alive"}

    @app.get("/readyz", tags=["status"], summary="200 only while both sensors stream fresh data and the model is loaded")
    async def readyz(request: Request) -> JSONResponse:
        problems = readiness(rt_of(request), now_message(rt_of(request)))
        return JSONResponse({"ready": not problems, "reasons": problems}, status_code=503 if problems else 200)

    @app.get("/metrics", tags=["status"], summary="Prometheus metrics")
    async def metrics(request: Request) -> Response:
        return Response(generate_latest(rt_of(request).registry), media_type=CONTENT_TYPE_LATEST)

    # -- state-changing: the token is required -----------------------------------------------

    @app.get("/api/v1/recordings", tags=["recordings"])
    async def list_recordings(request: Request) -> dict[str, Any]:
        recorder = rt_of(request).recorder
        current, last = recorder.current, recorder.last
        return {"current": current.describe() if current else None, "last": last.describe() if last else None,
                "files": recorder.list()}

    @app.post("/api/v1/recordings", status_code=201, tags=["recordings"], dependencies=[Depends(require_token)])
    async def start_recording(request: Request, body: RecordingRequest | None = None) -> dict[str, Any]:
        body = body or RecordingRequest()
        try:
            active = await asyncio.to_thread(rt_of(request).recorder.start, body.name, body.duration_s, body.viewable)
        except RecordingRequestError as exc:
            raise HTTPException(exc.status, str(exc)) from None
        return active.describe()

    @app.delete("/api/v1/recordings/current", tags=["recordings"], dependencies=[Depends(require_token)])
    async def stop_recording(request: Request) -> dict[str, Any]:
        try:
            active = await asyncio.to_thread(rt_of(request).recorder.stop)
        except RecordingRequestError as exc:
            raise HTTPException(exc.status, str(exc)) from None
        return active.describe()

    @app.get("/api/v1/calibration", tags=["calibration"], summary="the mount in use and the last calibration")
    async def calibration(request: Request) -> dict[str, Any]:
        return rt_of(request).calibration.describe()

    @app.post("/api/v1/calibration", status_code=202, tags=["calibration"], dependencies=[Depends(require_token)],
              summary="calibrate the mount: stand still on level ground for `seconds`; GET says how it ended")  # fmt: skip
    async def calibrate(request: Request, body: CalibrationRequest | None = None) -> dict[str, Any]:
        body = body or CalibrationRequest()
        try:
            return rt_of(request).calibration.start(body.seconds)
        except CalibrationRequestError as exc:
            raise HTTPException(exc.status, str(exc)) from None

    @app.post("/api/v1/replay", tags=["replay"], dependencies=[Depends(require_token)],
              summary="pause or resume a replayed or simulated source")  # fmt: skip
    async def replay(request: Request, body: ReplayControl) -> dict[str, bool]:
        clock_ = rt_of(request).sensors.clock
        if clock_ is None:
            raise HTTPException(409, f"the source is {rt_of(request).sensors.kind}, not a replay")
        clock_.pause() if body.paused else clock_.resume()
        return {"paused": clock_.paused}

    # -- the status page -----------------------------------------------------------------------

    @app.get("/", include_in_schema=False)
    async def page() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app
