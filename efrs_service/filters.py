"""Stage 4, decision filters (section II.F): one probability vector in, one class out, per frame.

The paper replaces each frame's class with the median of a centred window (7 frames indoor, 11
outdoor). Offline that costs nothing; online the centre of the window is (window - 1) / 2 frames
in the past, so the causal form returns the same values that many frames late.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from efrs_service.classes import NUM_CLASSES


class DecisionFilter(Protocol):
    """Online filter: `update` takes the classifier's probabilities for one frame."""

    name: str

    @property
    def delay_frames(self) -> float: ...

    def update(self, probabilities: np.ndarray) -> int: ...

    def reset(self) -> None: ...


def _check(probabilities: np.ndarray) -> np.ndarray:
    p = np.asarray(probabilities, dtype=np.float64)
    if p.shape != (NUM_CLASSES,) or not np.all(np.isfinite(p)):
        raise ValueError(f"expected {NUM_CLASSES} finite class probabilities, got {p.tolist()}")
    return p


def _median_label(labels: Sequence[int]) -> int:
    ordered = sorted(labels)
    return int(ordered[(len(ordered) - 1) // 2])


class RawArgmax:
    """No filtering: the classifier's own decision."""

    name = "raw"
    delay_frames = 0.0

    def update(self, probabilities: np.ndarray) -> int:
        return int(np.argmax(_check(probabilities)))

    def reset(self) -> None:
        pass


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

    def update(self, probabilities: np.ndarray) -> int:
        self._labels.append(int(np.argmax(_check(probabilities))))
        return _median_label(self._labels)

    def reset(self) -> None:
        self._labels.clear()


def centred_median(labels: Sequence[int], window: int) -> np.ndarray:
    """Offline form: each frame gets the median of the window centred on it (truncated at the ends)."""
    if window < 1 or window % 2 == 0:
        raise ValueError(f"median window must be a positive odd number of frames, got {window}")
    labels = list(labels)
    half = window // 2
    return np.array(
        [_median_label(labels[max(0, i - half) : i + half + 1]) for i in range(len(labels))], dtype=np.int64
    )


def delay_seconds(filter_: DecisionFilter, frame_rate_hz: float) -> float:
    return filter_.delay_frames / frame_rate_hz
