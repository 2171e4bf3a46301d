"""Frames the fake camera produces: a supplied source, or a tilted ground plane."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Iterator

import numpy as np

# Made-up but plausible pico flexx intrinsics; the real ones come from the camera's ROM.
FAKE_LENS: dict[str, float] = {
    "cx": 111.5,
    "cy": 85.5,
    "fx": 210.0,
    "fy": 210.0,
    "p1": 0.0,
    "p2": 0.0,
    "k1": 0.0,
    "k2": 0.0,
    "k3": 0.0,
}

Frame = tuple[np.ndarray, np.ndarray]  # points (H, W, 3) float32 camera frame, confidence (H, W) uint8
FrameSource = Callable[[int], Frame] | Iterable[Frame]


def tilted_plane(
    width: int = 224,
    height: int = 171,
    *,
    lens: dict[str, float] = FAKE_LENS,
    camera_height_m: float = 0.5,
    pitch_down_deg: float = 30.0,
    max_range_m: float = 4.0,
    invalid_fraction: float = 0.03,
    seed: int = 0,
) -> Frame:
    """Level ground seen by a camera pitched down, in Royale's frame (x right, y down, z forward).

    Invalid pixels (confidence 0) keep non-zero xyz on purpose: the SDK's convention that they read 0 is
    not something a driver may rely on, so the fake makes the driver's own masking observable.
    """
    u = (np.arange(width, dtype=np.float64) - lens["cx"]) / lens["fx"]
    v = (np.arange(height, dtype=np.float64) - lens["cy"]) / lens["fy"]
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    phi = np.radians(pitch_down_deg)
    up = np.array([0.0, -np.cos(phi), -np.sin(phi)])
    along_up = rays @ up
    with np.errstate(divide="ignore"):
        t = np.where(along_up < 0, -camera_height_m / along_up, np.inf)
    points = rays * np.where(np.isfinite(t), t, 0.0)[..., None]
    rng = np.random.default_rng(seed)
    valid = np.isfinite(t) & (np.linalg.norm(points, axis=-1) <= max_range_m)
    valid &= rng.random((height, width)) >= invalid_fraction
    garbage = rng.uniform(-1.0, 1.0, size=points.shape)
    points = np.where(valid[..., None], points, garbage)
    confidence = np.where(valid, 255, 0).astype(np.uint8)
    return points.astype(np.float32), confidence


def frame_iterator(source: FrameSource | None, width: int, height: int) -> Iterator[Frame]:
    """Frames in delivery order; a callable is asked for frame 0, 1, 2, ...; an iterable simply ends."""
    if source is None:
        still = tilted_plane(width, height)
        return itertools.repeat(still)
    if callable(source):
        fn = source
        return (fn(i) for i in itertools.count())
    return iter(source)


def check_frame(frame: object) -> Frame:
    """A frame source's output, or a ValueError saying what is wrong with it."""
    if not isinstance(frame, tuple) or len(frame) != 2:
        raise ValueError(f"a frame source must yield (points, confidence), got {type(frame).__name__}")
    points, confidence = (np.asarray(a) for a in frame)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points must be (H, W, 3), got shape {points.shape}")
    if confidence.shape != points.shape[:2]:
        raise ValueError(f"confidence must be {points.shape[:2]}, got {confidence.shape}")
    return points.astype(np.float32, copy=False), confidence.astype(np.uint8, copy=False)
