"""Terrain of a simulated walk: segments along the walking distance s and the 2D profile z(s) they make.

The world is extruded sideways: the surface height depends on s only. Geometry conventions:

- level / ramp: one straight run from the segment's start to its end (ramps at `slope_deg`,
  signed, positive uphill along the walking direction).
- stairs: n = round(length_m / tread_m) treads between n + 1 risers. The first riser stands at
  the segment's start, the last at its end, so the segment covers exactly the flight and the
  landings belong to the neighbouring segments. Up stairs rise by `riser_m` at each riser, down
  stairs drop by it; the flight changes height by (n + 1) * riser_m.

Before s = 0 the ground is level (lead-in) and after the last segment it runs on level (run-out)
so that the camera always has something to see; both are labelled level ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from efrs_service.perception.classes import NUM_CLASSES, Terrain
from efrs_service.simulation.obstacles import Box

LEAD_IN_M = 10.0
RUN_OUT_M = 12.0
BUMP_SPACING_M = 0.05
_BUMP_TAPER_M = 0.2  # bumps fade out near segment ends so joints stay exact
_SMOOTH_WIDTH_M = 0.35  # box filter giving the wearer's mean path over stairs
_SMOOTH_GRID_M = 0.01


@dataclass(frozen=True)
class TerrainSegment:
    kind: Terrain
    length_m: float
    slope_deg: float = 0.0
    tread_m: float = 0.0
    riser_m: float = 0.0
    # Stairs: each tread tilts this much along the walking direction (outdoor treads drain 1-2
    # deg); the nosings keep their heights, so a riser is shorter or taller by tread * tan.
    tread_slope_deg: float = 0.0

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "kind", Terrain(self.kind))
        except ValueError:
            raise ValueError(f"TerrainSegment.kind: {self.kind!r} is not a Terrain class") from None
        if not (math.isfinite(self.length_m) and self.length_m > 0):
            raise ValueError(f"TerrainSegment.length_m must be a positive number, got {self.length_m!r}")
        kind = self.kind
        if self.tread_slope_deg and not kind.is_stairs:
            raise ValueError(f"a {kind.label} segment takes no tread_slope_deg")
        if kind is Terrain.LEVEL_GROUND:
            if self.slope_deg or self.tread_m or self.riser_m:
                raise ValueError("a level_ground segment takes no slope_deg, tread_m or riser_m")
        elif kind in (Terrain.UP_RAMP, Terrain.DOWN_RAMP):
            if self.tread_m or self.riser_m:
                raise ValueError(f"a {kind.label} segment takes no tread_m or riser_m")
            sign = 1.0 if kind is Terrain.UP_RAMP else -1.0
            if not (0.0 < sign * self.slope_deg < 45.0):
                raise ValueError(
                    f"{kind.label}: slope_deg is signed (positive uphill) and must lie in "
                    f"{'(0, 45)' if sign > 0 else '(-45, 0)'}, got {self.slope_deg!r}"
                )
        else:
            if self.slope_deg:
                raise ValueError(f"a {kind.label} segment takes no slope_deg")
            if not (0.05 <= self.tread_m <= 2.0):
                raise ValueError(f"{kind.label}: tread_m must lie in [0.05, 2.0] m, got {self.tread_m!r}")
            if not (0.0 < self.riser_m <= 0.5):
                raise ValueError(f"{kind.label}: riser_m must lie in (0, 0.5] m, got {self.riser_m!r}")
            if not (math.isfinite(self.tread_slope_deg) and abs(self.tread_slope_deg) <= 5.0):
                raise ValueError(f"{kind.label}: tread_slope_deg must lie in [-5, 5], got {self.tread_slope_deg!r}")
            if self.tread_m * math.tan(math.radians(abs(self.tread_slope_deg))) >= self.riser_m:
                raise ValueError(f"{kind.label}: a tread sloping {self.tread_slope_deg} deg would swallow its riser")
            if self.n_treads < 1:
                raise ValueError(
                    f"{kind.label}: length_m {self.length_m} is shorter than half a tread ({self.tread_m} m)"
                )

    @property
    def n_treads(self) -> int:
        return round(self.length_m / self.tread_m) if self.kind.is_stairs else 0

    @property
    def effective_length_m(self) -> float:
        """Length the segment really covers (stairs: a whole number of treads)."""
        return self.n_treads * self.tread_m if self.kind.is_stairs else self.length_m

    @property
    def rise_m(self) -> float:
        """Height change from the segment's start to its end."""
        if self.kind.is_stairs:
            sign = 1.0 if self.kind is Terrain.UP_STAIRS else -1.0
            return sign * (self.n_treads + 1) * self.riser_m
        return math.tan(math.radians(self.slope_deg)) * self.length_m


