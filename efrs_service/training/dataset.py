"""Training and validation images: the paper database (eqs. 6-9) and simulated walks, mixed.

Every image comes out of the pipeline's own functions (`crop_window` + `binary_image`; for walks
the pipeline's stages 1-3, `side_view`, with `Synchroniser` pairing), so training and run time see the same images.
Splits are by scene, never by frame: the paper database by its index t (all five classes of one
t in the same split), walks by walk. Neighbouring walk frames are near-duplicates; splitting
them frame by frame would overstate accuracy.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import multiprocessing
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from efrs_service.config import PipelineConfig
from efrs_service.offline.inputs import merge_by_host_time
from efrs_service.perception.classes import NUM_CLASSES
from efrs_service.perception.pipeline import SideView, side_view
from efrs_service.perception.projection import binary_image, crop_window
from efrs_service.perception.step import paired_frames
from efrs_service.sensing.sync import Synchroniser
from efrs_service.simulation.paper_db import iter_database
from efrs_service.simulation.walk import check_truth_window
from efrs_service.training.augment import AugmentParams, augment_points, drop_pixels, tilt_imu

log = logging.getLogger(__name__)

SOURCE_PAPER, SOURCE_WALK = 0, 1
WALK_SCENARIOS = ("random", "random", "random", "level_stairs_up_level_ramp_down", "ramp_up_level_stairs_down")
# Walks of the randomised family (`simulation/conditions.py`), in turn as `efrs evaluate --randomised`
# draws them: approaches and static starts on every terrain.
RANDOMISED_SCENARIOS = ("level_stairs_up_level_ramp_down", "ramp_up_level_stairs_down", "random", "on_level_ground",
                        "on_up_stairs", "on_down_stairs", "on_up_ramp", "on_down_ramp")  # fmt: skip


@dataclass(frozen=True)
class WalkSpec:
    """One simulated walk: built-in scenario name (with environment suffix) and seed."""

    scenario: str
    seed: int
    duration_s: float | None = None
    noise: bool = True  # False: exact depth, no dropouts, exact IMU (the look of hand-made test scenes)
    # True: conditions drawn by `sample_conditions` from the seed (camera pitch and height, speed,
    # frame rate, camera noise, a mount seated off and not corrected), as `efrs evaluate --randomised`.
    randomised: bool = False

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def walk_specs(count: int, seed_base: int, duration_s: float | None, noise: bool = True) -> list[WalkSpec]:
    """`count` walks alternating indoor / outdoor, mostly random scenarios, seeds from `seed_base`."""
    out = []
    for i in range(count):
        environment = "indoor" if i % 2 == 0 else "outdoor"
        name = WALK_SCENARIOS[(i // 2) % len(WALK_SCENARIOS)]
        out.append(WalkSpec(f"{name}_{environment}", seed_base + i, duration_s, noise))
    return out


def randomised_walk_specs(count: int, seed_base: int, duration_s: float | None) -> list[WalkSpec]:
    """`count` walks of the randomised family, scenarios in turn, indoor / outdoor alternating."""
    return [WalkSpec(f"{RANDOMISED_SCENARIOS[(i // 2) % len(RANDOMISED_SCENARIOS)]}_{'indoor' if i % 2 == 0 else 'outdoor'}",
                     seed_base + i, duration_s, randomised=True) for i in range(count)]  # fmt: skip


def simulate_spec(spec: WalkSpec, config: PipelineConfig):
    """The walk of `spec`; a randomised one has its mount seated off the config's by its conditions'
    error, which the pipeline (run with the config's mount) does not know: the field before calibration."""
    from efrs_service.simulation.conditions import sample_conditions
    from efrs_service.simulation.walk import scenario, simulate_walk

    if not spec.randomised:
        return simulate_walk(scenario(spec.scenario, np.random.default_rng(spec.seed)), spec.seed,
                             duration_s=spec.duration_s, noise=spec.noise)  # fmt: skip
    # The same draws as `evaluation.families.randomised_sequence` (its seeds are held out).
    conditions = sample_conditions(np.random.default_rng([spec.seed, 12]))
    walk_scenario = scenario(spec.scenario, np.random.default_rng(spec.seed), fps=conditions.fps)
    return simulate_walk(walk_scenario, spec.seed, duration_s=spec.duration_s, noise=spec.noise,
                         conditions=conditions, mount=np.asarray(config.mount.camera_to_imu, dtype=float))  # fmt: skip


WALK_LABELS = ("majority", "anticipate", "anticipate_visible")


@dataclass(frozen=True)
class DataRecipe:
    paper_per_class: int = 1000
    paper_seed: int = 0
    paper_val_fraction: float = 0.4  # the paper's 60 / 40 split
    paper_augmented_copies: int = 2
    train_walks: int = 48
    val_walks: int = 12
    clean_walks: int = 12  # extra training walks rendered without sensor noise (thin, exact profiles)
    train_walk_seed: int = 1000
    clean_walk_seed: int = 3000
    val_walk_seed: int = 5000
    walk_duration_s: float | None = 30.0
    walk_augmented_passes: int = 1
    # Label of a walk frame whose window holds two classes: "majority", or "anticipate": the class
    # of the terrain ahead (the next transition's) once it covers `anticipate_fraction` of the window,
    # or "anticipate_visible": the same once the class ahead is also in view, and a majority that is
    # out of view (a landing hidden above the camera) gives way to the class the image shows.
    walk_label: str = "anticipate"
    anticipate_fraction: float = 0.2
    # Training walks drawn from the randomised family of conditions (seeds disjoint from the
    # evaluation's), each once as simulated and `walk_augmented_passes` times augmented.
    randomised_walks: int = 0
    randomised_walk_seed: int = 20000
    augment: AugmentParams = field(default_factory=AugmentParams)

    def __post_init__(self) -> None:
        if self.walk_label not in WALK_LABELS:
            raise ValueError(f"walk_label must be one of {', '.join(WALK_LABELS)}, got {self.walk_label!r}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["augment"] = self.augment.to_dict()
        if self.randomised_walks == 0:
            # Recipes from before the randomised walks read and hash (cache names) as they did.
            del d["randomised_walks"], d["randomised_walk_seed"]
        return d

    def key(self, config: PipelineConfig) -> str:
        recipe = self.to_dict()
        if self.walk_label == "majority":
            # Majority labels were the only kind at first; their caches keep their names.
            del recipe["walk_label"], recipe["anticipate_fraction"]
        text = json.dumps({"recipe": recipe, "geometry": config.geometry.model_dump(),
                           "sync": config.sync.model_dump(), "mount": config.mount.model_dump()}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class ImageSet:
    images: np.ndarray  # (N, S, S) uint8, 0 / 1
    labels: np.ndarray  # (N,) int64, Terrain order
    source: np.ndarray  # (N,) SOURCE_PAPER / SOURCE_WALK
    group: np.ndarray  # (N,) paper: t; walk: seed
    pure: np.ndarray  # (N,) bool: one class covers >= 90 % of the window (always True for the paper's)
    augmented: np.ndarray  # (N,) bool

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def select(self, mask: np.ndarray) -> ImageSet:
        return ImageSet(*(getattr(self, f.name)[mask] for f in dataclasses.fields(self)))

    @classmethod
    def concat(cls, parts: Sequence[ImageSet], size: int) -> ImageSet:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty(size)
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(cls)))

    @classmethod
    def empty(cls, size: int) -> ImageSet:
        return cls(np.zeros((0, size, size), np.uint8), np.zeros(0, np.int64), np.zeros(0, np.int64),
                   np.zeros(0, np.int64), np.zeros(0, bool), np.zeros(0, bool))

    def class_counts(self) -> np.ndarray:
        return np.bincount(self.labels, minlength=NUM_CLASSES)

    def save(self, path: Path, prefix: str, out: dict) -> None:
        out[f"{prefix}_images"] = np.packbits(self.images.reshape(len(self), -1), axis=1)
        for f in dataclasses.fields(self):
            if f.name != "images":
                out[f"{prefix}_{f.name}"] = getattr(self, f.name)

    @classmethod
    def load(cls, data: dict, prefix: str, size: int) -> ImageSet:
        packed = data[f"{prefix}_images"]
        images = np.unpackbits(packed, axis=1, count=size * size).reshape(-1, size, size)
        return cls(images, *(data[f"{prefix}_{f.name}"] for f in dataclasses.fields(cls) if f.name != "images"))


@dataclass
class Dataset:
    train: ImageSet
    val: ImageSet
    recipe: DataRecipe
    cache_path: Path | None = None


def paper_val_t(per_class: int, seed: int, val_fraction: float) -> set[int]:
    """The t indices of the paper database's validation split (the same for every class)."""
    rng = np.random.default_rng(seed + 1)
    return set(rng.permutation(np.arange(1, per_class + 1))[: round(val_fraction * per_class)].tolist())


def paper_images(recipe: DataRecipe, config: PipelineConfig) -> tuple[ImageSet, ImageSet]:
    """The paper database split by t; the training part also gets augmented copies."""
    g = config.geometry
    n = recipe.paper_per_class
    val_t = paper_val_t(n, recipe.paper_seed, recipe.paper_val_fraction)
    # The augmentation stream continues the split's generator (kept so cached datasets stay reproducible).
    rng = np.random.default_rng(recipe.paper_seed + 1)
    rng.permutation(n)
    rows: dict[bool, list[tuple[np.ndarray, int, int, bool]]] = {True: [], False: []}
    for sample in iter_database(n, recipe.paper_seed):
        is_val = sample.t in val_t
        window = crop_window(sample.points_xz, g.window_m)
        rows[is_val].append((binary_image(window, g.pixel_m, g.image_size), int(sample.label), sample.t, False))
        if not is_val:
            for _ in range(recipe.paper_augmented_copies):
                pts = augment_points(sample.points_xz, rng, recipe.augment)
                image = binary_image(crop_window(pts, g.window_m), g.pixel_m, g.image_size)
                rows[False].append((image, int(sample.label), sample.t, True))

    def build(items: list[tuple[np.ndarray, int, int, bool]]) -> ImageSet:
        if not items:
            return ImageSet.empty(g.image_size)
        images, labels, groups, aug = zip(*items, strict=True)
        count = len(items)
        return ImageSet(np.stack(images), np.array(labels, np.int64), np.full(count, SOURCE_PAPER, np.int64),
                        np.array(groups, np.int64), np.ones(count, bool), np.array(aug, bool))

    return build(rows[False]), build(rows[True])


def walk_frame_images(walk, config: PipelineConfig, rng: np.random.Generator | None = None,
                      augment: AugmentParams | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """(frame index, window image) for each frame the pipeline accepts, run exactly as online.

    With `augment`, the depth frames lose pixels and the IMU gets a slowly drifting tilt error.
    """
    frames, imu = walk.frames, walk.imu
    if augment is not None and rng is not None:
        frames = [drop_pixels(f, rng, augment) for f in frames]
        # A bias plus a slow wander: attitude errors of an IMU are low-frequency.
        east0, north0 = rng.uniform(-augment.max_tilt_deg, augment.max_tilt_deg, 2)
        phase, period = rng.uniform(0, 2 * np.pi, 2), rng.uniform(5.0, 20.0)
        t0 = imu[0].host_time_ns if imu else 0
        tilted = []
        for s in imu:
            t = (s.host_time_ns - t0) / 1e9
            wave = 0.5 * augment.max_tilt_deg * np.sin(2 * np.pi * t / period + phase)
            tilted.append(tilt_imu(s, float(np.clip(east0 + wave[0], -augment.max_tilt_deg, augment.max_tilt_deg)),
                                   float(np.clip(north0 + wave[1], -augment.max_tilt_deg, augment.max_tilt_deg))))
        imu = tilted
    index = {id(f): k for k, f in enumerate(frames)}
    for frame, paired in paired_frames(merge_by_host_time(frames, imu), Synchroniser(config.sync)):
        view = side_view(frame, paired, config)
        if isinstance(view, SideView):
            yield index[id(frame)], view.image


IN_VIEW_MIN = 0.05  # share of the window's points in view below which a class is not in the image


def frame_label(truth, transitions, policy: str, anticipate_fraction: float) -> int:
    label = int(truth.label)
    if truth.pure or truth.next_transition is None or not truth.class_fractions:
        return label
    ahead = int(transitions[truth.next_transition].to_class)
    if policy == "anticipate":
        return ahead if truth.class_fractions[ahead] >= anticipate_fraction else label
    visible = getattr(truth, "visible_fractions", ())
    if policy == "anticipate_visible" and len(visible) and sum(visible) > 0:
        # As "anticipate", but only with the class ahead in the image; and a window whose majority
        # is out of view (a landing above the camera) gets the class the image shows.
        if truth.class_fractions[ahead] >= anticipate_fraction and visible[ahead] >= IN_VIEW_MIN:
            return ahead
        return label if visible[label] >= IN_VIEW_MIN else int(np.argmax(visible))
    return label


def _walk_worker(args: tuple[WalkSpec, PipelineConfig, int, AugmentParams, str, float]) -> ImageSet:
    spec, config, passes, augment, policy, fraction = args
    walk = simulate_spec(spec, config)
    rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(77,)))
    images, labels, pure, aug = [], [], [], []
    for p in range(passes + 1):
        for k, image in walk_frame_images(walk, config, rng if p else None, augment if p else None):
            truth = walk.truths[k]
            if not truth.window_visible:
                continue
            images.append(image)
            labels.append(frame_label(truth, walk.transitions, policy, fraction))
            pure.append(bool(truth.pure))
            aug.append(p > 0)
    n = len(images)
    size = config.geometry.image_size
    if n == 0:
        return ImageSet.empty(size)
    return ImageSet(np.stack(images), np.array(labels, np.int64), np.full(n, SOURCE_WALK, np.int64),
                    np.full(n, spec.seed, np.int64), np.array(pure, bool), np.array(aug, bool))


