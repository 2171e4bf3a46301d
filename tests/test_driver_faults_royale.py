"""pico flexx driver faults: frames soon after any replug, roypy's import order, a roypy without numpy."""

from __future__ import annotations

import os
import sys
import textwrap
import time

import pytest

from drivers.royale import ENV_VAR, PicoFlexxCamera, RoyaleUnavailableError, load_roypy
from drivers.royale.usecase import fastest_keeping_up, parse_fps
from drivers.sensor import SensorClosedError
from drivers.types import SensorState
from fakes.roypy_fake import FakeUseCase, make_roypy

LONG = pytest.mark.skipif(
    not os.environ.get("EFRS_LONG_TESTS"), reason="long outage variant: set EFRS_LONG_TESTS=1 to run it"
)
RECOVERY_S = 2.0
MODULE_NAMES = ("roypy", "roypypack", "roypypack.roypy")


def wait_for(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


@pytest.fixture
def roypy_of():
    made = []

    def make(flavour: str):
        module = make_roypy(flavour)
        made.append(module)
        return module

    yield make
    for module in made:
        module.fake_bus.shutdown()
        assert module.fake_bus.violations == []


# -- 1. frames within 2 s of any replug ------------------------------------------------------------


def replug_to_frame_s(cam: PicoFlexxCamera, hw, outage_s: float) -> float:
    cam.wait_next(3.0)
    hw.unplug()
    assert wait_for(lambda: cam.status.state is SensorState.RECONNECTING, 2.0)
    time.sleep(outage_s)
    hw.replug()
    replugged_ns = time.monotonic_ns()
    frame = cam.wait_next(RECOVERY_S + 8.0)
    assert frame.host_time_ns > replugged_ns
    return (frame.host_time_ns - replugged_ns) / 1e9


@pytest.mark.parametrize("flavour", ["4.11", "5.12"])
def test_frames_within_2s_of_the_replug_after_a_4s_unplug(roypy_of, flavour):
    roypy = roypy_of(flavour)
    hw = roypy.fake_bus.add_camera()
    with PicoFlexxCamera(roypy_module=roypy) as cam:  # the defaults, as the service builds it
        recovery_s = replug_to_frame_s(cam, hw, 4.0)
        assert cam.status.reconnects == 1
    print(f"{flavour}: 4 s unplug, first frame {recovery_s:.3f} s after the replug")
    assert recovery_s <= RECOVERY_S


def test_recovery_after_an_unplug_does_not_wait_for_the_backoff(roypy_of):
    # A delay that doubles up to 8 s would be at its 3.2 s step when the cable comes back.
    roypy = roypy_of("4.11")
    hw = roypy.fake_bus.add_camera()
    with PicoFlexxCamera(roypy_module=roypy, reconnect_backoff_s=0.2, max_reconnect_backoff_s=8.0) as cam:
        recovery_s = replug_to_frame_s(cam, hw, 4.0)
    print(f"4 s unplug, backoff 0.2..8 s: first frame {recovery_s:.3f} s after the replug")
    assert recovery_s <= RECOVERY_S


def test_failing_opens_after_a_replug_are_retried_within_the_cap(roypy_of):
    # Royale's startCapture sporadically says "disconnected" right after a reconnect: three times here.
    roypy = roypy_of("4.11")
    hw = roypy.fake_bus.add_camera()
    with PicoFlexxCamera(roypy_module=roypy) as cam:
        cam.wait_next(3.0)
        hw.unplug()
        assert wait_for(lambda: cam.status.state is SensorState.RECONNECTING, 2.0)
        time.sleep(1.5)
        created = hw.devices_created
        hw.fail_next_starts(3)
        hw.replug()
        replugged = time.monotonic()
        frame = cam.wait_next(RECOVERY_S + 3.0)
        recovery_s = frame.host_time_ns / 1e9 - replugged
        opens = [t - replugged for t in hw.device_created_at[created:]]
    assert len(opens) == 4  # three failed, one good
    assert opens[0] <= 0.2  # the camera is noticed at the next look at the list
    assert recovery_s <= RECOVERY_S, (recovery_s, opens)


@LONG
@pytest.mark.parametrize("outage_s", [10.0, 20.0])
def test_frames_within_2s_of_the_replug_after_long_unplugs(roypy_of, outage_s):
    roypy = roypy_of("4.11")
    hw = roypy.fake_bus.add_camera()
    with PicoFlexxCamera(roypy_module=roypy) as cam:
        recovery_s = replug_to_frame_s(cam, hw, outage_s)
    print(f"{outage_s:g} s unplug: first frame {recovery_s:.3f} s after the replug")
    assert recovery_s <= RECOVERY_S


# -- 5. an explicit EFRS_ROYPY_DIR wins; a failure names every place searched -------------------


@pytest.fixture
def clean_import(monkeypatch):
    """Isolate sys.path and the roypy module names."""
    monkeypatch.setattr(sys, "path", list(sys.path))
    saved = {name: sys.modules.pop(name, None) for name in MODULE_NAMES}
    monkeypatch.delenv(ENV_VAR, raising=False)
    yield monkeypatch
    for name in MODULE_NAMES:
        module = sys.modules.pop(name, None)
        bus = getattr(module, "fake_bus", None) or getattr(getattr(module, "roypy", None), "fake_bus", None)
        if bus is not None:
            bus.shutdown()
    for name, module in saved.items():
        if module is not None:
            sys.modules[name] = module


def _installed_roypypack(site, flavour: str = "5.12") -> None:
    (site / "roypypack").mkdir(parents=True)
    (site / "roypypack" / "__init__.py").write_text(
        f"from fakes.roypy_fake import make_roypy\nroypy = make_roypy({flavour!r})\n"
    )
    sys.path.append(str(site))  # like site-packages: on the path, after the project


def _sdk_folder(folder, flavour: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "roypy.py").write_text(
        textwrap.dedent(
            f"""
            import sys
            from fakes.roypy_fake import make_roypy
            sys.modules[__name__] = make_roypy({flavour!r})
            """
        )
    )


def test_an_explicit_folder_wins_over_an_installed_roypypack(clean_import, tmp_path):
    _installed_roypypack(tmp_path / "site-packages")
    _sdk_folder(tmp_path / "sdk", "3.21")
    clean_import.setenv(ENV_VAR, str(tmp_path / "sdk"))
    assert load_roypy().fake_flavour == "3.21"


def test_an_explicit_folder_without_roypy_fails_and_says_what_was_not_used(clean_import, tmp_path):
    _installed_roypypack(tmp_path / "site-packages")
    (tmp_path / "empty").mkdir()
    clean_import.setenv(ENV_VAR, str(tmp_path / "empty"))
    with pytest.raises(RoyaleUnavailableError) as info:
        load_roypy()
    message = str(info.value)
    assert f"{ENV_VAR}={tmp_path / 'empty'}, and only there" in message
    assert str(tmp_path / "empty" / "roypy") in message and str(tmp_path / "empty" / "roypypack") in message
    assert str(tmp_path / "site-packages" / "roypypack") in message and "unset it" in message


def test_roypy_not_found_names_every_place_searched(clean_import, tmp_path):
    for name in ("roypy", "roypypack"):
        clean_import.setitem(sys.modules, name, None)  # whatever this machine has installed
    extra = tmp_path / "extra-site"
    extra.mkdir()
    sys.path.append(str(extra))
    with pytest.raises(RoyaleUnavailableError) as info:
        load_roypy()
    message = str(info.value)
    assert f"{ENV_VAR}: not set" in message
    for entry in sys.path:
        assert (entry or os.getcwd()) in message, entry


# -- 6. a roypy without numpy gets a use case its per-point copy keeps up with -----------------------


def _streams(name: str) -> int:
    return 2 if "MIXED" in name else 1


@pytest.mark.parametrize("flavour", ["3.21", "4.11-nonumpy"])
def test_per_point_copy_runs_the_fastest_use_case_it_keeps_up_with(roypy_of, flavour):
    roypy = roypy_of(flavour)
    hw = roypy.fake_bus.add_camera()
    with PicoFlexxCamera(roypy_module=roypy) as cam:
        assert wait_for(lambda: cam.status.extra["use_case"] != "MODE_5_45FPS_500", 4.0)
        status = cam.status
        chosen, judged_s = status.extra["use_case"], status.extra["per_point_copy_ms"] / 1e3
        fps = parse_fps(chosen)
        cam.wait_next(2.0)  # past the switch's pause
        delivered = hw.frames_delivered
        time.sleep(2.0)
        delivered = hw.frames_delivered - delivered
        dropped = cam.status.extra["dropped"]
    print(f"{flavour}: per-point copy {judged_s * 1e3:.1f} ms -> {chosen}; {delivered} frames in 2 s")
    names = [u.name for u in hw.use_cases]
    # Half the period left for the processing loop if any mode allows it (an idle machine: ~31 ms ->
    # 15 fps); on a busy moment, the fastest mode the copy keeps up with at all.
    expected = fastest_keeping_up(judged_s, names, _streams) or fastest_keeping_up(judged_s, names, _streams, 1.0)
    assert chosen == expected
    assert fps is not None and fps < 45 and judged_s <= 1 / fps
    assert delivered >= 0.8 * 2 * fps - 1  # Royale's thread keeps the mode's rate: the copy does not hold it up
    assert dropped == 0 and status.state is SensorState.STREAMING


def test_an_explicit_use_case_is_kept_even_when_the_copy_cannot_keep_up(roypy_of):
    roypy = roypy_of("3.21")
    hw = roypy.fake_bus.add_camera()
    with PicoFlexxCamera(roypy_module=roypy, use_case="MODE_5_45FPS_500") as cam:
        assert wait_for(lambda: cam.status.extra.get("per_point_copy_ms") is not None, 3.0)
        time.sleep(0.3)
        status = cam.status
    live = [d for d in hw.live_devices() if d.isConnected()]
    assert status.extra["use_case"] == "MODE_5_45FPS_500" and status.state is SensorState.STREAMING
    assert all(d.getCurrentUseCase() == "MODE_5_45FPS_500" for d in live)


def test_no_use_case_slow_enough_is_refused_with_the_fix(roypy_of):
    roypy = roypy_of("3.21")
    fast_only = (FakeUseCase("MODE_9_500FPS_100", 500, (27, 100)), FakeUseCase("MODE_9_400FPS_100", 400, (27, 100)))
    roypy.fake_bus.add_camera(use_cases=fast_only)
    cam = PicoFlexxCamera(roypy_module=roypy)
    try:
        cam.connect()
        assert wait_for(lambda: cam.status.state is SensorState.FAILED, 3.0)
        message = cam.status.last_error
        assert "numpy" in message and "camera_use_case" in message and "Royale >= 4" in message
        assert not cam.is_connected
        with pytest.raises(SensorClosedError):
            cam.wait_next(0.5)
    finally:
        cam.close()
