"""A classifier with a real pico flexx CNN's error statistics, applied to a walk's true classes.

Filters tuned on our own CNN's scores over our own simulator learn that simulator's errors. The
sequences of real CNN scores from 70 indoor and outdoor walks (71,587 frames, 15 fps; issue 12)
err differently: in bursts (42 % of indoor error frames lie in runs of >= 4), often confidently
(a median top probability of 0.75 at errors, 0.98 at the p90), and around true changes (28 % of
the errors within 7 frames of one). `realistic_probabilities` draws such a score sequence for
any sequence of true classes, so every filter design can be judged on the errors it will meet.

The model, per frame:
- Error runs start at a rate that is higher within `NEAR_CHANGE_FRAMES` of a true change, so that
  the share of errors there matches; their lengths follow `RUN_LENGTH_PMF`, fitted to the mean,
  median, p90 and long-run share of the real runs (checked by `tests/test_classifier_model.py`).
- The wrong class of a run: near a change, the class on the other side of it (switching early or
  late); elsewhere, a class the CNN confuses with the true one (`CONFUSABLE`).
- The top probability follows the real quantiles (piecewise linear through them). Which frames
  get which confidence the table does not say, and it decides how much a confidence-weighting
  filter can gain over a median. Here confidence is correlated from frame to frame (AR(1) in a
  Gaussian copula), longer error runs are surer, and right frames next to an error run are less
  sure, by amounts fitted per environment so that the shipped HMM trails the centred median 7
  indoors and leads it outdoors by what it did on the real sequences; independent draws would
  let it win by 0.4 points indoors. The rest of the mass goes to the true class at an error and to a
  confusable class when right.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from efrs_service.perception.classes import NUM_CLASSES, Terrain

NEAR_CHANGE_FRAMES = 7
# An error rate near changes above this is no longer a classifier's but a coin's.
MAX_NEAR_ERROR_RATE = 0.5
CONFIDENCE_CORRELATION = 0.7
HESITATION_FRAMES = 2

_L, _US, _DS, _UR, _DR = (t.value for t in Terrain)
# What each class is mistaken for away from a change, most likely first.
CONFUSABLE: dict[int, tuple[int, ...]] = {
    _L: (_UR, _DR, _US, _DS),
    _US: (_UR, _L, _DS),
    _DS: (_DR, _L, _US),
    _UR: (_L, _US, _DR),
    _DR: (_L, _DS, _UR),
}
_CONFUSION_WEIGHTS = (0.6, 0.25, 0.1, 0.05)


@dataclass(frozen=True)
class ErrorStatistics:
    """What the real sequences show (issue 12's table), per environment."""

    accuracy: float
    run_mean: float
    run_median: int
    run_p90: int
    run_max: int
    long_run_share: float  # share of error frames in runs of >= 4
    wrong_top: tuple[tuple[float, float], ...]  # (quantile, top probability) at errors
    right_top: tuple[tuple[float, float], ...]  # the same where the classifier is right
    near_change_share: float = 0.28
    # Not in the table: fitted so that the shipped HMM (0.02, 0.005) trails or leads the centred
    # median 7 on this model by what it did on the real sequences (see `REAL_FILTER_GAP`).
    length_confidence: float = 0.0  # how much surer longer error runs are (0: not at all)
    hesitation: float = 0.0  # how much less sure the right frames beside an error run are


REAL = {
    "indoor": ErrorStatistics(
        accuracy=0.950, run_mean=2.1, run_median=1, run_p90=4, run_max=14, long_run_share=0.42,
        wrong_top=((0.0, 0.40), (0.5, 0.75), (0.9, 0.98), (1.0, 0.999)),
        right_top=((0.0, 0.50), (0.1, 0.86), (0.5, 0.98), (1.0, 0.9995)),
        length_confidence=0.5, hesitation=1.0,
    ),
    "outdoor": ErrorStatistics(
        accuracy=0.919, run_mean=1.85, run_median=1, run_p90=3, run_max=28, long_run_share=0.36,
        wrong_top=((0.0, 0.40), (0.5, 0.70), (0.9, 0.98), (1.0, 0.999)),
        right_top=((0.0, 0.45), (0.1, 0.76), (0.5, 0.97), (1.0, 0.9995)),
        length_confidence=0.0, hesitation=0.15,
    ),
}  # fmt: skip
# Pure-frame accuracy of the shipped HMM minus the centred median 7's on the real sequences
# (96.8 - 97.3 indoor, 96.1 - 96.0 outdoor, percentage points).
REAL_FILTER_GAP = {"indoor": -0.5, "outdoor": 0.1}


def _run_length_pmf(short: tuple[float, float, float], continue_p: float, max_length: int) -> np.ndarray:
    """P(length = 1..max_length): masses at 1, 2, 3, then a geometric tail from 4 on."""
    pmf = np.zeros(max_length + 1)
    pmf[1:4] = short
    tail = 1.0 - sum(short)
    lengths = np.arange(4, max_length + 1)
    pmf[4:] = tail * (1 - continue_p) * continue_p ** (lengths - 4)
    pmf[4:] *= tail / pmf[4:].sum()  # the tail beyond max_length folded back in
    return pmf


# Fitted by hand to the table (the tests check what the generator then produces): indoor mean
# 2.10, median 1, p90 4, 42 % of error frames in runs >= 4; outdoor 1.85, 1, 3, 36 % (p90 3 needs
# P(length <= 3) just over 0.9).
RUN_LENGTH_PMF = {
    "indoor": _run_length_pmf((0.545, 0.225, 0.07), 0.66, 40),
    "outdoor": _run_length_pmf((0.63, 0.245, 0.033), 0.80, 40),
}


def _top_quantile(knots: tuple[tuple[float, float], ...], u: np.ndarray) -> np.ndarray:
    q, v = zip(*knots, strict=True)
    return np.interp(u, q, v)


def _correlated_uniforms(n: int, rho: float, rng: np.random.Generator) -> np.ndarray:
    z = np.empty(n)
    e = rng.standard_normal(n)
    z[0] = e[0] if n else 0.0
    scale = math.sqrt(1 - rho * rho)
    for i in range(1, n):
        z[i] = rho * z[i - 1] + scale * e[i]
    return 0.5 * (1.0 + np.vectorize(math.erf)(z / math.sqrt(2.0)))


def _near_change(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: within NEAR_CHANGE_FRAMES of a change of the true class, and the index of the
    nearest change (-1 where there is none)."""
    n = len(labels)
    changes = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    near = np.zeros(n, dtype=bool)
    nearest = np.full(n, -1)
    if len(changes):
        idx = np.arange(n)
        pos = np.clip(np.searchsorted(changes, idx), 1, len(changes)) - 1
        cand = np.stack([changes[pos], changes[np.minimum(pos + 1, len(changes) - 1)]])
        best = cand[np.argmin(np.abs(cand - idx), axis=0), idx]
        nearest = best
        # A change at k sits between frames k - 1 and k: frames k - 7 .. k + 6 are within 7 of it.
        near = (idx >= best - NEAR_CHANGE_FRAMES) & (idx < best + NEAR_CHANGE_FRAMES)
    return near, nearest


def _error_rates(near: np.ndarray, stats: ErrorStatistics) -> tuple[float, float]:
    """Per-frame error rates near and away from changes that give the overall accuracy and, where
    the sequence's changes allow it, the real share of errors near them."""
    n, n_near = len(near), int(near.sum())
    errors = (1.0 - stats.accuracy) * n
    if n_near == 0:
        return 0.0, 1.0 - stats.accuracy
    rate_near = min(MAX_NEAR_ERROR_RATE, stats.near_change_share * errors / n_near)
    rate_far = (errors - rate_near * n_near) / max(n - n_near, 1)
    return rate_near, min(rate_far, MAX_NEAR_ERROR_RATE)


def error_runs(labels: np.ndarray, environment: str, rng: np.random.Generator) -> np.ndarray:
    """The class the model outputs per frame (= the truth except in error runs)."""
    stats, pmf = REAL[environment], RUN_LENGTH_PMF[environment]
    labels = np.asarray(labels, dtype=np.int64)
    n = len(labels)
    out = labels.copy()
    near, nearest = _near_change(labels)
    rate_near, rate_far = _error_rates(near, stats)
    mean_run = float((np.arange(len(pmf)) * pmf).sum())
    # An error fraction e needs runs starting at h per correct frame: e = h m / (1 + h m).
    start = {True: rate_near / (mean_run * (1 - rate_near)), False: rate_far / (mean_run * (1 - rate_far))}
    i = 0
    while i < n:
        if rng.random() >= start[bool(near[i])]:
            i += 1
            continue
        length = int(rng.choice(len(pmf), p=pmf))
        if near[i]:
            k = int(nearest[i])
            wrong = int(labels[k]) if i < k else int(labels[k - 1])  # early: the new class; late: the old
        else:
            options = CONFUSABLE[int(labels[i])]
            weights = np.asarray(_CONFUSION_WEIGHTS[: len(options)])
            wrong = int(options[rng.choice(len(options), p=weights / weights.sum())])
        end = min(n, i + length)
        run = np.arange(i, end)
        run = run[labels[run] != wrong]  # a run that crosses the change is right on the far side
        out[run] = wrong
        i = end + 1  # a run ends on a correct frame
    return out


def _ranks(score: np.ndarray) -> np.ndarray:
    """Uniforms in (0, 1) in the order of `score`: the marginal is then exactly the quantile knots'."""
    u = np.empty(len(score))
    u[np.argsort(score, kind="stable")] = (np.arange(len(score)) + 0.5) / max(len(score), 1)
    return u


def _run_ids(wrong: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: the index of its error run (-1 where right) and that run's length."""
    starts = np.flatnonzero(wrong & ~np.concatenate(([False], wrong[:-1])))
    ids = np.cumsum(wrong & ~np.concatenate(([False], wrong[:-1]))) - 1
    ids = np.where(wrong, ids, -1)
    lengths = np.bincount(ids[wrong], minlength=len(starts)) if wrong.any() else np.zeros(0, np.int64)
    return ids, np.where(wrong, lengths[np.maximum(ids, 0)] if len(lengths) else 0, 0)


def realistic_probabilities(
    labels: np.ndarray,
    environment: str,
    rng: np.random.Generator,
    *,
    length_confidence: float | None = None,
    hesitation: float | None = None,
) -> np.ndarray:
    """(N, 5) probabilities with the real error statistics for the true classes `labels` (N,).

    `length_confidence` and `hesitation` (None: the environment's fitted values) shape which
    frames get which confidence; see `ErrorStatistics`."""
    if environment not in REAL:
        raise ValueError(f"environment must be one of {sorted(REAL)}, got {environment!r}")
    stats = REAL[environment]
    length_confidence = stats.length_confidence if length_confidence is None else length_confidence
    hesitation = stats.hesitation if hesitation is None else hesitation
    labels = np.asarray(labels, dtype=np.int64)
    n = len(labels)
    output = error_runs(labels, environment, rng)
    wrong = output != labels
    # Confidence scores: frame-to-frame correlated noise, plus, at errors, a level per run that
    # grows with its length; ranked separately for right and wrong frames onto the real quantiles.
    noise = _correlated_uniforms(n, CONFIDENCE_CORRELATION, rng)
    ids, lengths = _run_ids(wrong)
    run_level = rng.random(int(ids.max()) + 1 if wrong.any() else 0)
    score = noise.copy()
    if wrong.any():
        score[wrong] = (1 - length_confidence) * (noise[wrong] + run_level[ids[wrong]]) / 2 + \
            length_confidence * (1 - 1 / lengths[wrong])  # fmt: skip
    if hesitation > 0 and wrong.any():
        # Right frames next to an error run: the CNN was unsure there too.
        beside = np.convolve(wrong.astype(float), np.ones(2 * HESITATION_FRAMES + 1), mode="same") > 0
        score[beside & ~wrong] -= hesitation
    u = np.empty(n)
    u[wrong], u[~wrong] = _ranks(score[wrong]), _ranks(score[~wrong])
    top = np.where(wrong, _top_quantile(stats.wrong_top, u), _top_quantile(stats.right_top, u))
    rest = 1.0 - top
    probabilities = np.zeros((n, NUM_CLASSES))
    share = rng.uniform(0.1, 0.9, n)  # of the rest: the true class (at an error) or a confusable one
    for i in range(n):
        second = int(labels[i]) if wrong[i] else CONFUSABLE[int(labels[i])][0]
        others = [c for c in range(NUM_CLASSES) if c not in (output[i], second)]
        # The output must stay the top class: the second, and the other three together, get at
        # most 95 % of its probability.
        runner_up = min(max(rest[i] * share[i], rest[i] - 0.95 * top[i]), 0.95 * top[i])
        probabilities[i, output[i]] = top[i]
        probabilities[i, second] = runner_up
        probabilities[i, others] = (rest[i] - runner_up) * rng.dirichlet(np.ones(len(others)))
    return probabilities
