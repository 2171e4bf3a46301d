"""Hardware layer: sensor drivers and the data types they produce.

Nothing in this package imports from `efrs_service` or `fakes`.
"""

from drivers.types import DepthFrame, ImuSample, SensorStatus

__all__ = ["DepthFrame", "ImuSample", "SensorStatus"]
