"""Foxglove-viewable channels in recordings: written beside the lossless ones, read back with the
plain `mcap` reader, decoded from their own schemas, checked against the frames they show; and
`efrs export-foxglove`, end to end and on bad input."""

from __future__ import annotations

import itertools
import os
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from drivers.types import DepthFrame, ImuSample
from efrs_service.cli import main
from efrs_service.config import ConfigError, PipelineConfig, ViewableChannelsConfig, load_config, parse_config
from efrs_service.perception.alignment import ground_rotation, quaternion_to_matrix
from efrs_service.perception.pipeline import SideView, side_view
from efrs_service.recording import RecordingReader, RecordingWriter, schemas
from efrs_service.recording import viewable as viewable_module
from efrs_service.recording.viewable import RateGate, ViewableChannels
from efrs_service.simulation.walk import WalkPlan, scenario
from tests.foxglove_support import VIEWABLE_SCHEMAS, message_class

ROOT = Path(__file__).resolve().parent.parent
OFFSET = 1_700_000_000 * 10**9
FRAMES = 40  # 1.6 s of the indoor walk at 25 fps
EXPECTED = VIEWABLE_SCHEMAS
Sensors = list[tuple[tuple[ImuSample, ...], DepthFrame]]


@pytest.fixture(scope="module")
def walk() -> tuple[Sensors, list[Any]]:
    plan = WalkPlan(scenario("level_stairs_up_level_ramp_down_indoor", np.random.default_rng(3)), 3)
    steps = list(itertools.islice(plan.steps(), FRAMES))
    return [(step.imu, step.frame) for step in steps], [step.truth for step in steps]


def record(path: Path, sensors: Sensors, viewable: ViewableChannels | None, truths: list[Any] | None = None) -> Path:
    with RecordingWriter(path, unix_offset_ns=OFFSET, source="test", walk={"scenario": "indoor"},
                         fsync_interval_s=None, viewable=viewable) as writer:  # fmt: skip
        for i, (imu, frame) in enumerate(sensors):
            for sample in imu:
                writer.write_imu(sample)
            writer.write_depth(frame)
            if truths is not None:
                writer.write_truth(truths[i].to_dict(), frame.host_time_ns)
    return path


def read_all(path: Path) -> tuple[dict[str, Any], dict[str, Any], dict[str, list[Any]]]:
    """Schemas and channels by topic, and each topic's messages in log-time order."""
    schemas_by_topic: dict[str, Any] = {}
    channels: dict[str, Any] = {}
    messages: dict[str, list[Any]] = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for channel in summary.channels.values():
            channels[channel.topic] = channel
            schemas_by_topic[channel.topic] = summary.schemas.get(channel.schema_id)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            messages[channel.topic].append(message)
    return schemas_by_topic, channels, messages


def paired_imu(samples: list[ImuSample], host_time_ns: int, max_age_ns: int) -> ImuSample | None:
    received = [s for s in samples if s.host_time_ns <= host_time_ns]
    newest = max(received, key=lambda s: s.host_time_ns, default=None)
    return newest if newest is not None and host_time_ns - newest.host_time_ns <= max_age_ns else None


def rotation(q: Any) -> np.ndarray:
    return quaternion_to_matrix((q.w, q.x, q.y, q.z))


