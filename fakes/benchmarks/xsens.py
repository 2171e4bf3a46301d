"""Xsens driver: MTData2 decoder throughput, and last-byte-to-slot latency over a pty."""

from __future__ import annotations

import time

import numpy as np

from drivers.xsens.device import XsensImu, orientation_enu
from drivers.xsens.framing import FrameSplitter, build_frame
from drivers.xsens.mtdata2 import decode_mtdata2, encode_mtdata2
from efrs_service.benchmarks.timing import BenchResult
from fakes.xsens import MtiEmulator

THROUGHPUT_TARGET = 50_000.0
LATENCY_P99_TARGET_MS = 2.0


def _stream(n: int) -> bytes:
    """The driver's default output set (PacketCounter, SampleTimeFine, Quaternion, Acc, RateOfTurn)."""
    frames = []
    for k in range(n):
        payload = encode_mtdata2(
            [(0x1020, k & 0xFFFF), (0x1060, 100 * k), (0x2010, (0.7071, 0.0, 0.0, 0.7071)),
             (0x4020, (0.1, -0.2, 9.81)), (0x8020, (0.01, 0.02, -0.03))]
        )  # fmt: skip
        frames.append(build_frame(0x36, payload))
    return b"".join(frames)


def _throughput(quick: bool) -> list[BenchResult]:
    n = 20_000
    stream = _stream(n)
    chunks = [stream[i : i + 4096] for i in range(0, len(stream), 4096)]
    repeats = 3 if quick else 15
    split_decode, decode_only = [], []
    for _ in range(repeats):
        splitter = FrameSplitter()
        t0 = time.perf_counter()
        count = 0
        payloads = []
        for chunk in chunks:
            for frame in splitter.feed(chunk):
                packet = decode_mtdata2(frame.data)
                orientation_enu(packet)
                payloads.append(frame.data)
                count += 1
        split_decode.append(count / (time.perf_counter() - t0))
        assert count == n, f"splitter found {count} of {n} frames"
        t0 = time.perf_counter()
        for data in payloads:
            decode_mtdata2(data)
        decode_only.append(n / (time.perf_counter() - t0))
    rates = np.asarray(split_decode)
    worst = float(np.percentile(rates, 1))
    return [
        BenchResult(
            "xsens.split_decode_throughput", "msg/s", float(np.median(rates)), worst, repeats * n,
            target=f">= {THROUGHPUT_TARGET:g} msg/s (p99 column = slowest 1% of runs)",
            passed=worst >= THROUGHPUT_TARGET,
            extra={"decode_only_median_msg_s": round(float(np.median(decode_only)))},
        )
    ]  # fmt: skip


def _latency(quick: bool) -> list[BenchResult]:
    """Emulator writes MTData2 at 100 Hz into a pty; time from its last byte to the sample in the slot."""
    wanted = 200 if quick else 1000
    published: dict[int, int] = {}
    with MtiEmulator() as emulator, XsensImu(emulator.port) as imu:
        original = imu._publish

        def timed_publish(sample) -> None:  # type: ignore[no-untyped-def]
            original(sample)
            published[sample.packet_counter] = time.monotonic_ns()

        imu._publish = timed_publish  # type: ignore[method-assign]
        imu.wait_next(1.0)
        start_ns = time.monotonic_ns()
        deadline = time.monotonic() + wanted / 100.0 * 2 + 5.0
        while len(published) < wanted + 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        sent = [p for p in emulator.sent if p.intact and p.write_ns >= start_ns]
    lat = [(published[p.packet_counter] - p.write_ns) / 1e6 for p in sent if p.packet_counter in published]
    lat_ms = np.asarray(lat[:wanted])
    p99 = float(np.percentile(lat_ms, 99))
    return [
        BenchResult(
            "xsens.last_byte_to_slot_latency", "ms", float(np.median(lat_ms)), p99, len(lat_ms),
            target=f"p99 <= {LATENCY_P99_TARGET_MS:g} ms", passed=p99 <= LATENCY_P99_TARGET_MS,
            extra={"max_ms": round(float(lat_ms.max()), 3), "lost": len(sent) - len(lat)},
        )
    ]  # fmt: skip


def run(quick: bool) -> list[BenchResult]:
    return _throughput(quick) + _latency(quick)
