"""Import pmd's `roypy` only when a live camera is asked for, and say clearly why it failed."""

from __future__ import annotations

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


def _guidance(attempts: list[str]) -> str:
    major, minor = sys.version_info[:2]
    tried = "; ".join(attempts) if attempts else "nothing"
    lines = [
        f"pmd Royale's Python wrapper 'roypy' could not be imported (tried: {tried}).",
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


def _extend_path(env: Mapping[str, str], attempts: list[str]) -> None:
    folder = env.get(ENV_VAR)
    if not folder:
        return
    path = Path(folder).expanduser()
    if not path.is_dir():
        attempts.append(f"{ENV_VAR}={folder}: not a directory")
        return
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))


def load_roypy(env: Mapping[str, str] | None = None) -> ModuleType:
    """The roypy module: from $EFRS_ROYPY_DIR or the path, as `roypypack.roypy` (Royale 5) or `roypy`."""
    env = os.environ if env is None else env
    attempts: list[str] = []
    _extend_path(env, attempts)
    causes: list[BaseException] = []
    for name, importer in (("from roypypack import roypy", _from_roypypack), ("import roypy", _plain)):
        try:
            module = importer()
        except ImportError as exc:
            # A wrong Python minor version or a missing libpythonX.Y also surfaces as ImportError.
            attempts.append(f"{name}: {exc}")
            causes.append(exc)
            continue
        log.info("using %s (Royale %s) from %s", name, _version(module), getattr(module, "__file__", "?"))
        return module
    raise RoyaleUnavailableError(_guidance(attempts)) from (causes[-1] if causes else None)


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
