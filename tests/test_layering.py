"""The layers stay apart: drivers know nothing above them; runtime reaches fakes only via the factory."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from efrs_service.config import LiveSource, ReplaySource
from efrs_service.sensing.factory import open_sensors

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "fakes" / "recordings" / "indoor_level_stairs_up_level_ramp_down.mcap"


def imported_modules(path: Path) -> set[str]:
    """Every absolute module name `path` imports, lazily or not (`from a.b import c` gives a.b and a.b.c)."""
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def imported_packages(path: Path) -> set[str]:
    return {name.split(".")[0] for name in imported_modules(path)}


def _files(*parts: str) -> list[Path]:
    return sorted(ROOT.joinpath(*parts).rglob("*.py"))


def _imports_any(path: Path, prefixes: tuple[str, ...]) -> set[str]:
    return {m for m in imported_modules(path) if m in prefixes or m.startswith(tuple(p + "." for p in prefixes))}


def test_drivers_import_nothing_above_them() -> None:
    for path in _files("drivers"):
        assert not imported_packages(path) & {"efrs_service", "fakes"}, path


@pytest.mark.parametrize("path", _files("efrs_service"), ids=lambda p: str(p.relative_to(ROOT)))
def test_runtime_reaches_fakes_only_through_the_factory(path: Path) -> None:
    if path == ROOT / "efrs_service" / "sensing" / "factory.py":
        return  # the factory itself
    assert "fakes" not in imported_packages(path), f"{path} imports fakes outside efrs_service/sensing/factory.py"


# What each runtime layer may not import: every arrow points down (drivers -> sensing -> perception
# -> service -> commands), and nothing the prosthesis runs leans on the offline tools.
OFFLINE = ("efrs_service.simulation", "efrs_service.training", "efrs_service.evaluation", "efrs_service.benchmarks",
           "efrs_service.offline")
ABOVE = {
    # The factory opens recordings for replay, so sensing may use recording; perception may not.
    "sensing": ("efrs_service.perception", "efrs_service.service", "efrs_service.commands", "efrs_service.cli",
                *OFFLINE),
    "perception": ("efrs_service.service", "efrs_service.commands", "efrs_service.cli", "efrs_service.recording",
                   *OFFLINE),
    "service": ("efrs_service.commands", "efrs_service.cli", *OFFLINE),
}


@pytest.mark.parametrize("layer", sorted(ABOVE))
def test_runtime_layers_import_only_downwards(layer: str) -> None:
    files = _files("efrs_service", layer)
    assert files, f"efrs_service/{layer} is empty"
    for path in files:
        assert not _imports_any(path, ABOVE[layer]), f"{path} imports {_imports_any(path, ABOVE[layer])}"


def test_error_types_import_nothing_of_the_project() -> None:
    assert not imported_packages(ROOT / "efrs_service" / "errors.py") & {"efrs_service", "drivers", "fakes"}


def test_commands_do_not_import_the_cli() -> None:
    for path in _files("efrs_service", "commands"):
        assert not _imports_any(path, ("efrs_service.cli",)), path


def test_nothing_imports_tests() -> None:
    for path in _files("efrs_service") + _files("drivers") + _files("fakes"):
        assert "tests" not in imported_packages(path), path


def test_the_core_is_not_one_flat_room() -> None:
    flat = sorted(p.name for p in (ROOT / "efrs_service").glob("*.py"))
    assert flat == ["__init__.py", "__main__.py", "cli.py", "config.py", "errors.py"], flat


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
