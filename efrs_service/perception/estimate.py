"""What the pipeline says about one frame."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from enum import StrEnum


class InvalidReason(StrEnum):
    NO_POINTS = "no_points"
    TOO_FEW_SLAB_POINTS = "too_few_slab_points"
    STALE_IMU = "stale_imu"
    BAD_ORIENTATION = "bad_orientation"


@dataclass(frozen=True)
class Estimate:
    sequence: int
    frame_device_time_ns: int
    frame_host_time_ns: int
    valid: bool
    reason: InvalidReason | None = None
    raw_class: str | None = None
    filtered_class: str | None = None  # the filter's class: the mode to hold while the terrain is unknown
    unknown_reason: str | None = None  # set: the terrain ahead is none of the classes (perception/unknown.py)
    probabilities: tuple[float, ...] | None = None
    slope_deg: float | None = None
    stair_width_m: float | None = None
    stair_height_m: float | None = None
    # The flight's riser height and tread width: the median of its frames' measurements in the
    # last few seconds (perception/flight.py), and how old the newest of them is.
    flight_height_m: float | None = None
    flight_width_m: float | None = None
    flight_age_s: float | None = None
    slab_points: int = 0
    window_points: int = 0
    # How far ahead of the camera (horizontally) the window's points start and end: a window
    # that ends near the feet says little about the terrain coming, which the filter weighs.
    window_near_m: float | None = None
    window_far_m: float | None = None
    camera_pitch_deg: float | None = None  # the optical axis below the horizon, by the IMU
    # The next terrain change (perception/countdown.py), each None where unknown: how far ahead
    # (horizontally, from the camera), to which class, and in how long at the walking speed.
    transition_distance_m: float | None = None
    transition_distance_sd_m: float | None = None
    transition_to: str | None = None
    time_to_transition_s: float | None = None
    time_to_transition_sd_s: float | None = None
    walking_speed_mps: float | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def mode(self) -> str | None:
        """What to publish as the terrain ahead: the filtered class, or "unknown"."""
        return "unknown" if self.unknown_reason is not None else self.filtered_class

    def to_dict(self) -> dict:
        out = asdict(self)
        out["reason"] = self.reason.value if self.reason is not None else None
        out["probabilities"] = list(self.probabilities) if self.probabilities is not None else None
        return out

    @classmethod
    def from_dict(cls, data: dict) -> Estimate:
        data = dict(data)
        data["reason"] = InvalidReason(data["reason"]) if data.get("reason") else None
        if data.get("probabilities") is not None:
            data["probabilities"] = tuple(data["probabilities"])
        return cls(**data)
