"""A recording replays the pipeline exactly: `efrs process FILE.mcap` equals the pipeline fed
directly, for a fresh simulated walk and for the bundled sample recordings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivers.types import DepthFrame, ImuSample
from efrs_service.config import PipelineConfig, load_config
from efrs_service.offline.inputs import merge_by_host_time, open_input
from efrs_service.offline.stream import run_stream
from efrs_service.perception.pipeline import Pipeline
from efrs_service.recording import RecordingReader, RecordingWriter, quantise
from efrs_service.sensing.sync import Synchroniser
from efrs_service.simulation.walk import FrameTruth, Transition, WalkPlan, scenario
from fakes.make_recordings import MAX_TOTAL_BYTES, RECORDINGS_DIR, WALKS

ROOT = Path(__file__).resolve().parent.parent


def _stub_classifier(image: np.ndarray) -> np.ndarray:
    """Deterministic and sensitive to every band of the image, so any difference in the
    points reaching it changes the probabilities."""
    bands = np.array_split(np.asarray(image, dtype=np.float64), 5, axis=0)
    score = np.array([b.sum() for b in bands]) + 1e-3
    return (score / score.sum()).astype(np.float32)


def _direct(frames: list[DepthFrame], imu: list[ImuSample], config: PipelineConfig) -> list[dict]:
    pipeline = Pipeline(config, classifier=_stub_classifier)
    sync = Synchroniser(config.sync)
    out = []
    for item in merge_by_host_time(frames, imu):
        if isinstance(item, DepthFrame):
            out.append(pipeline.process(item, sync.pair(item)).to_dict())
        else:
            sync.add_imu(item)
    return out


def _via_recording(path: Path, config: PipelineConfig) -> list[dict]:
    pipeline = Pipeline(config, classifier=_stub_classifier)
    return [e.to_dict() for e in run_stream(open_input(path), config, pipeline=pipeline)]


def _strip(estimates: list[dict]) -> list[dict]:
    return [{k: v for k, v in e.items() if k != "timings_ms"} for e in estimates]


def test_recorded_walk_gives_the_estimates_of_the_walk_fed_directly(tmp_path: Path) -> None:
    plan = WalkPlan(scenario("level_stairs_up_level_ramp_down", np.random.default_rng(3)), 3, duration_s=2.5)
    frames: list[DepthFrame] = []
    imu: list[ImuSample] = []
    path = tmp_path / "walk.mcap"
    with RecordingWriter(path, walk={"transitions": [t.to_dict() for t in plan.transitions]}) as w:
        for step in plan.steps():
            for s in step.imu:
                w.write_imu(s)
            imu.extend(step.imu)
            w.write_depth(step.frame)
            w.write_truth(step.truth.to_dict(), step.frame.host_time_ns)
            frames.append(step.frame)
    config = PipelineConfig()
    direct = _strip(_direct([quantise(f) for f in frames], imu, config))
    recorded = _strip(_via_recording(path, config))
    assert len(recorded) == len(frames) > 50
    assert sum(e["valid"] for e in recorded) > len(frames) // 2, "the walk should mostly give valid estimates"
    assert recorded == direct
    stream = open_input(path)
    assert len(stream.truths) == len(frames)


@pytest.mark.parametrize("walk", WALKS, ids=lambda w: w.file)
def test_bundled_recording_processes_like_its_frames_fed_directly(walk) -> None:
    path = RECORDINGS_DIR / walk.file
    assert path.is_file(), f"{path} missing: run python -m fakes.make_recordings"
    with RecordingReader(path) as r:
        assert not r.recovered
        frames, imu = list(r.frames()), list(r.imu_samples())
        truths, transitions = r.truths(), r.transitions()
        assert r.metadata()["efrs.walk"]["description"] == walk.description
    assert len(truths) == len(frames)
    duration_s = (frames[-1].host_time_ns - frames[0].host_time_ns) / 1e9
    assert len(imu) >= 0.95 * 100.0 * duration_s  # 100 Hz, none lost
    labels = {FrameTruth.from_dict(t).label for t in truths}
    assert Transition.from_dict(transitions[0]).to_class.label in ("up_stairs", "up_ramp")
    assert len(labels) >= 3
    assert [t["to_class"] for t in transitions][-1] == "level_ground" and len(transitions) == 4
    config = PipelineConfig()
    assert _strip(_via_recording(path, config)) == _strip(_direct(frames, imu, config))


def test_bundled_recordings_stay_small() -> None:
    sizes = {p.name: p.stat().st_size for p in RECORDINGS_DIR.glob("*.mcap")}
    assert set(sizes) == {w.file for w in WALKS}
    assert sum(sizes.values()) <= MAX_TOTAL_BYTES


def test_efrs_process_cli_on_a_bundled_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = load_config()
    model = ROOT / config.pipeline.classifier.model
    # The model ships in models/; a checkout without it is broken, not a reason to skip.
    assert model.is_file(), f"efrs process needs the shipped classifier {model}"
    from efrs_service.cli import main

    path = RECORDINGS_DIR / WALKS[0].file
    out = tmp_path / "estimates.jsonl"
    assert main(["process", str(path), "--out", str(out)]) == 0
    got = [json.loads(line) for line in out.read_text().splitlines()]
    with RecordingReader(path) as r:
        frames, imu = list(r.frames()), list(r.imu_samples())
    pipeline = Pipeline(config.pipeline)
    sync = Synchroniser(config.pipeline.sync)
    direct = []
    for item in merge_by_host_time(frames, imu):
        if isinstance(item, DepthFrame):
            direct.append(pipeline.process(item, sync.pair(item)).to_dict())
        else:
            sync.add_imu(item)
    assert _strip(got) == _strip(direct)
