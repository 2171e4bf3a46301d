"""Stage 4, decision filters (section II.F): one probability vector in, one class out, per frame.

The paper replaces each frame's class with the median of a centred window (7 frames indoor, 11
outdoor). Offline that costs nothing; online the centre of the window is (window - 1) / 2 frames
in the past, so the causal form returns the same values that many frames late.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import NamedTuple, Protocol

import numpy as np

from efrs_service.perception.classes import NUM_CLASSES


class Coming(NamedTuple):
    """A terrain change tracked ahead: the class beyond it, how far ahead it is (m) and how soon the
    camera passes it at the walking speed (s; None while the speed is unknown)."""

    to_class: int
    distance_m: float
    time_s: float | None = None


class DecisionFilter(Protocol):
    """Online filter: `update` takes the classifier's probabilities for one frame, how far ahead
    of the camera that frame's window reaches (metres), the camera's pitch below the horizon by
    the IMU (degrees), and the terrain change the countdown tracked ahead at the frame before (its
    class and distance, `perception/countdown.py`); None where unknown."""

    name: str

    @property
    def delay_frames(self) -> float: ...

    def update(self, probabilities: np.ndarray, window_far_m: float | None = None,
               camera_pitch_deg: float | None = None, coming: Coming | None = None) -> int: ...  # fmt: skip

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
               camera_pitch_deg: float | None = None, coming: Coming | None = None) -> int:  # fmt: skip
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
               camera_pitch_deg: float | None = None, coming: Coming | None = None) -> int:  # fmt: skip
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


# Frames' worth of evidence the HMM counts in full after a reset before it tempers any (chosen
# on the tuning seeds 11000-11031: 0 -> 99.59 %, 1 or 3 -> 99.72 %, 6 or 10 -> 99.77 %).
SETTLE_EVIDENCE_FRAMES = 6.0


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
    Either weighting starts only once `SETTLE_EVIDENCE_FRAMES` frames' worth of evidence is in the
    belief: there is nothing to keep through a swing before that.

    Also beyond the paper: the terrain's geometry says where it changes before the CNN says what
    comes. With `change_prior` > 0, while the countdown tracks a change to another class within
    `change_within_m` ahead, the prior of that class is raised to at least `change_prior`: the
    CNN's first, still weak, evidence of it then switches, where otherwise it must first
    outweigh a belief of 0.99 in the old class. The class still comes from the CNN; a change the
    CNN never confirms moves nothing.

    And: a real CNN errs in bursts (issue 12: 42 % of indoor error frames in runs of >= 4), which a
    chain of classes alone can only explain as the terrain changing and changing back. With
    `burst_start` > 0 the hidden state is (class, whether the CNN is in an error burst): a burst
    starts with probability `burst_start` per frame and goes on with `burst_continue`, and inside
    one the CNN's scores say nothing (likelihood `burst_likelihood` for every class). A confident
    run for another class is then weighed as a change against a burst, and the old class is
    still believed when the run ends, so the output comes back at once.

    And: once switched to the class the countdown tracks ahead, a knee camera's swing down to the
    feet shows windows of the old terrain only, and the CNN rightly calls them the old class,
    which switches back until the next swing up (issue 12: 11 of the 22 late transitions held
    out). With `hold_within_m` > 0, while the output is the class of a change tracked at most
    `hold_within_m` ahead and at most `hold_within_s` away at the walking speed, for at most
    `hold_frames` frames after the switch, a frame's evidence leaves the belief as it is. A third
    class cannot come before the change tracked, so its evidence is taken for an error there too
    (letting it through cost the realistic model 0.04 points and 0.13-0.18 spurious switches a
    minute on the tuning seeds). Only the time bound keeps a slow approach to a drop from holding
    a descent through seconds of level landing (the countdown has no time while the speed is
    unknown, so nothing is held then).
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
        change_prior: float = 0.0,
        change_within_m: float = 0.0,
        burst_start: float = 0.0,
        burst_continue: float = 0.5,
        burst_likelihood: float = 0.8,
        hold_within_m: float = 0.0,
        hold_within_s: float = 0.0,
        hold_frames: int = 0,
    ) -> None:
        if not 0.0 < switch_probability < 0.5:
            raise ValueError(f"switch_probability must lie in (0, 0.5), got {switch_probability}")
        if not 0.0 < min_likelihood <= 1.0:
            raise ValueError(f"min_likelihood must lie in (0, 1], got {min_likelihood}")
        if blind_reach_m < 0.0 or full_reach_m < 0.0 or (full_reach_m > 0.0 and blind_reach_m > full_reach_m):
            raise ValueError(f"need 0 <= blind_reach_m <= full_reach_m, got {blind_reach_m}, {full_reach_m}")
        if not 0.0 <= full_pitch_deg < blind_pitch_deg <= 90.0:
            raise ValueError(f"need 0 <= full_pitch_deg < blind_pitch_deg <= 90, got {full_pitch_deg}, {blind_pitch_deg}")
        # From 0.5 on, the hint alone would outweigh the old class: the geometry, not the CNN, would switch.
        if not 0.0 <= change_prior < 0.5 or change_within_m < 0.0:
            raise ValueError(f"need 0 <= change_prior < 0.5 and change_within_m >= 0, got {change_prior}, "
                             f"{change_within_m}")  # fmt: skip
        self.change_prior, self.change_within_m = change_prior, change_within_m
        if not (0.0 <= burst_start < 0.5 and 0.0 <= burst_continue < 1.0 and 0.0 < burst_likelihood <= 1.0):
            raise ValueError(f"need 0 <= burst_start < 0.5, 0 <= burst_continue < 1, 0 < burst_likelihood <= 1, got "
                             f"{burst_start}, {burst_continue}, {burst_likelihood}")  # fmt: skip
        self.burst_start, self.burst_continue, self.burst_likelihood = burst_start, burst_continue, burst_likelihood
        if hold_within_m < 0.0 or hold_within_s < 0.0 or hold_frames < 0:
            raise ValueError(f"need hold_within_m, hold_within_s and hold_frames >= 0, got {hold_within_m}, "
                             f"{hold_within_s}, {hold_frames}")  # fmt: skip
        self.hold_within_m, self.hold_within_s, self.hold_frames = hold_within_m, hold_within_s, int(hold_frames)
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
        if change_prior > 0.0 and change_within_m > 0.0:
            suffix += f"_ahead_{change_prior:g}_{change_within_m:g}"
        if burst_start > 0.0:
            suffix += f"_burst_{burst_start:g}_{burst_continue:g}_{burst_likelihood:g}"
        if self._holds():
            suffix += f"_hold_{hold_within_m:g}_{hold_within_s:g}_{hold_frames}"
        self.name = f"hmm_{switch_probability:g}_{min_likelihood:g}{suffix}"
        off = switch_probability / (NUM_CLASSES - 1)
        terrain = np.full((NUM_CLASSES, NUM_CLASSES), off)
        np.fill_diagonal(terrain, 1.0 - switch_probability)
        # With bursts, state 2c + m: class c, the CNN reliable (m = 0) or in a burst (m = 1).
        self._modes = 2 if burst_start > 0.0 else 1
        if self._modes == 2:
            mode = np.array([[1.0 - burst_start, burst_start], [1.0 - burst_continue, burst_continue]])
            self._transition = np.kron(terrain, mode)
            self._start = np.tile(mode[0], NUM_CLASSES) / NUM_CLASSES
        else:
            self._transition = terrain
            self._start = np.full(NUM_CLASSES, 1.0 / NUM_CLASSES)
        self._belief: np.ndarray | None = None  # over the hidden states
        self._output: int | None = None
        self._output_frames = 0  # frames the output has been what it is
        self._counted = 0.0  # frames' worth of evidence in the belief since the start
        self._delay = self._switch_frames(0.99)

    def _holds(self) -> bool:
        return self.hold_within_m > 0.0 and self.hold_within_s > 0.0 and self.hold_frames > 0

    @property
    def uses_countdown(self) -> bool:
        """Whether the change the countdown tracks moves it at all (the hint or the hold)."""
        return (self.change_prior > 0.0 and self.change_within_m > 0.0) or self._holds()

    def replaced(self, **changes: float | str) -> HmmForwardFilter:
        """A fresh filter with these constructor parameters changed and the others as here."""
        parameters: dict[str, float | str] = {
            "switch_probability": self.switch_probability, "min_likelihood": self.min_likelihood,
            "blind_reach_m": self.blind_reach_m, "full_reach_m": self.full_reach_m, "weighting": self.weighting,
            "full_pitch_deg": self.full_pitch_deg, "blind_pitch_deg": self.blind_pitch_deg,
            "change_prior": self.change_prior, "change_within_m": self.change_within_m,
            "burst_start": self.burst_start, "burst_continue": self.burst_continue,
            "burst_likelihood": self.burst_likelihood, "hold_within_m": self.hold_within_m,
            "hold_within_s": self.hold_within_s, "hold_frames": self.hold_frames,
        }  # fmt: skip
        unknown = set(changes) - set(parameters)
        if unknown:
            raise TypeError(f"not a parameter of the HMM: {sorted(unknown)}")
        return HmmForwardFilter(**{**parameters, **changes})  # type: ignore[arg-type]

    def _switch_frames(self, confidence: float) -> float:
        """Frames to follow a change the classifier reports with `confidence`, after a long steady run."""
        probe = HmmForwardFilter.__new__(HmmForwardFilter)
        probe.__dict__.update(self.__dict__)
        probe.reset()  # the parameters, with the fresh state that reset() alone defines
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
        """Per class (summed over the CNN's modes)."""
        if self._belief is None:
            return None
        return self._belief.reshape(NUM_CLASSES, self._modes).sum(axis=1)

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
               camera_pitch_deg: float | None = None, coming: Coming | None = None) -> int:  # fmt: skip
        p = _check(probabilities)
        if not self._held(coming):
            self._belief = self._posterior(p, window_far_m, camera_pitch_deg, coming)
        output = self._argmax()
        if output == self._output:
            self._output_frames += 1
        else:
            # The first output after a reset is no switch: nothing holds it.
            self._output_frames = 0 if self._output is not None else self.hold_frames
            self._output = output
        return output

    def _held(self, coming: Coming | None) -> bool:
        """The output is the class of a change tracked near ahead, switched to a moment ago (class docstring)."""
        return (self._holds() and coming is not None and self._belief is not None
                and coming.to_class == self._output and self._output_frames < self.hold_frames
                and 0.0 <= coming.distance_m <= self.hold_within_m
                and coming.time_s is not None and 0.0 <= coming.time_s <= self.hold_within_s)  # fmt: skip

    def _posterior(self, p: np.ndarray, window_far_m: float | None, camera_pitch_deg: float | None,
                   coming: Coming | None) -> np.ndarray:  # fmt: skip
        likelihood = self._likelihood(p)
        # Tempering keeps a belief through the swing down. Until a few frames have built one there is
        # nothing to keep: a start looking at the feet (weight 0) would publish the uniform prior's
        # argmax, level ground, a class never seen; one frame's word would be held through the swing.
        weight = self.evidence_weight(window_far_m, camera_pitch_deg) if self._counted >= SETTLE_EVIDENCE_FRAMES else 1.0
        self._counted += weight
        if weight < 1.0:
            # Tempered evidence: a weight of 0 leaves the prior as it is.
            likelihood = likelihood**weight
        if self._belief is None:
            prior = self._start
        else:
            prior = self._belief @ self._transition
            if coming is not None and self.change_prior > 0.0 and 0.0 <= coming.distance_m <= self.change_within_m:
                self._hint(prior, coming.to_class)
        posterior = prior * likelihood
        return posterior / posterior.sum()

    def _likelihood(self, p: np.ndarray) -> np.ndarray:
        """Per hidden state, over the last axis of one frame's (5,) or a sequence's (N, 5) scores."""
        likelihood = np.maximum(p, 0.0) + self.min_likelihood
        if self._modes == 2:
            likelihood = np.repeat(likelihood, 2, axis=-1)
            likelihood[..., 1::2] = self.burst_likelihood + self.min_likelihood  # in a burst: no word on the class
        return likelihood

    def _hint(self, prior: np.ndarray, to_class: int) -> None:
        """Raises `to_class`'s share of `prior` (in place) to change_prior, the others scaled to share the rest."""
        if not 0 <= to_class < NUM_CLASSES or to_class == self._argmax():
            return
        states = slice(to_class * self._modes, (to_class + 1) * self._modes)
        share = float(prior[states].sum())
        if 0.0 < share < self.change_prior:
            prior *= (1.0 - self.change_prior) / (1.0 - share)
            prior[states] *= self.change_prior * (1.0 - share) / ((1.0 - self.change_prior) * share)

    def smoothed(self, probabilities: np.ndarray) -> np.ndarray:
        """Offline only: each frame's most probable class given the whole (N, 5) sequence, the
        frames after it too (forward-backward over the same chain and bursts; no tempering, no
        countdown). What this model could say with the walk's end in view: a bound to judge the
        online filter by, never something to publish."""
        p = np.asarray(probabilities, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != NUM_CLASSES or not np.isfinite(p).all():
            raise ValueError(f"expected (N, {NUM_CLASSES}) finite class probabilities, got shape {p.shape}")
        likelihood = self._likelihood(p)
        n = len(p)
        forward = np.empty_like(likelihood)
        state = self._start
        for t in range(n):
            state = (state if t == 0 else state @ self._transition) * likelihood[t]
            state = forward[t] = state / state.sum()
        backward = np.ones(likelihood.shape[1])
        posterior = np.empty_like(likelihood)
        for t in range(n - 1, -1, -1):
            posterior[t] = forward[t] * backward
            backward = self._transition @ (likelihood[t] * backward)
            backward /= backward.sum()
        return posterior.reshape(n, NUM_CLASSES, self._modes).sum(axis=2).argmax(axis=1).astype(np.int64)

    def _argmax(self) -> int:
        belief = self._belief if self._modes == 1 else self.belief
        return int(np.argmax(belief))

    def reset(self) -> None:
        self._belief, self._output, self._output_frames = None, None, 0
        self._counted = 0.0

    @property
    def current(self) -> int | None:
        return None if self._belief is None else self._argmax()


def _per_frame(values: np.ndarray | None, n: int) -> list[float | None]:
    if values is None or len(values) != n:
        return [None] * n
    return [None if not np.isfinite(v) else float(v) for v in values]


def coming_changes(countdown: np.ndarray | None, n: int) -> list[Coming | None]:
    """Per frame, the change the countdown tracked at the frame before, from an (N, >= 3) array
    of (distance m, sd, class or -1, time s or NaN, ...) per frame as the evaluation stores it."""
    if countdown is None or countdown.ndim != 2 or len(countdown) != n:
        return [None] * n
    times = countdown[:-1, 3] if countdown.shape[1] > 3 else np.full(max(n - 1, 0), np.nan)
    out: list[Coming | None] = [None]
    for distance, to_class, time_s in zip(countdown[:-1, 0], countdown[:-1, 2], times, strict=True):
        known = to_class >= 0 and np.isfinite(distance)
        out.append(Coming(int(to_class), float(distance), float(time_s) if np.isfinite(time_s) else None)
                   if known else None)  # fmt: skip
    return out[:n]


def run_filter(
    filter_: DecisionFilter, probabilities: np.ndarray, window_far_m: np.ndarray | None = None,
    camera_pitch_deg: np.ndarray | None = None, countdown: np.ndarray | None = None,
) -> np.ndarray:  # fmt: skip
    """The online filter over a whole (N, 5) sequence (and its (N,) window reach and camera
    pitch, and its (N, >= 3) countdown, see `coming_changes`), from a fresh state."""
    filter_.reset()
    n = len(probabilities)
    reach, pitch = _per_frame(window_far_m, n), _per_frame(camera_pitch_deg, n)
    coming = coming_changes(countdown, n)
    return np.array([filter_.update(p, r, a, c) for p, r, a, c in zip(probabilities, reach, pitch, coming, strict=True)],
                    dtype=np.int64)  # fmt: skip
