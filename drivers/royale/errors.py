"""What can go wrong with the pmd camera, as exceptions the service can tell apart."""

from __future__ import annotations


class RoyaleError(RuntimeError):
    """Base of every error of the Royale camera driver."""


class RoyaleUnavailableError(RoyaleError, ImportError):
    """pmd's `roypy` wrapper cannot be imported; the message says what to install."""


class CameraNotFoundError(RoyaleError):
    """No pmd camera (or not the requested one) is connected."""


class CameraSdkError(RoyaleError):
    """A Royale call failed; the message names the call and carries the SDK's text."""


class UseCaseError(RoyaleError, ValueError):
    """The requested use case is not one the camera offers, or cannot be used here."""


class ExposureError(RoyaleError, ValueError):
    """The requested exposure is not valid for the camera's current use case."""


class RrfError(RoyaleError, ValueError):
    """A Royale recording (.rrf) that cannot be played: missing, not an .rrf, refused or cut short by the
    SDK. The message names the file."""
