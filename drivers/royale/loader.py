"""Import pmd's `roypy` only when a live camera is asked for, and say clearly why it failed."""

from __future__ import annotations

import importlib.machinery
import logging
import os
import platform
import sys
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType

from drivers.royale.errors import RoyaleUnavailableError

log = logging.getLogger(__name__)

ENV_VAR = "EFRS_ROYPY_DIR"
DOWNLOAD_URL = "https://pmdtec.com/picofamily/software/"


def _guidance(attempts: list[str], searched: list[str]) -> str:
    major, minor = sys.version_info[:2]
    tried = "; ".join(attempts) if attempts else "nothing"
    lines = [
        f"pmd Royale's Python wrapper 'roypy' could not be imported (tried: {tried}).",
        "Searched:",
        *(f"  - {place}" for place in searched),
        f"This is CPython {major}.{minor} on {sys.platform}/{platform.machine()}.",
        f"roypy is not on PyPI and may not be bundled (pmd licence): install the Royale SDK from {DOWNLOAD_URL}, then",
        "  Royale 5: pip install <SDK>/python/packages/roypypack-<version>-<tag>.whl"
        " (on Linux also export LD_LIBRARY_PATH=<site-packages>/roypypack), or",
        f"  Royale 3/4: export {ENV_VAR}=<SDK>/python (the folder holding roypy.py and _roypy.*).",
        "Each roypy binary is built for ONE CPython minor version and one platform/architecture"
        " (see <SDK>/python/README.md); if yours differs, rebuild it from <SDK>/swig or use a matching Python.",
    ]
    if sys.platform.startswith("linux"):
        lines.append(
            "On Linux the matching libpython3.X shared library must be installed, and the SDK's udev rule"
            " (driver/udev/10-royale-ubuntu.rules) with the user in 'plugdev' for the camera to be found."
        )
    elif sys.platform == "win32":
        lines.append("On Windows install pywin32 (roypy's samples need CoInitialize to find UVC cameras).")
    return "\n".join(lines)


# (how it is imported, as the log and errors say it; the top-level name it is found under)
_IMPORTS = (
    ("from roypypack import roypy", "roypypack"),  # Royale 5 wheel
    ("import roypy", "roypy"),  # Royale 3/4 folder
)


def load_roypy(env: Mapping[str, str] | None = None) -> ModuleType:
    """The roypy module: only from $EFRS_ROYPY_DIR when that is set, else whatever is installed; in either
    place Royale 5's `roypypack.roypy` comes before a plain `roypy`."""
    env = os.environ if env is None else env
    folder = env.get(ENV_VAR)
    if folder:
        return _from_folder(folder)
    attempts: list[str] = []
    causes: list[BaseException] = []
    for name, top in _IMPORTS:
        try:
            return _import(name, top)
        except ImportError as exc:
            # A wrong Python minor version or a missing libpythonX.Y also surfaces as ImportError.
            attempts.append(f"{name}: {exc}")
            causes.append(exc)
    searched = [f"{ENV_VAR}: not set", "installed packages, for roypypack and roypy, in: " + ", ".join(_path_entries())]
    raise RoyaleUnavailableError(_guidance(attempts, searched)) from (causes[-1] if causes else None)


def _from_folder(folder: str) -> ModuleType:
    # An explicit folder is the user's choice: an installed roypy elsewhere must not win over it, nor
    # stand in for it when it fails.
    path = Path(folder).expanduser()
    where = f"{ENV_VAR}={folder}"
    if not path.is_dir():
        raise RoyaleUnavailableError(_guidance([f"{where}: not a directory"], [f"{where}: not a directory"]))
    if str(path) in sys.path:
        sys.path.remove(str(path))
    sys.path.insert(0, str(path))  # first, and _roypy.* next to roypy.py must be importable too
    attempts: list[str] = []
    searched: list[str] = []
    causes: list[BaseException] = []
    for name, top in _IMPORTS:
        if importlib.machinery.PathFinder.find_spec(top, [str(path)]) is None:
            searched.append(f"{path / top}(.py, /, .so): not there")
            continue
        searched.append(f"{path / top}: found")
        try:
            return _import(name, top)
        except ImportError as exc:
            attempts.append(f"{name} from {path}: {exc}")
            causes.append(exc)
    elsewhere = [f"{top} in {spec.origin}" for _, top in _IMPORTS if (spec := _installed_spec(top, path)) is not None]
    if elsewhere:
        searched.append(f"not used, as {ENV_VAR} is set (unset it to use them): " + ", ".join(elsewhere))
    if not attempts:
        attempts.append(f"{where}: holds neither roypypack nor roypy")
    raise RoyaleUnavailableError(_guidance(attempts, [f"{where}, and only there:", *searched])) from (
        causes[-1] if causes else None
    )


def _installed_spec(top: str, exclude: Path) -> importlib.machinery.ModuleSpec | None:
    entries = [e for e in sys.path if Path(e or ".").resolve() != exclude.resolve()]
    try:
        return importlib.machinery.PathFinder.find_spec(top, entries)
    except (ImportError, ValueError):
        return None


def _path_entries() -> list[str]:
    return [entry or os.getcwd() for entry in sys.path]


def _import(name: str, top: str) -> ModuleType:
    module = _from_roypypack() if top == "roypypack" else _plain()
    log.info("using %s (Royale %s) from %s", name, _version(module), getattr(module, "__file__", "?"))
    return module


def _from_roypypack() -> ModuleType:
    from roypypack import roypy  # Royale 5 wheel

    return roypy


def _plain() -> ModuleType:
    import roypy  # Royale 3/4 folder on sys.path

    return roypy


def _version(module: ModuleType) -> str:
    try:
        return str(module.getVersionString())
    except Exception:  # an exotic build without it: the version is only for the log
        return "unknown"
