"""Foxglove-viewable channels beside a recording's lossless ones (docs/recording-format.md).

What Foxglove draws without knowing EFRS: the depth as a `foxglove.RawImage` (16UC1, mm), a
decimated cloud (`foxglove.PointCloud`, camera frame), the levelled slab (`foxglove.PointCloud`,
ground frame), the CNN's image (`foxglove.RawImage`, mono8) and the transforms ground -> imu ->
camera (`foxglove.FrameTransforms`), so that the cloud shows levelled. foxglove-sdk encodes them
as protobuf and gives each schema as the FileDescriptorSet Foxglove itself publishes.

They are derived from the lossless channels and never replace them: replay reads only those.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from foxglove import Schema
from foxglove.messages import (
    FrameTransform,
    FrameTransforms,
    PackedElementField,
    PackedElementFieldNumericType,
    PointCloud,
    Pose,
    Quaternion,
    RawImage,
    Timestamp,
    Vector3,
)

from drivers.types import DepthFrame, ImuSample
from efrs_service.config import PipelineConfig, ViewableChannelsConfig
from efrs_service.perception.alignment import OrientationError, ground_rotation
from efrs_service.perception.mount_refine import pitch_rotation
from efrs_service.perception.pipeline import SideView, side_view
from efrs_service.recording import schemas

MESSAGE_ENCODING = schemas.VIEWABLE_ENCODING
FRAME_GROUND, FRAME_IMU, FRAME_CAMERA = "ground", "imu", "camera"

_XYZ = [PackedElementField(name=name, offset=4 * i, type=PackedElementFieldNumericType.Float32)
        for i, name in enumerate("xyz")]  # fmt: skip
_ORIGIN = Vector3(x=0.0, y=0.0, z=0.0)
# Foxglove reads an unset orientation as the zero quaternion, which rotates nothing into view.
_IDENTITY = Pose(position=_ORIGIN, orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def channel_schemas() -> list[tuple[str, Schema]]:
    """(topic, schema) of every viewable channel, in the order a frame's messages are written."""
    image, cloud = RawImage.get_schema(), PointCloud.get_schema()
    return [
        (schemas.TOPIC_VIEWABLE_TF, FrameTransforms.get_schema()),
        (schemas.TOPIC_VIEWABLE_DEPTH, image),
        (schemas.TOPIC_VIEWABLE_CLOUD, cloud),
        (schemas.TOPIC_VIEWABLE_SLAB, cloud),
        (schemas.TOPIC_VIEWABLE_IMAGE, image),
    ]


def timestamp(unix_ns: int) -> Timestamp:
    sec, nsec = divmod(int(unix_ns), 1_000_000_000)
    return Timestamp(sec, nsec)


