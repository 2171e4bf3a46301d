"""The real service on the live drivers and their lowest-level fakes, watched as a client sees it.

- The camera is `PicoFlexxCamera` on the roypy fake (a fake USB bus with unplug/replug/stall).
- The IMU is `XsensImu` on the MTi emulator's pseudo-terminal.
- The app (lifespan, loop, hub) runs under uvicorn on a free port of 127.0.0.1 in a thread.
- A WebSocket watcher records every message with its receipt time, and REST is polled as needed.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import httpx
import numpy as np
import uvicorn
from websockets.asyncio.client import connect

from drivers.royale import PicoFlexxCamera
from drivers.xsens import XsensImu
from efrs_service.config import Config, LiveSource, ServiceConfig
from efrs_service.perception.classes import Terrain
from efrs_service.sensing.factory import SensorPair
from efrs_service.service.app import create_app
from efrs_service.simulation.walk import TerrainSegment, render_static
from fakes.roypy_fake import make_roypy
from fakes.xsens import MtiEmulator, RecordedMotion

TOKEN = "fault-rig-token-0123456789abcdef"
FRAME, IMU = render_static((TerrainSegment(Terrain.LEVEL_GROUND, 4.0),), 0.5, 30.0, noise=False, seed=1)
LEVEL = (FRAME.points, FRAME.confidence)
INVALID = (np.zeros_like(FRAME.points), np.zeros_like(FRAME.confidence))


@dataclass
class Watcher:
    """Every WebSocket message with its receipt time (monotonic ns), from a thread of its own."""

    url: str
    messages: list[tuple[int, dict]] = field(default_factory=list)
    closed: list[int] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> Watcher:
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), name="asyncio-ws-watcher")
        self._thread.start()
        return self

    async def _run(self) -> None:
        while not self._stop.is_set():
            try:
                async with connect(self.url, open_timeout=2) as ws:
                    while not self._stop.is_set():
                        try:
                            raw = await asyncio.wait_for(ws.recv(), 0.2)
                        except TimeoutError:
                            continue
                        self.messages.append((time.monotonic_ns(), json.loads(raw)))
            except (OSError, TimeoutError, Exception) as exc:  # the server restarting: reconnect
                self.closed.append(time.monotonic_ns())
                if self._stop.wait(0.05):
                    return
                del exc

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)

    def first_after(self, t0_ns: int, predicate: Callable[[dict], bool], timeout_s: float) -> tuple[int, dict]:
        """The first message received after `t0_ns` that `predicate` accepts: (ms after t0, message)."""
        deadline = time.monotonic() + timeout_s
        seen = 0
        while time.monotonic() < deadline:
            batch = self.messages[seen:]
            seen += len(batch)
            for t, message in batch:
                if t >= t0_ns and predicate(message):
                    return round((t - t0_ns) / 1e6, 1), message
            time.sleep(0.005)
        last = self.messages[-1][1] if self.messages else None
        raise AssertionError(f"no such message within {timeout_s} s; the last was {last}")


@dataclass
class Rig:
    url: str
    roypy: object
    camera_hw: object
    emulator: MtiEmulator
    watcher: Watcher
    http: httpx.Client

    def get(self, path: str) -> httpx.Response:
        return self.http.get(self.url + path)

    def status(self) -> dict:
        return self.get("/api/v1/status").json()

    def wait_ready(self, timeout_s: float = 10.0) -> float:
        """Seconds until /readyz says 200."""
        t0 = time.monotonic()
        while self.get("/readyz").status_code != 200:
            if time.monotonic() - t0 > timeout_s:
                raise AssertionError(f"not ready after {timeout_s} s: {self.get('/readyz').json()}")
            time.sleep(0.02)
        return time.monotonic() - t0

    def wait_not_ready(self, timeout_s: float = 2.0, until: Callable[[list[str]], bool] | None = None) -> list[str]:
        """/readyz's reasons once it says 503 (and, with `until`, once they satisfy it: on a loaded
        machine a late IMU sample can make it 503 for a moment for another reason first)."""
        t0 = time.monotonic()
        last: list[str] = []
        while True:
            response = self.get("/readyz")
            if response.status_code == 503:
                last = response.json()["reasons"]
                if until is None or until(last):
                    return last
            if time.monotonic() - t0 > timeout_s:
                raise AssertionError(f"/readyz not 503 with the expected reasons after {timeout_s} s (last: {last})")
            time.sleep(0.01)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serve(app, port: int) -> Iterator[str]:
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on",
                                           ws="websockets-sansio", timeout_graceful_shutdown=2))  # fmt: skip
    thread = threading.Thread(target=server.run, name="asyncio-uvicorn")
    thread.start()
    deadline = time.monotonic() + 15
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            thread.join(5)
            raise AssertionError("uvicorn did not start")
        time.sleep(0.01)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)
        assert not thread.is_alive(), "uvicorn did not stop"


@contextlib.contextmanager
def live_service(*, camera_present: bool = True, imu_present: bool = True, **service: object) -> Iterator[Rig]:
    roypy = make_roypy("4.11")
    frames = {"source": LEVEL}
    camera_hw = roypy.fake_bus.add_camera(frame_source=lambda i: frames["source"])
    camera_hw.frames = frames  # a test swaps the scene through this
    if not camera_present:
        camera_hw.unplug()
    emulator = MtiEmulator(motion=RecordedMotion([IMU.quaternion], 100.0))
    emulator.start()
    if not imu_present:
        emulator.unplug()
    camera = PicoFlexxCamera(roypy_module=roypy, reconnect_backoff_s=0.2, max_reconnect_backoff_s=1.0)
    imu = XsensImu(emulator.port)
    config = Config(source=LiveSource(imu_port=emulator.port), service=ServiceConfig(api_token=TOKEN, **service))
    app = create_app(config, sensors=SensorPair(camera, imu, "live", {}))
    port = free_port()
    try:
        with serve(app, port) as url, httpx.Client(timeout=5.0) as http:
            watcher = Watcher(url.replace("http://", "ws://") + "/api/v1/stream").start()
            try:
                yield Rig(url, roypy, camera_hw, emulator, watcher, http)
            finally:
                watcher.stop()
        assert app.state.leftover_tasks == []
    finally:
        emulator.stop()
        roypy.fake_bus.shutdown()
