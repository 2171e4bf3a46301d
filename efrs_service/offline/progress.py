"""Progress bars for long offline commands (tqdm, on stderr)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import TypeVar

from tqdm import tqdm

# tqdm's monitor thread outlives the bar; nothing here needs it, and a stray thread is a leak.
tqdm.monitor_interval = 0

T = TypeVar("T")


def progress(items: Iterable[T], **kwargs) -> tqdm:
    kwargs.setdefault("dynamic_ncols", True)
    return tqdm(items, **kwargs)