def matrix_quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a 3 x 3 rotation matrix, Foxglove's order (Shepperd's method: divide by the
    largest component, so it stays well conditioned near 180 degrees)."""
    m = np.asarray(r, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    norm = math.sqrt(sum(c * c for c in q))
    return q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm


def _transform(parent: str, child: str, rotation: np.ndarray, stamp: Timestamp) -> FrameTransform:
    x, y, z, w = matrix_quaternion(rotation)
    return FrameTransform(timestamp=stamp, parent_frame_id=parent, child_frame_id=child, translation=_ORIGIN,
                          rotation=Quaternion(x=x, y=y, z=z, w=w))  # fmt: skip


def transforms(imu: ImuSample, mount: np.ndarray | tuple, stamp: Timestamp, pitch_correction_deg: float = 0.0) -> bytes:
    """ground -> imu -> camera. The IMU's rotation is its orientation levelled as the pipeline
    levels it (`ground_rotation`: heading removed, roll and pitch kept, the refined pitch applied),
    so that ground <- imu <- camera is exactly the pipeline's ground <- camera. Raises
    OrientationError for an orientation that levels nothing."""
    rotation = ground_rotation(imu.quaternion, mount)
    if pitch_correction_deg:
        rotation = pitch_rotation(pitch_correction_deg) @ rotation
    camera_to_imu = np.asarray(mount, dtype=np.float64)
    return FrameTransforms(transforms=[
        _transform(FRAME_GROUND, FRAME_IMU, rotation @ camera_to_imu.T, stamp),
        _transform(FRAME_IMU, FRAME_CAMERA, camera_to_imu, stamp),
    ]).encode()  # fmt: skip


def depth_image(frame: DepthFrame, stamp: Timestamp) -> bytes:
    """z in whole mm, little-endian u16; invalid or out-of-range pixels 0 (Royale's own convention)."""
    mm = np.rint(frame.points[..., 2] * np.float32(1000.0))
    # NaN fails both comparisons, so it is zeroed with the rest.
    mm[~((mm >= 0.0) & (mm <= 65535.0)) | (frame.confidence == 0)] = 0.0
    h, w = mm.shape
    return RawImage(timestamp=stamp, frame_id=FRAME_CAMERA, width=w, height=h, encoding="16UC1", step=2 * w,
                    data=mm.astype("<u2").tobytes()).encode()  # fmt: skip


def _cloud(xyz: np.ndarray, frame_id: str, stamp: Timestamp) -> bytes:
    return PointCloud(timestamp=stamp, frame_id=frame_id, pose=_IDENTITY, point_stride=12, fields=_XYZ,
                      data=np.ascontiguousarray(xyz, dtype="<f4").tobytes()).encode()  # fmt: skip


def camera_points(frame: DepthFrame, stride: int) -> np.ndarray:
    """(N, 3) float32: every `stride`-th pixel of every `stride`-th row that measured something."""
    points = frame.points[::stride, ::stride]
    # One comparison drops a NaN z as well as a pixel that measured nothing.
    keep = (frame.confidence[::stride, ::stride] > 0) & (points[..., 2] > 0.0)
    return points[keep]


def slab_points(slab: np.ndarray, stride: int) -> np.ndarray:
    """(N, 3) float32 ground-frame points of every `stride`-th slab point: (x, 0, z), the slab's
    side view seen from the side (its y was only a selection)."""
    kept = slab[::stride]
    xyz = np.zeros((kept.shape[0], 3), dtype=np.float32)
    xyz[:, 0] = kept[:, 0]
    xyz[:, 2] = kept[:, 1]
    return xyz


def cnn_image(image: np.ndarray, stamp: Timestamp) -> bytes:
    """The CNN's binary image as mono8 0/255, flipped so that up is up (its row 0 is the lowest z)."""
    size_h, size_w = image.shape
    data = np.where(image[::-1] != 0, np.uint8(255), np.uint8(0))
    return RawImage(timestamp=stamp, frame_id=FRAME_GROUND, width=size_w, height=size_h, encoding="mono8",
                    step=size_w, data=data.tobytes()).encode()  # fmt: skip


class ViewableEncoder:
    """One frame's viewable messages. Holds only configuration: any thread may use it."""

    def __init__(self, viewable: ViewableChannelsConfig, pipeline: PipelineConfig) -> None:
        self.viewable, self.pipeline = viewable, pipeline

    def encode(self, frame: DepthFrame, imu: ImuSample | None, unix_ns: int, pitch_correction_deg: float = 0.0,
               pipeline: PipelineConfig | None = None) -> list[tuple[str, bytes]]:  # fmt: skip
        """(topic, protobuf) of the frame received at Unix time `unix_ns`, paired with `imu`. Without
        an IMU sample (or with one that levels nothing) only the camera-frame channels."""
        config = pipeline if pipeline is not None else self.pipeline
        stamp = timestamp(unix_ns)
        out: list[tuple[str, bytes]] = []
        if imu is not None:
            try:
                out.append((schemas.TOPIC_VIEWABLE_TF, transforms(imu, config.mount.camera_to_imu, stamp,
                                                                   pitch_correction_deg)))  # fmt: skip
            except OrientationError:
                imu = None
        stride = self.viewable.cloud_stride
        out.append((schemas.TOPIC_VIEWABLE_DEPTH, depth_image(frame, stamp)))
        out.append((schemas.TOPIC_VIEWABLE_CLOUD, _cloud(camera_points(frame, stride), FRAME_CAMERA, stamp)))
        if imu is not None:
            view = side_view(frame, imu, config, pitch_correction_deg=pitch_correction_deg)
            if isinstance(view, SideView):
                out.append((schemas.TOPIC_VIEWABLE_SLAB, _cloud(slab_points(view.slab, stride), FRAME_GROUND, stamp)))
                out.append((schemas.TOPIC_VIEWABLE_IMAGE, cnn_image(view.image, stamp)))
        return out


class RateGate:
    """At most `rate_hz` on the times it is asked at, on a steady cadence (a frame a little early
    for its slot does not push the next slot back); time going back starts the cadence afresh."""

    def __init__(self, rate_hz: float) -> None:
        self._period = int(1e9 / rate_hz)
        self._last: int | None = None
        self._next = 0

    def take(self, t_ns: int) -> bool:
        if self._last is not None and self._last <= t_ns < self._next:
            return False
        if self._last is not None and 0 <= t_ns - self._next < self._period:
            self._next += self._period
        else:
            self._next = t_ns + self._period
        self._last = t_ns
        return True


class LatestImu:
    """The newest IMU sample received by a given time, if at most `max_age_ns` old: the paper's
    `latest` pairing over the samples seen so far (a writer sees no clock offsets to slerp with)."""

    def __init__(self, max_age_ns: int, keep: int = 64) -> None:
        self._max_age_ns = max_age_ns
        self._samples: deque[ImuSample] = deque(maxlen=keep)

    def add(self, sample: ImuSample) -> None:
        self._samples.append(sample)

    def at(self, host_time_ns: int) -> ImuSample | None:
        best: ImuSample | None = None
        # All of them: writers on two threads may append samples slightly out of order.
        for sample in self._samples:
            if sample.host_time_ns <= host_time_ns and (best is None or sample.host_time_ns > best.host_time_ns):
                best = sample
        if best is None or host_time_ns - best.host_time_ns > self._max_age_ns:
            return None
        return best


class ViewableChannels:
    """What a recording holds beside its lossless channels: per depth frame, when due at
    `cloud_rate_hz`, its viewable messages. Not thread-safe: RecordingWriter calls it under its lock."""

    def __init__(self, viewable: ViewableChannelsConfig, pipeline: PipelineConfig) -> None:
        self.encoder = ViewableEncoder(viewable, pipeline)
        self._gate = RateGate(viewable.cloud_rate_hz)
        self._imu = LatestImu(int(pipeline.sync.imu_max_age_ms * 1e6))

    @staticmethod
    def channels() -> list[tuple[str, Schema]]:
        return channel_schemas()

    def add_imu(self, sample: ImuSample) -> None:
        self._imu.add(sample)

    def frame_messages(self, frame: DepthFrame, unix_ns: int) -> list[tuple[str, bytes]]:
        if not self._gate.take(frame.host_time_ns):
            return []
        return self.encoder.encode(frame, self._imu.at(frame.host_time_ns), unix_ns)
