"""The realistic classifier model reproduces the real CNN sequences' statistics (issue 12's table),
and with them the real sequences' verdict on the filters."""

from __future__ import annotations

import numpy as np
import pytest

from efrs_service.config import PROJECT_ROOT
from efrs_service.evaluation.classifier_model import REAL, REAL_FILTER_GAP, _near_change, realistic_probabilities
from efrs_service.evaluation.sequences import load_sequences
from efrs_service.perception.classes import CLASS_NAMES, NUM_CLASSES
from efrs_service.perception.filters import HmmForwardFilter, centred_median, run_filter

# The long-run share rests on ~150 runs of >= 4 per seed and varies by +-0.06 from seed to seed.
SEEDS = range(10)


@pytest.fixture(scope="module")
def walks():
    """True classes of the held-out simulated walks (14 sequences, 10,459 frames)."""
    return load_sequences(PROJECT_ROOT / "models" / "evaluation" / "sequences.npz")


def _runs(mask: np.ndarray) -> list[int]:
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1))


def _generated(walks, environment: str):
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        for walk in walks:
            yield walk, realistic_probabilities(walk.label, environment, rng)


@pytest.mark.parametrize("environment", sorted(REAL))
def test_the_generated_errors_have_the_real_statistics(walks, environment: str) -> None:
    stats = REAL[environment]
    runs: list[int] = []
    wrong_top, right_top = [], []
    frames = errors = near_errors = 0
    for walk, p in _generated(walks, environment):
        assert p.shape == (len(walk.label), NUM_CLASSES)
        assert np.allclose(p.sum(axis=1), 1.0) and (p >= 0).all()
        wrong = p.argmax(axis=1) != walk.label
        runs += _runs(wrong)
        wrong_top += list(p.max(axis=1)[wrong])
        right_top += list(p.max(axis=1)[~wrong])
        frames, errors = frames + len(wrong), errors + int(wrong.sum())
        near_errors += int((wrong & _near_change(walk.label)[0]).sum())
    r = np.asarray(runs)
    assert abs((1 - errors / frames) - stats.accuracy) <= 0.006
    assert abs(r.mean() - stats.run_mean) <= 0.15, r.mean()
    assert np.median(r) == stats.run_median and np.percentile(r, 90) == stats.run_p90
    assert abs(r[r >= 4].sum() / r.sum() - stats.long_run_share) <= 0.05, r[r >= 4].sum() / r.sum()
    assert stats.run_max * 0.5 <= r.max() <= stats.run_max * 2
    top = dict(stats.wrong_top)
    assert abs(np.median(wrong_top) - top[0.5]) <= 0.03 and abs(np.percentile(wrong_top, 90) - top[0.9]) <= 0.02
    top = dict(stats.right_top)
    assert abs(np.percentile(right_top, 10) - top[0.1]) <= 0.02 and abs(np.median(right_top) - top[0.5]) <= 0.02
    assert abs(near_errors / errors - stats.near_change_share) <= 0.05


@pytest.mark.parametrize("environment", sorted(REAL))
def test_on_the_model_the_shipped_hmm_stands_to_the_centred_median_as_on_the_real_sequences(
    walks, environment: str
) -> None:
    """Real sequences: the shipped HMM 96.8 / 96.1 %, the centred median 7 97.3 / 96.0 % (indoor /
    outdoor). A model on which the HMM won by more would flatter every confidence-weighting filter."""
    right = {"raw": 0, "median": 0, "hmm": 0}
    pure = 0
    for walk, p in _generated(walks, environment):
        raw = p.argmax(axis=1)
        for name, out in (("raw", raw), ("median", centred_median(raw, 7)),
                          ("hmm", run_filter(HmmForwardFilter(0.02, 0.005), p))):  # fmt: skip
            right[name] += int((out == walk.label)[walk.pure].sum())
        pure += int(walk.pure.sum())
    accuracy = {k: 100 * v / pure for k, v in right.items()}
    assert accuracy["median"] > accuracy["raw"] + 1.5 and accuracy["hmm"] > accuracy["raw"] + 1.5, accuracy
    assert abs(accuracy["hmm"] - accuracy["median"] - REAL_FILTER_GAP[environment]) <= 0.25, accuracy


def test_the_model_is_reproducible_and_refuses_an_unknown_environment(walks) -> None:
    labels = walks[2].label
    a = realistic_probabilities(labels, "indoor", np.random.default_rng(7))
    b = realistic_probabilities(labels, "indoor", np.random.default_rng(7))
    assert np.array_equal(a, b)
    with pytest.raises(ValueError, match="environment must be one of"):
        realistic_probabilities(labels, "underwater", np.random.default_rng(0))


def test_the_filters_are_compared_on_the_model_with_the_report_seeds_named(walks) -> None:
    from efrs_service.evaluation.realistic import REPORT_SEEDS, TUNING_SEEDS, compare_on_model

    assert not set(REPORT_SEEDS) & set(TUNING_SEEDS)
    hmm = HmmForwardFilter(0.02, 0.005)
    result = compare_on_model(walks[:4], hmm, seeds=range(100, 101))
    assert result["seeds"] == [100, 100] and result["tuning_seeds"] == [TUNING_SEEDS.start, TUNING_SEEDS.stop - 1]
    for environment in REAL:
        part = result["environments"][environment]
        rows = {r["filter"]: r for r in part["filters"]}
        assert list(rows) == ["raw", "median_causal_7", "median_centred_7", hmm.name]
        online, centred = rows[hmm.name], rows["median_centred_7"]
        assert rows["raw"]["added_delay_frames"] == 0.0 and rows["raw"]["spurious_per_min"] > 0
        assert part["passed"] == (online["accuracy_pure"] >= centred["accuracy_pure"]
                                  and online["added_delay_frames"] <= 1.0
                                  and online["spurious_per_min"] <= centred["spurious_per_min"])  # fmt: skip
        name, lowest = online["lowest_class"]
        # The lowest class cannot beat the average over classes.
        assert name in CLASS_NAMES and 0 < lowest <= online["accuracy_pure"] + 1e-9
        # The best lowest class of the hand-built offline filters, the centred median 7 among them.
        offline = part["best_offline"]
        assert offline["tried"] == 24 and offline["filter"]
        assert offline["lowest_class"][1] >= centred["lowest_class"][1] - 1e-12
