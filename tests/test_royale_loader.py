"""roypy is imported lazily: from $EFRS_ROYPY_DIR, Royale 5's roypypack or the path; else a clear error."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from drivers.royale import ENV_VAR, PicoFlexxCamera, RoyaleUnavailableError, load_roypy
from drivers.types import SensorState

MODULE_NAMES = ("roypy", "roypypack", "roypypack.roypy")


@pytest.fixture
def clean_import(monkeypatch):
    """Isolate sys.path and the roypy module names; block anything real on this machine."""
    monkeypatch.setattr(sys, "path", list(sys.path))
    saved = {name: sys.modules.get(name) for name in MODULE_NAMES}
    for name in MODULE_NAMES:
        sys.modules.pop(name, None)
    monkeypatch.delenv(ENV_VAR, raising=False)
    yield monkeypatch
    loaded = [sys.modules.pop(name, None) for name in MODULE_NAMES]
    for module in loaded:
        bus = getattr(module, "fake_bus", None)
        if bus is not None:
            bus.shutdown()
    for name, module in saved.items():
        if module is not None:
            sys.modules[name] = module


def _shim(folder, flavour: str) -> None:
    (folder / "roypy.py").write_text(
        textwrap.dedent(
            f"""
            import sys
            from fakes.roypy_fake import make_roypy
            sys.modules[__name__] = make_roypy({flavour!r})
            """
        )
    )


def test_missing_roypy_names_what_to_install(clean_import):
    clean_import.setitem(sys.modules, "roypy", None)  # None in sys.modules: import raises ImportError
    clean_import.setitem(sys.modules, "roypypack", None)
    with pytest.raises(RoyaleUnavailableError) as info:
        load_roypy()
    message = str(info.value)
    major, minor = sys.version_info[:2]
    assert f"CPython {major}.{minor}" in message
    assert "ONE CPython minor version" in message and "platform" in message
    assert "roypypack" in message and ENV_VAR in message and "pmdtec.com" in message
    assert "licence" in message
    assert isinstance(info.value, ImportError)
    assert isinstance(info.value.__cause__, ImportError)


def test_connect_without_roypy_reports_in_status(clean_import):
    clean_import.setitem(sys.modules, "roypy", None)
    clean_import.setitem(sys.modules, "roypypack", None)
    cam = PicoFlexxCamera()
    with pytest.raises(RoyaleUnavailableError):
        cam.connect()
    status = cam.status
    assert status.state is SensorState.FAILED
    assert "roypy" in status.last_error and ENV_VAR in status.last_error
    cam.close()


def test_env_var_folder_is_used(clean_import, tmp_path):
    _shim(tmp_path, "4.11")
    clean_import.setitem(sys.modules, "roypypack", None)
    clean_import.setenv(ENV_VAR, str(tmp_path))
    module = load_roypy()
    assert module.fake_flavour == "4.11"
    assert str(tmp_path) in sys.path
    module.fake_bus.add_camera()
    with PicoFlexxCamera(watchdog_s=1.0) as cam:  # no injection: the driver imports it itself
        assert cam.wait_next(2.0).points.shape == (171, 224, 3)
        assert cam.status.extra["royale_version"] == "4.11.0.0"


def test_roypypack_is_preferred(clean_import, tmp_path):
    _shim(tmp_path, "4.11")
    package = tmp_path / "roypypack"
    package.mkdir()
    (package / "__init__.py").write_text("from fakes.roypy_fake import make_roypy\nroypy = make_roypy('5.12')\n")
    clean_import.setenv(ENV_VAR, str(tmp_path))
    assert load_roypy().fake_flavour == "5.12"


def test_broken_binary_keeps_the_original_reason(clean_import, tmp_path):
    (tmp_path / "roypy.py").write_text(
        "raise ImportError('libpython3.5m.so.1.0: cannot open shared object file: No such file or directory')\n"
    )
    clean_import.setitem(sys.modules, "roypypack", None)
    clean_import.setenv(ENV_VAR, str(tmp_path))
    with pytest.raises(RoyaleUnavailableError, match=r"libpython3\.5m\.so\.1\.0") as info:
        load_roypy()
    assert "libpython3.5m" in str(info.value.__cause__)


def test_env_var_that_is_not_a_folder(clean_import, tmp_path):
    clean_import.setitem(sys.modules, "roypy", None)
    clean_import.setitem(sys.modules, "roypypack", None)
    clean_import.setenv(ENV_VAR, str(tmp_path / "missing"))
    with pytest.raises(RoyaleUnavailableError, match="not a directory"):
        load_roypy()


def test_nothing_imports_roypy_until_connect():
    code = (
        "import sys, drivers, drivers.royale, fakes.roypy_fake\n"
        "from drivers.royale import PicoFlexxCamera\n"
        "PicoFlexxCamera()\n"
        "assert not {'roypy', 'roypypack'} & set(sys.modules), sorted(sys.modules)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
