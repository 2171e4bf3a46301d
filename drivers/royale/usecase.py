"""Choosing the camera's use case and applying the exposure setting the driver was given."""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from typing import Any, Literal

from drivers.royale.errors import ExposureError, UseCaseError

PREFERRED_FPS = 45  # the fastest single-stream pico flexx mode; the paper ran 25 indoor and 15 outdoor
# Per-point copying runs Python for every pixel while holding the GIL, so it may take at most this share
# of a frame period: the rest is left for the processing loop, which needs the GIL too.
PER_POINT_SHARE = 0.5
_FPS = re.compile(r"(\d+)\s*FPS", re.IGNORECASE)

Exposure = Literal["auto", "manual"] | int


def parse_fps(name: str) -> int | None:
    """5 for MODE_9_5FPS_2000 or Mode_9_5fps; None where the name does not say (Fast_Acquisition)."""
    match = _FPS.search(name)
    return int(match.group(1)) if match else None


def choose_use_case(
    requested: str | None, offered: Sequence[str], current: str, streams_of: Callable[[str], int]
) -> str:
    """The configured use case, checked against the camera's list; else its 45 fps mode, else `current`."""
    if requested is not None:
        if requested not in offered:  # names are case-sensitive in the SDK
            raise UseCaseError(f"use case {requested!r} is not offered by this camera; it offers: {', '.join(offered)}")
        if streams_of(requested) > 1:
            raise UseCaseError(
                f"use case {requested!r} delivers {streams_of(requested)} interleaved streams (mixed mode), "
                "which this driver does not separate; choose a single-stream one of: "
                + ", ".join(n for n in offered if streams_of(n) == 1)
            )
        return requested
    for name in offered:
        if parse_fps(name) == PREFERRED_FPS and streams_of(name) == 1:
            return name
    return current


def fastest_keeping_up(
    copy_s: float, offered: Sequence[str], streams_of: Callable[[str], int], share: float = PER_POINT_SHARE
) -> str | None:
    """The fastest single-stream use case whose frame period leaves `copy_s` at most `share` of it; None if
    none does. Names that do not state a frame rate are skipped (their rate is unknown until selected)."""
    best: tuple[int, str] | None = None
    for name in offered:
        fps = parse_fps(name)
        if fps is None or copy_s > share / fps or streams_of(name) != 1:
            continue
        if best is None or fps > best[0]:
            best = (fps, name)
    return best[1] if best else None


def validate_exposure(exposure: object) -> Exposure:
    if exposure in ("auto", "manual"):
        return exposure  # type: ignore[return-value]
    if isinstance(exposure, int) and not isinstance(exposure, bool) and exposure > 0:
        return exposure
    raise ExposureError(f"exposure must be 'auto', 'manual' or a time in microseconds > 0, got {exposure!r}")


def apply_exposure(call: Callable[..., Any], roypy: Any, exposure: Exposure, use_case: str) -> str:
    """Set the exposure mode (and time) through `call(method, *args)`; a use-case change resets both,
    so this runs after each. Returns a description for the status."""
    if exposure == "auto":
        call("setExposureMode", roypy.ExposureMode_AUTOMATIC)
        return "auto"
    call("setExposureMode", roypy.ExposureMode_MANUAL)
    if exposure == "manual":
        return "manual (use case default)"
    limits = call("getExposureLimits")
    lo, hi = int(limits[0]), int(limits[1])
    if not lo <= exposure <= hi:
        raise ExposureError(f"exposure {exposure} us is outside {use_case}'s limits {lo}..{hi} us")
    call("setExposureTime", exposure)
    return f"manual {exposure} us"
