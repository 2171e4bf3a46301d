"""Access, attacked: tokens, path traversal, symlinks, CORS, body sizes, and the token kept out of logs
and recordings. In-process app (the real lifespan on the bundled replay)."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from efrs_service.config import Config, ReplaySource, ServiceConfig
from efrs_service.recording import RecordingReader
from efrs_service.service.app import MAX_BODY_BYTES, create_app
from tests.test_service_api import BUNDLED, wait_for

TOKEN = "access-test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
STATE_CHANGING = [
    ("post", "/api/v1/recordings", {"name": "x"}),
    ("delete", "/api/v1/recordings/current", None),
    ("post", "/api/v1/replay", {"paused": True}),
]


@pytest.fixture
def recordings(tmp_path: Path) -> Path:
    return tmp_path / "recordings"


@pytest.fixture
def client(recordings: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[TestClient]:
    monkeypatch.delenv("EFRS_API_TOKEN", raising=False)
    config = Config(source=ReplaySource(path=BUNDLED, loop=True),
                    service=ServiceConfig(api_token=TOKEN, recordings_dir=recordings))  # fmt: skip
    with TestClient(create_app(config)) as c:
        wait_for(lambda: c.get("/api/v1/estimate").json()["valid"], 10, "a first valid estimate")
        yield c


def _call(client: TestClient, method: str, path: str, body: dict | None, headers: dict) -> int:
    kwargs = {"headers": headers} | ({"json": body} if body is not None else {})
    return getattr(client, method)(path, **kwargs).status_code


@pytest.mark.parametrize(("method", "path", "body"), STATE_CHANGING)
@pytest.mark.parametrize("headers", [
    {}, {"Authorization": "Bearer"}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN},
    {"Authorization": f"Basic {TOKEN}"}, {"Authorization": f"Bearer {TOKEN[:-1]}X"}, {"Authorization": f"Bearer {TOKEN}x"},
    {"Authorization": f"Bearer {TOKEN[:-1]}"}, {"Authorization": f"Bearer {TOKEN.upper()}"},
], ids=["none", "empty", "wrong", "no-scheme", "basic", "last-byte", "longer", "shorter", "case"])  # fmt: skip
def test_every_state_changing_endpoint_refuses_a_bad_token(client: TestClient, method: str, path: str,
                                                           body: dict | None, headers: dict) -> None:  # fmt: skip
    assert _call(client, method, path, body, headers) == 401
    assert client.get("/api/v1/recordings").json()["current"] is None
    assert client.get("/api/v1/status").json()["replay"]["paused"] is False


@pytest.mark.parametrize(("method", "path", "body"), STATE_CHANGING)
def test_with_no_token_configured_every_state_change_is_disabled(tmp_path: Path, monkeypatch, method: str, path: str,
                                                                 body: dict | None) -> None:  # fmt: skip
    monkeypatch.delenv("EFRS_API_TOKEN", raising=False)
    config = Config(source=ReplaySource(path=BUNDLED), service=ServiceConfig(recordings_dir=tmp_path / "r"))
    with TestClient(create_app(config)) as c:
        response = getattr(c, method)(path, headers=AUTH, **({"json": body} if body else {}))
        assert response.status_code == 403 and "disabled" in response.json()["detail"]
        assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("name", [
    "..", "../x", "..%2f..%2fetc", "%2e%2e", "/etc/passwd", "a/../../b", "a\\..\\b", "．．／x", "x\u2215y", "x\x00y",
    "~/x", "$HOME", "x y", "-rf", ".x", "x" * 101,
])  # fmt: skip
def test_recording_names_cannot_leave_the_directory(client: TestClient, recordings: Path, tmp_path: Path,
                                                     name: str) -> None:  # fmt: skip
    response = client.post("/api/v1/recordings", json={"name": name}, headers=AUTH)
    assert response.status_code in (400, 422), (name, response.status_code)
    assert "detail" in response.json()
    written = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert written == [], written


def test_a_symlink_planted_in_the_directory_is_neither_followed_nor_listed(client: TestClient, recordings: Path,
                                                                           tmp_path: Path) -> None:  # fmt: skip
    outside = tmp_path / "outside"
    outside.mkdir()
    secret = outside / "secret.mcap"
    secret.write_bytes(b"not yours")
    recordings.mkdir(parents=True, exist_ok=True)
    (recordings / "planted.mcap").symlink_to(secret)
    (recordings / "dangling.mcap").symlink_to(outside / "new.mcap")
    assert client.get("/api/v1/recordings").json()["files"] == []
    for name in ("planted", "dangling"):
        response = client.post("/api/v1/recordings", json={"name": name}, headers=AUTH)
        assert response.status_code in (400, 409), response.text
    assert secret.read_bytes() == b"not yours" and not (outside / "new.mcap").exists()


def test_cors_is_closed_by_default(client: TestClient) -> None:
    response = client.get("/api/v1/estimate", headers={"Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in response.headers
    preflight = client.options("/api/v1/recordings", headers={
        "Origin": "http://evil.example", "Access-Control-Request-Method": "POST"})  # fmt: skip
    assert "access-control-allow-origin" not in preflight.headers


def test_request_bodies_are_size_limited(client: TestClient) -> None:
    big = {"name": "x" * (MAX_BODY_BYTES + 10)}
    response = client.post("/api/v1/recordings", json=big, headers=AUTH)
    assert response.status_code == 413 and "bytes" in response.json()["detail"]

    def chunks():
        for _ in range(4):
            yield b"x" * MAX_BODY_BYTES

    assert client.post("/api/v1/recordings", content=chunks(), headers=AUTH).status_code == 413
    assert client.get("/api/v1/recordings").json()["current"] is None


def test_the_token_is_never_logged_nor_recorded(client: TestClient, recordings: Path,
                                                caplog: pytest.LogCaptureFixture) -> None:  # fmt: skip
    with caplog.at_level(logging.DEBUG):
        client.post("/api/v1/recordings", json={"name": "wrong"}, headers={"Authorization": f"Bearer {TOKEN}x"})
        assert client.post("/api/v1/recordings", json={"name": "kept"}, headers=AUTH).status_code == 201
        wait_for(lambda: client.get("/api/v1/recordings").json()["current"]["frames"] >= 3, 5, "frames")
        assert client.delete("/api/v1/recordings/current", headers=AUTH).status_code == 200
        client.get("/api/v1/status")
    assert TOKEN not in caplog.text and TOKEN[:12] not in caplog.text
    assert TOKEN not in client.get("/api/v1/status").text
    with RecordingReader(recordings / "kept.mcap") as reader:
        assert TOKEN not in repr(reader.metadata())
    assert TOKEN.encode() not in (recordings / "kept.mcap").read_bytes()


def test_the_dockerfile_adds_no_capabilities() -> None:
    lines = (Path(__file__).resolve().parent.parent / "Dockerfile").read_text().splitlines()
    code = "\n".join(line for line in lines if not line.lstrip().startswith("#"))  # its comments say "never"
    for forbidden in ("setcap", "--cap-add", "--privileged", "chmod u+s", "chmod 4", "sudo"):
        assert forbidden not in code, forbidden
    run_lines = [line for line in lines if "docker run" in line]
    assert run_lines and not any("--cap-add" in line or "--privileged" in line for line in run_lines)
