"""What the service publishes, schema version 2: one model for REST, WebSocket and the JSON Schema.

Version 2 adds the next terrain change (issue 14): `transition_distance_m`, `transition_to`,
`time_to_transition_s`, their `_sd` fields and `walking_speed_mps`; version 1's fields are unchanged.

Small on purpose: the prosthesis's microcontroller parses one on every poll. Per-stage timings
live in /api/v1/status and /metrics, not here.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from drivers.types import SensorState, SensorStatus
from efrs_service.perception.classes import CLASS_NAMES
from efrs_service.perception.estimate import Estimate, InvalidReason

SCHEMA_VERSION = 3


class Reason(StrEnum):
    """Why a message is invalid. The pipeline's own reasons, then the service's."""

    NO_POINTS = InvalidReason.NO_POINTS.value
    TOO_FEW_SLAB_POINTS = InvalidReason.TOO_FEW_SLAB_POINTS.value
    BAD_ORIENTATION = InvalidReason.BAD_ORIENTATION.value
    IMU_STALE = "imu_stale"  # the IMU streams, but not in time for this frame
    IMU_DISCONNECTED = "imu_disconnected"
    CAMERA_STALE = "camera_stale"  # the camera is connected but no frame came in time
    CAMERA_DISCONNECTED = "camera_disconnected"
    REPLAY_FINISHED = "replay_finished"
    INTERNAL_ERROR = "internal_error"  # the pipeline failed on this frame; logged with its sequence
    STARTING = "starting"  # no frame processed yet
    STALE = "stale"  # the newest message is older than service.max_age_ms when it is sent


class SensorHealth(BaseModel):
    model_config = ConfigDict(frozen=True)

    state: SensorState
    rate_hz: float = Field(description="delivery rate over the last second or so")
    age_ms: float | None = Field(description="age of the newest frame or sample when the message was published")
    last_error: str | None = None


class SensorsHealth(BaseModel):
    model_config = ConfigDict(frozen=True)

    camera: SensorHealth
    imu: SensorHealth


class EstimateMessage(BaseModel):
    """The terrain ahead, from one camera frame (or why there is none)."""

    model_config = ConfigDict(frozen=True, populate_by_name=True)

    schema_: Literal[3] = Field(SCHEMA_VERSION, alias="schema", description="message schema version")
    seq: int = Field(ge=0, description="publish counter: +1 per message, never reused while the service runs")
    capture_device_ns: int | None = Field(description="the frame's exposure time, camera clock (null: no frame)")
    capture_host_ns: int | None = Field(description="the frame's receipt, host monotonic clock (null: no frame)")
    publish_host_ns: int = Field(description="when the service published it, host monotonic clock")
    age_ms: float = Field(
        description="at send time: how old the frame is (or, with no frame, the message); "
        "valid messages are never older than service.max_age_ms"
    )
    valid: bool = Field(description="false: do not act on mode or features; `reason` says why")
    reason: Reason | None = None
    mode: str | None = Field(
        None, description=f"filtered terrain class ahead, one of {list(CLASS_NAMES)}, or \"unknown\": the "
        "terrain ahead is none of them (a wall, an obstacle, no floor); hold `held_mode` then"
    )
    unknown_reason: str | None = Field(
        None, description="why `mode` is unknown: out_of_distribution, no_floor, short_window or low_confidence"
    )
    held_mode: str | None = Field(None, description="the filter's class, the mode to hold while `mode` is unknown")
    raw_mode: str | None = Field(None, description="the CNN's own class for this frame, before the filter")
    confidence: float | None = Field(None, ge=0.0, le=1.0, description="the filter's belief in `mode`")
    probabilities: dict[str, float] | None = Field(None, description="the CNN's class probabilities")
    slope_deg: float | None = Field(None, description="ramp slope, + up (road classes)")
    stair_width_m: float | None = Field(None, description="stair tread width (stair classes)")
    stair_height_m: float | None = Field(None, description="stair riser height (stair classes)")
    flight_height_m: float | None = Field(
        None, description="the flight's riser height: the median of the heights this flight's frames measured in "
        "the last pipeline.stairs.flight.window_s (stair classes; null before the first, and after the flight)"
    )
    flight_width_m: float | None = Field(None, description="the flight's tread width, the same way")
    flight_age_s: float | None = Field(
        None, ge=0.0, description="how old the newest measurement behind the flight's values is, at the frame's capture"
    )
    transition_distance_m: float | None = Field(
        None, ge=0.0, description="horizontal distance from the camera to where the terrain underfoot changes to "
        "`transition_to` (a flight's first or last riser, a ramp's slope break), at the frame's capture; null: no "
        "change in view, or the terrain is unknown"
    )
    transition_distance_sd_m: float | None = Field(None, ge=0.0, description="its standard deviation")
    transition_to: str | None = Field(None, description=f"the class beyond the change, one of {list(CLASS_NAMES)}")
    time_to_transition_s: float | None = Field(
        None, ge=0.0, description="when the camera reaches the change at the walking speed, counted from the frame's "
        "capture (`age_ms` of it has passed when the message is read); null until the speed has settled"
    )
    time_to_transition_sd_s: float | None = Field(None, ge=0.0, description="its standard deviation")
    walking_speed_mps: float | None = Field(
        None, description="the camera's speed along the ground, from how the change points move; null until settled"
    )
    sensors: SensorsHealth


def sensor_health(status: SensorStatus, newest_host_ns: int | None, now_ns: int) -> SensorHealth:
    fps = status.extra.get("fps")
    return SensorHealth(
        state=status.state,
        rate_hz=float(fps) if isinstance(fps, int | float) else 0.0,
        age_ms=None if newest_host_ns is None else round((now_ns - newest_host_ns) / 1e6, 3),
        last_error=status.last_error,
    )


def from_estimate(
    estimate: Estimate, seq: int, now_ns: int, sensors: SensorsHealth, confidence: float | None,
    reason: Reason | None = None,
) -> EstimateMessage:
    """The message for one processed frame; `reason` overrides the pipeline's (a stale IMU told apart)."""
    if estimate.valid:
        probabilities = dict(zip(CLASS_NAMES, estimate.probabilities or (), strict=True))
        return EstimateMessage(
            seq=seq, capture_device_ns=estimate.frame_device_time_ns, capture_host_ns=estimate.frame_host_time_ns,
            publish_host_ns=now_ns, age_ms=round((now_ns - estimate.frame_host_time_ns) / 1e6, 3), valid=True,
            mode=estimate.mode, unknown_reason=estimate.unknown_reason, held_mode=estimate.filtered_class,
            raw_mode=estimate.raw_class, confidence=confidence,
            probabilities=probabilities, slope_deg=estimate.slope_deg, stair_width_m=estimate.stair_width_m,
            stair_height_m=estimate.stair_height_m, flight_height_m=estimate.flight_height_m,
            flight_width_m=estimate.flight_width_m, flight_age_s=estimate.flight_age_s,
            transition_distance_m=estimate.transition_distance_m,
            transition_distance_sd_m=estimate.transition_distance_sd_m, transition_to=estimate.transition_to,
            time_to_transition_s=estimate.time_to_transition_s, time_to_transition_sd_s=estimate.time_to_transition_sd_s,
            walking_speed_mps=estimate.walking_speed_mps, sensors=sensors,
        )  # fmt: skip
    if reason is None:
        reason = Reason(estimate.reason.value) if estimate.reason is not None else Reason.INTERNAL_ERROR
    return EstimateMessage(
        seq=seq, capture_device_ns=estimate.frame_device_time_ns, capture_host_ns=estimate.frame_host_time_ns,
        publish_host_ns=now_ns, age_ms=round((now_ns - estimate.frame_host_time_ns) / 1e6, 3), valid=False,
        reason=reason, sensors=sensors,
    )  # fmt: skip


