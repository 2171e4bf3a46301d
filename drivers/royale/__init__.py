"""The pmd CamBoard pico flexx through pmd's Royale SDK (`roypy`), imported only on connect()."""

from drivers.royale.camera import PicoFlexxCamera
from drivers.royale.errors import (
    CameraNotFoundError,
    CameraSdkError,
    ExposureError,
    RoyaleError,
    RoyaleUnavailableError,
    RrfError,
    UseCaseError,
)
from drivers.royale.loader import ENV_VAR, load_roypy

__all__ = [
    "ENV_VAR",
    "CameraNotFoundError",
    "CameraSdkError",
    "ExposureError",
    "PicoFlexxCamera",
    "RoyaleError",
    "RoyaleUnavailableError",
    "RrfError",
    "UseCaseError",
    "load_roypy",
]