@dataclass(frozen=True)
class PlacedSegment:
    """A segment placed on the walking distance axis. index -1 = lead-in, len(segments) = run-out."""

    index: int
    kind: Terrain
    start_s: float
    end_s: float
    z_start: float
    z_end: float
    slope_deg: float | None
    tread_m: float | None
    riser_m: float | None
    tread_slope_deg: float = 0.0

    def to_dict(self) -> dict:
        return {
            "index": self.index,
            "kind": self.kind.label,
            "start_s": self.start_s,
            "end_s": self.end_s,
            "z_start": self.z_start,
            "z_end": self.z_end,
            "slope_deg": self.slope_deg,
            "tread_m": self.tread_m,
            "riser_m": self.riser_m,
            "tread_slope_deg": self.tread_slope_deg,
        }


def _place(segments: tuple[TerrainSegment, ...]) -> list[PlacedSegment]:
    placed = [PlacedSegment(-1, Terrain.LEVEL_GROUND, -LEAD_IN_M, 0.0, 0.0, 0.0, 0.0, None, None)]
    s, z = 0.0, 0.0
    for i, seg in enumerate(segments):
        end, z_end = s + seg.effective_length_m, z + seg.rise_m
        if seg.kind.is_stairs:
            geometry: tuple = (None, seg.tread_m, seg.riser_m)
        else:
            geometry = (float(seg.slope_deg), None, None)
        placed.append(PlacedSegment(i, seg.kind, s, end, z, z_end, *geometry, tread_slope_deg=seg.tread_slope_deg))
        s, z = end, z_end
    placed.append(PlacedSegment(len(segments), Terrain.LEVEL_GROUND, s, s + RUN_OUT_M, z, z, 0.0, None, None))
    return placed


def _bump_function(rng: np.random.Generator | None, amplitude_m: float):
    if rng is None or amplitude_m <= 0:
        return None
    wavelengths = rng.uniform(0.25, 2.5, size=4)
    phases = rng.uniform(0, 2 * np.pi, size=4)
    weights = rng.uniform(0.5, 1.0, size=4)
    weights *= amplitude_m / weights.sum()

    def bump(s: np.ndarray) -> np.ndarray:
        arg = 2 * np.pi * s[:, None] / wavelengths[None, :] + phases[None, :]
        return np.sin(arg) @ weights

    return bump


def _road_vertices(p: PlacedSegment, bump) -> tuple[np.ndarray, np.ndarray]:
    length = p.end_s - p.start_s
    n = max(1, math.ceil(length / BUMP_SPACING_M)) if bump is not None else 1
    s = np.linspace(p.start_s, p.end_s, n + 1)
    z = p.z_start + (s - p.start_s) * (p.z_end - p.z_start) / length
    if bump is not None:
        taper = np.clip(np.minimum(s - p.start_s, p.end_s - s) / _BUMP_TAPER_M, 0.0, 1.0)
        z = z + bump(s) * taper
    return s, z


def tread_plane_distance(p: PlacedSegment) -> float:
    """The riser height as the pipeline defines it: the perpendicular distance between successive
    tread planes. Level treads: the riser. Treads sloping by a (rising along the walk) step up
    by riser - tread tan(a) at the same x on up stairs, and down by riser + tread tan(a) on down
    stairs (`_stair_vertices`), times cos(a) to the planes' normal."""
    assert p.tread_m is not None and p.riser_m is not None
    a = math.radians(p.tread_slope_deg)
    sign = 1.0 if p.kind is Terrain.UP_STAIRS else -1.0
    return (p.riser_m - sign * p.tread_m * math.tan(a)) * math.cos(a)


def _stair_vertices(p: PlacedSegment) -> tuple[np.ndarray, np.ndarray]:
    assert p.tread_m is not None and p.riser_m is not None
    n = round((p.end_s - p.start_s) / p.tread_m)
    sign = 1.0 if p.kind is Terrain.UP_STAIRS else -1.0
    k = np.arange(n + 1)
    s = np.repeat(p.start_s + k * p.tread_m, 2)
    tops = p.z_start + sign * p.riser_m * (k + 1)
    # A sloping tread ends higher or lower than its nosing: the next riser starts from there.
    drift = p.tread_m * math.tan(math.radians(p.tread_slope_deg))
    bottoms = np.concatenate(([p.z_start], tops[:-1] + drift))
    z = np.stack([bottoms, tops], axis=1).ravel()
    return s, z


def _with_curbs(s: np.ndarray, z: np.ndarray, curbs: tuple[tuple[float, float], ...]) -> tuple[np.ndarray, ...]:
    for at, dz in curbs:
        if not (math.isfinite(at) and math.isfinite(dz) and 0.0 < abs(dz) <= 0.5):
            raise ValueError(f"a curb is (s, dz) with 0 < |dz| <= 0.5 m, got {(at, dz)}")
        i = int(np.searchsorted(s, at, side="right"))
        z_at = float(np.interp(at, s, z))
        s = np.concatenate([s[:i], [at, at], s[i:]])
        z = np.concatenate([z[:i], [z_at, z_at + dz], z[i:] + dz])
    return s, z


