"""The live service end to end: `efrs serve` as a subprocess replaying a 45 fps walk in real time,
loaded by 20 WebSocket clients (this process, uvloop) and one REST client polling at 200 Hz (a
process of its own), all lean (`clients`), so what is measured is the service.

Measured: frame capture -> message received on each WebSocket (the server stamps the frame's
receipt on the host's CLOCK_MONOTONIC, which this process reads too), REST round trips, the
loop's processing rate and the server's CPU time over the window.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from efrs_service.benchmarks.clients import (
    CLIENT_NICE,
    poller_result,
    raised_priority,
    run_async,
    start_poller,
    ws_client,
)
from efrs_service.benchmarks.timing import BenchResult
from efrs_service.commands import BLAS_THREADS
from efrs_service.config import load_config
from efrs_service.errors import UsageError

FPS = 45.0
# Issue 13's figures for the whole service (the first service issue's were p50 3 / p99 10 ms, 25 %).
WS_P50_MAX_MS, WS_P99_MAX_MS = 3.0, 5.0
CPU_MAX_PCT = 15.0
RSS_MAX_MB = 250.0
# 45 Hz would do on paper, but the token bucket runs on receipt times, and camera jitter
# (5-15 ms in the simulator) brings two frames closer than 1/45 s often enough to drain it.
MAX_RATE_HZ = 60.0
WS_CLIENTS = 20
POLL_HZ = 200.0
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0
_URL = re.compile(r"EFRS service: open (http://\S+?)/? ")


@dataclass
class _Window:
    """Samples count only while `open`: the warm-up and the wind-down stay out."""

    open: bool = False


@dataclass
class _Load:
    ws_received: list[list[tuple[int, bytes]]]  # per client: (monotonic ns at receipt, payload)
    rest_ms: list[float]
    rest_errors: int
    window_s: float
    status_before: dict[str, Any]
    status_after: dict[str, Any]
    status_span_s: float
    server_cpu_s: float
    bench_cpu_s: float
    thread_cpu_s: dict[str, float]  # by thread name, over the window
    server_rss_kb: tuple[int, int] = (0, 0)  # (resident now, peak resident) at the window's end


@dataclass
class ServiceRun:
    results: list[BenchResult]
    server_pid: int
    server_returncode: int | None
    messages: int
    details: dict[str, Any] = field(default_factory=dict)


def _scenario(walk_s: float):
    from efrs_service.perception.classes import Terrain
    from efrs_service.simulation.terrain import TerrainSegment
    from efrs_service.simulation.walk import WalkScenario

    # fakes/make_recordings.py's indoor walk, then back over a ramp and stairs, long enough that
    # `walk_s` ends it. A looped replay's seam opens a ~135 ms gap without frames (the IMU starts
    # 0.1 s before the first frame) and resets the filter: the window must fit inside one lap.
    segments = (
        TerrainSegment(Terrain.LEVEL_GROUND, 1.5),
        TerrainSegment(Terrain.UP_STAIRS, 4 * 0.28, tread_m=0.28, riser_m=0.17),
        TerrainSegment(Terrain.LEVEL_GROUND, 1.6),
        TerrainSegment(Terrain.DOWN_RAMP, 2.2, slope_deg=-7.0),
        TerrainSegment(Terrain.LEVEL_GROUND, 1.5),
        TerrainSegment(Terrain.UP_RAMP, 2.4, slope_deg=6.0),
        TerrainSegment(Terrain.LEVEL_GROUND, 1.6),
        TerrainSegment(Terrain.DOWN_STAIRS, 4 * 0.28, tread_m=0.28, riser_m=0.17),
        TerrainSegment(Terrain.LEVEL_GROUND, 4.5),
    )
    return WalkScenario(f"bench_service_{walk_s:g}s", segments, environment="indoor", fps=FPS, walls_m=(0.8, 0.9))


def render_walk(path: Path, walk_s: float, seed: int = 11) -> int:
    """Writes a simulated 45 fps walk of at most `walk_s` to `path`; returns the frame count."""
    from efrs_service.recording import RecordingWriter
    from efrs_service.simulation.walk import WalkPlan

    plan = WalkPlan(_scenario(walk_s), seed, duration_s=walk_s)
    frames = 0
    with RecordingWriter(path, source=f"simulated:{plan.scenario.name}:seed={seed}", fsync_interval_s=None) as writer:
        for step in plan.steps():
            for sample in step.imu:
                writer.write_imu(sample)
            writer.write_depth(step.frame)
            frames += 1
    return frames


def write_config(directory: Path, recording: Path) -> Path:
    """The project's config with this replay and rate cap; recordings (none are made) stay in `directory`."""
    config = load_config().model_dump(mode="json")
    config["source"] = {"kind": "replay", "path": str(recording), "timing": "realtime", "loop": True}
    config["pipeline"]["frame_rate_hz"] = FPS
    config["service"].update(max_rate_hz=MAX_RATE_HZ, recordings_dir=str(directory / "recordings"),
                             host="127.0.0.1", port=0)  # fmt: skip
    path = directory / "config.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def _tail(path: Path, chars: int = 2000) -> str:
    try:
        return path.read_text(errors="replace")[-chars:]
    except OSError:
        return ""


