"""Recording through the API at 45 fps when things go wrong: kill -9, a full disk, the directory
removed. The real server in a subprocess on a 45 fps replay."""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from efrs_service.benchmarks.service import render_walk
from efrs_service.recording import RecordingReader

TOKEN = "recording-faults-token-0123456789ab"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def walk_45fps(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("walk") / "walk45.mcap"
    render_walk(path, 4.0)
    return path


class Server:
    def __init__(self, process: subprocess.Popen, url: str, log: Path) -> None:
        self.process, self.url, self.log = process, url, log

    def get(self, path: str) -> httpx.Response:
        return httpx.get(self.url + path, timeout=5)

    def post(self, path: str, **kwargs) -> httpx.Response:
        return httpx.post(self.url + path, timeout=5, headers=AUTH, **kwargs)

    def delete(self, path: str) -> httpx.Response:
        return httpx.delete(self.url + path, timeout=5, headers=AUTH)


def _start(tmp_path: Path, walk: Path, file_limit: int | None = None) -> Server:
    config = tmp_path / "config.yaml"
    config.write_text(json.dumps({
        "source": {"kind": "replay", "path": str(walk), "loop": True},
        "service": {"api_token": TOKEN, "recordings_dir": str(tmp_path / "recordings"), "max_rate_hz": 60},
    }))  # fmt: skip

    def limit_files() -> None:  # in the child: every file it writes is capped, like a full disk
        if file_limit is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (file_limit, file_limit))

    log = tmp_path / "server.log"
    with log.open("w") as stderr:
        process = subprocess.Popen(
            [sys.executable, "-m", "efrs_service", "--config", str(config), "serve", "--port", "0"],
            stdout=subprocess.PIPE, stderr=stderr, text=True, cwd=tmp_path, preexec_fn=limit_files,
        )  # fmt: skip
    line = process.stdout.readline() if process.stdout else ""
    assert "http://" in line, (line, log.read_text())
    server = Server(process, line[line.index("http://"):].split()[0].rstrip("/"), log)
    deadline = time.monotonic() + 20
    while server.get("/readyz").status_code != 200:
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.05)
    return server


def _stop(server: Server) -> None:
    if server.process.poll() is None:
        server.process.send_signal(signal.SIGTERM)
        try:
            server.process.wait(10)
        except subprocess.TimeoutExpired:
            server.process.kill()
            server.process.wait(5)
    if server.process.stdout:
        server.process.stdout.close()


@pytest.fixture
def server(tmp_path: Path, walk_45fps: Path) -> Iterator[Server]:
    s = _start(tmp_path, walk_45fps)
    yield s
    _stop(s)
    assert "Traceback" not in s.log.read_text()


def test_kill_9_while_recording_keeps_all_but_the_last_second(server: Server, tmp_path: Path) -> None:
    assert server.post("/api/v1/recordings", json={"name": "killed"}).status_code == 201
    time.sleep(3.0)
    status = server.get("/api/v1/status").json()["recording"]
    assert status["frames"] >= 100  # ~45 fps
    killed_at = time.monotonic_ns()
    os.kill(server.process.pid, signal.SIGKILL)
    server.process.wait(5)
    with RecordingReader(tmp_path / "recordings" / "killed.mcap") as reader:  # recovers an unfinished file
        frames = list(reader.frames())
    assert len(frames) >= 0.6 * status["frames"]
    lost_s = (killed_at - frames[-1].host_time_ns) / 1e9
    assert lost_s <= 1.0, f"the file ends {lost_s:.2f} s before the kill"


def test_a_full_disk_stops_the_recording_with_its_error_and_the_service_goes_on(tmp_path: Path,
                                                                                 walk_45fps: Path) -> None:  # fmt: skip
    server = _start(tmp_path, walk_45fps, file_limit=3_000_000)
    try:
        assert server.post("/api/v1/recordings", json={"name": "full"}).status_code == 201
        deadline = time.monotonic() + 20
        while (status := server.get("/api/v1/status").json())["recording"] is not None:
            assert time.monotonic() < deadline, status["recording"]
            time.sleep(0.1)
        error = status["last_recording"]["error"]
        assert error and ("too large" in error.lower() or "no space" in error.lower()), error
        assert server.get("/api/v1/recordings").json()["last"]["error"] == error
        assert server.get("/api/v1/estimate").json()["valid"]
        assert server.get("/readyz").status_code == 200
        assert server.process.poll() is None
    finally:
        _stop(server)
    assert "Traceback" not in server.log.read_text()


def test_the_recordings_directory_removed_while_recording_is_a_clear_error(server: Server, tmp_path: Path) -> None:
    assert server.post("/api/v1/recordings", json={"name": "gone"}).status_code == 201
    time.sleep(0.5)
    shutil.rmtree(tmp_path / "recordings")
    deadline = time.monotonic() + 5
    while (status := server.get("/api/v1/status").json())["recording"] is not None:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert "removed" in status["last_recording"]["error"]
    assert server.get("/api/v1/recordings").json()["files"] == []
    assert server.get("/api/v1/estimate").json()["valid"]
    # and the next recording simply makes the directory again
    assert server.post("/api/v1/recordings", json={"name": "again"}).status_code == 201
    time.sleep(0.3)
    stopped = server.delete("/api/v1/recordings/current").json()
    assert stopped["frames"] > 0 and stopped["error"] is None
    assert [f["name"] for f in server.get("/api/v1/recordings").json()["files"]] == ["again"]
