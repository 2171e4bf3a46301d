"""A regular (non-editable) install works on its own: wheel built from a copy of the checkout,
installed into a fresh venv, run from a directory that is not the checkout."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from efrs_service import config as config_module
from efrs_service.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ("config.yaml", "models/efrs_cnn.onnx", "models/efrs_cnn.json", "models/efrs_cnn_int8.onnx",
         "models/efrs_cnn_int8.json", "models/README.md")


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    # Offline and quiet: everything needed is already in this venv.
    env |= {"PYTHONNOUSERSITE": "1", "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    return env


def _run(argv: list[str | Path], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(a) for a in argv], cwd=cwd, env=_env(), capture_output=True, text=True, timeout=60)


def _build_artifacts() -> set[str]:
    return {p.name for p in ROOT.iterdir() if p.name == "build" or p.name.endswith(".egg-info")}


@pytest.fixture(scope="module")
def venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout to copy the sources from")
    base = tmp_path_factory.mktemp("packaging")
    # setuptools writes build/ and *.egg-info next to the sources: build from a copy, so the
    # checkout stays as it is. Untracked files count, so work not yet committed is what gets built.
    listed = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        check=True, capture_output=True, text=True,
    ).stdout  # fmt: skip
    src = base / "src"
    for name in filter(None, listed.split("\0")):
        if (ROOT / name).is_file():  # deleted but not yet staged: skip
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    before = _build_artifacts()
    wheels = base / "wheels"
    built = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", wheels, src], base)
    assert built.returncode == 0, built.stdout + built.stderr
    assert _build_artifacts() == before
    assert not (ROOT / "efrs_service" / "_bundled").exists()
    (wheel,) = wheels.glob("efrs_service-*.whl")

    new = base / "venv"
    made = _run([sys.executable, "-m", "venv", "--without-pip", new], base)
    assert made.returncode == 0, made.stderr
    python = new / "bin" / "python"
    installed = _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", wheel], base)
    assert installed.returncode == 0, installed.stdout + installed.stderr
    # The dependencies come from this venv. A directory named in a .pth file has its own .pth files
    # ignored, so the checkout's editable finder in there does not leak into the new venv.
    here = sysconfig.get_paths()
    site = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], base).stdout.strip())
    (site / "efrs_test_deps.pth").write_text("".join(f"{p}\n" for p in dict.fromkeys((here["purelib"], here["platlib"]))))
    return new


@pytest.mark.timeout(120)
def test_installed_package_is_the_wheel_with_its_bundle(venv: Path, tmp_path: Path) -> None:
    probe = (
        "import json, sysconfig, efrs_service, efrs_service.config as c;"
        "print(json.dumps([efrs_service.__file__, str(c.PROJECT_ROOT), sysconfig.get_paths()['purelib']]))"
    )
    result = _run([venv / "bin" / "python", "-c", probe], tmp_path)
    assert result.returncode == 0, result.stderr
    module, root, site = map(Path, json.loads(result.stdout))
    assert module.is_relative_to(site) and not module.is_relative_to(ROOT)
    assert root == site / "efrs_service" / "_bundled"
    for name in BUNDLED:
        assert (root / name).read_bytes() == (ROOT / name).read_bytes(), name
    recordings = sorted(p.name for p in (ROOT / "fakes" / "recordings").glob("*.mcap"))
    assert recordings and sorted(p.name for p in (root / "fakes" / "recordings").glob("*.mcap")) == recordings


@pytest.mark.timeout(120)
def test_installed_demo_replays_the_bundled_recording(venv: Path, tmp_path: Path) -> None:
    result = _run([venv / "bin" / "python", "-m", "efrs_service", "demo"], tmp_path)
    assert result.returncode == 0, result.stderr
    summary = [line for line in result.stdout.splitlines() if line.startswith("frames: ")]
    assert summary and not summary[0].startswith("frames: 0,"), result.stdout


@pytest.mark.timeout(120)
def test_installed_cli_names_a_missing_config(venv: Path, tmp_path: Path) -> None:
    result = _run([venv / "bin" / "python", "-m", "efrs_service", "--config", "/nonexistent.yaml", "demo"], tmp_path)
    assert result.returncode == 2
    assert "/nonexistent.yaml" in result.stderr and "cannot read configuration" in result.stderr
    # The Dockerfile's CMD runs the console script, not `python -m`.
    version = _run([venv / "bin" / "efrs", "--version"], tmp_path)
    assert version.returncode == 0 and version.stdout.startswith("efrs "), version.stderr


def test_missing_default_config_says_where_it_looked(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(config_module, "DEFAULT_CONFIG_PATH", tmp_path / "config.yaml")
    with pytest.raises(ConfigError) as err:
        config_module.load_config()
    assert str(tmp_path / "config.yaml") in str(err.value) and "--config" in str(err.value)


def test_checkout_is_its_own_project_root() -> None:
    if not Path(config_module.__file__).is_relative_to(ROOT):
        pytest.skip("efrs_service is imported from an install, not from this checkout")
    assert config_module.PROJECT_ROOT == ROOT
    assert config_module.DEFAULT_CONFIG_PATH == ROOT / "config.yaml"
