"""Stage 4, decision filters (section II.F): one probability vector in, one class out, per frame.

The paper replaces each frame's class with the median of a centred window (7 frames indoor, 11
outdoor). Offline that costs nothing; online the centre of the window is (window - 1) / 2 frames
in the past, so the causal form returns the same values that many frames late.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from efrs_service.perception.classes import NUM_CLASSES


class DecisionFilter(Protocol):
    """Online filter: `update` takes the classifier's probabilities for one frame, how far ahead
    of the camera that frame's window reaches (metres) and the camera's pitch below the horizon
    by the IMU (degrees); None where unknown."""

    name: str

    @property
    def delay_frames(self) -> float: ...

    def update(self, probabilities: np.ndarray, window_far_m: float | None = None,
               camera_pitch_deg: float | None = None) -> int: ...  # fmt: skip

    def reset(self) -> None: ...

    @property
    def current(self) -> int | None:
        """The class it last gave, without new evidence (None before any)."""
        ...


def _check(probabilities: np.ndarray) -> np.ndarray:
    p = np.asarray(probabilities, dtype=np.float64)
    if p.shape != (NUM_CLASSES,) or not np.isfinite(p).all():
        raise ValueError(f"expected {NUM_CLASSES} finite class probabilities, got {p.tolist()}")
    return p


def _unit(value: float) -> float:
    """value clipped to [0, 1], as a float (np.clip's result for a finite one)."""
    return float(min(1.0, max(0.0, value)))


def _median_label(labels: Sequence[int]) -> int:
    ordered = sorted(labels)
    return int(ordered[(len(ordered) - 1) // 2])


class RawArgmax:
    """No filtering: the classifier's own decision."""

    name = "raw"
    delay_frames = 0.0

    def __init__(self) -> None:
        self._last: int | None = None

    def update(self, probabilities: np.ndarray, window_far_m: float | None = None,
               camera_pitch_deg: float | None = None) -> int:  # fmt: skip
        self._last = int(np.argmax(_check(probabilities)))
        return self._last

    def reset(self) -> None:
        self._last = None

    @property
    def current(self) -> int | None:
        return self._last


class CausalMedianFilter:
    """The paper's median of class labels over the last `window` frames."""

    def __init__(self, window: int) -> None:
        if window < 1 or window % 2 == 0:
            raise ValueError(f"median window must be a positive odd number of frames, got {window}")
        self.window = window
        self.name = f"median_causal_{window}"
        self._labels: deque[int] = deque(maxlen=window)

    @property
    def delay_frames(self) -> float:
        return (self.window - 1) / 2

    def update(self, probabilities: np.ndarray, window_far_m: float | None = None,
               camera_pitch_deg: float | None = None) -> int:  # fmt: skip
        self._labels.append(int(np.argmax(_check(probabilities))))
        return _median_label(self._labels)

    def reset(self) -> None:
        self._labels.clear()

    @property
    def current(self) -> int | None:
        return _median_label(self._labels) if self._labels else None


def centred_median(labels: Sequence[int], window: int) -> np.ndarray:
    """Offline form: each frame gets the median of the window centred on it (truncated at the ends)."""
    if window < 1 or window % 2 == 0:
        raise ValueError(f"median window must be a positive odd number of frames, got {window}")
    labels = list(labels)
    half = window // 2
    return np.array(
        [_median_label(labels[max(0, i - half) : i + half + 1]) for i in range(len(labels))], dtype=np.int64
    )


class HmmForwardFilter:
    """Causal Bayesian forward filter: the class ahead is a hidden Markov chain, the CNN's
    probabilities are its per-frame evidence.

    Each frame: prior = belief @ T, where T keeps the class with 1 - `switch_probability` and
    moves to each other class with switch_probability / 4; belief = prior * (p + floor),
    normalised. The floor bounds how much one frame can say (a CNN that is wrongly sure,
    p = 0.999 for a wrong class, moves the belief by at most (1 + floor) / floor), so an
    isolated error is outvoted by the history while a run of a few consistent frames switches.
    Unlike a median it costs no fixed delay: a confident, consistent change switches within a
    frame or two.

    Beyond the paper: a frame's evidence may be tempered (likelihood ** w). Every gait cycle
    swings a knee camera down to the feet, where the window shows the terrain being walked on,
    not the terrain coming; counting those frames fully flips a change seen further ahead back
    to the old class for part of each cycle. `weighting`:
    - "pitch" (default): w falls from 1 at `full_pitch_deg` to 0 at `blind_pitch_deg` of camera
      pitch below the horizon, which the IMU measures directly, whatever the terrain;
    - "reach": w falls from 1 at a window reaching `full_reach_m` ahead to 0 at `blind_reach_m`.
      A proxy tuned to one simulated gait: the first riser of a stair ends the window close to
      the camera too, and this weighting then throws away the evidence of stairs underfoot;
    - "none": every frame counts fully.
    """

    def __init__(
        self,
        switch_probability: float = 0.02,
        min_likelihood: float = 0.005,
        blind_reach_m: float = 0.0,
        full_reach_m: float = 0.0,
        *,
        weighting: str | None = None,
        full_pitch_deg: float = 45.0,
        blind_pitch_deg: float = 60.0,
    ) -> None:
        if not 0.0 < switch_probability < 0.5:
            raise ValueError(f"switch_probability must lie in (0, 0.5), got {switch_probability}")
        if not 0.0 < min_likelihood <= 1.0:
            raise ValueError(f"min_likelihood must lie in (0, 1], got {min_likelihood}")
        if blind_reach_m < 0.0 or full_reach_m < 0.0 or (full_reach_m > 0.0 and blind_reach_m > full_reach_m):
            raise ValueError(f"need 0 <= blind_reach_m <= full_reach_m, got {blind_reach_m}, {full_reach_m}")
        if not 0.0 <= full_pitch_deg < blind_pitch_deg <= 90.0:
            raise ValueError(f"need 0 <= full_pitch_deg < blind_pitch_deg <= 90, got {full_pitch_deg}, {blind_pitch_deg}")
        # Without an explicit weighting, reach distances given mean the reach weighting (as before).
        weighting = weighting if weighting is not None else ("reach" if full_reach_m > 0 else "none")
        if weighting not in ("none", "reach", "pitch"):
            raise ValueError(f"weighting must be none, reach or pitch, got {weighting!r}")
        if weighting == "reach" and full_reach_m <= 0.0:
            raise ValueError("the reach weighting needs full_reach_m > 0")
        self.weighting = weighting
        self.blind_reach_m = blind_reach_m
        self.full_reach_m = full_reach_m
        self.full_pitch_deg, self.blind_pitch_deg = full_pitch_deg, blind_pitch_deg
        self.switch_probability = switch_probability
        self.min_likelihood = min_likelihood
        suffix = {"none": "", "reach": f"_reach_{blind_reach_m:g}_{full_reach_m:g}",
                  "pitch": f"_pitch_{full_pitch_deg:g}_{blind_pitch_deg:g}"}[weighting]  # fmt: skip
        self.name = f"hmm_{switch_probability:g}_{min_likelihood:g}{suffix}"
        off = switch_probability / (NUM_CLASSES - 1)
        self._transition = np.full((NUM_CLASSES, NUM_CLASSES), off)
        np.fill_diagonal(self._transition, 1.0 - switch_probability)
        self._belief: np.ndarray | None = None
        self._delay = self._switch_frames(0.99)

    def _switch_frames(self, confidence: float) -> float:
        """Frames to follow a change the classifier reports with `confidence`, after a long steady run."""
        probe = HmmForwardFilter.__new__(HmmForwardFilter)
        probe.__dict__.update({k: v for k, v in self.__dict__.items() if k != "_belief"})
        probe._belief = None
        steady = np.full(NUM_CLASSES, (1.0 - confidence) / (NUM_CLASSES - 1))
        steady[0] = confidence
        for _ in range(200):
            probe.update(steady)
        changed = np.roll(steady, 1)
        for k in range(1, 100):
            if probe.update(changed) == 1:
                return float(k - 1)
        return float("inf")

    @property
    def delay_frames(self) -> float:
        return self._delay

    @property
    def belief(self) -> np.ndarray | None:
        return None if self._belief is None else self._belief.copy()

    def evidence_weight(self, window_far_m: float | None, camera_pitch_deg: float | None = None) -> float:
        """How much of a frame's evidence counts (see the class): 1 unless the weighting's input
        says the camera looks at the feet; 1 where that input is unknown."""
        # Plain floats: numpy's scalar calls cost more than the HMM's own arithmetic (once a frame).
        if self.weighting == "pitch":
            if camera_pitch_deg is None or not math.isfinite(camera_pitch_deg):
                return 1.0
            return _unit((self.blind_pitch_deg - camera_pitch_deg) / (self.blind_pitch_deg - self.full_pitch_deg))
        if self.weighting == "none" or window_far_m is None or not math.isfinite(window_far_m):
            return 1.0
        if self.full_reach_m == self.blind_reach_m:
            return 1.0 if window_far_m >= self.full_reach_m else 0.0
        return _unit((window_far_m - self.blind_reach_m) / (self.full_reach_m - self.blind_reach_m))

    def update(self, probabilities: np.ndarray, window_far_m: float | None = None,
               camera_pitch_deg: float | None = None) -> int:  # fmt: skip
        p = _check(probabilities)
        likelihood = np.maximum(p, 0.0) + self.min_likelihood
        weight = self.evidence_weight(window_far_m, camera_pitch_deg)
        if weight < 1.0:
            # Tempered evidence: a weight of 0 leaves the prior as it is.
            likelihood = likelihood**weight
        prior = np.full(NUM_CLASSES, 1.0 / NUM_CLASSES) if self._belief is None else self._belief @ self._transition
        posterior = prior * likelihood
        self._belief = posterior / posterior.sum()
        return int(np.argmax(self._belief))

    def reset(self) -> None:
        self._belief = None

    @property
    def current(self) -> int | None:
        return None if self._belief is None else int(np.argmax(self._belief))


def _per_frame(values: np.ndarray | None, n: int) -> list[float | None]:
    if values is None or len(values) != n:
        return [None] * n
    return [None if not np.isfinite(v) else float(v) for v in values]


def run_filter(
    filter_: DecisionFilter, probabilities: np.ndarray, window_far_m: np.ndarray | None = None,
    camera_pitch_deg: np.ndarray | None = None,
) -> np.ndarray:  # fmt: skip
    """The online filter over a whole (N, 5) sequence (and its (N,) window reach and camera
    pitch), from a fresh state."""
    filter_.reset()
    n = len(probabilities)
    reach, pitch = _per_frame(window_far_m, n), _per_frame(camera_pitch_deg, n)
    return np.array([filter_.update(p, r, a) for p, r, a in zip(probabilities, reach, pitch, strict=True)],
                    dtype=np.int64)  # fmt: skip
