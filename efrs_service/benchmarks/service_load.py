"""The live service under a crowd for minutes: `efrs serve` as a subprocess on the looping 45 fps
replay of `service`, loaded from this process by 100 WebSocket clients (10 of them reading one
message a second) and 4 REST pollers at 200 Hz each, for 5 minutes (30 s with --quick).

Measured over the window: the loop's rate; capture -> receipt latency and the longest silence of
every well-behaved client; REST round trips and rate per poller; what became of the slow clients
(conflated, closed with 1013); the server's RSS, threads, descriptors and CPU (whole process and
per thread name). The server is sampled every 30 s; `EFRS_SOAK_S=1800` turns the window into a
30-minute soak whose rows are named `service_load.soak.*`.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import itertools
import json
import logging
import math
import os
import re
import socket
import struct
import tempfile
import time
from array import array
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from efrs_service.benchmarks.clients import (
    poller_result,
    raised_priority,
    run_async,
    start_poller,
    ws_client,
)
from efrs_service.benchmarks.service import (
    FPS,
    MAX_RATE_HZ,
    _Window,
    cpu_seconds,
    priority_note,
    served_walk,
    thread_cpu_seconds,
)
from efrs_service.benchmarks.timing import BenchResult
from efrs_service.errors import UsageError
from efrs_service.service.message import Reason
from efrs_service.service.server import SEND_BUFFER_BYTES
from efrs_service.service.stream import SEND_TIMEOUT_S

log = logging.getLogger(__name__)

CLIENTS = 100  # WebSocket clients in all, the slow ones included
SLOW_CLIENTS = 10
POLLERS = 4
POLL_HZ = 200.0
FULL_S, QUICK_S = 300.0, 30.0
SAMPLE_S = 30.0
SOAK_ENV = "EFRS_SOAK_S"
# The longest walk the scenario holds: fewer lap seams (filter resets) in a long window.
WALK_S = 16.0

LATENCY_P99_MS = 10.0
MAX_GAP_S = 0.3
RSS_GROWTH_MB = 10.0
RSS_SLOPE_MB_PER_H = 10.0
SLOPE_MIN_WINDOW_S = 600.0
LOOP_RATE_HZ = 44.5
REST_P99_MS = 10.0  # the stream's budget: the service bench's 2 ms is for 20 clients, not 100
REST_RATE_SHARE = 0.95

SLOW_READ_PERIOD_S = 1.0
# Small enough that the kernel's window closes after a few messages, so the server's capped send
# buffer, not this process's memory, is where a slow reader's backlog stops.
SLOW_RCVBUF = 4096
SLOW_STREAM_LIMIT = 1024  # asyncio stops reading the socket past twice this
SLOW_READ_TIMEOUT_S = 10.0
SLOW_CONTROL_MAX = 8  # pings or pongs in a row before a message; uvicorn sends one every ws_ping_s
SETTLE_S = 10.0
RSS_SETTLE_MAX_S = 60.0
RSS_SETTLE_STEP_S = 2.0
RSS_SETTLE_KB = 1024

# What the loop publishes without a frame (ProcessingLoop._camera_reason); every other invalid
# reason belongs to a processed frame and is already counted in `processed`.
NO_FRAME_REASONS = frozenset(r.value for r in (Reason.STARTING, Reason.CAMERA_STALE, Reason.CAMERA_DISCONNECTED,
                                                Reason.REPLAY_FINISHED))  # fmt: skip

# Pydantic writes the fields in declaration order; a regex over the head is ~1 us where json.loads
# of the whole message is ~20, paid by every client before the next one stamps its receipt.
_HEAD = re.compile(r'"seq":(\d+),"capture_device_ns":(?:-?\d+|null),"capture_host_ns":(\d+|null),'
                   r'"publish_host_ns":(\d+)')  # fmt: skip


def _head(raw: str | bytes) -> tuple[int, int | None, int]:
    """seq, capture_host_ns, publish_host_ns of one message."""
    text = raw.decode() if isinstance(raw, bytes) else raw
    match = _HEAD.search(text, 0, 300)
    if match is None:
        message = json.loads(text)
        return int(message["seq"]), message.get("capture_host_ns"), int(message["publish_host_ns"])
    capture = match.group(2)
    return int(match.group(1)), None if capture == "null" else int(capture), int(match.group(3))


class _Receipts:
    """One well-behaved client's window as numbers, not text: 90 clients for 30 minutes would hold
    gigabytes of messages. `clients.ws_client` appends to it as to its list."""

    def __init__(self) -> None:
        self.count = 0
        self.no_frame = 0
        self.missed = 0  # sequence numbers skipped: messages conflated away from this client
        self.gaps_over = 0
        self.max_gap_ns = 0
        self.closed: str | None = None
        self.capture_ms = array("f")
        self.delivery_ms = array("f")  # publish -> receipt
        self._last_ns: int | None = None
        self._last_seq: int | None = None

    def append(self, item: tuple[int, bytes]) -> None:
        now, raw = item
        seq, capture, publish = _head(raw)
        self.count += 1
        if self._last_ns is not None:
            gap = now - self._last_ns
            self.max_gap_ns = max(self.max_gap_ns, gap)
            self.gaps_over += gap > MAX_GAP_S * 1e9
        if self._last_seq is not None and seq > self._last_seq + 1:
            self.missed += seq - self._last_seq - 1
        self._last_ns, self._last_seq = now, seq
        if capture is None:
            self.no_frame += 1
            return
        self.capture_ms.append((now - capture) / 1e6)
        self.delivery_ms.append((now - publish) / 1e6)


async def _steady(url: str, window: _Window, sink: _Receipts) -> None:
    # A close is recorded, not raised: the figures say how many well-behaved clients the server dropped.
    sink.closed = str(await ws_client(url, lambda: window.open, sink))


@dataclass
class _Slow:
    reads_left: int = 0  # shared by its connections: the bound on the whole client's reads
    connections: int = 0
    messages: int = 0
    pings: int = 0
    closes: Counter[str] = field(default_factory=Counter)  # close code, "eof", "stalled" or the error
    age_ms: array = field(default_factory=lambda: array("f"))  # capture -> read, of what was read


def _masked(opcode: int, payload: bytes = b"") -> bytes:
    """A client frame (always masked, RFC 6455 5.3); only short control frames are ever sent."""
    mask = os.urandom(4)
    return bytes((0x80 | opcode, 0x80 | len(payload))) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


async def _frame(reader: asyncio.StreamReader) -> tuple[int, bytes]:
    b0, b1 = await reader.readexactly(2)
    size = b1 & 0x7F
    if size == 126:
        (size,) = struct.unpack("!H", await reader.readexactly(2))
    elif size == 127:
        (size,) = struct.unpack("!Q", await reader.readexactly(8))
    return b0 & 0x0F, await reader.readexactly(size)  # server frames are not masked


async def _slow_session(host: str, port: int, stop: asyncio.Event, state: _Slow) -> None:
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    # Before connect: the window scale is settled in the handshake.
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SLOW_RCVBUF)
    sock.setblocking(False)
    try:
        await asyncio.wait_for(loop.sock_connect(sock, (host, port)), 5.0)
        reader, writer = await asyncio.open_connection(sock=sock, limit=SLOW_STREAM_LIMIT)
    except BaseException:
        sock.close()
        raise
    try:
        key = base64.b64encode(os.urandom(16))
        writer.write(b"GET /api/v1/stream HTTP/1.1\r\nHost: %s:%d\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                     b"Sec-WebSocket-Key: %s\r\nSec-WebSocket-Version: 13\r\n\r\n" % (host.encode(), port, key))  # fmt: skip
        head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5.0)
        if not head.startswith(b"HTTP/1.1 101"):
            raise RuntimeError(f"slow client: no upgrade: {head[:200]!r}")
        state.connections += 1
        while state.reads_left > 0:
            state.reads_left -= 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), SLOW_READ_PERIOD_S)
            if stop.is_set():
                writer.write(_masked(8, struct.pack("!H", 1000)))
                return
            for _ in range(SLOW_CONTROL_MAX):  # control frames do not count as the second's message
                try:
                    async with asyncio.timeout(SLOW_READ_TIMEOUT_S):
                        opcode, payload = await _frame(reader)
                except TimeoutError:
                    state.closes["stalled"] += 1
                    return
                except asyncio.IncompleteReadError:
                    state.closes["eof"] += 1
                    return
                except OSError as exc:  # a reset: the server closed with our pong or close frame unread
                    state.closes[type(exc).__name__] += 1
                    return
                if opcode == 0x9:
                    state.pings += 1
                    writer.write(_masked(0xA, payload))
                    continue
                if opcode == 0x8:
                    code = struct.unpack("!H", payload[:2])[0] if len(payload) >= 2 else 1005
                    state.closes[str(code)] += 1
                    writer.write(_masked(8, payload[:2]))
                    return
                now = time.monotonic_ns()
                state.messages += 1
                _, capture, _ = _head(payload)
                if capture is not None:
                    state.age_ms.append((now - capture) / 1e6)
                break
    finally:
        # Whatever is still unread makes the kernel reset the connection: the server frees it at once.
        writer.close()
        with contextlib.suppress(OSError, ConnectionError):
            await writer.wait_closed()


async def _slow_client(host: str, port: int, stop: asyncio.Event, state: _Slow, total_s: float) -> None:
    """Reads one message a second; once the server closes it, connects again, as a real client would."""
    state.reads_left = int(total_s / SLOW_READ_PERIOD_S) + 1
    while state.reads_left > 0 and not stop.is_set():  # each session takes at least one read
        await _slow_session(host, port, stop, state)
        state.reads_left -= 1
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), SLOW_READ_PERIOD_S)


def _proc_status(pid: int) -> dict[str, int]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM", "RssAnon", "RssFile", "Threads"):
            out[key] = int(value.split()[0])
    return out


async def _sample(control: Any, pid: int, t0: float) -> dict[str, Any]:
    # Descriptors first: the status request's own connection is not one of them yet.
    proc, fds = _proc_status(pid), len(os.listdir(f"/proc/{pid}/fd"))
    s0 = time.monotonic()
    status = (await control.get("/api/v1/status")).raise_for_status().json()
    s1 = time.monotonic()
    loop, clients = status["loop"], status["clients"]
    invalid = loop["invalid"]
    return {
        "t_s": round((s0 + s1) / 2 - t0, 3),
        "rss_mb": round(proc["VmRSS"] / 1024, 2), "hwm_mb": round(proc["VmHWM"] / 1024, 2),
        "anon_mb": round(proc["RssAnon"] / 1024, 2), "file_mb": round(proc["RssFile"] / 1024, 2),
        "threads": proc["Threads"], "threads_listed": len(status["threads"]),
        "thread_ids": {t["native_id"]: t["name"] for t in status["threads"]},
        "tids": [int(tid) for tid in os.listdir(f"/proc/{pid}/task")],
        "fds": fds,
        **{k: loop[k] for k in ("processed", "published", "skipped", "rate_limited", "seam_frames", "resets", "errors")},
        "no_frame": sum(v for k, v in invalid.items() if k in NO_FRAME_REASONS),
        "invalid": sum(invalid.values()), "reasons": dict(invalid),
        **{k: clients[k] for k in ("websocket", "connected_total", "conflated", "rejected")},
    }  # fmt: skip


@dataclass
class _Load:
    steady: list[_Receipts]
    slow: list[_Slow]
    rest: list[tuple[array, list[int]]]  # per poller: round trips (ms) and errors
    samples: list[dict[str, Any]]  # before the clients, at each sample time of the window, after the clients
    marks: list[list[int]]  # per window sample: each steady client's latency count so far
    window_s: float
    server_cpu_s: float
    bench_cpu_s: float
    thread_cpu_s: dict[str, float]
    warmed_s: float  # from the first sample to the window's start
    load_avg: tuple[tuple[float, float, float], tuple[float, float, float]]  # the machine's, at the window's ends


async def _rss_steady(pid: int) -> None:
    """Until the server's RSS stops climbing: the replay stand-in fills its history of decoded frames
    first (it once held 1024 of them, ~0.5 GB after 23 s), which is not the load's growth."""
    deadline = time.monotonic() + RSS_SETTLE_MAX_S
    rss = _proc_status(pid)["VmRSS"]
    while time.monotonic() < deadline:
        await asyncio.sleep(RSS_SETTLE_STEP_S)
        now = _proc_status(pid)["VmRSS"]
        if now - rss < RSS_SETTLE_KB:
            return
        rss = now
    log.warning("service_load: the server's RSS still grows after %g s of warm-up", RSS_SETTLE_MAX_S)


