"""A fake of pmd's `roypy` (Royale SDK Python wrapper) for tests and CI without a camera.

`make_roypy(flavour)` returns a fresh module shaped like the real one (CameraManager, ICameraDevice,
IDepthDataListener, DepthData, RuntimeError texts, SWIG constants) for one of the wrapper builds the
reference describes. Frames come from a supplied source or a synthetic tilted ground plane, on the
fake's own capture thread at the use case's frame rate. The module's `fake_bus` (not part of the
real API) holds the cameras and their test hooks: `unplug()`, `replug()`, `stall()`, `resume()`, `raise_event()`,
`fail_next_starts()`, and `violations`, the API misuse the fake saw (calls from inside callbacks, a listener that
was garbage-collected while registered, a DepthData kept past its callback, exceptions out of onNewData).

`createCamera(path)` plays a recording as Royale plays an .rrf (`_replay`): frames at their recorded rate
through the normal IDepthDataListener, `asReplay()` on Royale >= 4 flavours. Real .rrf is pmd's proprietary
format, so the files are the fake's own (`write_fake_rrf`, layout in `_rrf_file`), never pmd's.
"""

from __future__ import annotations

import types

import numpy as np

from fakes.roypy_fake import _status
from fakes.roypy_fake._data import DepthData, ExposurePair, Flavour, make_depth_data
from fakes.roypy_fake._device import FakeCameraDevice, IDepthDataListener, PythonEventListener, bind_manager
from fakes.roypy_fake._hardware import PICO_FLEXX_USE_CASES, FakeBus, FakeCameraHardware, FakeUseCase
from fakes.roypy_fake._rrf_file import FakeRrfFile, write_fake_rrf
from fakes.roypy_fake._scene import FAKE_LENS, FrameSource, tilted_plane

FLAVOURS: dict[str, Flavour] = {
    # Royale 3.21 (folder install): per-point access only, lens parameters via an out-parameter.
    "3.21": Flavour((3, 21, 1, 70), npoints_channels=None, lens_dict=False, int_timestamp=False),
    # Royale 4.11 built with numpy: npoints() -> (H, W, 6) [x, y, z, noise, gray, confidence].
    "4.11": Flavour((4, 11, 0, 0), npoints_channels=6),
    # Royale 4.x built without ROYALE_ACTIVATE_NUMPY: npoints() raises.
    "4.11-nonumpy": Flavour((4, 11, 0, 0), npoints_channels=6, numpy_support=False),
    # Royale 5 wheel (roypypack): npoints() -> (H, W, 5) without noise, PythonEventListener.
    "5.12": Flavour((5, 12, 0, 3089), npoints_channels=5, python_event_listener=True),
}


def make_roypy(flavour: str = "4.11", bus: FakeBus | None = None) -> types.ModuleType:
    """A new fake `roypy` module with its own (empty unless `bus` is given) fake USB bus."""
    try:
        spec = FLAVOURS[flavour]
    except KeyError:
        raise ValueError(f"unknown roypy flavour {flavour!r}; known: {sorted(FLAVOURS)}") from None
    bus = bus if bus is not None else FakeBus()
    module = types.ModuleType("roypy", f"fake roypy {flavour} (fakes.roypy_fake)")
    version = ".".join(str(v) for v in spec.version)
    module.__dict__.update(_status.module_constants())
    module.__dict__.update(
        fake_bus=bus,
        fake_flavour=flavour,
        CameraManager=bind_manager(bus, spec),
        IDepthDataListener=IDepthDataListener,
        getVersionString=lambda: version,
        getVersion=lambda: spec.version,
        getStatusString=lambda code: _status.NAMES.get(code, "UNKNOWN"),
        getErrorString=lambda code: _status.MESSAGES.get(code, _status.MESSAGES[_status.UNKNOWN]),
    )
    if spec.python_event_listener:
        module.PythonEventListener = PythonEventListener
    return module


def depth_data(flavour: str, points: object, confidence: object, **kwargs: object) -> DepthData:
    """A DepthData of the named wrapper build, for tests and benchmarks of onNewData code."""
    return make_depth_data(FLAVOURS[flavour], np.asarray(points), np.asarray(confidence), **kwargs)  # type: ignore[arg-type]


__all__ = [
    "FAKE_LENS",
    "FLAVOURS",
    "PICO_FLEXX_USE_CASES",
    "DepthData",
    "ExposurePair",
    "FakeBus",
    "FakeCameraDevice",
    "FakeCameraHardware",
    "FakeRrfFile",
    "FakeUseCase",
    "Flavour",
    "FrameSource",
    "depth_data",
    "make_roypy",
    "tilted_plane",
    "write_fake_rrf",
]
