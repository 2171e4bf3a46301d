"""One open serial port speaking Xbus: request/reply transactions and the MTi start-up sequence."""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import serial

from drivers.xsens import messages as m
from drivers.xsens.errors import (
    XbusFrameError,
    XsensConfigurationError,
    XsensConnectionError,
    XsensDeviceError,
    XsensTimeoutError,
)
from drivers.xsens.framing import FrameSplitter, XbusFrame, build_frame
from drivers.xsens.mtdata2 import is_every_packet_item, item_name

log = logging.getLogger(__name__)

EVERY_PACKET_HZ = 0xFFFF


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    device_id: int
    product_code: str
    firmware: m.FirmwareRevision
    configuration: m.DeviceConfiguration | None = None
    output_configuration: tuple[tuple[int, int], ...] = ()
    was_measuring: bool = False  # MTData2 seen before GoToConfig took effect
    output_configuration_written: bool = False  # False: the device already had it stored

    def describe(self) -> str:
        return f"{self.product_code} id {self.device_id:08X} firmware {self.firmware}"


@dataclass(slots=True)
class _Seen:
    """What came back while waiting for a reply, for the error message."""

    mids: Counter[int] = field(default_factory=Counter)

    def __str__(self) -> str:
        if not self.mids:
            return "nothing"
        return ", ".join(f"{m.mid_name(mid)} x{n}" for mid, n in self.mids.most_common())


