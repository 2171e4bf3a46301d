"""The paper's pipeline as it is written, in plain numpy: the yardstick for the production
pipeline's speed (issue 13: >= 4x, interleaved on the same frames).

Literal, not slow on purpose: each step is what eqs. 1-5 say, done the obvious numpy way.
1. eq. 1: every pixel rotated into the gravity frame in float64 (`points @ R.T`);
2. eq. 2: the slab |y| <= half width, valid pixels within range;
3. eq. 3: the first metre ahead, the metre above its lowest point, as a 100 x 100 occupancy image;
4. the same CNN in fp32; the paper's median filter over the last 7 classes (causal: online);
5. eq. 4: least-squares slope from centred sums;
6. eq. 5: RANSAC, `RANSAC_TRIALS` random points' heights per horizontal line: the one with most
   inliers within d, then the best among the rest; height from the lines' median z, width
   from their largest x.
Unlike production it has no flying-pixel filter, unknown checks, mount refinement or
countdown: only what the paper describes.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.benchmarks.reference import ground_rotation
from efrs_service.config import PipelineConfig
from efrs_service.perception.classes import CLASS_NAMES, Terrain
from efrs_service.perception.classifier import Classifier, load_classifier

RANSAC_TRIALS = 10  # the authors' setting
MEDIAN_FRAMES = 7


@dataclass(frozen=True)
class PaperEstimate:
    raw_class: str | None
    filtered_class: str | None
    slope_deg: float | None = None
    stair_width_m: float | None = None
    stair_height_m: float | None = None


def ransac_level(z: np.ndarray, d: float, rng: np.random.Generator) -> np.ndarray:
    """Eq. 5's horizontal line: of `RANSAC_TRIALS` sampled heights, the inliers of the best."""
    best = np.zeros(z.shape[0], dtype=bool)
    for zs in z[rng.integers(0, z.shape[0], RANSAC_TRIALS)]:
        inliers = np.abs(z - zs) <= d
        if inliers.sum() > best.sum():
            best = inliers
    return best


def stairs_eq5(x: np.ndarray, z: np.ndarray, d: float, rng: np.random.Generator) -> tuple[float, float] | None:
    """(width, height) from two RANSAC horizontal lines, or None without two lines."""
    if x.shape[0] < 2:
        return None
    first = ransac_level(z, d, rng)
    rest = ~first
    if rest.sum() < 2:
        return None
    second_of_rest = ransac_level(z[rest], d, rng)
    x2, z2 = x[rest][second_of_rest], z[rest][second_of_rest]
    height = abs(float(np.median(z2)) - float(np.median(z[first])))
    width = abs(float(np.max(x2)) - float(np.max(x[first])))
    return width, height


def slope_eq4(x: np.ndarray, z: np.ndarray) -> float | None:
    dx = x - x.mean()
    sxx = float(np.sum(dx * dx))
    if sxx < 1e-9:
        return None
    return float(np.degrees(np.arctan(np.sum(dx * (z - z.mean())) / sxx)))


class PaperPipeline:
    """Eqs. 1-5 frame by frame; `process(frame, imu)` as `Pipeline.process`."""

    def __init__(self, config: PipelineConfig, classifier: Classifier | None = None, seed: int = 0) -> None:
        self.config = config
        self.classifier = classifier if classifier is not None else load_classifier(config.with_precision("fp32"))
        self.history: deque[int] = deque(maxlen=MEDIAN_FRAMES)
        self.rng = np.random.default_rng(seed)

    def process(self, frame: DepthFrame, imu: ImuSample | None) -> PaperEstimate:
        g = self.config.geometry
        if imu is None:
            return PaperEstimate(None, None)
        rotation = ground_rotation(imu.quaternion, self.config.mount.camera_to_imu)
        points = frame.points.reshape(-1, 3).astype(np.float64) @ rotation.T  # eq. 1
        valid = frame.confidence.reshape(-1) > 0
        distance = np.linalg.norm(frame.points.reshape(-1, 3), axis=1)
        keep = valid & (distance > 0) & (distance <= g.max_range_m) & (np.abs(points[:, 1]) <= g.slab_half_width_m)
        x, z = points[keep, 0], points[keep, 2]  # eq. 2
        if x.shape[0] < g.min_slab_points:
            return PaperEstimate(None, None)
        near = x <= x.min() + g.window_m  # eq. 3
        z_min = z[near].min()
        inside = near & (z <= z_min + g.window_m)
        x, z = x[inside], z[inside]
        image = np.zeros((g.image_size, g.image_size), dtype=np.uint8)
        cols = np.clip(((x - x.min()) / g.pixel_m).astype(int), 0, g.image_size - 1)
        rows = np.clip(((z - z_min) / g.pixel_m).astype(int), 0, g.image_size - 1)
        image[rows, cols] = 1
        raw = int(np.argmax(self.classifier(image)))
        self.history.append(raw)
        filtered = Counter(self.history).most_common(1)[0][0]
        terrain = Terrain(filtered)
        if terrain.is_stairs:
            found = stairs_eq5(x, z, self.config.stairs.inlier_distance_m, self.rng)
            width, height = found if found is not None else (None, None)
            return PaperEstimate(CLASS_NAMES[raw], CLASS_NAMES[filtered], stair_width_m=width, stair_height_m=height)
        return PaperEstimate(CLASS_NAMES[raw], CLASS_NAMES[filtered], slope_deg=slope_eq4(x, z))
