"""The decision filters on the realistic classifier model (`classifier_model`): the walks' true
classes scored as a real pico flexx CNN scores, so a filter is judged on errors it was not
tuned on. Filter parameters may be chosen on `TUNING_SEEDS`; the report uses `REPORT_SEEDS`
only, and says which are which."""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from typing import Any

import numpy as np

from efrs_service.evaluation import metrics as M
from efrs_service.evaluation.classifier_model import REAL, realistic_probabilities
from efrs_service.evaluation.sequences import LabelledSequence
from efrs_service.perception.filters import HmmForwardFilter, centred_median

TUNING_SEEDS = range(0, 10)
REPORT_SEEDS = range(100, 105)
CENTRED = "median_centred_7"
MIN_CLASS_ACCURACY = 0.98
# Hand-built offline filters that see the whole walk, to judge the online filter's lowest class by:
# the HMM smoothed over this grid of switch probabilities x burst starts (0: no bursts), and wider
# centred medians. No bound: a learned decoder reads more (`training/filter_bound.py`).
OFFLINE_SWITCH = (0.002, 0.005, 0.012, 0.02, 0.05)
OFFLINE_BURST = (0.0, 0.0005, 0.005, 0.02)
OFFLINE_MEDIANS = (7, 11, 15, 21)


def scored_as_real(sequences: list[LabelledSequence], environment: str, seed: int) -> list[LabelledSequence]:
    """Each sequence with its CNN scores replaced by the model's for its true classes."""
    rng = np.random.default_rng(seed)
    return [dataclasses.replace(seq, probabilities=realistic_probabilities(seq.label, environment, rng))
            for seq in sequences if len(seq.label)]  # fmt: skip


def _offline_filters(hmm: HmmForwardFilter) -> dict[str, Callable[[LabelledSequence], np.ndarray]]:
    filters: dict[str, Callable[[LabelledSequence], np.ndarray]] = {}
    for switch, burst in itertools.product(OFFLINE_SWITCH, OFFLINE_BURST):
        smoother = hmm.replaced(switch_probability=switch, burst_start=burst, weighting="none", change_prior=0.0,
                                hold_frames=0)  # fmt: skip
        filters[f"{smoother.name}_smoothed"] = lambda s, f=smoother: f.smoothed(s.probabilities)
    for window in OFFLINE_MEDIANS:
        filters[f"median_centred_{window}"] = lambda s, w=window: centred_median(s.raw.tolist(), w)
    return filters


def best_offline(scored: list[LabelledSequence], hmm: HmmForwardFilter) -> dict[str, Any]:
    """The hand-built offline filter (whole walk in view, so no delay at all) whose lowest class is
    highest on `scored`, picked on those very sequences. What these designs can read in the
    scores, not what the scores hold: a GRU that sees only each frame's top class and its
    probability does better, even online (`training/filter_bound.py`; the model card)."""
    best: dict[str, Any] | None = None
    filters = _offline_filters(hmm)
    for name, run in filters.items():
        accuracy = M.pure_accuracy([(seq, run(seq)) for seq in scored])
        lowest = accuracy["lowest_class"]
        if lowest is not None and (best is None or lowest[1] > best["lowest_class"][1]):
            best = {"filter": name, "accuracy_pure": accuracy["accuracy"], "lowest_class": lowest}
    return {**(best or {"filter": None, "accuracy_pure": None, "lowest_class": None}), "tried": len(filters)}


def _row(rows: list[dict], name: str) -> dict:
    return next(r for r in rows if r["filter"] == name)


def compare_on_model(sequences: list[LabelledSequence], hmm: HmmForwardFilter,
                     seeds: range = REPORT_SEEDS) -> dict[str, Any]:  # fmt: skip
    """Per environment of the model: accuracy on pure frames, lowest class accuracy, added delay
    and spurious switches per minute, for raw, the medians and the configured HMM."""
    from efrs_service.evaluation.report import compare_filters  # the walk report's own measures

    minutes = sum(float(s.t_s[-1] - s.t_s[0]) for s in sequences if len(s.t_s) > 1) / 60 * len(seeds)
    out: dict[str, Any] = {"seeds": [seeds.start, seeds.stop - 1], "tuning_seeds": [TUNING_SEEDS.start,
                           TUNING_SEEDS.stop - 1], "environments": {}}  # fmt: skip
    for environment in sorted(REAL):
        scored = [s for seed in seeds for s in scored_as_real(sequences, environment, seed)]
        outputs = [M.filter_outputs(seq, hmm) for seq in scored]
        rows, _ = compare_filters(scored, hmm, outputs)
        table = []
        for name in ("raw", "median_causal_7", CENTRED, hmm.name):
            r = _row(rows, name)
            lowest = M.pure_accuracy([(seq, o[name]) for seq, o in zip(scored, outputs, strict=True)])["lowest_class"]
            table.append({"filter": name, "online": r["online"], "accuracy_pure": r["accuracy_pure"],
                          "lowest_class": lowest,
                          "added_delay_frames": r["added_delay_frames"],
                          "spurious_per_min": r["spurious_switches"] / minutes if minutes else None})  # fmt: skip
        centred, online = _row(table, CENTRED), _row(table, hmm.name)
        passed = (online["accuracy_pure"] >= centred["accuracy_pure"] and (online["added_delay_frames"] or 0) <= 1.0
                  and online["spurious_per_min"] <= centred["spurious_per_min"])  # fmt: skip
        out["environments"][environment] = {"filters": table, "online_filter": hmm.name, "passed": passed,
                                            "best_offline": best_offline(scored, hmm)}  # fmt: skip
    return out

