"""The layers stay apart: drivers know nothing above them; runtime reaches fakes only via the factory."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from efrs_service.config import LiveSource, ReplaySource
from efrs_service.sensors import open_sensors

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "fakes" / "recordings" / "indoor_level_stairs_up_level_ramp_down.mcap"


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_drivers_import_nothing_above_them() -> None:
    for path in (ROOT / "drivers").rglob("*.py"):
        assert not imported_packages(path) & {"efrs_service", "fakes"}, path


@pytest.mark.parametrize("path", sorted((ROOT / "efrs_service").rglob("*.py")), ids=lambda p: p.name)
def test_runtime_reaches_fakes_only_through_the_factory(path: Path) -> None:
    allowed = {ROOT / "efrs_service" / "sensors.py"}
    if path in allowed or "benchmarks" in path.parts:
        return  # the factory itself; benchmarks drive the emulators on purpose
    assert "fakes" not in imported_packages(path), f"{path} imports fakes outside efrs_service/sensors.py"


def test_factory_builds_replay_fakes_that_say_so() -> None:
    pair = open_sensors(ReplaySource(path=BUNDLED, timing="fast"))
    try:
        pair.camera.connect()
        pair.imu.connect()
        frame = pair.camera.wait_next(5.0)
        assert frame.points.shape == (171, 224, 3)
        assert pair.camera.status.source.startswith("replay:")
        assert pair.imu.status.source.startswith("replay:")
    finally:
        pair.close()


def test_factory_builds_live_drivers_without_opening_hardware() -> None:
    pair = open_sensors(LiveSource(imu_port="/dev/does-not-exist", camera_exposure=500))
    assert type(pair.camera).__name__ == "PicoFlexxCamera"
    assert type(pair.imu).__name__ == "XsensImu"
    assert pair.description["imu"]["port"] == "/dev/does-not-exist"
    pair.close()  # never connected: closing is still fine
