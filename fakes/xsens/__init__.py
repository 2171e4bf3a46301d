"""A software Xsens MTi 1-series on a pseudo-terminal, and the motions it can stream."""

from fakes.xsens.emulator import MtiEmulator, SentPacket
from fakes.xsens.motion import GaitMotion, RecordedMotion

__all__ = ["GaitMotion", "MtiEmulator", "RecordedMotion", "SentPacket"]
