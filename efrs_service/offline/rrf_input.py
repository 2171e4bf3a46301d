"""A Royale recording (.rrf) as an offline input: played through pmd's SDK as fast as the pipeline takes
it, with its IMU from a companion recording, a level stand-in (`assume_level`) or none (stale_imu)."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

from drivers.royale import RoyaleUnavailableError, RrfError
from drivers.royale.rrf import RrfPlayer, check_rrf_path
from drivers.types import DepthFrame, ImuSample
from efrs_service.offline.inputs import InputError, SensorStream
from efrs_service.sensing.rrf_stream import CompanionImu, RrfStreamError, rrf_stream

log = logging.getLogger(__name__)


def imu_note(companion: Path | None, assume_level: bool) -> str:
    """What stands in for the IMU, as the output and the log say it."""
    if companion is not None:
        return f"companion recording {companion}, aligned by Unix time"
    if assume_level:
        return "assumed level (--assume-level): a level, identity-orientation IMU sample stands in (fixed mount)"
    return "none: every frame is invalid (stale_imu); give --imu COMPANION.mcap, or --assume-level for a fixed mount"


def open_rrf(path: Path, imu: Path | None = None, assume_level: bool = False) -> SensorStream:
    if imu is not None and assume_level:
        raise InputError(f"{path}: --imu and --assume-level exclude each other")
    try:
        check_rrf_path(path)
        companion = CompanionImu(imu) if imu is not None else None
        player = RrfPlayer(path)
        info = player.open()
    except (RrfError, RrfStreamError) as exc:
        raise InputError(str(exc)) from None
    except RoyaleUnavailableError as exc:
        raise InputError(f"{path}: a Royale recording can only be played by pmd's Royale SDK, whose Python "
                         f"wrapper is not available here.\n{exc}") from None  # fmt: skip
    note = imu_note(imu, assume_level)
    log.info("%s: IMU: %s", path, note)
    items = rrf_stream(player.frames(), name=str(path), fps=info.fps, companion=companion, assume_level=assume_level)
    meta = {"efrs.rrf": {"file": str(path), "camera": f"{info.camera_name} {info.camera_id}", "use_case": info.use_case,
                         "fps": info.fps, "frames": info.frame_count, "royale": info.royale_version, "imu": note,
                         "imu_kind": "companion" if imu else "assumed level" if assume_level else "none"}}  # fmt: skip
    return SensorStream(path, _read_through(items, player), meta=meta)


def _read_through(items: Iterator[DepthFrame | ImuSample], player: RrfPlayer) -> Iterator[DepthFrame | ImuSample]:
    # What goes wrong mid-way (the SDK giving up on a damaged file, clocks that never meet) is an
    # InputError like any unreadable input; the player is closed however the stream ends.
    try:
        yield from items
    except (RrfError, RrfStreamError) as exc:
        raise InputError(str(exc)) from None
    finally:
        player.close()
        if player.dropped:
            log.warning("%s: %d of %d frames dropped", player.path, player.dropped, player.received)
