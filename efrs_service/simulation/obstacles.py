"""Things in the way that are no terrain class: walls, doors, boxes, legs (boxes in the walk frame).

The terrain is a profile extruded sideways; an obstacle is an axis-aligned box in the walk frame
(s along the walk, u to the left, z up), so it has the width, gaps and edges a real one shows
the slab. The ray caster takes the nearest of the profile, the side walls and the boxes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Box:
    s_min: float
    s_max: float
    u_min: float
    u_max: float
    z_min: float
    z_max: float

    def __post_init__(self) -> None:
        values = (self.s_min, self.s_max, self.u_min, self.u_max, self.z_min, self.z_max)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"Box: every bound must be finite, got {values}")
        for axis, lo, hi in (("s", self.s_min, self.s_max), ("u", self.u_min, self.u_max),
                             ("z", self.z_min, self.z_max)):  # fmt: skip
            if not hi > lo:
                raise ValueError(f"Box: {axis}_max must exceed {axis}_min, got {lo} and {hi}")

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def intersect_boxes(
    origin: np.ndarray, directions: np.ndarray, boxes: tuple[Box, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Per ray (origin + t * direction, t > 0): the nearest box hit's t (inf if none) and the
    |cos| between the ray and the face it hits (unnormalised by the ray's length)."""
    n = len(directions)
    t_best = np.full(n, np.inf)
    cos_best = np.zeros(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / directions
    for box in boxes:
        lo = np.array([box.s_min, box.u_min, box.z_min]) - origin
        hi = np.array([box.s_max, box.u_max, box.z_max]) - origin
        with np.errstate(invalid="ignore"):
            t_lo, t_hi = lo * inverse, hi * inverse
        near = np.nan_to_num(np.minimum(t_lo, t_hi), nan=-np.inf)
        far = np.nan_to_num(np.maximum(t_lo, t_hi), nan=np.inf)
        entry_axis = np.argmax(near, axis=1)
        t_in, t_out = near.max(axis=1), far.min(axis=1)
        hit = (t_in <= t_out) & (t_in > 0) & (t_in < t_best)
        t_best[hit] = t_in[hit]
        cos_best[hit] = np.abs(directions[hit, entry_axis[hit]])
    return t_best, cos_best
