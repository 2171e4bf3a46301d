"""The REST API, fuzzed by schemathesis from the OpenAPI document the real server serves
(`efrs serve` in a subprocess on 127.0.0.1): valid and invalid requests, with the bearer token,
without it and with a wrong one. Never a 5xx, every error a JSON body, no request that hangs,
no state change without the token, and nothing written outside the recordings directory."""

from __future__ import annotations

import os
import stat
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

from tests.fuzz_support import LONG, budget, long_only, start_configured
from tests.test_service_server import ROOT, Server, stop_server

TOKEN = "fuzz-http-token-0123456789abcdef"
BEARER = f"Bearer {TOKEN}"
REQUEST_TIMEOUT_S = 5.0  # a long-poll is capped at 100 ms below: anything near this is a hang
# Every operation the server documents; a new one fails test_the_served_document_is_what_is_fuzzed until added.
OPERATIONS = [
    ("GET", "/api/v1/estimate"), ("GET", "/api/v1/schema/estimate"), ("GET", "/api/v1/view"),
    ("GET", "/api/v1/status"), ("GET", "/healthz"), ("GET", "/readyz"), ("GET", "/metrics"),
    ("GET", "/api/v1/recordings"), ("POST", "/api/v1/recordings"), ("DELETE", "/api/v1/recordings/current"),
    ("POST", "/api/v1/replay"), ("GET", "/api/v1/calibration"), ("POST", "/api/v1/calibration"),
]  # fmt: skip
STATE_CHANGING = [op for op in OPERATIONS if op[0] != "GET"]
MODES = [GenerationMode.POSITIVE, GenerationMode.NEGATIVE]

pytestmark = pytest.mark.timeout(300)


class Served:
    def __init__(self, server: Server, directory: Path, schema: Any) -> None:
        self.server, self.directory, self.schema = server, directory, schema
        self.base = server.url.rstrip("/")
        self.started: list[str] = []  # recordings the fuzzing started (with the token)

    def operation(self, method: str, path: str) -> Any:
        for result in self.schema.get_all_operations():
            op = result.ok()
            if (op.method.upper(), op.path) == (method, path):
                return op
        raise AssertionError(f"{method} {path} is not in the served OpenAPI document")


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    os.environ.pop("EFRS_API_TOKEN", None)  # the server must take the config's token, not the caller's
    tmp = tmp_path_factory.mktemp("fuzz-http")
    server = start_configured(tmp, {"api_token": TOKEN, "recordings_dir": str(tmp / "recordings"),
                                    "long_poll_max_ms": 100, "max_recording_s": 30.0})  # fmt: skip
    try:
        yield Served(server, tmp, schemathesis.openapi.from_url(server.url + "openapi.json", timeout=5))
    finally:
        httpx.post(server.url + "api/v1/replay", json={"paused": False}, headers={"Authorization": BEARER}, timeout=5)
        stop_server(server)  # asserts an orderly shutdown: no traceback, no WebSocket task left


def check_response(response: Any, elapsed_s: float, case: Any) -> None:
    what = f"{case.method} {case.formatted_path} query={case.query} body={case.body!r}"[:300]
    assert response.status_code < 500, f"{what} -> {response.status_code} {response.text[:300]}"
    assert elapsed_s < REQUEST_TIMEOUT_S - 1, f"{what} took {elapsed_s:.1f} s"
    if response.status_code >= 400:
        content_type = response.headers.get("content-type") or [""]  # schemathesis: a list per header
        assert content_type[0].startswith("application/json"), (what, response.headers)
        body = response.json()  # raises on a body that is not JSON
        assert isinstance(body, dict) and body.get("detail"), (what, body)


