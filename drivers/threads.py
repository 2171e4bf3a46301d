"""Bounded joins for the acquisition threads of drivers and fakes."""

from __future__ import annotations

import logging
import threading

log = logging.getLogger(__name__)


def join_bounded(thread: threading.Thread, timeout_s: float, what: str) -> bool:
    """Join `thread` for at most `timeout_s`; a thread still alive after that is logged, not waited
    for (close() must return), and the caller learns it from the False."""
    thread.join(timeout_s)
    if thread.is_alive():
        log.warning("%s did not stop within %.1f s", what, timeout_s)
        return False
    return True