async def _load(base: str, pid: int, clients: int, slow: int, pollers: int, poll_hz: float, warmup_s: float,
                load_s: float, sample_s: float, settle_rss: bool) -> _Load:  # fmt: skip
    import httpx

    ws_url = base.replace("http://", "ws://", 1) + "/api/v1/stream"
    host, port = base.split("//", 1)[1].rstrip("/").rsplit(":", 1)
    if host != "127.0.0.1":
        raise RuntimeError(f"the load is for this machine only, not {host}")
    window, stop = _Window(), asyncio.Event()
    steady = [_Receipts() for _ in range(clients - slow)]
    slows = [_Slow() for _ in range(slow)]
    # Pollers in processes of their own, bounded by the longest the run can take; stopped at the end.
    longest_s = warmup_s + (RSS_SETTLE_MAX_S if settle_rss else 0.0) + load_s + 60.0
    samples: list[dict[str, Any]] = []
    marks: list[list[int]] = []
    t_origin = time.monotonic()
    async with contextlib.AsyncExitStack() as stack:
        # No keep-alive: 30 s between samples outlasts uvicorn's 5 s, and a request racing the
        # server's close of the idle connection fails.
        control = await stack.enter_async_context(httpx.AsyncClient(
            base_url=base, timeout=5.0, limits=httpx.Limits(max_keepalive_connections=0)))  # fmt: skip
        samples.append(await _sample(control, pid, t_origin))
        poller_procs = [start_poller(base, poll_hz, longest_s) for _ in range(pollers)]
        stack.callback(_kill, poller_procs)
        receivers = [asyncio.create_task(_steady(ws_url, window, sink)) for sink in steady]
        others = [asyncio.create_task(_slow_client(host, int(port), stop, s, warmup_s + load_s)) for s in slows]
        tasks = receivers + others
        try:
            await asyncio.sleep(warmup_s)
            for task in tasks:
                if task.done():
                    task.result()  # a client that could not connect: its error, now
            if settle_rss:
                await _rss_steady(pid)
            warmed_s = time.monotonic() - t_origin
            threads0 = thread_cpu_seconds(pid)
            cpu0, bench0, t0 = cpu_seconds(pid), time.process_time(), time.monotonic()
            load_avg0 = os.getloadavg()
            window.open = True
            samples.append(await _sample(control, pid, t_origin))
            marks.append([0] * len(steady))
            n = max(1, math.ceil(load_s / sample_s - 1e-9))
            for i in range(1, n + 1):
                await asyncio.sleep(max(0.0, t0 + min(i * sample_s, load_s) - time.monotonic()))
                if i == n:
                    window.open = False
                    cpu1, bench1, t1 = cpu_seconds(pid), time.process_time(), time.monotonic()
                    threads1 = thread_cpu_seconds(pid)
                    load_avg1 = os.getloadavg()
                marks.append([len(r.capture_ms) for r in steady])
                samples.append(await _sample(control, pid, t_origin))
                s = samples[-1]
                log.info("service_load: %.0f/%.0f s rss %.1f MB threads %d fds %d processed %d conflated %d "
                         "rejected %d", s["t_s"] - samples[1]["t_s"], load_s, s["rss_mb"], s["threads"], s["fds"],
                         s["processed"], s["conflated"], s["rejected"])  # fmt: skip
        finally:
            stop.set()
            for task in receivers:
                task.cancel()  # closes each socket with a close handshake, bounded by close_timeout
            done, pending = await asyncio.wait(tasks, timeout=SLOW_READ_TIMEOUT_S + 5.0)
            for task in pending:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        for task in done:
            if not task.cancelled() and task.exception() is not None:
                raise task.exception()  # type: ignore[misc]
        rest = [_window_polls(await asyncio.to_thread(poller_result, proc, 30.0, stop=True), t0, t1)
                for proc in poller_procs]  # fmt: skip
        # What the server holds once everyone left: a leak shows as descriptors or threads above the first sample.
        deadline = time.monotonic() + SETTLE_S
        while True:
            settled = await _sample(control, pid, t_origin)
            if (settled["websocket"] == 0 and settled["fds"] <= samples[0]["fds"]) or time.monotonic() > deadline:
                break
            await asyncio.sleep(0.2)
        samples.append(settled)
    return _Load(steady, slows, rest, samples, marks, t1 - t0, cpu1 - cpu0, bench1 - bench0,
                 _by_name(threads0, threads1, samples[1]["thread_ids"]), warmed_s,
                 (load_avg0, load_avg1))  # fmt: skip


