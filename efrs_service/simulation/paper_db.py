"""The paper's simulation database (section III.A, eqs. 6-9): side-view points of the five classes.

Geometry and noise are the paper's: noise = 0.01 * rand with rand uniform in (-1, 1); stair
width 0.32 + 0.05 sin t, height +-0.15 + 0.05 sin t; ramp angle +-15 + 5 sin t degrees;
t = 1..n. Points are laid on a regular grid along x (the paper does not give its density; 2 mm
is about what a pico flexx gives at 1 m over the 0.2 m slab).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from efrs_service.perception.classes import CLASS_NAMES, Terrain
from efrs_service.perception.projection import Window, binary_image, crop_window

GRID_M = 0.002
NOISE_M = 0.01


@dataclass(frozen=True)
class PaperSample:
    label: Terrain
    t: int
    points_xz: np.ndarray  # (N, 2) float32
    slope_deg: float | None
    stair_width_m: float | None
    stair_height_m: float | None


def _noise(rng: np.random.Generator, n: int) -> np.ndarray:
    return NOISE_M * rng.uniform(-1.0, 1.0, n)


def _stairs(w: float, h: float, rng: np.random.Generator) -> np.ndarray:
    """Eqs. 7/8: four treads and three risers; risers at 0.21 (up) or 0.19 (down) + k w."""
    x = np.arange(0.0, 1.0, GRID_M)
    edges = np.array([0.2, 0.2 + w, 0.2 + 2 * w])
    level = np.searchsorted(edges, x, side="right")
    treads = np.column_stack((x, level * h + _noise(rng, x.size)))
    riser_x0 = 0.21 if h > 0 else 0.19
    risers = []
    for k in range(3):
        lo, hi = sorted((k * h + 0.01 * np.sign(h), (k + 1) * h - 0.01 * np.sign(h)))
        z = np.arange(lo, hi, GRID_M)
        risers.append(np.column_stack((riser_x0 + k * w + _noise(rng, z.size), z)))
    return np.vstack([treads, *risers])


def generate_sample(label: Terrain, t: int, rng: np.random.Generator) -> PaperSample:
    s = np.sin(t)
    x = np.arange(0.0, 1.0, GRID_M)
    slope = width = height = None
    if label == Terrain.LEVEL_GROUND:
        points = np.column_stack((x, _noise(rng, x.size)))
        slope = 0.0
    elif label.is_stairs:
        width = 0.32 + 0.05 * s
        signed_h = (0.15 if label == Terrain.UP_STAIRS else -0.15) + 0.05 * s
        points = _stairs(width, signed_h, rng)
        height = abs(signed_h)
    else:
        slope = (15.0 if label == Terrain.UP_RAMP else -15.0) + 5.0 * s
        points = np.column_stack((x, np.tan(np.radians(slope)) * x + _noise(rng, x.size)))
    return PaperSample(label, t, points.astype(np.float32), slope, width, height)


def iter_database(samples_per_class: int, seed: int) -> Iterator[PaperSample]:
    rng = np.random.default_rng(seed)
    for label in Terrain:
        for t in range(1, samples_per_class + 1):
            yield generate_sample(label, t, rng)


def sample_window(sample: PaperSample, window_m: float = 1.0) -> Window:
    return crop_window(sample.points_xz, window_m)


def sample_image(sample: PaperSample, window_m: float = 1.0, pixel_m: float = 0.01) -> np.ndarray:
    return binary_image(sample_window(sample, window_m), pixel_m, round(window_m / pixel_m))


def write_database(samples: list[PaperSample], out_dir: Path, window_m: float = 1.0, pixel_m: float = 0.01) -> Path:
    """One `paper_db.npz`: images (N, S, S) uint8, labels, t, truth, and the 2D points (ragged, with offsets)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    lengths = np.array([s.points_xz.shape[0] for s in samples])

    def column(name: str) -> np.ndarray:
        return np.array([np.nan if getattr(s, name) is None else getattr(s, name) for s in samples])

    path = out_dir / "paper_db.npz"
    np.savez_compressed(
        path,
        images=np.stack([sample_image(s, window_m, pixel_m) for s in samples]),
        labels=np.array([int(s.label) for s in samples], dtype=np.int64),
        class_names=np.array(CLASS_NAMES),
        t=np.array([s.t for s in samples]),
        slope_deg=column("slope_deg"),
        stair_width_m=column("stair_width_m"),
        stair_height_m=column("stair_height_m"),
        points_xz=np.concatenate([s.points_xz for s in samples]),
        point_offsets=np.concatenate(([0], np.cumsum(lengths))),
    )
    return path
