"""Where the terrain changes (issue 14): the edges of the levelled side-view profile z(x).

A riser is a vertical run of the profile, a slope break a change of dz/dx. Both are found on
2 cm columns of the slab's points from the window's start to `SEARCH_M` past it:
- steps on the profile of each column's lowest point (a riser face's lowest point is the tread
  below it; a down-stair's hidden riser leaves a gap, then a lower level), as `unknown.py` does;
- slope breaks on least-squares lines of the points themselves, split at the column boundary
  that explains them best. The lowest point of a column is biased low by the range noise,
  which grows with distance and would bend a level floor into a false break.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

# The search runs compiled (`_edges.c`): in numpy its ~130 calls on ~100 columns cost ~0.3 ms a
# frame, three times issue 14's budget. Its parameters live there, with why each is what it is.
from efrs_service.perception._edges import (
    BREAK_F,
    COLUMN_M,
    MAX_BREAK_GAP_M,
    MAX_POINTS,
    MAX_SURFACE_SD_M,
    MIN_BREAK_DEG,
    MIN_COLUMN_POINTS,
    MIN_FACE_POINTS,
    MIN_NEAR_SIDE_M,
    MIN_RUN_COLUMNS,
    MIN_SIDE_M,
    REFINE_FAR_M,
    REFINE_NEAR_M,
    RISER_SEARCH_M,
    STEP_M,
    TOP_BAND_M,
)
from efrs_service.perception._edges import find_edges as _find_edges

__all__ = [
    "BREAK_F", "COLUMN_M", "MAX_BREAK_GAP_M", "MAX_POINTS", "MAX_SURFACE_SD_M", "MIN_BREAK_DEG", "MIN_COLUMN_POINTS",
    "MIN_FACE_POINTS", "MIN_NEAR_SIDE_M", "MIN_RUN_COLUMNS", "MIN_SIDE_M", "REFINE_FAR_M", "REFINE_NEAR_M",
    "RISER_SEARCH_M", "STEP_M", "TOP_BAND_M", "Edge", "EdgeKind", "Profile", "find_edges", "find_edges_in_rows",
]  # fmt: skip


class EdgeKind(StrEnum):
    STEP_UP = "step_up"
    STEP_DOWN = "step_down"
    BREAK = "break"  # the profile's slope changes


@dataclass(frozen=True)
class Edge:
    x_m: float  # horizontal distance ahead of the camera (ground frame)
    kind: EdgeKind
    slope_before_deg: float
    slope_after_deg: float
    rise_m: float = 0.0  # steps: how far the profile rises (+) or drops (-) there


@dataclass(frozen=True)
class Profile:
    """The slab's profile ahead: what `edges` found, and how far it was seen."""

    edges: tuple[Edge, ...]
    near_m: float  # the first filled column
    far_m: float  # the last filled column


_KINDS = (EdgeKind.STEP_UP, EdgeKind.STEP_DOWN, EdgeKind.BREAK)  # _edges.c's kind codes


def find_edges(points_xz: np.ndarray, x_from: float, x_to: float) -> Profile | None:
    """The profile's steps and slope breaks between `x_from` and `x_to` (metres ahead), nearest
    first, from (N, 2) x-ahead, z-up points; None if fewer than two levels' worth of columns
    are filled."""
    points_xz = np.asarray(points_xz)
    if points_xz.ndim != 2 or points_xz.shape[1] != 2:
        raise ValueError(f"find_edges: points must be (N, 2) x, z, got shape {points_xz.shape}")
    return find_edges_in_rows(points_xz[:, 0], points_xz[:, 1], x_from, x_to)


def find_edges_in_rows(x_all: np.ndarray, z_all: np.ndarray, x_from: float, x_to: float) -> Profile | None:
    """`find_edges` on the slab's x and z as separate float32 or float64 rows."""
    found = _find_edges(x_all, z_all, x_from, x_to)
    if found is None:
        return None
    near_m, far_m, edges = found
    return Profile(tuple(Edge(x, _KINDS[kind], before, after, rise) for x, kind, before, after, rise in edges),
                   near_m, far_m)  # fmt: skip
