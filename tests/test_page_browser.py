"""The clinicians' status page in a real browser (Debian's chromium via Playwright) against the
real server: `efrs serve` on the bundled indoor replay, as a subprocess on a free port.

Skips, loudly, only when /usr/bin/chromium or the playwright package is missing (`make test`
installs both when it runs as root).
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import secrets
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from efrs_service.perception.classes import CLASS_NAMES

ROOT = Path(__file__).resolve().parents[1]
RECORDING = ROOT / "fakes" / "recordings" / "indoor_level_stairs_up_level_ramp_down.mcap"
CHROMIUM = Path("/usr/bin/chromium")
# Playwright's own browser download cannot work offline: it drives the distribution's chromium.
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
ARTIFACTS = ROOT / "tests" / "artifacts"
DOCS_SCREENSHOT = ROOT / "docs" / "status-page.png"
# A tracked PNG rewritten by every run would dirty everyone's tree: docs/ gets a new one only
# when it is missing or this is set.
UPDATE_DOCS_ENV = "EFRS_UPDATE_DOCS_SCREENSHOT"
SERVER_START_S = 30.0
STALE_BANNER_S = 1.0

pytestmark = pytest.mark.timeout(120)


def _missing() -> str | None:
    if not CHROMIUM.is_file():
        return f"{CHROMIUM} not found (apt-get install chromium; `make test` does it as root)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError as exc:
        return f"the playwright package cannot be imported ({exc}); pip install -e '.[test]'"
    return None


def _skip_loudly(request: pytest.FixtureRequest, reason: str) -> None:
    message = f"status page browser test SKIPPED: {reason}"
    capture = request.config.pluginmanager.getplugin("capturemanager")
    quiet = capture.global_and_fixture_disabled() if capture is not None else contextlib.nullcontext()
    with quiet:  # so it shows even under pytest's output capture
        print(f"\n{'!' * 10} {message} {'!' * 10}", flush=True)
    pytest.skip(message)


@dataclass
class Server:
    """`efrs serve` as a subprocess; restartable on the same port, as a page sees a restart."""

    config: Path
    workdir: Path
    token: str
    log: Path
    url: str = ""
    proc: subprocess.Popen[bytes] | None = None

    @property
    def port(self) -> int:
        return int(self.url.rstrip("/").rsplit(":", 1)[1])

    def start(self, port: int = 0) -> None:
        env = {k: v for k, v in os.environ.items() if k != "EFRS_API_TOKEN"}  # it would win over the config's
        offset = self.log.stat().st_size if self.log.exists() else 0
        with self.log.open("ab") as out:  # a file, not a pipe: nobody has to keep draining it
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "efrs_service", "--config", str(self.config), "serve",
                 "--host", "127.0.0.1", "--port", str(port)],
                stdout=out, stderr=subprocess.STDOUT, cwd=self.workdir, env=env,
            )  # fmt: skip
        self.url = self._wait_for_url(offset, SERVER_START_S)
        self._wait_ready(SERVER_START_S)

    def stop(self) -> None:
        proc, self.proc = self.proc, None
        if proc is None:
            return
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)

    def _wait_for_url(self, offset: int, timeout_s: float) -> str:
        assert self.proc is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = re.search(r"http://127\.0\.0\.1:\d+/", self.log.read_text(errors="replace")[offset:])
            if found:
                return found.group(0)
            if self.proc.poll() is not None:
                pytest.fail(f"efrs serve exited with {self.proc.returncode} before listening:\n{self.log.read_text()}")
            time.sleep(0.05)
        pytest.fail(f"efrs serve printed no URL within {timeout_s:g} s:\n{self.log.read_text()}")

    def _wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        last: Any = None
        while time.monotonic() < deadline:
            with contextlib.suppress(OSError, ValueError):
                status, last = self.call("GET", "/readyz")
                if status == 200:
                    return
            time.sleep(0.1)
        pytest.fail(f"the server was not ready within {timeout_s:g} s: {last}\n{self.log.read_text()}")

    def call(self, method: str, path: str, body: Any = None, token: str | None = None) -> tuple[int, Any]:
        headers = {"Content-Type": "application/json"}
        if token is not None:
            headers["Authorization"] = f"Bearer {token}"
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(self.url.rstrip("/") + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=5) as response:
                return response.status, json.loads(response.read() or b"null")
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"null")

    def replay(self, paused: bool) -> None:
        status, body = self.call("POST", "/api/v1/replay", {"paused": paused}, token=self.token)
        assert (status, body) == (200, {"paused": paused}), (status, body)


@dataclass
class Page:
    page: Any
    errors: list[str] = field(default_factory=list)

    def text(self, selector: str) -> str:
        return (self.page.text_content(selector) or "").strip()


@pytest.fixture(scope="module")
def browser(request: pytest.FixtureRequest) -> Iterator[Any]:
    reason = _missing()
    if reason is not None:
        _skip_loudly(request, reason)
    from playwright.sync_api import sync_playwright

    playwright = sync_playwright().start()
    try:
        chromium = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, timeout=30_000)
        try:
            yield chromium
        finally:
            chromium.close()
    finally:
        playwright.stop()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("status_page")
    token = secrets.token_hex(16)
    config = tmp / "config.yaml"
    config.write_text(yaml.safe_dump({
        "source": {"kind": "replay", "path": str(RECORDING), "timing": "realtime", "loop": True},
        "service": {"api_token": token, "recordings_dir": str(tmp / "recordings")},
    }))  # fmt: skip
    server = Server(config, tmp, token, tmp / "server.log")
    try:
        server.start()
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def page(browser: Any, server: Server) -> Iterator[Page]:
    context = browser.new_context(viewport={"width": 1280, "height": 1000})
    try:
        tab = context.new_page()
        tab.set_default_timeout(10_000)
        result = Page(tab)
        tab.on("console", lambda m: result.errors.append(f"console: {m.text}") if m.type == "error" else None)
        tab.on("pageerror", lambda e: result.errors.append(f"pageerror: {e}"))
        tab.goto(server.url, wait_until="load")
        yield result
    finally:
        context.close()


def _mode_class(page: Page) -> str | None:
    """The class the page shows, read off the visible text ("Up stairs" -> up_stairs)."""
    name = page.text("#mode").lower().replace(" ", "_")
    return name if name in CLASS_NAMES else None


def _wait_banner(page: Page, visible: bool, timeout_s: float) -> None:
    page.page.wait_for_selector("#banner", state="visible" if visible else "hidden", timeout=timeout_s * 1000)


def test_page_loads_without_console_errors_and_shows_live_data(page: Page) -> None:
    for element in ("#mode", "#confidence", "#banner", "#image", "#sideview", "#timeline", "#camera-state",
                    "#imu-state", "#record-start", "#record-stop"):  # fmt: skip
        assert page.page.query_selector(element) is not None, f"{element} is missing"
    # One moment where all of it holds: a class, its confidence, both sensors streaming, no banner.
    page.page.wait_for_function(
        """() => {
            const text = (id) => document.getElementById(id).textContent;
            return document.getElementById('mode').dataset.mode !== '' && /^\\d+ %$/.test(text('confidence'))
                && text('camera-state') === 'streaming' && text('imu-state') === 'streaming'
                && document.getElementById('banner').hidden;
        }""",
        timeout=10_000,
    )
    time.sleep(1.0)  # let polls and a few hundred messages go through
    assert page.errors == []


def test_mode_changes_as_the_replay_crosses_a_transition(page: Page) -> None:
    seen: list[str] = []
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and len(set(seen)) < 2:
        mode = _mode_class(page)
        if mode is not None and (not seen or seen[-1] != mode):
            seen.append(mode)
        time.sleep(0.05)
    assert len(set(seen)) >= 2, f"classes seen on #mode in 15 s: {seen}"


def _canvas_pixels(page: Page, selector: str) -> np.ndarray:
    data = page.page.evaluate(
        """(selector) => {
            const canvas = document.querySelector(selector);
            const pixels = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height);
            return {width: canvas.width, height: canvas.height, rgba: Array.from(pixels.data)};
        }""",
        selector,
    )
    return np.asarray(data["rgba"], dtype=np.uint8).reshape(data["height"], data["width"], 4)


def test_image_canvas_is_not_blank(page: Page) -> None:
    page.page.wait_for_function("/frame #\\d+/.test(document.getElementById('image-info').textContent)")
    lit = (_canvas_pixels(page, "#image")[..., 0] > 128).sum()
    assert 0 < lit < 100 * 100, f"{lit} pixels set on the 100 x 100 image canvas"


def test_stale_banner_on_pause_and_gone_on_resume(page: Page, server: Server) -> None:
    _wait_banner(page, visible=False, timeout_s=5)
    started = time.monotonic()
    server.replay(paused=True)
    try:
        _wait_banner(page, visible=True, timeout_s=3)
        elapsed = time.monotonic() - started
        assert elapsed < STALE_BANNER_S, f"the stale banner took {elapsed:.2f} s to appear"
        assert "STALE" in page.text("#banner").upper()
        assert _mode_class(page) is None, f"a class is still shown on stale data: {page.text('#mode')}"

        # Paused, the view holds still: the canvas must be the server's image exactly, z up.
        status, view = server.call("GET", "/api/v1/view")
        assert status == 200 and view["available"], view
        page.page.wait_for_function(
            "(seq) => document.getElementById('image-info').textContent.endsWith(`#${seq})`)", arg=view["seq"]
        )
        size = view["image"]["size"]
        bits = np.frombuffer(base64.b64decode(view["image"]["bits"]), dtype=np.uint8)
        expected = np.unpackbits(bits)[: size * size].reshape(size, size).astype(bool)[::-1]
        shown = _canvas_pixels(page, "#image")[..., 0] > 128
        assert shown.shape == expected.shape
        assert np.array_equal(shown, expected), f"{(shown != expected).sum()} pixels differ from /api/v1/view"
    finally:
        server.replay(paused=False)
    _wait_banner(page, visible=False, timeout_s=3)


def test_recording_buttons_show_the_servers_errors_and_record(page: Page, server: Server) -> None:
    status, body = server.call("POST", "/api/v1/recordings", {}, token="not-the-token")
    assert status == 401
    errors_before = len(page.errors)
    page.page.fill("#token", "not-the-token")
    page.page.click("#record-start")
    page.page.wait_for_function("document.getElementById('record-error').textContent.includes('401')")
    assert body["detail"] in page.text("#record-error")
    # The browser logs every failed request as a console error; only the expected 401 may appear.
    unexpected = [e for e in page.errors[errors_before:] if "401" not in e]
    assert unexpected == []
    del page.errors[errors_before:]

    page.page.fill("#token", server.token)
    assert page.page.evaluate("sessionStorage.getItem('efrs.apiToken')") == server.token
    page.page.fill("#record-name", "browser-test")
    page.page.click("#record-start")
    page.page.wait_for_function("document.getElementById('record-status').textContent.includes('browser-test')")
    assert page.text("#record-error") == ""
    page.page.wait_for_function("!document.getElementById('record-stop').disabled")
    page.page.click("#record-stop")
    page.page.wait_for_function("document.getElementById('record-status').textContent === 'not recording'")
    status, listing = server.call("GET", "/api/v1/recordings")
    assert status == 200 and listing["current"] is None
    assert "browser-test" in [f["name"] for f in listing["files"]]
    assert page.errors == []


def test_screenshot_of_the_page_on_stairs(page: Page) -> None:
    # A picture worth having in the docs: stairs ahead, with tread and riser measured.
    page.page.wait_for_function(
        """() => document.getElementById('mode').dataset.mode === 'up_stairs'
                 && document.getElementById('stair-width').textContent !== '—'
                 && document.getElementById('banner').hidden""",
        timeout=20_000,
    )
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "status-page.png"
    # Not screenshot(path=...): Playwright writes that file from an executor thread that outlives the test.
    shot.write_bytes(page.page.screenshot(full_page=True))
    assert shot.stat().st_size > 10_000
    if not DOCS_SCREENSHOT.exists() or os.environ.get(UPDATE_DOCS_ENV):
        DOCS_SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, DOCS_SCREENSHOT)
    assert page.errors == []


def test_stair_features_show_the_flights_values_beside_the_frames(page: Page) -> None:
    page.page.wait_for_function(
        """() => document.getElementById('mode').dataset.mode.endsWith('_stairs')
                 && document.getElementById('flight-height').textContent.startsWith('flight')
                 && document.getElementById('flight-width').textContent.startsWith('flight')""",
        timeout=20_000,
    )
    for frame, flight in (("#stair-height", "#flight-height"), ("#stair-width", "#flight-width")):
        assert re.fullmatch(r"\d+\.\d cm|—", page.text(frame)), page.text(frame)
        assert re.fullmatch(r"flight \d+\.\d cm", page.text(flight)), page.text(flight)
    assert page.errors == []


def test_the_next_change_shows_as_a_distance_and_a_countdown(page: Page) -> None:
    # The replay walks up to stairs and a ramp: somewhere on it the page must name the change ahead,
    # its distance, and (once the speed has settled) seconds to it, all from the live messages.
    page.page.wait_for_function(
        """() => /^(Level ground|Up stairs|Down stairs|Up ramp|Down ramp) in \\d+(\\.\\d+)? (cm|m)/
                     .test(document.getElementById('next-change').textContent)
                 && /^\\d+\\.\\d\\d s( ± \\d+\\.\\d\\d s)?$/.test(document.getElementById('countdown').textContent)""",
        timeout=30_000,
    )
    text = page.text("#countdown")
    seconds = float(text.split(" s")[0])
    assert 0.0 <= seconds < 30.0, text
    assert page.errors == []


def test_page_reconnects_by_itself_after_a_server_restart(page: Page, server: Server) -> None:
    _wait_banner(page, visible=False, timeout_s=5)
    port = server.port
    server.stop()
    _wait_banner(page, visible=True, timeout_s=2)
    assert "NO CONNECTION" in page.text("#banner")
    assert _mode_class(page) is None, f"a class is still shown with the server gone: {page.text('#mode')}"
    server.start(port)
    _wait_banner(page, visible=False, timeout_s=20)
    page.page.wait_for_function("document.getElementById('mode').dataset.mode !== ''", timeout=10_000)
    # While the server was down the browser logged each refused request; nothing else may appear.
    unexpected = [e for e in page.errors if "net::ERR_" not in e]
    assert unexpected == []
