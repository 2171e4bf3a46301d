"""Orientation sources for the MTi emulator: a synthetic walk and recorded quaternions."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from drivers.xsens.orientation import Quat, normalize, quaternion_from_euler_deg

Motion = Callable[[float], Quat]  # seconds since power-up -> q_ENU_S


class GaitMotion:
    """A shank-like sensor while walking: the pitch swings through ~60° each stride (~1 Hz), with a
    small roll and heading wobble about an arbitrary heading. ENU, q_LS (sensor -> earth)."""

    def __init__(
        self,
        *,
        cadence_hz: float = 1.0,
        pitch_swing_deg: float = 60.0,
        roll_deg: float = 4.0,
        yaw_wobble_deg: float = 3.0,
        heading_deg: float = 37.0,
    ) -> None:
        self.cadence_hz = cadence_hz
        self.pitch_amplitude = pitch_swing_deg / 2.0
        self.roll_deg = roll_deg
        self.yaw_wobble_deg = yaw_wobble_deg
        self.heading_deg = heading_deg

    def euler_deg(self, t: float) -> tuple[float, float, float]:
        phase = 2.0 * math.pi * self.cadence_hz * t
        roll = self.roll_deg * math.sin(phase + 0.7)
        # Stance is slower than swing: a second harmonic skews the swing like a real gait.
        pitch = self.pitch_amplitude * (0.85 * math.sin(phase) + 0.15 * math.sin(2.0 * phase))
        yaw = self.heading_deg + self.yaw_wobble_deg * math.sin(phase + 1.9)
        return roll, pitch, yaw

    def __call__(self, t: float) -> Quat:
        return quaternion_from_euler_deg(*self.euler_deg(t))


class RecordedMotion:
    """Quaternions (w, x, y, z; sensor -> ENU) sampled at `rate_hz`, played in a loop."""

    def __init__(self, quaternions: Sequence[Sequence[float]], rate_hz: float) -> None:
        if not quaternions:
            raise ValueError("a recording needs at least one quaternion")
        if rate_hz <= 0:
            raise ValueError(f"rate_hz {rate_hz} must be positive")
        self._q = [normalize(tuple(float(c) for c in q)) for q in quaternions]
        self.rate_hz = rate_hz

    def __call__(self, t: float) -> Quat:
        return self._q[math.floor(t * self.rate_hz + 1e-9) % len(self._q)]