class TerrainProfile:
    """The polyline z(s) (vertices with non-decreasing s; equal s = a vertical riser) plus side walls.

    `walls_m` = (left, right): distance of the wall planes from the walking line (u = +left,
    u = -right), None for no wall. `obstacles`: boxes standing in the way. `curbs`: (s, dz), a
    single vertical step of dz at s that raises or lowers everything beyond it.
    """

    def __init__(
        self,
        segments: tuple[TerrainSegment, ...] | list[TerrainSegment],
        *,
        walls_m: tuple[float | None, float | None] = (None, None),
        unevenness_m: float = 0.0,
        rng: np.random.Generator | None = None,
        obstacles: tuple[Box, ...] = (),
        curbs: tuple[tuple[float, float], ...] = (),
    ) -> None:
        segments = tuple(segments)
        if not segments:
            raise ValueError("a terrain profile needs at least one segment")
        for side, wall in zip(("left", "right"), walls_m, strict=True):
            if wall is not None and not (0.05 <= wall <= 20.0):
                raise ValueError(f"{side} wall distance must lie in [0.05, 20] m or be None, got {wall!r}")
        self.segments = segments
        self.walls_m = (walls_m[0], walls_m[1])
        self.obstacles = tuple(obstacles)
        self.curbs = tuple((float(at), float(dz)) for at, dz in curbs)
        self.placed = tuple(_place(segments))
        self.end_s = self.placed[-1].start_s
        bump = _bump_function(rng, unevenness_m)
        parts_s, parts_z = [], []
        for p in self.placed:
            s, z = _stair_vertices(p) if p.kind.is_stairs else _road_vertices(p, bump)
            parts_s.append(s)
            parts_z.append(z)
        s_all, z_all = _with_curbs(np.concatenate(parts_s), np.concatenate(parts_z), self.curbs)
        keep = np.ones(len(s_all), dtype=bool)
        keep[1:] = (np.abs(np.diff(s_all)) > 1e-12) | (np.abs(np.diff(z_all)) > 1e-12)
        self.s = s_all[keep]
        self.z = z_all[keep]
        self._starts = np.array([p.start_s for p in self.placed])
        grid = np.arange(self.s[0], self.s[-1] + _SMOOTH_GRID_M / 2, _SMOOTH_GRID_M)
        half = round(_SMOOTH_WIDTH_M / _SMOOTH_GRID_M / 2)
        padded = np.pad(self.height_at(grid), half, mode="edge")
        kernel = np.full(2 * half + 1, 1.0 / (2 * half + 1))
        self._smooth_grid, self._smooth_z = grid, np.convolve(padded, kernel, mode="valid")

    def height_at(self, s: np.ndarray | float, side: str = "right") -> np.ndarray:
        """Surface height at s; at a riser, side='right' gives the height just past it, 'left' before."""
        q = np.atleast_1d(np.asarray(s, dtype=float))
        if side == "right":
            i = np.clip(np.searchsorted(self.s, q, side="right") - 1, 0, len(self.s) - 2)
        else:
            i = np.clip(np.searchsorted(self.s, q, side="left") - 1, 0, len(self.s) - 2)
        s0, s1, z0, z1 = self.s[i], self.s[i + 1], self.z[i], self.z[i + 1]
        ds = s1 - s0
        frac = np.where(ds > 0, (q - s0) / np.where(ds > 0, ds, 1.0), 1.0)
        return z0 + np.clip(frac, 0.0, 1.0) * (z1 - z0)

    def smoothed_height(self, s: np.ndarray | float) -> np.ndarray:
        """The height the wearer's body follows: the profile averaged over about one tread."""
        return np.interp(np.asarray(s, dtype=float), self._smooth_grid, self._smooth_z)

    def segment_at(self, s: float) -> PlacedSegment:
        i = int(np.clip(np.searchsorted(self._starts, s, side="right") - 1, 0, len(self.placed) - 1))
        return self.placed[i]

    def kinds_at(self, s: np.ndarray) -> np.ndarray:
        """Terrain class (int) of the segment under each walking distance in `s`."""
        starts = np.array([p.start_s for p in self.placed])
        kinds = np.array([int(p.kind) for p in self.placed])
        return kinds[np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(kinds) - 1)]

    def coverage(self, start_s: float, end_s: float) -> tuple[np.ndarray, PlacedSegment | None]:
        """Fraction of [start_s, end_s] covered by each class, and the largest-covering segment of
        the dominant class."""
        fractions = np.zeros(NUM_CLASSES)
        overlaps = []
        width = end_s - start_s
        for p in self.placed:
            overlap = min(end_s, p.end_s) - max(start_s, p.start_s)
            overlaps.append(max(0.0, overlap))
            fractions[p.kind] += max(0.0, overlap)
        total = fractions.sum()
        if width <= 0 or total <= 0:
            return fractions, None
        fractions /= total
        dominant = int(np.argmax(fractions))
        best = max(
            (i for i, p in enumerate(self.placed) if p.kind == dominant), key=lambda i: overlaps[i]
        )
        return fractions, self.placed[best]


