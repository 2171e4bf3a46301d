"""Mount calibration through the running service: `POST /api/v1/calibration` (token) starts
collecting the loop's next seconds and returns at once; `GET` says when it ended and how. A good
result is written to the calibration file and used from the next frame on."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from drivers.types import DepthFrame
from efrs_service.config import DEFAULT_CAMERA_TO_IMU
from efrs_service.offline.inputs import merge_by_host_time
from efrs_service.recording import RecordingWriter
from efrs_service.simulation.conditions import mount_with_error
from efrs_service.simulation.standing import simulate_standing
from tests.test_service_server import AUTH, Server, start_server, stop_server

pytestmark = pytest.mark.timeout(120)
NOMINAL = np.asarray(DEFAULT_CAMERA_TO_IMU, dtype=float)


def _ended(server: Server, timeout_s: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = server.get("/api/v1/calibration").json()
        if not state["collecting"]:
            return state
        time.sleep(0.05)
    raise AssertionError("the calibration never ended")


def test_calibrating_a_standing_wearer_through_the_api(tmp_path: Path) -> None:
    standing = tmp_path / "standing.mcap"
    walk = simulate_standing(6.0, mount=mount_with_error(NOMINAL, 4.0, -3.0), seed=8)
    with RecordingWriter(standing, source="simulated:standing", fsync_interval_s=None) as writer:
        for item in merge_by_host_time(walk.frames, walk.imu):
            if isinstance(item, DepthFrame):
                writer.write_depth(item)
            else:
                writer.write_imu(item)
    server = start_server(tmp_path, source=standing)
    try:
        assert server.post("/api/v1/calibration", json={"seconds": 1.0}).status_code in (401, 403)
        bad = server.post("/api/v1/calibration", json={"seconds": 100}, headers=AUTH)
        assert bad.status_code == 422 and "seconds" in bad.text
        before = server.get("/api/v1/calibration").json()
        assert np.allclose(before["camera_to_imu"], NOMINAL) and before["last"] is None and not before["collecting"]
        started = time.monotonic()
        accepted = server.post("/api/v1/calibration", json={"seconds": 1.5}, headers=AUTH)
        assert accepted.status_code == 202 and accepted.json()["collecting"], accepted.text
        assert time.monotonic() - started < 1.0  # the request is not held while it collects
        busy = server.post("/api/v1/calibration", json={"seconds": 1.0}, headers=AUTH)
        assert busy.status_code == 409 and "already" in busy.text
        state = _ended(server)
        last = state["last"]
        assert last["accepted"], last
        assert 3.5 < last["residual_deg"] < 6.0 and last["frames"] >= 30
        written = yaml.safe_load((tmp_path / "calibration.yaml").read_text())
        assert np.allclose(written["camera_to_imu"], last["camera_to_imu"])
        assert np.allclose(written["calibrated_from"], NOMINAL)
        assert np.allclose(state["camera_to_imu"], last["camera_to_imu"])
        assert server.get("/readyz").status_code == 200  # the loop goes on with the new mount
    finally:
        log = stop_server(server)
    assert "mount calibrated over" in log


def test_a_walk_is_refused_with_the_reason_and_changes_nothing(tmp_path: Path) -> None:
    server = start_server(tmp_path)  # the bundled walk
    try:
        assert server.post("/api/v1/calibration", json={"seconds": 1.0}, headers=AUTH).status_code == 202
        state = _ended(server)
        assert state["last"]["accepted"] is False and "calibration refused" in state["last"]["reason"], state
        assert np.allclose(state["camera_to_imu"], NOMINAL)
        assert not (tmp_path / "calibration.yaml").exists()
        # A calibration still collecting when the service stops is cancelled, writes nothing and leaks nothing.
        assert server.post("/api/v1/calibration", json={"seconds": 20}, headers=AUTH).status_code == 202
    finally:
        log = stop_server(server)
    assert not (tmp_path / "calibration.yaml").exists() and "0 WebSocket tasks left" in log
