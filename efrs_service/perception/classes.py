"""The terrain classes, in the one order used everywhere (model outputs, reports, API)."""

from __future__ import annotations

from enum import IntEnum


class Terrain(IntEnum):
    LEVEL_GROUND = 0
    UP_STAIRS = 1
    DOWN_STAIRS = 2
    UP_RAMP = 3
    DOWN_RAMP = 4

    @property
    def label(self) -> str:
        return self.name.lower()

    @property
    def is_stairs(self) -> bool:
        return self in (Terrain.UP_STAIRS, Terrain.DOWN_STAIRS)

    @property
    def is_road(self) -> bool:
        return not self.is_stairs


CLASS_NAMES: tuple[str, ...] = tuple(t.label for t in Terrain)
NUM_CLASSES = len(CLASS_NAMES)
