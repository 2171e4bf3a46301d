"""Walk conditions beyond the simulator's own draws: the camera's pitch, the knee's height, the
speed, the frame rate, the camera's noise and a mount seated off its nominal rotation.

Filters and classifiers tuned on one simulator setting learn that setting. Independent walks
(another renderer, gait and mount) span camera pitch 32-48 deg below the horizon, knee height
0.42-0.56 m, 0.8-1.3 m/s, 15 and 25 fps, 1-2 % range noise and 3-10 % dropouts; mounts are off
by a few degrees. `sample_conditions` draws from ranges at least that wide, so `efrs evaluate
--conditions randomised` judges a design on conditions it was not tuned on.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from efrs_service.simulation.gait import GaitParams, rot_x, rot_z
from efrs_service.simulation.raycast import NoiseModel
from efrs_service.simulation.terrain import TerrainSegment

PITCH_MEAN_DEG = (32.0, 48.0)
HEIGHT_M = (0.42, 0.56)
SPEED_MPS = (0.8, 1.3)
FPS = (15.0, 25.0)
RANGE_NOISE = (0.01, 0.02)
DROPOUT = (0.03, 0.10)
MOUNT_ERROR_DEG = 3.0
TREAD_SLOPE_DEG = (1.0, 2.0)  # magnitude; either way along the walk


def mount_with_error(mount: np.ndarray, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """`mount` (R_imu_cam) with the camera turned by `pitch_deg` about its x axis and `roll_deg`
    about its optical axis: a camera seated a little off on its bracket."""
    return np.asarray(mount, dtype=float) @ rot_x(np.radians(pitch_deg)) @ rot_z(np.radians(roll_deg))


@dataclass(frozen=True)
class WalkConditions:
    """None keeps the simulator's own draw (or model) for that quantity."""

    pitch_mean_deg: float | None = None  # mean camera pitch below the horizon over the gait cycle
    height_m: float | None = None  # mean camera height above the ground
    speed_mps: float | None = None  # level-ground walking speed
    fps: float | None = None  # the scenario's frame rate (the caller builds the scenario with it)
    range_sigma_frac: float | None = None
    dropout_prob: float | None = None
    mount_error_deg: tuple[float, float] = (0.0, 0.0)  # (pitch, roll) of the true mount off the given one
    tread_slope_deg: float = 0.0  # every stair tread tilts this much along the walk (drainage)

    def gait(self, params: GaitParams) -> GaitParams:
        changes = {"pitch_mean_deg": self.pitch_mean_deg, "height_m": self.height_m,
                   "level_speed_mps": self.speed_mps}  # fmt: skip
        return dataclasses.replace(params, **{k: v for k, v in changes.items() if v is not None})

    def noise(self, model: NoiseModel) -> NoiseModel:
        if model.is_ideal:
            return model
        changes = {"range_sigma_frac": self.range_sigma_frac, "dropout_prob": self.dropout_prob}
        return dataclasses.replace(model, **{k: v for k, v in changes.items() if v is not None})

    def slope_treads(self, segments: tuple[TerrainSegment, ...]) -> tuple[TerrainSegment, ...]:
        if not self.tread_slope_deg:
            return tuple(segments)
        return tuple(dataclasses.replace(s, tread_slope_deg=self.tread_slope_deg) if s.kind.is_stairs else s
                     for s in segments)  # fmt: skip

    def seat(self, mount: np.ndarray) -> np.ndarray:
        if self.mount_error_deg == (0.0, 0.0):
            return mount
        return mount_with_error(mount, *self.mount_error_deg)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["mount_error_deg"] = list(self.mount_error_deg)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> WalkConditions:
        d = dict(d)
        d["mount_error_deg"] = tuple(d.get("mount_error_deg", (0.0, 0.0)))
        return cls(**d)


def sample_conditions(rng: np.random.Generator, *, mount_error: bool = True) -> WalkConditions:
    """One draw of the randomised family (uniform within each range; fps one of FPS)."""
    u = rng.uniform
    error = (float(u(-MOUNT_ERROR_DEG, MOUNT_ERROR_DEG)), float(u(-MOUNT_ERROR_DEG, MOUNT_ERROR_DEG)))
    conditions = WalkConditions(
        pitch_mean_deg=float(u(*PITCH_MEAN_DEG)), height_m=float(u(*HEIGHT_M)), speed_mps=float(u(*SPEED_MPS)),
        fps=float(rng.choice(FPS)), range_sigma_frac=float(u(*RANGE_NOISE)), dropout_prob=float(u(*DROPOUT)),
        mount_error_deg=error if mount_error else (0.0, 0.0),
    )  # fmt: skip
    # Drawn last, so every earlier draw of a seed stays what it was before treads sloped.
    slope = float(u(*TREAD_SLOPE_DEG)) * (1.0 if rng.random() < 0.5 else -1.0)
    return dataclasses.replace(conditions, tread_slope_deg=slope)
