"""`efrs evaluate --conditions randomised`: walks drawn from the randomised family of conditions
(`simulation/conditions.py`), static starts on every terrain among them, and the filters'
accuracy per condition family (pitch band, frame rate, environment, start, mount error), so a
weakness in one band cannot hide in an average."""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable
from typing import Any

import numpy as np
from tqdm import tqdm

from efrs_service.config import PipelineConfig
from efrs_service.evaluation import metrics as M
from efrs_service.evaluation.sequences import LabelledSequence, run_labelled
from efrs_service.perception.filters import DecisionFilter, HmmForwardFilter, centred_median, run_filter

RANDOMISED_SCENARIOS = ("level_stairs_up_level_ramp_down", "ramp_up_level_stairs_down", "random", "on_level_ground",
                        "on_up_stairs", "on_down_stairs", "on_up_ramp", "on_down_ramp")  # fmt: skip
TARGET_FILTERED = 0.995
TARGET_CLASS = 0.98


def randomised_jobs(count: int, seed: int, duration_s: float | None, config: PipelineConfig) -> list[tuple]:
    """Walk `i`: a scenario in turn, indoor and outdoor alternating, conditions drawn from seed + i."""
    return [(RANDOMISED_SCENARIOS[(i // 2) % len(RANDOMISED_SCENARIOS)], "indoor" if i % 2 == 0 else "outdoor",
             seed + i, duration_s, config) for i in range(count)]  # fmt: skip


def calibrated_mount(true_mount: np.ndarray, nominal: np.ndarray, config: PipelineConfig, seed: int) -> np.ndarray:
    """What `efrs calibrate` makes of three seconds standing on level ground with `true_mount`."""
    from efrs_service.offline.inputs import merge_by_host_time
    from efrs_service.perception.calibration import calibrate_mount
    from efrs_service.perception.step import paired_frames
    from efrs_service.sensing.sync import Synchroniser
    from efrs_service.simulation.standing import simulate_standing

    standing = simulate_standing(3.0, mount=true_mount, seed=seed)
    pairs = [(f, i) for f, i in paired_frames(merge_by_host_time(standing.frames, standing.imu),
                                              Synchroniser(config.sync)) if i is not None]  # fmt: skip
    return calibrate_mount(pairs, nominal, config.geometry.max_range_m).camera_to_imu


def randomised_sequence(job: tuple) -> tuple[LabelledSequence, LabelledSequence, dict[str, Any]]:
    """One walk of the family through the pipeline, with the config's mount and with the mount
    calibrated on a standing start (picklable for a process pool)."""
    from efrs_service.offline.inputs import merge_by_host_time
    from efrs_service.perception.pipeline import Pipeline
    from efrs_service.simulation.conditions import sample_conditions
    from efrs_service.simulation.walk import scenario, simulate_walk

    name, environment, seed, duration_s, config = job
    conditions = sample_conditions(np.random.default_rng([seed, 12]))
    walk_scenario = scenario(name, np.random.default_rng(seed), environment=environment, fps=conditions.fps)
    nominal = np.asarray(config.mount.camera_to_imu, dtype=float)
    # A static start plays from where the wearer stands; an approach to its end (or duration_s).
    walk = simulate_walk(walk_scenario, seed, duration_s=duration_s, conditions=conditions, mount=nominal)
    rows = tuple(tuple(float(v) for v in row) for row in calibrated_mount(walk.mount, nominal, config, seed))
    calibrated = config.with_mount(rows)  # type: ignore[arg-type]
    label = f"{name}_{environment}#{seed}"
    seqs = [run_labelled(label, merge_by_host_time(walk.frames, walk.imu), walk.truths, walk.transitions, c,
                         Pipeline(c), environment, walk_scenario.fps) for c in (config, calibrated)]  # fmt: skip
    return seqs[0], seqs[1], {**conditions.to_dict(), "scenario": name, "environment": environment}


def run_jobs(jobs: list[tuple], workers: int) -> list[tuple[LabelledSequence, LabelledSequence, dict[str, Any]]]:
    if workers > 1 and len(jobs) > 1:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            return list(tqdm(pool.imap(randomised_sequence, jobs), total=len(jobs), desc="randomised", unit="walk"))
    return [randomised_sequence(job) for job in tqdm(jobs, desc="randomised", unit="walk")]


def families(conditions: dict[str, Any]) -> dict[str, str]:
    pitch = conditions["pitch_mean_deg"]
    error = max(abs(v) for v in conditions["mount_error_deg"])
    return {
        "pitch": "32-40 deg" if pitch < 40.0 else "40-48 deg",
        "fps": f"{conditions['fps']:g} fps",
        "environment": conditions["environment"],
        "start": "static on the terrain" if conditions["scenario"].startswith("on_") else "walking up to it",
        "mount error": "< 1.5 deg" if error < 1.5 else "1.5-3 deg",
    }


def _designs(hmm: HmmForwardFilter) -> dict[str, Callable[[LabelledSequence], np.ndarray]]:
    """Raw, the centred median 7, the configured HMM, and the same HMM with each other weighting."""
    designs: dict[str, Callable[[LabelledSequence], np.ndarray]] = {
        "raw": lambda s: s.raw,
        "median_centred_7": lambda s: centred_median(s.raw.tolist(), 7) if len(s.raw) else s.raw,
    }
    variants: list[DecisionFilter] = [hmm]
    for weighting in ("none", "reach", "pitch"):
        if weighting != hmm.weighting:
            variants.append(hmm.replaced(weighting=weighting, blind_reach_m=hmm.blind_reach_m or 0.8,
                                         full_reach_m=hmm.full_reach_m or 1.2))  # fmt: skip
    if (plain := M.without_countdown(hmm)) is not None:
        variants.append(plain)
    for variant in variants:
        designs[variant.name] = lambda s, f=variant: run_filter(f, s.probabilities, s.window_far_m, s.camera_pitch_deg,
                                                                s.countdown)  # fmt: skip
    return designs


def compare_by_family(results: list[tuple[LabelledSequence, LabelledSequence, dict[str, Any]]],
                      hmm: HmmForwardFilter) -> dict[str, Any]:  # fmt: skip
    """Per design and family on the walks as they are (the config's mount, off by the walk's
    error), and overall with the mount calibrated as `efrs calibrate` would."""
    designs = _designs(hmm)
    outputs = {name: [(seq, fn(seq)) for seq, _, _ in results] for name, fn in designs.items()}
    calibrated = {name: M.pure_accuracy([(seq, fn(seq)) for _, seq, _ in results]) for name, fn in designs.items()}
    tags = [families(c) for _, _, c in results]
    by_family: dict[str, dict[str, dict[str, Any]]] = {}
    for family in (tags[0] if tags else {}):
        for value in sorted({t[family] for t in tags}):
            chosen = [i for i, t in enumerate(tags) if t[family] == value]
            by_family.setdefault(family, {})[value] = {
                name: M.pure_accuracy([rows[i] for i in chosen]) for name, rows in outputs.items()}  # fmt: skip
    overall = {name: M.pure_accuracy(rows) for name, rows in outputs.items()}
    online = overall[hmm.name]
    return {
        "walks": len(results), "online_filter": hmm.name, "overall": overall, "by_family": by_family,
        "calibrated": calibrated, "conditions": [c for _, _, c in results],
        "passed_filtered": online["accuracy"] is not None and online["accuracy"] >= TARGET_FILTERED,
        "passed_class": online["lowest_class"] is not None and online["lowest_class"][1] >= TARGET_CLASS,
    }
