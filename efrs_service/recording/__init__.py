"""EFRS recordings: MCAP files of depth frames, IMU samples, estimates and truths.

Format: docs/recording-format.md.
"""

from efrs_service.recording.codec import quantise
from efrs_service.recording.reader import RecordedMessage, RecordingError, RecordingReader
from efrs_service.recording.writer import RecordingWriter

__all__ = ["RecordedMessage", "RecordingError", "RecordingReader", "RecordingWriter", "quantise"]