# Built-in terrain sequences: indoor stairs follow building codes, outdoor ones are shallower
# and deeper; "any" spans the whole range the simulator is meant to cover.
_STAIR_SIZES = {
    "indoor": ((0.27, 0.32), (0.15, 0.18)),
    "outdoor": ((0.30, 0.40), (0.10, 0.16)),
    "any": ((0.25, 0.40), (0.10, 0.20)),
}


def _level(rng: np.random.Generator, lo: float, hi: float) -> TerrainSegment:
    return TerrainSegment(Terrain.LEVEL_GROUND, float(rng.uniform(lo, hi)))


def _stairs(kind: Terrain, rng: np.random.Generator, sizes: str) -> TerrainSegment:
    tread_range, riser_range = _STAIR_SIZES[sizes]
    tread = float(rng.uniform(*tread_range))
    return TerrainSegment(kind, int(rng.integers(5, 12)) * tread, tread_m=tread, riser_m=float(rng.uniform(*riser_range)))


def _ramp(kind: Terrain, rng: np.random.Generator, sizes: str) -> TerrainSegment:
    steepest = 10.0 if sizes == "indoor" else 16.0
    sign = 1.0 if kind is Terrain.UP_RAMP else -1.0
    return TerrainSegment(kind, float(rng.uniform(3.0, 6.0)), slope_deg=sign * float(rng.uniform(4.0, steepest)))


def _random_segments(rng: np.random.Generator) -> list[TerrainSegment]:
    segments = [_level(rng, 3.0, 5.0)]
    previous: Terrain | None = None
    for _ in range(int(rng.integers(5, 9))):
        choices = [k for k in Terrain if k is not Terrain.LEVEL_GROUND and k is not previous]
        kind = Terrain(int(rng.choice(choices)))
        # A ramp running straight into stairs of the same direction (or back) happens; anything
        # else gets a landing in between.
        same_way = previous is not None and (previous in (Terrain.UP_RAMP, Terrain.UP_STAIRS)) == (
            kind in (Terrain.UP_RAMP, Terrain.UP_STAIRS)
        ) and previous.is_stairs != kind.is_stairs
        if previous is not None and not (same_way and rng.random() < 0.3):
            segments.append(_level(rng, 2.0, 5.0))
        segments.append(_stairs(kind, rng, "any") if kind.is_stairs else _ramp(kind, rng, "any"))
        previous = kind
    segments.append(_level(rng, 4.0, 6.0))
    return segments


def builtin_segments(base: str, rng: np.random.Generator, sizes: str) -> list[TerrainSegment]:
    """Segments of a built-in scenario ("level", "level_stairs_up_level_ramp_down",
    "ramp_up_level_stairs_down", "random"); geometry drawn from rng."""
    up_stairs = _stairs(Terrain.UP_STAIRS, rng, sizes)
    down_stairs = _stairs(Terrain.DOWN_STAIRS, rng, sizes)
    up_ramp, down_ramp = _ramp(Terrain.UP_RAMP, rng, sizes), _ramp(Terrain.DOWN_RAMP, rng, sizes)
    if base == "level":
        return [TerrainSegment(Terrain.LEVEL_GROUND, 80.0)]
    if base == "level_stairs_up_level_ramp_down":
        return [_level(rng, 4, 6), up_stairs, _level(rng, 3, 5), down_ramp, _level(rng, 4, 6)]
    if base == "ramp_up_level_stairs_down":
        return [_level(rng, 4, 6), up_ramp, _level(rng, 3, 5), down_stairs, _level(rng, 4, 6)]
    if base == "random":
        return _random_segments(rng)
    if base.startswith("on_"):
        # A walk that starts on the terrain (a static start: no approach to see it coming).
        first = {"on_level_ground": _level(rng, 6, 9), "on_up_stairs": up_stairs, "on_down_stairs": down_stairs,
                 "on_up_ramp": up_ramp, "on_down_ramp": down_ramp}.get(base)  # fmt: skip
        if first is not None:
            if first.kind.is_stairs:  # long enough to be seen as a flight, not a step
                first = TerrainSegment(first.kind, max(first.length_m, 8 * (first.tread_m or 0.3)),
                                       tread_m=first.tread_m, riser_m=first.riser_m)  # fmt: skip
            return [first, _level(rng, 4, 6)]
    raise ValueError(f"unknown built-in terrain {base!r}")