def without_frame(seq: int, now_ns: int, sensors: SensorsHealth, reason: Reason) -> EstimateMessage:
    """An explicit invalid state when no frame can be processed (a stalled or lost sensor, the end)."""
    return EstimateMessage(
        seq=seq, capture_device_ns=None, capture_host_ns=None, publish_host_ns=now_ns, age_ms=0.0, valid=False,
        reason=reason, sensors=sensors,
    )


def as_sent(message: EstimateMessage, now_ns: int, max_age_ms: float) -> EstimateMessage:
    """The message as it leaves the server: `age_ms` at send time, and never valid past `max_age_ms`."""
    since = message.capture_host_ns if message.capture_host_ns is not None else message.publish_host_ns
    age_ms = round((now_ns - since) / 1e6, 1)
    if message.valid and age_ms > max_age_ms:
        return message.model_copy(update={
            "age_ms": age_ms, "valid": False, "reason": Reason.STALE, "mode": None, "unknown_reason": None,
            "held_mode": None, "raw_mode": None,
            "confidence": None, "probabilities": None, "slope_deg": None, "stair_width_m": None,
            "stair_height_m": None, "flight_height_m": None, "flight_width_m": None, "flight_age_s": None,
            "transition_distance_m": None, "transition_distance_sd_m": None,
            "transition_to": None, "time_to_transition_s": None, "time_to_transition_sd_s": None,
            "walking_speed_mps": None,
        })  # fmt: skip
    return message.model_copy(update={"age_ms": age_ms})


class Renderer:
    """JSON of messages as sent, rendered once per message and tenth of a millisecond of age:
    20 WebSocket clients and a 200 Hz poller mostly share one rendering."""

    def __init__(self, max_age_ms: float) -> None:
        self.max_age_ms = max_age_ms
        self._key: tuple[int, int, int] | None = None
        self._text = ""

    def __call__(self, message: EstimateMessage, now_ns: int) -> str:
        since = message.capture_host_ns if message.capture_host_ns is not None else message.publish_host_ns
        key = (message.seq, message.publish_host_ns, (now_ns - since) // 100_000)
        if key != self._key:
            self._text = as_sent(message, now_ns, self.max_age_ms).model_dump_json(by_alias=True)
            self._key = key
        return self._text