def _kill(procs: list[Any]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _window_polls(polls: list[tuple[int, int, int]], t0: float, t1: float) -> tuple[array, list[int]]:
    """One poller's round trips (ms) and failures that started inside the window."""
    start_ns, end_ns = t0 * 1e9, t1 * 1e9
    inside = [(elapsed, status) for start, elapsed, status in polls if start_ns <= start < end_ns]
    return array("f", [elapsed / 1e6 for elapsed, status in inside if status == 200]), \
        [status for _, status in inside if status != 200]  # fmt: skip


def _by_name(before: dict[int, float], after: dict[int, float], names: dict[int, str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for tid, seconds in after.items():
        # Native threads Python does not list (the CNN runtime's, the C libraries') and any started late.
        name = names.get(tid, "unlisted")
        out[name] = out.get(name, 0.0) + seconds - before.get(tid, 0.0)
    return out


def _floats(arrays: list[array]) -> np.ndarray:
    parts = [np.frombuffer(a, dtype=np.float32) for a in arrays if len(a)]
    return np.concatenate(parts).astype(np.float64) if parts else np.empty(0)


def _p(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else math.nan


def _r(value: float, digits: int = 3) -> float:
    return round(float(value), digits)


def _slope_per_h(samples: list[dict[str, Any]], key: str) -> float:
    if len(samples) < 2:
        return math.nan
    t = np.asarray([s["t_s"] for s in samples]) / 3600.0
    return float(np.polyfit(t, np.asarray([s[key] for s in samples], dtype=float), 1)[0])


def _interval_p99(load: _Load) -> list[float]:
    """Each sample interval's latency p99 over the well-behaved clients: a soak's drift shows here."""
    out = []
    for lo, hi in itertools.pairwise(load.marks):
        part = _floats([r.capture_ms[a:b] for r, a, b in zip(load.steady, lo, hi, strict=True)])
        out.append(_r(_p(part, 99), 2))
    return out


def _results(load: _Load, prefix: str, poll_hz: float) -> list[BenchResult]:
    pre, post = load.samples[0], load.samples[-1]
    window = load.samples[1:-1]
    first, last = window[0], window[-1]
    span = last["t_s"] - first["t_s"]

    def delta(key: str) -> int:
        return int(last[key] - first[key])

    steady = load.steady
    lat = _floats([r.capture_ms for r in steady])
    delivery = _floats([r.delivery_ms for r in steady])
    processing = lat - delivery if lat.size == delivery.size else np.empty(0)
    per_client_p99 = [_p(np.frombuffer(r.capture_ms, dtype=np.float32), 99) for r in steady if len(r.capture_ms)]
    gaps_s = np.asarray([r.max_gap_ns / 1e9 for r in steady]) if steady else np.full(1, math.nan)
    closed = Counter(r.closed for r in steady if r.closed is not None)
    messages = sum(r.count for r in steady)
    missed = sum(r.missed for r in steady)
    ws_p50, ws_p99 = _p(lat, 50), _p(lat, 99)

    slow_closes: Counter[str] = Counter()
    for s in load.slow:
        slow_closes.update(s.closes)
    slow_age = _floats([s.age_ms for s in load.slow])
    conflated = delta("conflated")
    run_conflated = post["conflated"] - pre["conflated"]
    slow_rejected = post["rejected"] - pre["rejected"] - sum(closed.values())

    rest_all = _floats([sink for sink, _ in load.rest])
    rest_hz = [len(sink) / load.window_s for sink, _ in load.rest]
    rest_p99s = [_p(np.frombuffer(sink, dtype=np.float32), 99) for sink, _ in load.rest]
    rest_errors = sum(len(errors) for _, errors in load.rest)

    processed = delta("processed")
    rate_hz = processed / span if span > 0 else math.nan
    rss = [s["rss_mb"] for s in window]
    growth = last["rss_mb"] - first["rss_mb"]
    # Judged on the second half: the first shows the allocator and the connections' buffers
    # reaching their working set, which a fit over the whole window would extrapolate.
    slope = _slope_per_h(window[len(window) // 2 :], "rss_mb")
    threads = {(s["threads"], s["threads_listed"]) for s in window}
    names_changed = any(s["thread_ids"].values() and sorted(s["thread_ids"].values())
                        != sorted(first["thread_ids"].values()) for s in window)  # fmt: skip
    # Sockets the server holds beyond its clients: connections it closed but could not yet let go.
    held = [s["fds"] - pre["fds"] - s["websocket"] - len(load.rest) for s in window]
    mismatch = [s["published"] - s["processed"] - s["no_frame"] for s in load.samples]
    monotonic = all(b[k] >= a[k] for a, b in itertools.pairwise(load.samples)
                    for k in ("processed", "published", "conflated", "rejected", "connected_total"))  # fmt: skip
    cpu_pct = 100.0 * load.server_cpu_s / load.window_s
    threads_pct = {name.replace(" ", "_"): _r(100.0 * s / load.window_s, 1)
                   for name, s in sorted(load.thread_cpu_s.items(), key=lambda kv: -kv[1]) if s > 0}  # fmt: skip

    results = [
        BenchResult(
            f"{prefix}.capture_to_ws_ms", "ms", ws_p50, ws_p99, int(lat.size),
            f"p99 <= {LATENCY_P99_MS:g} ms over the well-behaved clients", bool(ws_p99 <= LATENCY_P99_MS),
            {"clients": len(steady), "messages": messages, "no_frame": sum(r.no_frame for r in steady),
             "p999_ms": _r(_p(lat, 99.9)), "max_ms": _r(float(lat.max()) if lat.size else math.nan),
             "worst_client_p99_ms": _r(max(per_client_p99, default=math.nan)),
             "capture_to_publish_p50_ms": _r(_p(processing, 50)), "capture_to_publish_p99_ms": _r(_p(processing, 99)),
             "publish_to_ws_p50_ms": _r(_p(delivery, 50)), "publish_to_ws_p99_ms": _r(_p(delivery, 99)),
             "interval_p99_ms": "/".join(f"{v:g}" for v in _interval_p99(load)), "ws_compression": "none"},
        ),
        BenchResult(
            f"{prefix}.ws_max_gap_s", "s", float(np.median(gaps_s)), float(np.max(gaps_s)), len(steady),
            f"no well-behaved client waits > {MAX_GAP_S:g} s for a message or is closed",
            bool(np.max(gaps_s) <= MAX_GAP_S and not closed),
            {"gaps_over": sum(r.gaps_over for r in steady), "closed": sum(closed.values()),
             "closed_codes": ",".join(f"{k}x{v}" for k, v in sorted(closed.items())) or "none",
             "missed_messages": missed, "per_client_min": min((r.count for r in steady), default=0),
             "per_client_max": max((r.count for r in steady), default=0), "published": delta("published")},
        ),
        # Over the whole run, not the window: a slow client is closed within seconds of its buffers
        # filling, during the warm-up, and hears of it only after reading through its backlog.
        BenchResult(
            f"{prefix}.slow_clients_closed", "closes", slow_rejected, slow_rejected, len(load.slow),
            f"slow clients conflated or closed (1013); RSS growth <= {RSS_GROWTH_MB:g} MB; closed connections "
            "held <= one per slow client",
            bool((slow_rejected > 0 or run_conflated > 0) and growth <= RSS_GROWTH_MB
                 and max(held, default=0) <= len(load.slow)),
            {"slow_clients": len(load.slow), "read_period_s": SLOW_READ_PERIOD_S, "rcvbuf": SLOW_RCVBUF,
             "server_sndbuf": SEND_BUFFER_BYTES, "send_timeout_s": SEND_TIMEOUT_S,
             "connections": sum(s.connections for s in load.slow),
             "closes_seen": ",".join(f"{k}x{v}" for k, v in sorted(slow_closes.items())) or "none",
             "rejected_window": delta("rejected"), "conflated_run": run_conflated, "conflated_window": conflated,
             "conflated_of_well_behaved_window": missed,
             "read": sum(s.messages for s in load.slow), "pings_answered": sum(s.pings for s in load.slow),
             "read_age_p50_ms": _r(_p(slow_age, 50), 1),
             "read_age_max_ms": _r(float(slow_age.max()) if slow_age.size else math.nan, 1),
             "held_sockets_max": max(held, default=0)},
        ),
        BenchResult(
            f"{prefix}.rest_estimate_ms", "ms", _p(rest_all, 50), _p(rest_all, 99), int(rest_all.size),
            f"p99 <= {REST_P99_MS:g} ms, each poller >= {REST_RATE_SHARE:.0%} of {poll_hz:g} Hz, no errors",
            bool(_p(rest_all, 99) <= REST_P99_MS and rest_errors == 0
                 and all(hz >= REST_RATE_SHARE * poll_hz for hz in rest_hz)),
            {"pollers": len(load.rest), "poll_hz": poll_hz, "achieved_hz": "/".join(f"{hz:.1f}" for hz in rest_hz),
             "poller_p99_ms": "/".join(f"{v:.2f}" for v in rest_p99s), "max_ms": _r(float(rest_all.max())
                                                                                    if rest_all.size else math.nan),
             "errors": rest_errors},
        ),
        BenchResult(
            f"{prefix}.loop_rate_hz", "Hz", rate_hz, rate_hz, processed,
            f">= {LOOP_RATE_HZ:g} Hz, no frame skipped or rate-limited, no loop error",
            bool(rate_hz >= LOOP_RATE_HZ and delta("skipped") == 0 and delta("rate_limited") == 0
                 and delta("errors") == 0),
            {"expected": _r(FPS * span, 1), "skipped": delta("skipped"), "rate_limited": delta("rate_limited"),
             "seam_frames": delta("seam_frames"), "resets": delta("resets"), "errors": delta("errors"),
             "max_rate_hz": MAX_RATE_HZ, "interval_hz": "/".join(
                 f"{(b['processed'] - a['processed']) / (b['t_s'] - a['t_s']):.1f}"
                 for a, b in itertools.pairwise(window))},
        ),
        BenchResult(
            f"{prefix}.rss_growth_mb", "MB", growth, growth, len(window),
            f"<= {RSS_GROWTH_MB:g} MB from the start of the window to its end", bool(growth <= RSS_GROWTH_MB),
            {"rss_start_mb": first["rss_mb"], "rss_end_mb": last["rss_mb"], "rss_max_mb": max(rss),
             "rss_before_clients_mb": pre["rss_mb"], "rss_after_clients_mb": post["rss_mb"],
             "hwm_mb": last["hwm_mb"], "anon_growth_mb": _r(last["anon_mb"] - first["anon_mb"], 2),
             "file_growth_mb": _r(last["file_mb"] - first["file_mb"], 2),
             "rss_series_mb": "/".join(f"{v:.1f}" for v in rss)},
        ),
        BenchResult(
            f"{prefix}.rss_slope_mb_per_h", "MB/h", slope, slope, len(window),
            f"<= {RSS_SLOPE_MB_PER_H:g} MB/h (least squares over the window's second half; judged on soaks of "
            f">= {SLOPE_MIN_WINDOW_S / 60:g} min)",
            # Minutes of samples extrapolated to an hour say more about the allocator's warm-up than a leak.
            bool(slope <= RSS_SLOPE_MB_PER_H) if load.window_s >= SLOPE_MIN_WINDOW_S else None,
            {"whole_window_mb_per_h": _r(_slope_per_h(window, "rss_mb"), 2),
             "sample_s": _r(span / max(1, len(window) - 1), 1), "window_s": _r(load.window_s, 1)},
        ),
        BenchResult(
            f"{prefix}.threads", "threads", last["threads"] - first["threads"],
            max(t for t, _ in threads) - min(t for t, _ in threads), len(window),
            "constant over the window, no more once the clients left; descriptors back to before the clients",
            # Not compared with before the clients: a native thread that Python does not list starts
            # within a second of /readyz, whoever is connected.
            bool(len(threads) == 1 and not names_changed and post["threads"] <= first["threads"]
                 and post["fds"] <= pre["fds"]),
            {"threads_before": first["threads"], "threads_after": last["threads"],
             "listed_before": first["threads_listed"], "listed_after": last["threads_listed"],
             "threads_before_clients": pre["threads"], "threads_after_clients": post["threads"],
             "fds_before_clients": pre["fds"], "fds_start": first["fds"], "fds_end": last["fds"],
             "fds_after_clients": post["fds"], "websocket_after_clients": post["websocket"],
             # Threads that Python does not list: the CNN runtime's and the C libraries'.
             "unlisted": sum(tid not in last["thread_ids"] for tid in last["tids"])},
        ),
        BenchResult(
            f"{prefix}.counters", "messages", max(map(abs, mismatch)), max(map(abs, mismatch)), len(load.samples),
            "published == processed + no-frame messages (+-1 in flight) at every sample; counters never decrease",
            bool(max(map(abs, mismatch)) <= 1 and monotonic),
            {"published": delta("published"), "processed": processed, "no_frame": delta("no_frame"),
             "invalid": delta("invalid"), "connected_total": delta("connected_total"), "monotonic": str(monotonic),
             "reasons": ",".join(f"{k}x{v - first['reasons'].get(k, 0)}" for k, v in sorted(last["reasons"].items())
                                 if v > first["reasons"].get(k, 0)) or "none"},
        ),
        BenchResult(
            f"{prefix}.cpu_percent_of_one_core", "%", cpu_pct, cpu_pct, 1, "reported, no target", None,
            {"window_s": _r(load.window_s, 1), **{f"thread_{k}_pct": v for k, v in threads_pct.items()},
             "bench_process_cpu_pct": _r(100.0 * load.bench_cpu_s / load.window_s, 1),
             "load_avg_start": "/".join(f"{v:.2f}" for v in load.load_avg[0]),
             "load_avg_end": "/".join(f"{v:.2f}" for v in load.load_avg[1]), "cores": os.cpu_count() or 0},
        ),
    ]  # fmt: skip
    return results


@dataclass
class LoadRun:
    results: list[BenchResult]
    server_pid: int
    server_returncode: int | None
    samples: list[dict[str, Any]]
    details: dict[str, Any] = field(default_factory=dict)


def measure(load_s: float, *, warmup_s: float = 5.0, clients: int = CLIENTS, slow: int = SLOW_CLIENTS,
            pollers: int = POLLERS, poll_hz: float = POLL_HZ, sample_s: float = SAMPLE_S, walk_s: float = WALK_S,
            prefix: str = "service_load", settle_rss: bool = True) -> LoadRun:  # fmt: skip
    """Renders the walk, serves it in a loop and loads the server for `load_s` after `warmup_s`; the
    server is gone and the temporary files removed when this returns or raises."""
    if not 0 <= slow <= clients:
        raise UsageError(f"{slow} slow clients out of {clients}")
    load_avg_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="efrs-bench-service-load-") as tmp:
        # On uvloop, as uvicorn serves: this process's event-loop time is in every receipt stamp.
        # Priority raised after the server started, so the server does not inherit it.
        with served_walk(Path(tmp), walk_s) as served, raised_priority() as prioritised:
            load = run_async(asyncio.wait_for(
                _load(served.base, served.proc.pid, clients, slow, pollers, poll_hz, warmup_s, load_s, sample_s,
                      settle_rss),
                warmup_s + RSS_SETTLE_MAX_S + load_s + SLOW_READ_TIMEOUT_S + SETTLE_S + 60.0))  # fmt: skip
        server_log = served.stderr_path.read_text(errors="replace")
    results = _results(load, prefix, poll_hz)
    for result in results:
        result.extra["client_priority"] = priority_note(prioritised)
    details = {"frames": served.frames, "walk_s": walk_s, "load_s": load_s, "warmup_s": round(load.warmed_s, 1), "clients": clients,
               "slow": slow, "pollers": pollers, "poll_hz": poll_hz, "load_avg_before": load_avg_before,
               "load_avg_after": os.getloadavg(), "server_warnings": [
                   line for line in server_log.splitlines() if " WARNING " in line or " ERROR " in line][:50]}  # fmt: skip
    return LoadRun(results, served.proc.pid, served.proc.returncode, load.samples, details)


def soak_seconds() -> float:
    raw = os.environ.get(SOAK_ENV, "").strip()
    if not raw:
        return 0.0
    try:
        value = float(raw)
    except ValueError:
        raise UsageError(f"{SOAK_ENV}={raw!r}: seconds expected") from None
    if not 0 < value <= 6 * 3600:
        raise UsageError(f"{SOAK_ENV}={raw!r}: between 0 and 21600 s")
    return value


def run(quick: bool) -> list[BenchResult]:
    soak_s = soak_seconds()
    if soak_s:
        return measure(soak_s, sample_s=SAMPLE_S, prefix="service_load.soak").results
    return measure(QUICK_S if quick else FULL_S, sample_s=5.0 if quick else SAMPLE_S).results
