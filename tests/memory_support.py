"""Whether repeated calls of compiled code keep memory: what tracemalloc sees grow over calls that
follow a warm-up. The C sides allocate with PyMem, which tracemalloc sees. Python's tuple free
list keeps up to 2000 freed tuples a size, which tracemalloc counts as live: the warm-up fills it
(and any working buffer a kernel keeps between calls), so a leak shows as growth afterwards."""

from __future__ import annotations

import gc
import tracemalloc
from collections.abc import Callable


def bytes_grown(calls: Callable[[int], None], warm_up: int, measured: int) -> tuple[int, list[str]]:
    """Bytes more after `measured` calls than after `warm_up` calls, and the biggest growths."""
    tracemalloc.start()
    try:
        calls(warm_up)
        gc.collect()
        before = tracemalloc.take_snapshot()
        calls(measured)
        gc.collect()
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    own = [tracemalloc.Filter(False, tracemalloc.__file__)]  # the snapshots' own bookkeeping
    diff = after.filter_traces(own).compare_to(before.filter_traces(own), "lineno")
    return sum(s.size_diff for s in diff), [str(s) for s in diff[:3]]