def check_viewable(path: Path, frames: list[DepthFrame], samples: list[ImuSample], config: ViewableChannelsConfig,
                   pipeline: PipelineConfig, offset: int = OFFSET) -> int:  # fmt: skip
    """Every viewable message of `path` against the frame it shows; returns how many frames carried them."""
    found_schemas, channels, messages = read_all(path)
    for topic, name in EXPECTED.items():
        assert found_schemas[topic].name == name and found_schemas[topic].encoding == "protobuf", topic
        assert channels[topic].message_encoding == "protobuf", topic
    decoded = {topic: {m.log_time: message_class(found_schemas[topic].name, found_schemas[topic].data).FromString(m.data) for m in messages[topic]}
               for topic in EXPECTED}  # fmt: skip
    gate = RateGate(config.cloud_rate_hz)
    carried = [f for f in frames if gate.take(f.host_time_ns)]
    assert sorted(decoded[schemas.TOPIC_VIEWABLE_DEPTH]) == [f.host_time_ns + offset for f in carried]
    stride, max_age = config.cloud_stride, int(pipeline.sync.imu_max_age_ms * 1e6)
    views = 0
    for frame in carried:
        t = frame.host_time_ns + offset
        z = frame.points[..., 2]
        image = decoded[schemas.TOPIC_VIEWABLE_DEPTH][t]
        assert (image.width, image.height, image.encoding, image.step) == (224, 171, "16UC1", 448)
        assert image.frame_id == "camera" and image.timestamp.seconds * 10**9 + image.timestamp.nanos == t
        mm = np.frombuffer(image.data, "<u2").reshape(171, 224)
        r, c = np.argwhere(frame.confidence > 0)[len(np.argwhere(frame.confidence > 0)) // 2]
        assert mm[r, c] == round(float(z[r, c]) * 1000) > 0
        np.testing.assert_array_equal(mm, np.where(frame.confidence > 0, np.rint(z * 1000), 0))

        cloud = decoded[schemas.TOPIC_VIEWABLE_CLOUD][t]
        assert cloud.frame_id == "camera" and cloud.point_stride == 12 and cloud.pose.orientation.w == 1.0
        assert [(f.name, f.offset) for f in cloud.fields] == [("x", 0), ("y", 4), ("z", 8)]
        points = np.frombuffer(cloud.data, "<f4").reshape(-1, 3)
        keep = frame.confidence[::stride, ::stride] > 0
        assert points.shape[0] == int(keep.sum()) > 0
        first = np.argwhere(keep)[0]
        np.testing.assert_array_equal(points[0], frame.points[first[0] * stride, first[1] * stride])
        np.testing.assert_array_equal(points, frame.points[::stride, ::stride][keep])

        imu = paired_imu(samples, frame.host_time_ns, max_age)
        assert imu is not None
        tf = decoded[schemas.TOPIC_VIEWABLE_TF][t]
        ground_imu, imu_camera = tf.transforms
        assert (ground_imu.parent_frame_id, ground_imu.child_frame_id) == ("ground", "imu")
        assert (imu_camera.parent_frame_id, imu_camera.child_frame_id) == ("imu", "camera")
        mount = np.asarray(pipeline.mount.camera_to_imu)
        np.testing.assert_allclose(rotation(imu_camera.rotation), mount, atol=1e-9)
        np.testing.assert_allclose(rotation(ground_imu.rotation) @ rotation(imu_camera.rotation),
                                   ground_rotation(imu.quaternion, mount), atol=1e-9)  # fmt: skip
        # Levelled, not re-oriented: the IMU sees "up" where its own quaternion says it is.
        up = np.array([0.0, 0.0, 1.0])
        np.testing.assert_allclose(rotation(ground_imu.rotation).T @ up, quaternion_to_matrix(imu.quaternion).T @ up,
                                   atol=1e-9)  # fmt: skip

        view = side_view(frame, imu, pipeline)
        if not isinstance(view, SideView):
            assert t not in decoded[schemas.TOPIC_VIEWABLE_SLAB]
            continue
        views += 1
        slab = decoded[schemas.TOPIC_VIEWABLE_SLAB][t]
        assert slab.frame_id == "ground"
        xyz = np.frombuffer(slab.data, "<f4").reshape(-1, 3)
        kept = view.slab[::stride]
        assert xyz.shape[0] == kept.shape[0] > 0
        np.testing.assert_array_equal(xyz[:, 0], kept[:, 0])
        np.testing.assert_array_equal(xyz[:, 2], kept[:, 1])
        assert not xyz[:, 1].any()
        cnn = decoded[schemas.TOPIC_VIEWABLE_IMAGE][t]
        assert (cnn.width, cnn.height, cnn.encoding, cnn.step) == (100, 100, "mono8", 100)
        np.testing.assert_array_equal(np.frombuffer(cnn.data, np.uint8).reshape(100, 100), view.image[::-1] * 255)
    assert views >= len(carried) // 2, "most frames of a level walk give a side view"
    return len(carried)


def test_viewable_channels_decode_to_the_frames_they_show(walk, tmp_path: Path) -> None:
    sensors, _ = walk
    config, pipeline = ViewableChannelsConfig(cloud_rate_hz=10.0, cloud_stride=3), PipelineConfig()
    path = record(tmp_path / "viewable.mcap", sensors, ViewableChannels(config, pipeline))
    frames = [frame for _, frame in sensors]
    samples = [s for imu, _ in sensors for s in imu]
    carried = check_viewable(path, frames, samples, config, pipeline)
    assert 14 <= carried <= 17  # 1.6 s at 10 Hz


def test_lossless_channels_are_the_same_with_or_without_them(walk, tmp_path: Path) -> None:
    sensors, _ = walk
    plain = record(tmp_path / "plain.mcap", sensors, None)
    viewable = record(tmp_path / "viewable.mcap", sensors, ViewableChannels(ViewableChannelsConfig(), PipelineConfig()))
    _, plain_channels, plain_messages = read_all(plain)
    _, channels, messages = read_all(viewable)
    assert not any(t.startswith(schemas.TOPIC_VIEWABLE_PREFIX) for t in plain_channels)
    assert set(EXPECTED) <= set(channels)
    for topic in (schemas.TOPIC_DEPTH, schemas.TOPIC_RAYS, schemas.TOPIC_IMU):
        assert [m.data for m in messages[topic]] == [m.data for m in plain_messages[topic]], topic
    with RecordingReader(viewable) as reader:
        assert len(list(reader.frames())) == len(sensors)
        summary = reader.metadata()["efrs.summary"]
        # 1.6 s at 5 Hz
        assert summary[schemas.TOPIC_VIEWABLE_DEPTH] == len(messages[schemas.TOPIC_VIEWABLE_DEPTH]) == 8


def test_a_view_that_fails_costs_no_frame(walk, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sensors, _ = walk

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("injected")

    monkeypatch.setattr(viewable_module, "side_view", broken)
    with RecordingWriter(tmp_path / "v.mcap", unix_offset_ns=OFFSET, fsync_interval_s=None,
                         viewable=ViewableChannels(ViewableChannelsConfig(), PipelineConfig())) as writer:  # fmt: skip
        for imu, frame in sensors[:10]:
            for sample in imu:
                writer.write_imu(sample)
            writer.write_depth(frame)
    assert writer.viewable_failures == 2  # 0.4 s at 5 Hz
    with RecordingReader(tmp_path / "v.mcap") as reader:
        assert len(list(reader.frames())) == 10


def test_config_holds_the_viewable_settings() -> None:
    shipped = load_config(ROOT / "config.yaml").service.viewable
    assert shipped == ViewableChannelsConfig() and shipped.enabled and shipped.live_port is None
    with pytest.raises(ConfigError, match=r"service\.viewable\.cloud_stride"):
        parse_config({"service": {"viewable": {"cloud_stride": 0}}})
    with pytest.raises(ConfigError, match=r"unknown key 'service\.viewable\.rate'"):
        parse_config({"service": {"viewable": {"rate": 3}}})


def test_efrs_record_writes_them_unless_disabled(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    on = tmp_path / "on.mcap"
    assert main(["record", "--out", str(on), "--source", "simulated", "--duration", "0.6", "--fast"]) == 0
    _, channels, messages = read_all(on)
    assert set(EXPECTED) <= set(channels) and len(messages[schemas.TOPIC_VIEWABLE_CLOUD]) >= 2
    off_config = tmp_path / "off.yaml"
    off_config.write_text("service:\n  viewable:\n    enabled: false\n")
    off = tmp_path / "off.mcap"
    assert main(["--config", str(off_config), "record", "--out", str(off), "--source", "simulated", "--duration", "0.6",
                 "--fast"]) == 0  # fmt: skip
    assert not any(t.startswith(schemas.TOPIC_VIEWABLE_PREFIX) for t in read_all(off)[1])


# -- efrs export-foxglove ------------------------------------------------------------------------


@pytest.fixture
def plain(walk, tmp_path: Path) -> Path:
    sensors, truths = walk
    return record(tmp_path / "plain.mcap", sensors, None, truths)


def lossless(path: Path) -> list[tuple[str, int, int, int, bytes]]:
    _, _, messages = read_all(path)
    return sorted((topic, m.log_time, m.publish_time, m.sequence, m.data) for topic, ms in messages.items()
                  if not topic.startswith(schemas.TOPIC_VIEWABLE_PREFIX) for m in ms)  # fmt: skip


def test_export_adds_the_viewable_channels_and_copies_the_rest(plain: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "out.mcap"
    assert main(["export-foxglove", str(plain), str(out)]) == 0
    assert f"exported {FRAMES} frames (8 with viewable channels at 5 Hz, stride 4)" in capsys.readouterr().err
    assert lossless(out) == lossless(plain)
    with RecordingReader(plain) as source, RecordingReader(out) as copy:
        assert not copy.recovered
        frames, samples = list(source.frames()), list(source.imu_samples())
        assert all(np.array_equal(a.points, b.points) for a, b in zip(frames, copy.frames(), strict=True))
        meta, copied = source.metadata(), copy.metadata()
        for name in ("efrs.recording", "efrs.sensors", "efrs.config", "efrs.walk"):
            assert copied[name] == meta[name], name
        assert copied["efrs.summary"][schemas.TOPIC_VIEWABLE_CLOUD] == 8
        assert copied["efrs.summary"][schemas.TOPIC_DEPTH] == FRAMES
    config = load_config()
    assert check_viewable(out, frames, samples, config.service.viewable, config.pipeline) == 8

    # Exporting an export makes its viewable channels again instead of doubling them.
    again = tmp_path / "again.mcap"
    assert main(["export-foxglove", str(out), str(again), "--rate", "10", "--stride", "2"]) == 0
    assert "viewable messages it had were made again" in capsys.readouterr().err
    assert lossless(again) == lossless(plain)
    viewable = ViewableChannelsConfig(cloud_rate_hz=10.0, cloud_stride=2)
    assert check_viewable(again, frames, samples, viewable, config.pipeline) >= 15


def test_export_of_a_cut_off_recording_copies_what_is_there(plain: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    cut = tmp_path / "cut.mcap"
    data = plain.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "out.mcap"
    assert main(["export-foxglove", str(cut), str(out)]) == 0
    assert "the input was cut off" in capsys.readouterr().err
    with RecordingReader(out) as copy:
        assert not copy.recovered
        frames = list(copy.frames())
        samples = list(copy.imu_samples())
    assert 0 < len(frames) < FRAMES
    config = load_config()
    assert check_viewable(out, frames, samples, config.service.viewable, config.pipeline) >= 3


def test_export_refuses_bad_input_with_a_message(plain: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording")
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2", library="test")
        writer.finish()
    existing = tmp_path / "existing.mcap"
    existing.write_bytes(b"keep me")
    os.link(plain, tmp_path / "hardlink.mcap")
    cases = [
        ([str(tmp_path / "missing.mcap"), str(tmp_path / "o.mcap")], "missing.mcap: no such recording"),
        ([str(tmp_path), str(tmp_path / "o.mcap")], "is not a file"),
        ([str(text), str(tmp_path / "o.mcap")], "is not an EFRS recording: not an MCAP file"),
        ([str(other), str(tmp_path / "o.mcap")], "is not an EFRS recording"),
        ([str(plain), str(plain)], "is the input recording"),
        ([str(plain), str(tmp_path / "." / "plain.mcap")], "is the input recording"),
        ([str(plain), str(tmp_path / "hardlink.mcap"), "--force"], "is the input recording"),
        ([str(plain), str(existing)], "exists; pass --force"),
        ([str(plain), str(tmp_path / "nowhere" / "o.mcap")], "is not a directory"),
        ([str(plain), str(tmp_path)], "is a directory"),
        ([str(plain), str(tmp_path / "o.mcap"), "--rate", "0"], "--rate: Input should be greater than 0"),
        ([str(plain), str(tmp_path / "o.mcap"), "--stride", "0"], "--stride: Input should be greater than or equal"),
    ]
    for argv, message in cases:
        assert main(["export-foxglove", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (argv, err)
    assert existing.read_bytes() == b"keep me"
    assert not (tmp_path / "o.mcap").exists() and not list(tmp_path.glob("*.partial"))
    assert main(["export-foxglove", str(plain), str(existing), "--force"]) == 0
    assert existing.read_bytes().startswith(b"\x89MCAP0\r\n")