class XbusSession:
    """A serial port opened by pyserial URL, with its frame splitter. Not thread-safe: one owner."""

    def __init__(self, url: str, baudrate: int = 115200, *, read_timeout_s: float = 0.02) -> None:
        self.url = url
        self.baudrate = baudrate
        self._read_timeout_s = read_timeout_s
        self._serial: serial.SerialBase | None = None
        self.splitter = FrameSplitter()

    @property
    def is_open(self) -> bool:
        return self._serial is not None and self._serial.is_open

    def open(self) -> None:
        try:
            port = serial.serial_for_url(
                self.url, baudrate=self.baudrate, bytesize=8, parity="N", stopbits=1,
                timeout=self._read_timeout_s, write_timeout=0.5, exclusive=True, do_not_open=True,
            )  # fmt: skip
            port.open()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise XsensConnectionError(f"cannot open IMU port {self.url!r}: {exc}") from exc
        self._serial = port
        self.splitter.reset()
        try:
            port.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            self.close()
            raise XsensConnectionError(f"IMU port {self.url!r} failed right after opening: {exc}") from exc

    def close(self) -> None:
        port, self._serial = self._serial, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError) as exc:
                log.debug("closing %s: %s", self.url, exc)

    def write(self, frame: bytes) -> None:
        if self._serial is None:
            raise XsensConnectionError(f"IMU port {self.url!r} is not open")
        try:
            self._serial.write(frame)
        except (serial.SerialException, OSError) as exc:
            raise XsensConnectionError(f"writing to IMU port {self.url!r} failed: {exc}") from exc

    def read_chunk(self) -> bytes:
        """Whatever is waiting, or what arrives within the read timeout (b"" if nothing)."""
        if self._serial is None:
            raise XsensConnectionError(f"IMU port {self.url!r} is not open")
        try:
            return self._serial.read(self._serial.in_waiting or 1)
        except (serial.SerialException, OSError) as exc:
            raise XsensConnectionError(f"reading IMU port {self.url!r} failed: {exc}") from exc

    def read_frames(self) -> list[XbusFrame]:
        return self.splitter.feed(self.read_chunk())

    def transact(
        self, name: str, mid: int, data: bytes = b"", *, timeout_s: float = 0.5, seen: _Seen | None = None
    ) -> XbusFrame:
        """Send one request; return its reply (MID + 1), skipping streamed data and other messages."""
        seen = seen if seen is not None else _Seen()
        garbage0 = self.splitter.counters.garbage_bytes
        self.write(build_frame(mid, data))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for frame in self.read_frames():
                if frame.mid == mid + 1:
                    return frame
                if frame.mid == m.ERROR:
                    raise self._device_error(name, frame)
                if frame.mid == m.WAKEUP:  # the device has just (re)booted: claim it for Config
                    self.write(m.wakeup_ack())
                seen.mids[frame.mid] += 1
        garbage = self.splitter.counters.garbage_bytes - garbage0
        raise XsensTimeoutError(
            f"{self.url}: no reply to {name} within {timeout_s:g} s (received: {seen}"
            + (f", {garbage} unframed bytes" if garbage else "")
            + ")"
        )

    def _device_error(self, name: str, frame: XbusFrame) -> XsensDeviceError:
        try:
            info = m.decode_error(frame.data)
        except XbusFrameError:
            return XsensDeviceError(f"{self.url}: {name} answered with an empty Error message", -1, name)
        return XsensDeviceError(f"{self.url}: {name} refused by the device: {info}", info.code, name)

    def goto_config(self, *, timeout_s: float = 3.0, retry_s: float = 0.2) -> bool:
        """GoToConfig, resent every `retry_s` until acknowledged; True if the device was streaming."""
        seen = _Seen()
        deadline = time.monotonic() + timeout_s
        attempts = 0
        while True:
            attempts += 1
            try:
                self.transact("GoToConfig", m.GOTO_CONFIG, timeout_s=min(retry_s, timeout_s), seen=seen)
                return seen.mids[m.MTDATA2] > 0
            except XsensTimeoutError:
                if time.monotonic() >= deadline:
                    raise XsensTimeoutError(
                        f"{self.url}: no GoToConfigAck after {attempts} GoToConfig attempts over "
                        f"{timeout_s:g} s (received: {seen}); is an MTi at {self.baudrate} bps on this port?"
                    ) from None

    def identify(self, *, timeout_s: float = 0.5) -> tuple[int, str, m.FirmwareRevision]:
        did = m.decode_device_id(self.transact("ReqDID", m.REQ_DID, timeout_s=timeout_s).data)
        code = m.decode_product_code(self.transact("ReqProductCode", m.REQ_PRODUCT_CODE, timeout_s=timeout_s).data)
        fw = m.FirmwareRevision.decode(self.transact("ReqFWRev", m.REQ_FW_REV, timeout_s=timeout_s).data)
        return did, code, fw

    def start_up(
        self,
        outputs: Sequence[tuple[int, int]],
        *,
        timeout_s: float = 0.5,
        config_timeout_s: float = 3.0,
    ) -> DeviceInfo:
        """GoToConfig, identify, read Configuration and the output configuration, SetOutputConfiguration
        (checked) only if the stored one differs, GoToMeasurement."""
        was_measuring = self.goto_config(timeout_s=config_timeout_s)
        did, code, fw = self.identify(timeout_s=timeout_s)
        conf = m.DeviceConfiguration.decode(
            self.transact("ReqConfiguration", m.REQ_CONFIGURATION, timeout_s=timeout_s).data
        )
        # Every Set is a write to the MT's non-volatile memory, and reconnects would repeat it for life.
        stored = m.decode_output_configuration(
            self.transact("ReqOutputConfiguration", m.OUTPUT_CONFIGURATION, timeout_s=timeout_s).data
        )
        written = not output_configuration_matches(outputs, stored)
        effective = stored
        if written:
            ack = self.transact(
                "SetOutputConfiguration",
                m.OUTPUT_CONFIGURATION,
                m.encode_output_configuration(outputs),
                timeout_s=timeout_s,
            )
            effective = m.decode_output_configuration(ack.data)
            check_output_configuration(outputs, effective, self.url)
        self.transact("GoToMeasurement", m.GOTO_MEASUREMENT, timeout_s=timeout_s)
        info = DeviceInfo(did, code, fw, conf, tuple(effective), was_measuring, written)
        log.info(
            "%s: %s measuring with %d outputs (%s)", self.url, info.describe(), len(effective),
            "output configuration written" if written else "output configuration already stored",
        )  # fmt: skip
        return info


def output_configuration_matches(asked: Sequence[tuple[int, int]], stored: Sequence[tuple[int, int]]) -> bool:
    """True if the device's configuration delivers exactly the asked items at the asked rates."""
    return (
        len(stored) == len(asked)
        and {x for x, _ in stored} == {x for x, _ in asked}
        and not _output_problems(asked, stored)
    )


def check_output_configuration(
    asked: Sequence[tuple[int, int]], acked: Sequence[tuple[int, int]], url: str
) -> None:
    """The ack carries the rates the device will actually use; any difference is an error."""
    problems = _output_problems(asked, acked)
    if problems:
        raise XsensConfigurationError(f"{url}: SetOutputConfiguration acknowledged with " + "; ".join(problems))


def _output_problems(asked: Sequence[tuple[int, int]], got_list: Sequence[tuple[int, int]]) -> list[str]:
    got = dict(got_list)
    problems = []
    for xdi, hz in asked:
        if xdi not in got:
            problems.append(f"{item_name(xdi)} missing")
            continue
        want = EVERY_PACKET_HZ if is_every_packet_item(xdi) else hz
        if got[xdi] != want and not (is_every_packet_item(xdi) and got[xdi] == 0):
            problems.append(f"{item_name(xdi)} at {got[xdi]} Hz (asked {hz} Hz)")
    return problems