def fuzz(served: Served, method: str, path: str, mode: GenerationMode, authorization: str | None,
         examples: int) -> Counter[int]:  # fmt: skip
    """`examples` generated requests to one operation; the status codes seen. `authorization`
    fixes that header; None leaves it to the generator (absent, or any string but the token)."""
    op = served.operation(method, path)
    statuses: Counter[int] = Counter()

    @settings(max_examples=examples, deadline=None, database=None, derandomize=not LONG,
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(case=op.as_strategy(generation_mode=mode,
                               headers={"authorization": authorization} if authorization else None))  # fmt: skip
    def one(case: Any) -> None:
        t0 = time.monotonic()
        response = case.call(base_url=served.base, timeout=REQUEST_TIMEOUT_S)
        check_response(response, time.monotonic() - t0, case)
        statuses[response.status_code] += 1
        if response.status_code == 201:
            served.started.append(response.json()["name"])
            # stopped at once, so the next generated name reaches the file system, not a 409
            stop = httpx.delete(served.base + "/api/v1/recordings/current", headers={"Authorization": BEARER},
                                timeout=REQUEST_TIMEOUT_S)  # fmt: skip
            assert stop.status_code in (200, 404), stop.text  # 404: a tiny duration_s ended it already

    try:
        one()
    except Unsatisfiable:
        # no invalid request exists for an operation whose only input is a free-form header
        assert mode is GenerationMode.NEGATIVE, (method, path)
    return statuses


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def test_the_served_document_is_what_is_fuzzed(served: Served) -> None:
    listed = sorted((r.ok().method.upper(), r.ok().path) for r in served.schema.get_all_operations())
    assert listed == sorted(OPERATIONS)


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
@pytest.mark.parametrize(("method", "path"), OPERATIONS, ids=[f"{m} {p}" for m, p in OPERATIONS])
def test_with_the_token_nothing_fails_hangs_or_answers_without_json(served: Served, method: str, path: str,
                                                                    mode: GenerationMode) -> None:  # fmt: skip
    statuses = fuzz(served, method, path, mode, BEARER, budget(25, 200))
    if mode is GenerationMode.POSITIVE:
        assert sum(statuses.values()) >= 1
        assert any(200 <= s < 300 for s in statuses) or (method, path) == ("DELETE", "/api/v1/recordings/current")


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
@pytest.mark.parametrize(("method", "path"), STATE_CHANGING, ids=[f"{m} {p}" for m, p in STATE_CHANGING])
@pytest.mark.parametrize("authorization", [None, "Bearer fuzz-http-token-0123456789abcdeX", TOKEN],
                         ids=["generated", "wrong-token", "no-scheme"])  # fmt: skip
def test_without_the_token_nothing_changes(served: Served, method: str, path: str, mode: GenerationMode,
                                           authorization: str | None) -> None:  # fmt: skip
    before = _tree(served.directory / "recordings") if (served.directory / "recordings").exists() else set()
    started = len(served.started)
    statuses = fuzz(served, method, path, mode, authorization, budget(15, 100))
    assert not any(200 <= s < 300 for s in statuses), statuses
    # a body that does not parse or validate may be refused before the token is looked at (400, 422)
    assert set(statuses) <= {400, 401, 413, 422} and (401 in statuses or mode is GenerationMode.NEGATIVE), statuses
    assert len(served.started) == started
    after = _tree(served.directory / "recordings") if (served.directory / "recordings").exists() else set()
    assert after == before


def test_nothing_was_written_outside_the_recordings_directory(served: Served) -> None:
    """Runs after the fuzzing above (file order): every generated name landed inside, flat."""
    started_at = time.time() - 600
    fuzz(served, "POST", "/api/v1/recordings", GenerationMode.POSITIVE, BEARER, budget(40, 200))
    assert served.started, "no recording was ever started: the names never reached the file system"
    recordings = served.directory / "recordings"
    for entry in recordings.iterdir():
        mode = entry.lstat().st_mode
        assert stat.S_ISREG(mode) and entry.suffix == ".mcap", entry
    assert {p.stem for p in recordings.iterdir()} == set(served.started)
    assert _tree(served.directory) - {str(p.relative_to(served.directory)) for p in recordings.rglob("*")} == {
        "config.yaml", "server.log", "recordings"}  # fmt: skip
    # nor beside the test's directory, nor in the checkout the server was started from
    strays = [p for p in (*served.directory.parent.glob("*.mcap"), *ROOT.glob("*.mcap"), *ROOT.glob("*/*.mcap"))
              if p.stat().st_mtime > started_at and "fakes" not in p.parts]  # fmt: skip
    assert not strays, strays


def test_a_long_fuzz_of_every_operation(served: Served) -> None:
    long_only()
    for method, path in OPERATIONS:
        for mode in MODES:
            for authorization in (BEARER, None):
                fuzz(served, method, path, mode, authorization, 200)
