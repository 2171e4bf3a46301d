"""One opened camera: the SDK's open sequence, the listeners it calls, and teardown.

Royale keeps only non-owning pointers to listeners, so a Session holds them for as long as they are
registered; a listener collected while registered would be called through a dangling pointer.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from drivers.royale.errors import CameraNotFoundError, CameraSdkError, ExposureError
from drivers.royale.usecase import Exposure, apply_exposure, choose_use_case, parse_fps

log = logging.getLogger(__name__)

# Methods whose result is a CameraStatus: older builds return it instead of raising.
_STATUS_METHODS = frozenset(
    {
        "initialize",
        "setUseCase",
        "setExposureMode",
        "setExposureTime",
        "registerDataListener",
        "unregisterDataListener",
        "registerEventListener",
        "unregisterEventListener",
        "startCapture",
        "stopCapture",
    }
)
_DISCONNECTED_TEXT = "disconnected"

DataSink = Callable[[Any], None]
EventSink = Callable[[int, str, int], None]


class SdkCaller:
    """Calls on one ICameraDevice with both error conventions turned into CameraSdkError."""

    def __init__(self, roypy: Any, cam: Any) -> None:
        self._roypy = roypy
        self._cam = cam

    def __call__(self, method: str, *args: Any) -> Any:
        try:
            result = getattr(self._cam, method)(*args)
        except RuntimeError as exc:
            raise CameraSdkError(f"{method}(): {exc}") from exc
        if method in _STATUS_METHODS and type(result) is int and result != 0:
            raise CameraSdkError(f"{method}(): {self._text(result)}")
        return result

    def _text(self, status: int) -> str:
        try:
            return f"{self._roypy.getErrorString(status)} (status {status})"
        except Exception:
            return f"status {status}"


def is_disconnect(exc: BaseException) -> bool:
    return _DISCONNECTED_TEXT in str(exc).lower()


@functools.cache
def _listener_classes(roypy: Any) -> tuple[type, type | None]:
    class DepthListener(roypy.IDepthDataListener):  # type: ignore[name-defined, misc]
        def __init__(self, sink: DataSink) -> None:
            super().__init__()
            self._sink = sink

        def onNewData(self, data: Any) -> None:
            try:
                self._sink(data)
            except Exception:  # an exception escaping a SWIG director can take Royale's thread down
                log.exception("depth callback failed")

    event_base = getattr(roypy, "PythonEventListener", None)  # Royale 5 only
    if event_base is None:
        return DepthListener, None

    class EventListener(event_base):  # type: ignore[misc, valid-type]
        def __init__(self, sink: EventSink) -> None:
            super().__init__()
            self._sink = sink

        def onEventPython(self, severity: Any, description: Any, type: Any) -> None:
            try:
                self._sink(int(severity), str(description), int(type))
            except Exception:
                log.exception("event callback failed")

    return DepthListener, EventListener


def make_depth_listener(roypy: Any, sink: DataSink) -> Any:
    return _listener_classes(roypy)[0](sink)


@dataclass
class SessionInfo:
    camera_id: str
    camera_name: str
    use_case: str
    offered_use_cases: list[str]
    exposure: str
    fps_nominal: int | None
    width: int | None
    height: int | None
    lens: dict[str, float] | None
    royale_version: str
    event_listener: bool = False
    extra: dict[str, object] = field(default_factory=dict)


class Session:
    def __init__(self, roypy: Any, manager: Any, cam: Any, call: SdkCaller, info: SessionInfo) -> None:
        self.roypy = roypy
        self.manager = manager
        self.cam = cam
        self.call = call
        self.info = info
        self.listener: Any = None
        self.event_listener: Any = None
        self.capturing = False

    def is_connected(self) -> bool:
        try:
            return bool(self.cam.isConnected())
        except RuntimeError:
            return False

    def set_use_case(self, requested: str, exposure: Exposure) -> None:
        offered = [str(u) for u in self.call("getUseCases")]
        name = choose_use_case(requested, offered, self.info.use_case, self._streams_of)
        previous = self.info.use_case
        self.call("setUseCase", name)
        self.info.offered_use_cases = offered
        try:
            self.info.exposure = apply_exposure(self.call, self.roypy, exposure, name)
        except ExposureError:
            # The new use case's limits exclude the exposure: go back to a working configuration.
            if previous in offered and previous != name:
                self.call("setUseCase", previous)
                self.info.exposure = apply_exposure(self.call, self.roypy, exposure, previous)
            raise
        self.info.use_case = name
        self.info.fps_nominal = self._fps(name)

    def _streams_of(self, name: str) -> int:
        try:
            return int(self.call("getNumberOfStreams", name))
        except AttributeError:  # a wrapper without it: only the MIXED modes have two streams
            return 2 if "MIXED" in name.upper() else 1

    def _fps(self, name: str) -> int | None:
        try:
            return int(self.call("getMaxFrameRate"))
        except (AttributeError, CameraSdkError):
            return parse_fps(name)

    def close(self) -> None:
        """Stop capture and unregister; a camera that is gone raises 'disconnected', which is fine here."""
        steps = ["stopCapture"] if self.capturing else []
        if self.listener is not None:  # an uninitialized device (a refused recording) refuses this too
            steps.append("unregisterDataListener")
        if self.event_listener is not None:
            steps.append("unregisterEventListener")
        for step in steps:
            try:
                self.call(step)
            except CameraSdkError as exc:
                log.log(logging.DEBUG if is_disconnect(exc) else logging.WARNING, "teardown: %s", exc)
        self.capturing = False
        self.listener = None
        self.event_listener = None
        self.cam = None
        self.manager = None


def read_lens(cam: Any) -> dict[str, float] | None:
    fn = getattr(cam, "getLensParameters", None)
    if fn is None:
        return None
    try:
        raw = fn()
    except TypeError:  # Royale 3.21: only the C++ out-parameter form, unusable from Python
        log.info("this roypy cannot read lens parameters (Royale 3.x out-parameter API)")
        return None
    except RuntimeError as exc:  # "Problem reading out lens parameters"
        log.warning("lens parameters: %s", exc)
        return None
    if not isinstance(raw, Mapping):
        return None
    return {str(k): float(v) for k, v in raw.items()}


def _created(roypy: Any, manager: Any, id_or_path: str) -> Session:
    """createCamera(id_or_path) as a Session (nothing initialised or registered yet)."""
    cam = manager.createCamera(id_or_path)
    if cam is None:
        raise CameraNotFoundError(f"CameraManager.createCamera({id_or_path!r}) gave no device")
    return Session(roypy, manager, cam, SdkCaller(roypy, cam), _blank_info(roypy, id_or_path))


def open_session(
    roypy: Any,
    *,
    camera_id: str | None,
    use_case: str | None,
    exposure: Exposure,
    on_data: DataSink,
    on_event: EventSink,
    manager: Any = None,
) -> Session:
    """Manager -> camera -> initialize -> use case -> exposure -> listeners -> startCapture.

    `manager`: a CameraManager that has just listed the camera (Royale wants one manager at a time)."""
    manager = roypy.CameraManager() if manager is None else manager
    connected = [str(c) for c in manager.getConnectedCameraList()]
    if camera_id is None:
        if not connected:
            raise CameraNotFoundError(
                "no pmd camera connected (USB 1c28:c012; on Linux check the Royale udev rule and 'plugdev'; "
                "only one process can hold the camera)"
            )
        chosen = connected[0]
    elif camera_id not in connected:
        raise CameraNotFoundError(f"camera {camera_id} is not connected (connected: {connected or 'none'})")
    else:
        chosen = camera_id
    session = _created(roypy, manager, chosen)
    try:
        _configure(session, use_case, exposure)
        _register_listeners(session, on_data, on_event)
        start_capture(session)
    except BaseException:
        session.close()
        raise
    return session


def open_recording(roypy: Any, path: str, *, on_data: DataSink, on_event: EventSink) -> Session:
    """Manager -> createCamera(path) -> initialize -> listeners, as for a camera; capture starts with
    start_capture(). Nothing is configured: a recording plays the use case and exposure it was made with
    (the exposure setters fail with LOGIC_ERROR during playback)."""
    manager = roypy.CameraManager()
    session = _created(roypy, manager, path)
    call = session.call
    try:
        call("initialize")  # FILE_NOT_FOUND, CALIBRATION_DATA_ERROR, ...: the recording cannot be played
        _describe_recording(session)
        _register_listeners(session, on_data, on_event)
    except BaseException:
        session.close()
        raise
    return session


def start_capture(session: Session) -> None:
    session.call("startCapture")
    session.capturing = True


def _register_listeners(session: Session, on_data: DataSink, on_event: EventSink) -> None:
    depth_cls, event_cls = _listener_classes(session.roypy)
    session.listener = depth_cls(on_data)
    session.call("registerDataListener", session.listener)
    if event_cls is not None:
        session.event_listener = event_cls(on_event)
        session.call("registerEventListener", session.event_listener)
        session.info.event_listener = True


def _describe_recording(session: Session) -> None:
    call, info = session.call, session.info
    info.camera_id = str(call("getId"))
    info.camera_name = str(call("getCameraName"))
    info.width = int(call("getMaxSensorWidth"))
    info.height = int(call("getMaxSensorHeight"))
    info.offered_use_cases = [str(u) for u in call("getUseCases")]
    info.use_case = str(call("getCurrentUseCase"))
    info.fps_nominal = session._fps(info.use_case)
    info.exposure = "recorded"
    info.lens = read_lens(session.cam)


def _blank_info(roypy: Any, camera_id: str) -> SessionInfo:
    try:
        version = str(roypy.getVersionString())
    except Exception:
        version = "unknown"
    return SessionInfo(camera_id, "?", "?", [], "?", None, None, None, None, version)


def _configure(session: Session, use_case: str | None, exposure: Exposure) -> None:
    call, info = session.call, session.info
    try:
        call("initialize")
    except CameraSdkError as exc:
        if "already initialized" not in str(exc).lower():  # the one recoverable initialize status
            raise
    info.camera_id = str(call("getId"))
    info.camera_name = str(call("getCameraName"))
    info.width = int(call("getMaxSensorWidth"))
    info.height = int(call("getMaxSensorHeight"))
    offered = [str(u) for u in call("getUseCases")]
    current = str(call("getCurrentUseCase"))
    info.use_case = current
    name = choose_use_case(use_case, offered, current, session._streams_of)
    session.set_use_case(name, exposure)
    info.lens = read_lens(session.cam)
    log.info(
        "opened %s %s (Royale %s): use case %s, exposure %s, %sx%s",
        info.camera_name,
        info.camera_id,
        info.royale_version,
        info.use_case,
        info.exposure,
        info.width,
        info.height,
    )
