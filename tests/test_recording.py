"""Recording round trip, recovery of cut-off files, rejection of non-recordings."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from drivers.types import DepthFrame, ImuSample
from efrs_service.benchmarks.recording import synthetic_frame
from efrs_service.recording import RecordingError, RecordingReader, RecordingWriter, quantise

OFFSET = 1_700_000_000 * 10**9


def _imu(i: int) -> ImuSample:
    a = 0.01 * i
    return ImuSample(
        device_time_ns=5_000_000 * i + 123,
        host_time_ns=1_000_000_000 + 5_000_000 * i + 2_000_000,
        quaternion=(float(np.cos(a)), float(np.sin(a)) / 3.0, 0.1 / 3.0, 1e-17),
        acceleration=(0.1 * i, -9.80665, 1.0 / 3.0) if i % 2 else None,
        rate_of_turn=(3.49, -0.0, 1e-300),
        packet_counter=i % 65536,
    )


@dataclass(frozen=True)
class _FakeEstimate:
    sequence: int
    frame_host_time_ns: int
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"sequence": self.sequence, "frame_host_time_ns": self.frame_host_time_ns, "valid": True,
                "probabilities": [0.1, 0.9], **self.extra}


@pytest.fixture
def frames() -> list[DepthFrame]:
    rng = np.random.default_rng(7)
    return [synthetic_frame(i, rng) for i in range(12)]


def _write(path: Path, frames: list[DepthFrame], imu_per_frame: int = 4, **kw) -> None:
    with RecordingWriter(path, unix_offset_ns=OFFSET, source="test", **kw) as w:
        for i, f in enumerate(frames):
            for k in range(imu_per_frame):
                w.write_imu(_imu(i * imu_per_frame + k))
            w.write_depth(f)
            w.write_truth({"terrain": "level_ground", "slope_deg": 0.5 * i}, f.host_time_ns)
            w.write_estimate(_FakeEstimate(f.sequence, f.host_time_ns))


def test_round_trip_is_bit_exact_after_quantisation(tmp_path: Path, frames: list[DepthFrame]) -> None:
    path = tmp_path / "r.mcap"
    _write(path, frames, sensors={"camera": {"id": "0005-4804"}}, config={"sync": {"method": "slerp"}},
           walk={"scenario": "x", "transitions": [[1.5, "level_ground", "up_stairs"]]})
    with RecordingReader(path) as r:
        assert not r.recovered
        got = list(r.frames())
        imu = list(r.imu_samples())
        truths = list(r.truths())
        estimates = list(r.estimates())
        assert r.metadata()["efrs.sensors"] == {"camera": {"id": "0005-4804"}}
        assert r.metadata()["efrs.config"] == {"sync": {"method": "slerp"}}
        assert r.transitions() == [[1.5, "level_ground", "up_stairs"]]
        assert r.metadata()["efrs.recording"]["source"] == "test"
    assert len(got) == len(frames)
    for g, f in zip(got, frames, strict=True):
        q = quantise(f)
        assert g.points.dtype == np.float32 and g.points.shape == f.points.shape
        assert np.array_equal(g.points, q.points)
        assert np.array_equal(g.confidence, f.confidence)
        assert (g.device_time_ns, g.host_time_ns, g.sequence) == (f.device_time_ns, f.host_time_ns, f.sequence)
        # Within half a millimetre of the original, plus float32 rounding of metres.
        assert np.abs(g.points - f.points).max() <= 0.0005 + 1e-6
    assert imu == [_imu(i) for i in range(len(frames) * 4)]
    assert [t["slope_deg"] for t in truths] == [0.5 * i for i in range(len(frames))]
    assert set(truths[0]) == {"terrain", "slope_deg"}
    with RecordingReader(path) as r:
        first = next(r.messages(["truth"]))
    assert first.host_time_ns == frames[0].host_time_ns and first.value == truths[0]
    assert [e["sequence"] for e in estimates] == [f.sequence for f in frames]
    assert estimates[0]["probabilities"] == [0.1, 0.9]


def test_quantised_frame_survives_a_second_round_trip(tmp_path: Path, frames: list[DepthFrame]) -> None:
    q = [quantise(f) for f in frames[:3]]
    _write(tmp_path / "q.mcap", q, imu_per_frame=0)
    with RecordingReader(tmp_path / "q.mcap") as r:
        for g, f in zip(r.frames(), q, strict=True):
            assert np.array_equal(g.points, f.points)


def test_lossless_whatever_the_ray_table_and_at_the_range_limits(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    h, w = 5, 7
    pts = np.stack([rng.uniform(-32.7, 32.7, (h, w)), rng.uniform(-32.7, 32.7, (h, w)),
                    rng.uniform(0.0, 65.5, (h, w))], axis=-1).astype(np.float32)
    pts[0, 0] = (-32.768, 32.767, 65.535)
    conf = rng.integers(0, 256, (h, w)).astype(np.uint8)
    pts[conf == 0] = 0.0
    frame = DepthFrame(1, 2, pts, conf, 3)
    path = tmp_path / "edge.mcap"
    with RecordingWriter(path, unix_offset_ns=OFFSET, rays=np.full((2, h, w), 7.5, np.float32)) as wr:
        wr.write_depth(frame)
    with RecordingReader(path) as r:
        (got,) = list(r.frames())
    assert np.array_equal(got.points, quantise(frame).points)
    assert np.array_equal(got.confidence, conf)


def test_frame_size_change_writes_a_new_ray_table(tmp_path: Path, frames: list[DepthFrame]) -> None:
    mid = (frames[0].host_time_ns + frames[1].host_time_ns) // 2
    small = DepthFrame(mid, mid, frames[0].points[::2, ::2].copy(), frames[0].confidence[::2, ::2].copy())
    path = tmp_path / "sizes.mcap"
    with RecordingWriter(path, unix_offset_ns=OFFSET) as w:
        w.write_depth(frames[0])
        w.write_depth(small)
        w.write_depth(frames[1])
    with RecordingReader(path) as r:
        shapes = [f.shape for f in r.frames()]
    assert shapes == [(171, 224), (86, 112), (171, 224)]


def test_messages_are_in_time_order_and_seekable(tmp_path: Path, frames: list[DepthFrame]) -> None:
    path = tmp_path / "order.mcap"
    with RecordingWriter(path, unix_offset_ns=OFFSET) as w:
        # Written out of order, as two threads might.
        for f in reversed(frames):
            w.write_depth(f)
        for i in range(40):
            w.write_imu(_imu(i))
    with RecordingReader(path) as r:
        times = [m.host_time_ns for m in r.messages()]
        assert times == sorted(times) and len(times) == len(frames) + 40
        lo, hi = frames[3].host_time_ns, frames[6].host_time_ns
        window = list(r.messages(["depth"], start_ns=lo, end_ns=hi))
        assert [m.value.sequence for m in window] == [3, 4, 5]
        assert r.frame_at(frames[8].host_time_ns + 1).sequence == 8
        assert r.frame_at(frames[0].host_time_ns - 1) is None
        assert r.time_range_ns() == (min(times), max(times))
        with pytest.raises(ValueError, match="unknown message kinds"):
            list(r.messages(["lidar"]))


def test_truncated_file_is_recovered_with_a_warning(
    tmp_path: Path, frames: list[DepthFrame], caplog: pytest.LogCaptureFixture
) -> None:
    rng = np.random.default_rng(3)
    many = [synthetic_frame(i, rng) for i in range(60)]  # 1.3 s at 45 fps
    full = tmp_path / "full.mcap"
    _write(full, many, imu_per_frame=2)
    data = full.read_bytes()
    last_written = many[-1].host_time_ns
    for cut in (len(data) - 10, int(len(data) * 0.8), int(len(data) * 0.6) + 1):
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        caplog.clear()
        with caplog.at_level(logging.WARNING), RecordingReader(cut_path) as r:
            got = list(r.frames())
            assert r.recovered and r.damage
            imu = list(r.imu_samples())
        assert any("not closed properly" in rec.getMessage() for rec in caplog.records)
        assert got, "nothing recovered"
        for g in got:
            assert np.array_equal(g.points, quantise(many[g.sequence]).points)
        assert [g.sequence for g in got] == list(range(len(got)))
        assert imu == [_imu(i) for i in range(len(imu))]
        if cut == len(data) - 10:  # only the summary is lost
            assert len(got) == len(many)
        else:
            # Everything up to the last closed chunk: within a second of what was cut.
            cut_time = (len(data[:cut]) / len(data)) * (last_written - many[0].host_time_ns)
            assert got[-1].host_time_ns - many[0].host_time_ns >= cut_time - 1.0e9


_KILL_SCRIPT = """
import sys, time
import numpy as np
from efrs_service.benchmarks.recording import synthetic_frame
from efrs_service.recording import RecordingWriter
rng = np.random.default_rng(0)
with RecordingWriter(sys.argv[1]) as w:
    i = 0
    t0 = time.monotonic_ns()
    while True:
        f = synthetic_frame(i, rng, host_offset_ns=0)
        f = type(f)(f.device_time_ns, time.monotonic_ns(), f.points, f.confidence, i)
        w.write_depth(f)
        print(i, f.host_time_ns, flush=True)
        i += 1
        time.sleep(max(0.0, (t0 + i * 22_222_222 - time.monotonic_ns()) / 1e9))
