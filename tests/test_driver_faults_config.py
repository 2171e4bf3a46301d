"""The live source's fault-handling keys: validated in config, handed to the drivers by the factory."""

from __future__ import annotations

import pytest

from efrs_service.config import LiveSource, parse_config
from efrs_service.errors import ConfigError
from efrs_service.sensing.factory import open_live


@pytest.mark.parametrize("value", [[0.0, 1.0], [2.0, 1.0], [1.0, 61.0]])
def test_camera_reconnect_backoff_is_validated_like_the_imus(value):
    with pytest.raises(ConfigError, match=r"camera_reconnect_backoff_s: .*0 < first <= longest <= 60 s"):
        parse_config({"source": {"kind": "live", "camera_reconnect_backoff_s": value}})


@pytest.mark.parametrize(
    "source",
    [{"imu_stale_after_s": 1.0}, {"imu_stale_after_s": 0.5, "imu_stall_timeout_s": 0.4}, {"imu_rate_hz": 2}],
)
def test_stale_threshold_must_come_before_the_stall_timeout(source):
    with pytest.raises(ConfigError, match=r"imu_stale_after_s .* must be shorter than imu_stall_timeout_s"):
        parse_config({"source": {"kind": "live", **source}})


def test_open_live_passes_the_keys_to_the_drivers():
    default = open_live(LiveSource(imu_port="/dev/does-not-exist"))
    tuned = open_live(
        LiveSource(imu_port="/dev/does-not-exist", camera_reconnect_backoff_s=(0.3, 1.5), imu_stale_after_s=0.05)
    )
    try:
        assert default.camera._backoff == (0.2, 1.0) and default.imu._stale_ns == 30_000_000  # 3 periods
        assert tuned.camera._backoff == (0.3, 1.5) and tuned.imu._stale_ns == 50_000_000
    finally:
        default.close()
        tuned.close()
