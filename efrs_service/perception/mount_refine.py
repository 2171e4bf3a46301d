"""The mount's pitch, refined while walking on level ground (issue 12: perception that holds on a
mount seated a few degrees off, between calibrations).

A camera seated off on its bracket by e degrees of pitch, or an IMU whose attitude is off by as
much, levels every frame e degrees wrong: level ground then shows as a ramp of e, and 2-3 deg is
enough for the CNN to call level ground a ramp. `efrs calibrate` removes it standing still. This
removes what is left, or what a knock of the bracket adds later, from the frames themselves: on
level ground the floor's least-squares slope in the levelled frame is the levelling error. Each
frame the filter decides as level ground, confidently, in a long window whose points lie on one
straight line, moves the correction a small step towards cancelling that slope. Ramps and
stairs are never used, and the correction is bounded.
"""

from __future__ import annotations

import math

import numpy as np

from efrs_service.config import MountRefineConfig
from efrs_service.perception._shape import near_line


def pitch_rotation(correction_deg: float) -> np.ndarray:
    """Rotation of ground-frame points (x ahead, y left, z up) that takes a floor rising at
    `correction_deg` ahead to level: x' = x cos c + z sin c, z' = -x sin c + z cos c."""
    c = math.radians(correction_deg)
    cos, sin = math.cos(c), math.sin(c)
    return np.array([[cos, 0.0, sin], [0.0, 1.0, 0.0], [-sin, 0.0, cos]])


class PitchRefiner:
    """The running pitch correction (degrees) and the evidence that moves it."""

    def __init__(self, config: MountRefineConfig) -> None:
        self.config = config
        self.correction_deg = 0.0
        self.updates = 0

    def reset(self) -> None:
        self.correction_deg = 0.0
        self.updates = 0

    def update(self, window_xz: np.ndarray, belief_level: float | None) -> bool:
        """One level-ground frame's window (already levelled with the current correction) and the
        filter's belief in level ground; True when it moved the correction."""
        cfg = self.config
        if not cfg.enabled or belief_level is None or belief_level < cfg.min_belief or window_xz.shape[0] < 50:
            return False
        # The near part only: the terrain coming enters the window's far end, and a ramp's first
        # centimetres there would pass for a levelling error just before every ramp.
        count, extent_m, sxx, slope, rms_m = near_line(window_xz[:, 0], window_xz[:, 1], cfg.min_window_m)
        if count < 50:
            return False
        if extent_m < 0.9 * cfg.min_window_m or sxx <= 0.0:
            return False
        # A floor is one line: a slope break, a step or an obstacle in the window is not a levelling error.
        if rms_m > cfg.max_residual_m:
            return False
        seen_deg = math.degrees(math.atan(slope))
        if abs(seen_deg) > cfg.max_deg:
            return False
        self.correction_deg = max(-cfg.max_deg, min(cfg.max_deg, self.correction_deg + cfg.gain * seen_deg))
        self.updates += 1
        return True