"""


def test_kill_9_while_recording_loses_under_a_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(path)], stdout=subprocess.PIPE, text=True)
    last: list[str] = []
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            line = proc.stdout.readline() if proc.stdout else ""
            if not line:
                break
            last = line.split()
            if int(last[0]) >= 80:  # ~1.8 s of frames
                break
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=10)
        if proc.stdout:
            proc.stdout.close()
    assert last and int(last[0]) >= 80, "writer subprocess did not get going"
    with RecordingReader(path) as r:
        got = list(r.frames())
        assert r.recovered
    assert got
    lost_s = (int(last[1]) - got[-1].host_time_ns) / 1e9
    assert lost_s < 1.0, f"kill -9 lost {lost_s:.2f} s"


def test_non_recordings_are_rejected_clearly(tmp_path: Path) -> None:
    text = tmp_path / "notes.txt"
    text.write_text("hello, not a recording\n")
    with pytest.raises(RecordingError, match=r"notes\.txt is not an EFRS recording: not an MCAP file"):
        RecordingReader(text)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="is not an EFRS recording: the file is empty"):
        RecordingReader(empty)
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        cid = w.register_channel("/chatter", "json", 0)
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    with pytest.raises(RecordingError, match="profile is 'ros2'"):
        RecordingReader(other)
    with pytest.raises(RecordingError, match="cannot open recording"):
        RecordingReader(tmp_path / "missing.mcap")
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + os.urandom(500))
    with pytest.raises(RecordingError, match="is not an EFRS recording"):
        RecordingReader(garbage)


def test_bad_frames_are_refused_by_name(tmp_path: Path, frames: list[DepthFrame]) -> None:
    f = frames[0]
    nan = f.points.copy()
    nan[80, 100, 0] = np.nan
    far = f.points.copy()
    far[80, 100, 2] = 70.0
    with RecordingWriter(tmp_path / "bad.mcap", unix_offset_ns=OFFSET) as w:
        with pytest.raises(ValueError, match="non-finite xyz at valid pixels"):
            w.write_depth(DepthFrame(0, 0, nan, f.confidence))
        with pytest.raises(ValueError, match="z must lie in"):
            w.write_depth(DepthFrame(0, 0, far, f.confidence))
        with pytest.raises(ValueError, match="confidence shape"):
            w.write_depth(DepthFrame(0, 0, f.points, f.confidence[:10]))
        with pytest.raises(ValueError, match="frame_host_time_ns"):
            w.write_estimate({"valid": False})
        # An invalid pixel's NaN is not data: it reads back as 0.
        holes = f.points.copy()
        holes[f.confidence == 0] = np.nan
        w.write_depth(DepthFrame(5, 5, holes, f.confidence, 1))
    with RecordingReader(tmp_path / "bad.mcap") as r:
        (got,) = list(r.frames())
    assert np.all(got.points[f.confidence == 0] == 0.0)
    w.close()  # idempotent
    with pytest.raises(RuntimeError, match="not open"):
        w.write_imu(_imu(0))


def test_sensor_stream_is_in_receipt_order_imu_first_on_ties(tmp_path: Path, frames: list[DepthFrame]) -> None:
    path = tmp_path / "ties.mcap"
    f = frames[0]
    tie = ImuSample(7, f.host_time_ns, (1.0, 0.0, 0.0, 0.0))
    later = ImuSample(8, f.host_time_ns + 1, (1.0, 0.0, 0.0, 0.0))
    with RecordingWriter(path, unix_offset_ns=OFFSET) as w:
        w.write_depth(f)  # written before the IMU sample received at the same instant
        w.write_imu(tie)
        w.write_imu(later)
    with RecordingReader(path) as r:
        items = list(r.sensor_stream())
    assert [type(i).__name__ for i in items] == ["ImuSample", "DepthFrame", "ImuSample"]
    assert items[0] == tie and items[2] == later