def walk_images(specs: Sequence[WalkSpec], config: PipelineConfig, passes: int, augment: AugmentParams,
                workers: int = 2, desc: str = "walks", policy: str = "majority",
                anticipate_fraction: float = 0.3) -> ImageSet:
    jobs = [(spec, config, passes, augment, policy, anticipate_fraction) for spec in specs]
    size = config.geometry.image_size
    if not jobs:
        return ImageSet.empty(size)
    if workers > 1 and len(jobs) > 1:
        # spawn, not fork: the parent may already run torch threads.
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            parts = list(tqdm(pool.imap(_walk_worker, jobs), total=len(jobs), desc=desc, unit="walk"))
    else:
        parts = [_walk_worker(job) for job in tqdm(jobs, desc=desc, unit="walk")]
    return ImageSet.concat(parts, size)


def build_dataset(recipe: DataRecipe, config: PipelineConfig, cache_dir: Path | None = None,
                  workers: int = 2) -> Dataset:
    """The mixed dataset, from `cache_dir/<recipe key>.npz` when that exists."""
    if recipe.train_walks or recipe.clean_walks or recipe.randomised_walks or recipe.val_walks:
        check_truth_window(config.geometry.window_m)
    size = config.geometry.image_size
    cache_path = cache_dir / f"dataset-{recipe.key(config)}.npz" if cache_dir is not None else None
    if cache_path is not None and cache_path.is_file():
        with np.load(cache_path) as data:
            log.info("dataset from cache %s", cache_path)
            return Dataset(ImageSet.load(data, "train", size), ImageSet.load(data, "val", size), recipe, cache_path)
    paper_train, paper_val = paper_images(recipe, config)
    specs = walk_specs(recipe.train_walks, recipe.train_walk_seed, recipe.walk_duration_s)
    specs += walk_specs(recipe.clean_walks, recipe.clean_walk_seed, recipe.walk_duration_s, noise=False)
    specs += randomised_walk_specs(recipe.randomised_walks, recipe.randomised_walk_seed, recipe.walk_duration_s)
    walk_train = walk_images(specs, config, recipe.walk_augmented_passes, recipe.augment, workers, "training walks",
                             recipe.walk_label, recipe.anticipate_fraction)
    walk_val = walk_images(walk_specs(recipe.val_walks, recipe.val_walk_seed, recipe.walk_duration_s),
                           config, 0, recipe.augment, workers, "validation walks")
    dataset = Dataset(ImageSet.concat([paper_train, walk_train], size), ImageSet.concat([paper_val, walk_val], size),
                      recipe, cache_path)
    if cache_path is not None:
        cache_path.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {}
        dataset.train.save(cache_path, "train", arrays)
        dataset.val.save(cache_path, "val", arrays)
        tmp = cache_path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(cache_path)
        log.info("dataset cached in %s", cache_path)
    return dataset
