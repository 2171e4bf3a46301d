"""`efrs record`: simulated and replayed sources, clean stops, clear refusals."""

from __future__ import annotations

from pathlib import Path

import pytest

from efrs_service.cli import main
from efrs_service.recording import RecordingReader
from fakes import replay
from fakes.make_recordings import RECORDINGS_DIR, WALKS

BUNDLED = RECORDINGS_DIR / WALKS[1].file


def test_record_a_simulated_walk(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sim.mcap"
    assert main(["record", "--out", str(out), "--source", "simulated", "--duration", "1.0", "--fast"]) == 0
    err = capsys.readouterr().err
    assert "recording sim.mcap:" in err and "fps" in err and "MB" in err
    with RecordingReader(out) as r:
        assert not r.recovered
        frames = list(r.frames())
        assert 20 <= len(frames) <= 26  # 25 fps indoors
        assert len(r.truths()) == len(frames)
        assert len(list(r.imu_samples())) >= 90
        # Each frame's estimate, after it, from the real pipeline: what Foxglove plots beside the cloud.
        estimates = r.estimates()
        assert [e["frame_host_time_ns"] for e in estimates] == [f.host_time_ns for f in frames]
        assert sum(e["valid"] for e in estimates) >= len(frames) - 3
        assert {e["filtered_class"] for e in estimates if e["valid"]} <= {"level_ground", "up_stairs", "unknown"}
        meta = r.metadata()
        assert meta["efrs.recording"]["source"] == "simulated"
        assert meta["efrs.config"]["pipeline"]["sync"]["method"] in ("latest", "slerp")
        assert meta["efrs.summary"]["/efrs/depth"] == len(frames)
    assert f"recorded {len(frames)} frames" in err


def test_record_from_the_replay_fakes_keeps_every_imu_sample(tmp_path: Path) -> None:
    out = tmp_path / "replayed.mcap"
    assert main(["record", "--out", str(out), "--source", "replay", "--replay", str(BUNDLED), "--duration", "0.8"]) == 0
    with RecordingReader(out) as r:
        frames = list(r.frames())
        imu = list(r.imu_samples())
    assert 8 <= len(frames) <= 14  # 15 fps outdoors, paced in real time
    counters = [s.packet_counter for s in imu]
    assert len(imu) >= 60 and counters == list(range(counters[0], counters[0] + len(counters)))


def test_a_failing_pipeline_costs_estimates_never_the_recording(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                caplog: pytest.LogCaptureFixture) -> None:  # fmt: skip
    from efrs_service.perception.step import PerceptionStep

    def broken(self, frame):
        raise RuntimeError("a pipeline bug")

    monkeypatch.setattr(PerceptionStep, "process", broken)
    out = tmp_path / "kept.mcap"
    assert main(["record", "--out", str(out), "--source", "simulated", "--duration", "0.5", "--fast"]) == 0
    with RecordingReader(out) as r:
        assert len(list(r.frames())) >= 10 and r.estimates() == [] and len(r.truths()) >= 10
    assert "no estimate recorded (the pipeline failed, 1 so far: a pipeline bug)" in caplog.text


def test_record_no_estimates_no_viewable_records_the_sensors_only(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    def topics(path: Path) -> set[str]:
        with open(path, "rb") as f:
            return {c.topic for c in make_reader(f).get_summary().channels.values()}

    out, viewable = tmp_path / "raw.mcap", tmp_path / "viewable.mcap"
    assert main(["record", "--out", str(out), "--source", "simulated", "--duration", "0.5", "--fast",
                 "--no-estimates", "--no-viewable"]) == 0  # fmt: skip
    with RecordingReader(out) as r:
        assert len(list(r.frames())) >= 10 and r.estimates() == []
    assert not any(t.startswith("/efrs/foxglove/") for t in topics(out))
    assert main(["record", "--out", str(viewable), "--source", "simulated", "--duration", "0.5", "--fast"]) == 0
    assert {t for t in topics(viewable) if t.startswith("/efrs/foxglove/")} == {
        "/efrs/foxglove/tf", "/efrs/foxglove/depth", "/efrs/foxglove/cloud", "/efrs/foxglove/slab",
        "/efrs/foxglove/cnn_image"}  # fmt: skip


def test_ctrl_c_closes_the_recording_properly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_open = replay.open_replay

    def interrupted(path, timing="realtime", speed=1.0, loop=False):
        camera, imu = real_open(path, timing="fast")
        wait_next = camera.wait_next
        calls = {"n": 0}

        def wait_then_interrupt(timeout_s: float):
            calls["n"] += 1
            if calls["n"] > 5:
                raise KeyboardInterrupt
            return wait_next(timeout_s)

        camera.wait_next = wait_then_interrupt  # type: ignore[method-assign]
        return camera, imu

    monkeypatch.setattr(replay, "open_replay", interrupted)
    out = tmp_path / "stopped.mcap"
    assert main(["record", "--out", str(out), "--source", "replay", "--replay", str(BUNDLED)]) == 0
    with RecordingReader(out) as r:
        assert not r.recovered  # finished with a summary, not cut off
        assert 1 <= len(list(r.frames())) <= 5


def test_record_refuses_what_it_cannot_do(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"keep me")
    assert main(["record", "--out", str(existing), "--duration", "1"]) == 2
    assert "exists; pass --force" in capsys.readouterr().err
    assert existing.read_bytes() == b"keep me"
    assert main(["record", "--out", str(tmp_path / "x.mcap"), "--duration", "0"]) == 2
    assert main(["record", "--out", str(tmp_path / "no" / "x.mcap"), "--duration", "1"]) == 2
    assert "is not a directory" in capsys.readouterr().err
    simulated_config = tmp_path / "simulated.yaml"
    simulated_config.write_text("source:\n  kind: simulated\n")
    assert main(["--config", str(simulated_config), "record", "--out", str(tmp_path / "r.mcap"), "--source", "replay"]) == 2
    assert "needs --replay FILE" in capsys.readouterr().err
    # No SDK and no serial device here: the live sensors cannot start, and no file is left.
    live = tmp_path / "live.mcap"
    assert main(["record", "--out", str(live), "--source", "live", "--duration", "1"]) == 1
    assert "cannot start the live sensors" in capsys.readouterr().err
    assert not live.exists()