def _wait_url(proc: subprocess.Popen, stdout: Path, stderr: Path, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        match = _URL.search(_tail(stdout, 10_000))
        if match:
            return match.group(1)
        if proc.poll() is not None:
            raise RuntimeError(f"efrs serve exited with {proc.returncode} before listening:\n{_tail(stderr)}")
        time.sleep(0.05)
    raise RuntimeError(f"efrs serve printed no URL within {timeout_s:g} s:\n{_tail(stderr)}")


def _wait_ready(httpx: Any, proc: subprocess.Popen, base: str, stderr: Path, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    with httpx.Client(base_url=base, timeout=2.0) as client:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"efrs serve exited with {proc.returncode} before ready:\n{_tail(stderr)}")
            try:
                response = client.get("/readyz")
            except httpx.TransportError as exc:
                last = str(exc)
            else:
                if response.status_code == 200:
                    return
                last = response.text
            time.sleep(0.1)
    raise RuntimeError(f"efrs serve not ready within {timeout_s:g} s ({last}):\n{_tail(stderr)}")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(STOP_TIMEOUT_S)


def thread_cpu_seconds(pid: int) -> dict[int, float]:
    """utime + stime of each thread (native id) of `pid` so far."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:
            continue  # the thread ended meanwhile
        fields = stat[stat.rindex(")") + 2 :].split()
        out[int(tid)] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def resident_kb(pid: int) -> tuple[int, int]:
    """(VmRSS, VmHWM) of `pid` in kB: resident memory now and its peak so far."""
    fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
    return int(fields["VmRSS"].split()[0]), int(fields["VmHWM"].split()[0])


def cpu_seconds(pid: int) -> float:
    """utime + stime of every thread of `pid` so far."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    # comm (field 2) may hold spaces and parentheses: count fields from the last ')'.
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _load(base: str, pid: int, clients: int, poll_hz: float, warmup_s: float, load_s: float) -> _Load:
    import httpx

    ws_url = base.replace("http://", "ws://", 1) + "/api/v1/stream"
    window = _Window()
    received: list[list[tuple[int, bytes]]] = [[] for _ in range(clients)]
    # The poller runs in its own process over the whole run; its requests inside the window count.
    poller = start_poller(base, poll_hz, warmup_s + load_s + 1.0) if poll_hz > 0 else None
    try:
        async with httpx.AsyncClient(base_url=base, timeout=5.0) as control:
            tasks = [asyncio.create_task(ws_client(ws_url, lambda: window.open, sink)) for sink in received]
            try:
                await asyncio.sleep(warmup_s)
                for task in tasks:
                    if task.done():
                        task.result()  # a client that could not connect or was closed: its error, now
                s0 = time.monotonic()
                before = (await control.get("/api/v1/status")).raise_for_status().json()
                s1 = time.monotonic()
                threads0 = thread_cpu_seconds(pid)
                cpu0, bench0, t0_ns = cpu_seconds(pid), time.process_time(), time.monotonic_ns()
                window.open = True
                await asyncio.sleep(load_s)
                window.open = False
                cpu1, bench1, t1_ns = cpu_seconds(pid), time.process_time(), time.monotonic_ns()
                threads1 = thread_cpu_seconds(pid)
                rss_kb = resident_kb(pid)
                s2 = time.monotonic()
                after = (await control.get("/api/v1/status")).raise_for_status().json()
                s3 = time.monotonic()
                closed_early = [task for task in tasks if task.done()]
            finally:
                for task in tasks:
                    task.cancel()  # each sends a close frame and waits briefly for the server's end
                await asyncio.gather(*tasks, return_exceptions=True)
            for task in closed_early:
                if not task.cancelled() and task.exception() is not None:
                    raise task.exception()  # type: ignore[misc]
        polls = await asyncio.to_thread(poller_result, poller, 30.0) if poller is not None else []
    finally:
        if poller is not None and poller.poll() is None:
            poller.kill()
            poller.wait()
    in_window = [(elapsed / 1e6, status) for start, elapsed, status in polls if t0_ns <= start < t1_ns]
    names = {t["native_id"]: t["name"] for t in before.get("threads", [])}
    by_name: dict[str, float] = {}
    for tid, seconds in threads1.items():
        name = names.get(tid, "other")
        by_name[name] = by_name.get(name, 0.0) + seconds - threads0.get(tid, 0.0)
    return _Load(received, [ms for ms, status in in_window if status == 200],
                 sum(1 for _, status in in_window if status != 200), (t1_ns - t0_ns) / 1e9, before, after,
                 (s2 + s3 - s0 - s1) / 2, cpu1 - cpu0, bench1 - bench0, by_name, rss_kb)  # fmt: skip


def _delta(load: _Load, *keys: str) -> int:
    def get(d: dict[str, Any]) -> int:
        for key in keys:
            d = d[key]
        return int(d)  # type: ignore[arg-type]

    return get(load.status_after) - get(load.status_before)


def _split(name: str, samples_ms: list[float]) -> dict[str, float]:
    if not samples_ms:
        return {}
    return {f"{name}_p50": round(float(np.median(samples_ms)), 3),
            f"{name}_p99": round(float(np.percentile(samples_ms, 99)), 3)}  # fmt: skip


def _server_loop_ms(load: _Load) -> dict[str, float]:
    """The server's own account of a frame's processing (the last 512 frames), to split
    capture -> publish into waiting for the loop and working on the frame."""
    loop_ms = load.status_after.get("loop", {}).get("loop_ms") or {}
    return {f"server_loop_{k}": v for k, v in loop_ms.items()}


def _results(load: _Load, clients: int, poll_hz: float) -> tuple[list[BenchResult], int]:
    latencies, processing, delivery, messages, no_frame = [], [], [], 0, 0
    for sink in load.ws_received:
        for received_ns, raw in sink:
            messages += 1
            message = json.loads(raw)
            capture = message.get("capture_host_ns")
            if capture is None:
                no_frame += 1
                continue
            latencies.append((received_ns - capture) / 1e6)
            # publish_host_ns splits it: the loop's share (replay wake-up, perception) and the hand-over's.
            processing.append((message["publish_host_ns"] - capture) / 1e6)
            delivery.append((received_ns - message["publish_host_ns"]) / 1e6)
    ws = np.asarray(latencies) if latencies else np.full(1, np.nan)
    ws_p50, ws_p99 = float(np.median(ws)), float(np.percentile(ws, 99))

    rest = np.asarray(load.rest_ms) if load.rest_ms else np.full(1, np.nan)
    rest_p50, rest_p99 = float(np.median(rest)), float(np.percentile(rest, 99))
    achieved_hz = len(load.rest_ms) / load.window_s

    processed = _delta(load, "loop", "processed")
    skipped, rate_limited = _delta(load, "loop", "skipped"), _delta(load, "loop", "rate_limited")
    rate_hz = processed / load.status_span_s
    cpu_pct = 100.0 * load.server_cpu_s / load.window_s
    per_client = [len(s) for s in load.ws_received]
    threads_pct = {name.replace(" ", "_"): round(100.0 * s / load.window_s, 1)
                   for name, s in sorted(load.thread_cpu_s.items(), key=lambda kv: -kv[1]) if s > 0}  # fmt: skip
    replay_pct = 100.0 * sum(s for name, s in load.thread_cpu_s.items() if name.startswith("replay-")) / load.window_s
    service_pct = cpu_pct - replay_pct

    results = [
        BenchResult(
            "service.capture_to_ws_ms", "ms", ws_p50, ws_p99, len(latencies),
            f"p50 <= {WS_P50_MAX_MS:g} ms, p99 <= {WS_P99_MAX_MS:g} ms",
            bool(ws_p50 <= WS_P50_MAX_MS and ws_p99 <= WS_P99_MAX_MS),
            {"clients": clients, "messages": messages, "no_frame": no_frame, "per_client_min": min(per_client, default=0),
             "conflated": _delta(load, "clients", "conflated"), "poll_hz": poll_hz, "ws_compression": "none",
             "max_ms": round(float(np.max(ws)), 3), **_split("capture_to_publish", processing),
             **_split("publish_to_ws", delivery), **_server_loop_ms(load)},
        ),
        BenchResult(
            "service.rest_estimate_ms", "ms", rest_p50, rest_p99, len(load.rest_ms), "p99 <= 2 ms at 200 Hz",
            bool(rest_p99 <= 2.0 and achieved_hz >= 0.95 * poll_hz and load.rest_errors == 0),
            {"achieved_hz": round(achieved_hz, 1), "errors": load.rest_errors, "keep_alive": "yes", "client": "http.client in its own process"},
        ),
        BenchResult(
            "service.loop_rate_hz", "Hz", rate_hz, rate_hz, processed, ">= 44.5 Hz, no frame skipped by the loop",
            bool(rate_hz >= 44.5 and skipped == 0 and rate_limited == 0),
            {"skipped": skipped, "rate_limited": rate_limited, "expected": round(FPS * load.status_span_s, 1),
             "errors": _delta(load, "loop", "errors"), "resets": _delta(load, "loop", "resets"),
             "max_rate_hz": f"{MAX_RATE_HZ:g} (headroom over 45 fps for the token bucket under camera jitter)"},
        ),
        # The replay threads stand in for the drivers' acquisition threads and cost more than they do
        # (decoding a recorded frame vs copying the SDK's buffer): the target is judged without
        # them, and the whole process is reported beside it.
        BenchResult(
            "service.cpu_percent_of_one_core", "%", service_pct, service_pct, 1,
            f"<= {CPU_MAX_PCT:g} % (without the replay stand-in's threads)", bool(service_pct <= CPU_MAX_PCT),
            {"window_s": round(load.window_s, 2), "whole_process_pct": round(cpu_pct, 1),
             "replay_fake_pct": round(replay_pct, 1), **{f"thread_{k}_pct": v for k, v in threads_pct.items()},
             "bench_process_cpu_pct": round(100 * load.bench_cpu_s / load.window_s, 1)},
        ),
        BenchResult(
            "service.rss_mb", "MB", load.server_rss_kb[0] / 1024, load.server_rss_kb[1] / 1024, 1,
            f"peak <= {RSS_MAX_MB:g} MB (p99 column: the peak)", bool(0 < load.server_rss_kb[1] / 1024 <= RSS_MAX_MB),
            {"what": "efrs serve's resident memory at the window's end (VmRSS) and its peak (VmHWM), replay included"},
        ),
    ]  # fmt: skip
    return results, messages


def server_command(config: Path) -> list[str]:
    serve = ["serve", "--host", "127.0.0.1", "--port", "0"]
    return [sys.executable, "-m", "efrs_service", "--config", str(config), *serve]


@dataclass
class Served:
    """`efrs serve` on a rendered walk, listening and ready."""

    proc: subprocess.Popen
    base: str
    stderr_path: Path
    frames: int
    render_s: float
    start_s: float


@contextlib.contextmanager
def served_walk(directory: Path, walk_s: float) -> Iterator[Served]:
    """Renders a walk into `directory` and serves it; the server is stopped when the block ends.
    httpx's per-request INFO lines (which `efrs` turns on) are silenced meanwhile."""
    try:
        import httpx
    except ImportError:
        raise UsageError("the service benchmarks need httpx (pip install -e '.[test]')") from None

    # httpx logs every request at INFO: 200 lines a second of noise and CPU.
    httpx_log = logging.getLogger("httpx")
    level = httpx_log.level
    httpx_log.setLevel(logging.WARNING)
    try:
        t0 = time.monotonic()
        frames = render_walk(directory / "walk.mcap", walk_s)
        render_s = time.monotonic() - t0
        config = write_config(directory, directory / "walk.mcap")
        env = {**os.environ, **dict.fromkeys(BLAS_THREADS, "1")}  # one core, whatever this shell has set
        stdout_path, stderr_path = directory / "serve.out", directory / "serve.err"
        with stdout_path.open("wb") as out, stderr_path.open("wb") as err:
            proc = subprocess.Popen(server_command(config), stdin=subprocess.DEVNULL, stdout=out, stderr=err,
                                    env=env, cwd=directory)  # fmt: skip
            try:
                t0 = time.monotonic()
                base = _wait_url(proc, stdout_path, stderr_path, START_TIMEOUT_S)
                _wait_ready(httpx, proc, base, stderr_path, START_TIMEOUT_S)
                yield Served(proc, base, stderr_path, frames, render_s, time.monotonic() - t0)
            finally:
                _stop(proc)
    finally:
        httpx_log.setLevel(level)


def priority_note(prioritised: bool) -> str:
    return f"nice {CLIENT_NICE}" if prioritised else "normal (not root)"


def measure(walk_s: float, load_s: float, *, warmup_s: float = 1.0, clients: int = WS_CLIENTS,
            poll_hz: float = POLL_HZ) -> ServiceRun:  # fmt: skip
    """Renders the walk, serves it, loads the server for `load_s` after `warmup_s`; the server is
    gone and the temporary files removed when this returns or raises."""
    # Priority raised after the server started: it must not inherit the clients' priority.
    with tempfile.TemporaryDirectory(prefix="efrs-bench-service-") as tmp, served_walk(Path(tmp), walk_s) as served, \
            raised_priority() as prioritised:  # fmt: skip
        load = run_async(asyncio.wait_for(_load(served.base, served.proc.pid, clients, poll_hz, warmup_s, load_s),
                                          warmup_s + load_s + 30.0))  # fmt: skip
    results, messages = _results(load, clients, poll_hz)
    for result in results:
        result.extra["client_priority"] = priority_note(prioritised)
    details = {"frames": served.frames, "walk_s": walk_s, "render_s": round(served.render_s, 2),
               "start_s": round(served.start_s, 2)}  # fmt: skip
    return ServiceRun(results, served.proc.pid, served.proc.returncode, messages, details)


def run(quick: bool) -> list[BenchResult]:
    # Each walk outlasts start-up (~1-3 s), warm-up and window, so no seam falls in the window.
    service = measure(walk_s=8.0 if quick else 16.0, load_s=4.0 if quick else 10.0)
    return service.results
