"""A software MTi 1-series on a real pseudo-terminal: the device side of the Xbus protocol.

The host opens `emulator.port` (a stable symlink to the pty slave, like /dev/serial/by-id) with
pyserial, so the driver's real serial code runs. One thread serves the pty master: it answers host
messages as the MTi does (LLD §4-§5), streams MTData2 in Measurement, and executes injected faults.
Choices where Xsens does not document the device's behaviour are marked "unverified".
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import queue
import random
import select
import struct
import tempfile
import termios
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from drivers.xsens import messages as m
from drivers.xsens.framing import FrameSplitter, XbusFrame, build_frame
from drivers.xsens.mtdata2 import (
    INT_ITEMS,
    REAL_ITEMS,
    TYPE_MASK,
    XDI_BY_NAME,
    XDI_UTC_TIME,
    encode_item,
    is_every_packet_item,
)
from drivers.xsens.orientation import (
    Quat,
    column_major_from_quaternion,
    conjugate,
    euler_deg_from_quaternion,
    from_enu,
    multiply,
    rotate,
)
from fakes.xsens.motion import GaitMotion, Motion

log = logging.getLogger(__name__)

GRAVITY = 9.81
EVERY = 0xFFFF
# Factory default of a VRU/AHRS (LLD Table 2): PacketCounter, SampleTimeFine, Quaternion, StatusWord.
DEFAULT_OUTPUTS: tuple[tuple[int, int], ...] = ((0x1020, EVERY), (0x1060, EVERY), (0x2010, 100), (0xE020, EVERY))
_ORIENTATION_TYPES = (0x2010, 0x2020, 0x2030, 0x4030)  # need the fusion filter (not on an MTi-1 IMU)
_HR_TYPES = (0x4040, 0x8040)  # 800-1000 Hz outputs: not emulated
_MEASUREMENT_OK = {m.GOTO_CONFIG, m.RESET, m.WAKEUP_ACK, m.REQ_DID, m.REQ_PRODUCT_CODE, m.REQ_FW_REV,
                   m.REQ_HARDWARE_VERSION}  # fmt: skip
_TERMIOS_SPEED = {getattr(termios, f"B{b}"): b for b in m.BAUD_CODES.values() if hasattr(termios, f"B{b}")}


@dataclass(frozen=True, slots=True)
class SentPacket:
    packet_counter: int
    sample_time_fine: int
    write_ns: int  # time.monotonic_ns() after the frame's last byte went into the pty
    intact: bool


class MtiEmulator:
    """An emulated MTi (default: an MTi-3 AHRS, firmware 1.8.2). Use as a context manager."""

    def __init__(
        self,
        *,
        motion: Motion | None = None,
        product_code: str = "MTi-3-8A7G6",
        device_id: int = 0x03880001,
        firmware: m.FirmwareRevision = m.FirmwareRevision(1, 8, 2, 123, 456),  # noqa: B008 (frozen)
        hardware_version: tuple[int, int] = (2, 0),
        outputs: Sequence[tuple[int, int]] = DEFAULT_OUTPUTS,
        max_rate_hz: int = 100,
        baudrate: int = 115200,
        wakeup_window_s: float = 0.5,
        start_sample_time_fine: int = 0,
        seed: int = 0,
    ) -> None:
        self.motion = motion or GaitMotion()
        self.product_code = product_code
        self.device_id = device_id
        self.firmware = firmware
        self.hardware_version = hardware_version
        self.max_rate_hz = max_rate_hz
        self.has_filter = not product_code.startswith("MTi-1-")
        self._factory_outputs = list(outputs)
        self._outputs = list(outputs)
        self.baudrate = baudrate
        self._pending_baud = baudrate
        self._option_flags = 0
        self._wakeup_window_ns = int(wakeup_window_s * 1e9)
        self._start_stf = start_sample_time_fine
        self._rng = random.Random(seed)
        self.state = "off"  # off | wakeup | config | measurement
        self._link_dir = Path(tempfile.mkdtemp(prefix="mti-emulator-"))
        self.port = str(self._link_dir / f"usb-Xsens_{product_code}_emulated-if00-port0")
        self._master: int | None = None
        self._slave: int | None = None
        self._splitter = FrameSplitter()
        self._commands: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.sent: deque[SentPacket] = deque(maxlen=200_000)
        self.received: deque[XbusFrame] = deque(maxlen=10_000)
        self.dropped_bytes = 0
        # Accepted SetOutputConfiguration requests: each one is a write to the MT's non-volatile memory.
        self.output_configuration_writes = 0
        self._garbage: list[bytes] = []
        self._corrupt = 0
        self._truncate = 0
        self._stall_until_ns = 0
        self._deadline_ns = 0
        self._tick = 0
        self._counter = 0
        self._stf = 0

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> MtiEmulator:
        if self._thread is not None:
            return self
        self._power_on()
        self._thread = threading.Thread(target=self._serve, name="mti-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=2.0)
        self._power_off()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._wake_r = self._wake_w = -1
        with contextlib.suppress(OSError):
            self._link_dir.rmdir()

    def __enter__(self) -> MtiEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- fault injection (thread-safe; each returns once the emulator thread has applied it) -----

    def inject_garbage(self, data: bytes | int = 64) -> None:
        """Random (or given) bytes on the line before the next message."""
        blob = bytes(self._rng.randrange(256) for _ in range(data)) if isinstance(data, int) else data
        self._call(lambda: self._garbage.append(blob))

    def corrupt_checksums(self, count: int = 1) -> None:
        """The next `count` MTData2 messages go out with a wrong checksum."""
        self._call(lambda: setattr(self, "_corrupt", self._corrupt + count))

    def truncate_messages(self, count: int = 1) -> None:
        """The next `count` MTData2 messages lose their tail (as when bytes drop on the line)."""
        self._call(lambda: setattr(self, "_truncate", self._truncate + count))

    def stall(self, seconds: float) -> None:
        """The device hangs: no data, no replies, input ignored, for `seconds`."""
        self._call(lambda: setattr(self, "_stall_until_ns", time.monotonic_ns() + int(seconds * 1e9)))

    def reboot(self) -> None:
        """A power dip: the MT restarts (WakeUp, counters from zero) behind the same open port."""
        self._call(self._boot)

    def unplug(self) -> None:
        """USB cable out: the pty and the port path disappear; the host's reads fail."""
        self._call(self._power_off)

    def replug(self, *, factory_settings: bool = False) -> None:
        """Cable back in: a new pty behind the same port path, and a fresh power-up (WakeUp).

        `factory_settings`: what comes back is another unit (or one reset meanwhile), holding the
        factory defaults rather than the settings stored before the unplug.
        """

        def plug_in() -> None:
            if factory_settings:
                self._restore_factory_settings()
            self._power_on()

        self._call(plug_in)

    def intact_counters(self, since_ns: int = 0, until_ns: int | None = None) -> list[int]:
        """Packet counters of the MTData2 messages that went out intact in [since_ns, until_ns]."""
        until = until_ns if until_ns is not None else time.monotonic_ns()
        with self._lock:
            return [p.packet_counter for p in self.sent if p.intact and since_ns <= p.write_ns <= until]

    def _call(self, fn: Callable[[], None], timeout_s: float = 2.0) -> None:
        if self._thread is None:
            fn()
            return
        done = threading.Event()

        def run() -> None:
            try:
                fn()
            finally:
                done.set()

        self._commands.put(run)
        os.write(self._wake_w, b"x")
        if not done.wait(timeout_s):
            raise TimeoutError("MTi emulator did not apply the command within 2 s")

    # -- power and pty -----------------------------------------------------------------------

    def _power_on(self) -> None:
        if self._master is None:
            master, slave = os.openpty()
            tty.setraw(slave)  # a device line carries binary: no echo, no CR/LF translation
            os.set_blocking(master, False)
            self._master, self._slave = master, slave
            tmp = self._link_dir / "link.tmp"
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(os.ttyname(slave))
            tmp.replace(self.port)
        self._boot()

    def _boot(self) -> None:
        self.baudrate = self._pending_baud  # SetBaudrate takes effect only now (LLD §4.1)
        self._splitter.reset()
        self._counter = 0
        self._stf = self._start_stf
        self._tick = 0
        self._write(m.build_frame(m.WAKEUP))
        self.state = "wakeup"
        self._deadline_ns = time.monotonic_ns() + self._wakeup_window_ns

    def _power_off(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.port)
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        self.state = "off"

    def _line_ok(self) -> bool:
        """False if the host's port speed differs from the device's: then the line carries noise."""
        if self._slave is None:
            return False
        try:
            speed = termios.tcgetattr(self._slave)[5]
        except termios.error:
            return True
        host = _TERMIOS_SPEED.get(speed)
        return host is None or host == self.baudrate

    def _write(self, data: bytes) -> bool:
        if self._master is None:
            return False
        if not self._line_ok():
            data = bytes(self._rng.randrange(256) for _ in data)
        try:
            n = os.write(self._master, data)
        except BlockingIOError:
            n = 0
        except OSError:
            return False
        if n < len(data):  # nobody is draining the port: a UART just sends into the void
            self.dropped_bytes += len(data) - n
            return False
        return True

    # -- serving thread ----------------------------------------------------------------------

    def _serve(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic_ns()
            wait_s = max(0.0, min(0.1, (self._deadline_ns - now) / 1e9)) if self.state != "config" else 0.1
            fds = [self._wake_r] + ([self._master] if self._master is not None else [])
            try:
                ready, _, _ = select.select(fds, [], [], wait_s)
            except (OSError, ValueError):
                ready = []
            if self._wake_r in ready:
                with contextlib.suppress(OSError):
                    os.read(self._wake_r, 4096)
                while True:
                    try:
                        self._commands.get_nowait()()
                    except queue.Empty:
                        break
            if self._master is not None and self._master in ready:
                self._receive()
            self._advance(time.monotonic_ns())

    def _receive(self) -> None:
        assert self._master is not None
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EIO: no host has the slave open; keep waiting
            return
        if time.monotonic_ns() < self._stall_until_ns or not self._line_ok():
            return
        for frame in self._splitter.feed(data):
            self.received.append(frame)
            self._handle(frame)

    def _advance(self, now: int) -> None:
        if self.state == "off" or now < self._stall_until_ns:
            return
        if self.state == "wakeup" and now >= self._deadline_ns:
            # No WakeUpAck within the window: Measurement, unless DisableAutoMeasurement (LLD §4).
            self._enter("config" if self._option_flags & m.OPTION_DISABLE_AUTO_MEASUREMENT else "measurement")
        if self.state != "measurement":
            return
        period = 1_000_000_000 // self.max_rate_hz
        if now - self._deadline_ns > 200_000_000:  # after a stall the device runs on from now
            self._deadline_ns = now
        while now >= self._deadline_ns and self.state == "measurement":
            self._emit()
            self._tick += 1
            self._stf = (self._stf + 10_000 // self.max_rate_hz) & 0xFFFFFFFF
            self._deadline_ns += period

    def _enter(self, state: str) -> None:
        self.state = state
        if state == "measurement":
            self._deadline_ns = time.monotonic_ns()

    # -- host messages -----------------------------------------------------------------------

    def _reply(self, frame: XbusFrame, mid: int, data: bytes = b"") -> None:
        self._write(build_frame(mid, data, frame.bid))  # an MT answers with the bus id it was addressed by

    def _error(self, frame: XbusFrame, code: int) -> None:
        self._write(build_frame(m.ERROR, bytes((code,)), frame.bid))

    def _handle(self, frame: XbusFrame) -> None:
        mid = frame.mid
        if mid == m.WAKEUP_ACK:
            if self.state == "wakeup":
                self.state = "config"
            return  # outside the window it means nothing
        if mid == m.GOTO_CONFIG:
            self.state = "config"
            self._reply(frame, m.GOTO_CONFIG_ACK)
            return
        if mid == m.RESET:
            self._reply(frame, m.RESET_ACK)
            self._boot()
            return
        if self.state in ("measurement", "wakeup") and mid not in _MEASUREMENT_OK:
            self._error(frame, m.XRV_INVALIDMSG)  # unverified: what an MT does with Config-only messages
            return
        handler = self._HANDLERS.get(mid)
        if handler is None:
            self._error(frame, m.XRV_INVALIDMSG)
            return
        handler(self, frame)

    def _info(self, frame: XbusFrame, reply_mid: int, payload: bytes) -> None:
        if frame.data:
            self._error(frame, m.XRV_INVALIDPARAM)
        else:
            self._reply(frame, reply_mid, payload)

    def _on_did(self, frame: XbusFrame) -> None:
        self._info(frame, m.DEVICE_ID, m.encode_device_id(self.device_id))

    def _on_product_code(self, frame: XbusFrame) -> None:
        self._info(frame, m.PRODUCT_CODE, self.product_code.encode("ascii"))

    def _on_fw_rev(self, frame: XbusFrame) -> None:
        self._info(frame, m.FIRMWARE_REV, self.firmware.encode())

    def _on_hw_version(self, frame: XbusFrame) -> None:
        self._info(frame, m.HARDWARE_VERSION, bytes(self.hardware_version))

    def _on_configuration(self, frame: XbusFrame) -> None:
        self._info(frame, m.CONFIGURATION, self.configuration().encode())

    def _on_goto_measurement(self, frame: XbusFrame) -> None:
        if frame.data:
            self._error(frame, m.XRV_INVALIDPARAM)
        elif not self._outputs:
            self._error(frame, m.XRV_OUTPUTCONFIGERROR)
        else:
            # In Measurement by the time it acknowledges, as GoToConfig is (a host that reads the
            # ack may rely on the state); streaming starts after the ack all the same.
            self._enter("measurement")
            self._reply(frame, m.GOTO_MEASUREMENT_ACK)

    def _on_output_configuration(self, frame: XbusFrame) -> None:
        if not frame.data:
            self._reply(frame, m.OUTPUT_CONFIGURATION_ACK, m.encode_output_configuration(self._outputs))
            return
        if len(frame.data) % 4 or len(frame.data) // 4 > m.MAX_OUTPUT_ENTRIES:
            self._error(frame, m.XRV_INVALIDPARAM)
            return
        asked = m.decode_output_configuration(frame.data)
        effective = []
        for xdi, hz in asked:
            if not self._supports(xdi):
                self._error(frame, m.XRV_INVALIDPARAM)
                return
            effective.append((xdi, self._effective_rate(xdi, hz)))
        self._outputs = effective
        self.output_configuration_writes += 1
        self._reply(frame, m.OUTPUT_CONFIGURATION_ACK, m.encode_output_configuration(effective))

    def _on_baudrate(self, frame: XbusFrame) -> None:
        if not frame.data:
            self._reply(frame, m.BAUDRATE_ACK, bytes((m.baud_code(self._pending_baud),)))
        elif len(frame.data) != 1:
            self._error(frame, m.XRV_INVALIDPARAM)
        elif frame.data[0] not in m.BAUD_CODES:
            self._error(frame, m.XRV_BAUDRATEINVALID)
        else:
            self._pending_baud = m.BAUD_CODES[frame.data[0]]
            self._reply(frame, m.BAUDRATE_ACK)

    def _on_option_flags(self, frame: XbusFrame) -> None:
        if not frame.data:
            self._reply(frame, m.OPTION_FLAGS_ACK, struct.pack(">I", self._option_flags))
        elif len(frame.data) != 8:
            self._error(frame, m.XRV_INVALIDPARAM)
        else:
            set_flags, clear_flags = struct.unpack(">II", frame.data)
            self._option_flags = (self._option_flags | set_flags) & ~clear_flags
            self._reply(frame, m.OPTION_FLAGS_ACK)

    def _on_restore_factory(self, frame: XbusFrame) -> None:
        self._restore_factory_settings()
        self._reply(frame, m.RESTORE_FACTORY_DEF_ACK)

    def _restore_factory_settings(self) -> None:
        self._outputs = list(self._factory_outputs)
        self._pending_baud = 115200
        self._option_flags = 0

    _HANDLERS: ClassVar[dict[int, Callable[[MtiEmulator, XbusFrame], None]]] = {
        m.REQ_DID: _on_did,
        m.REQ_PRODUCT_CODE: _on_product_code,
        m.REQ_FW_REV: _on_fw_rev,
        m.REQ_HARDWARE_VERSION: _on_hw_version,
        m.REQ_CONFIGURATION: _on_configuration,
        m.GOTO_MEASUREMENT: _on_goto_measurement,
        m.OUTPUT_CONFIGURATION: _on_output_configuration,
        m.REQ_BAUDRATE: _on_baudrate,
        m.REQ_OPTION_FLAGS: _on_option_flags,
        m.RESTORE_FACTORY_DEF: _on_restore_factory,
    }

    def _supports(self, xdi: int) -> bool:
        base = xdi & TYPE_MASK
        if xdi in INT_ITEMS or xdi == XDI_UTC_TIME:
            return True
        if base not in REAL_ITEMS or base in _HR_TYPES or xdi & 0xC == 0xC:
            return False
        return self.has_filter or base not in _ORIENTATION_TYPES

    def _effective_rate(self, xdi: int, hz: int) -> int:
        if is_every_packet_item(xdi) and xdi != XDI_UTC_TIME:
            return EVERY
        if hz in (0, EVERY) or hz >= self.max_rate_hz:
            return self.max_rate_hz
        while self.max_rate_hz % hz:  # unverified: we assume the MTi picks the next divisor below
            hz -= 1
        return hz

    def configuration(self) -> m.DeviceConfiguration:
        now = time.gmtime()
        return m.DeviceConfiguration(
            master_device_id=self.device_id, sampling_period=115200 // self.max_rate_hz, output_skip_factor=0,
            syncin_mode=0, syncin_skip_factor=0, syncin_offset=0, date=time.strftime("%Y%m%d", now).encode(),
            time=time.strftime("%H%M%S00", now).encode(), number_of_devices=1, device_id=self.device_id,
            mtdata2_length=len(self._payload(0, all_items=True)), output_mode=0, output_settings=0,
        )  # fmt: skip

    # -- streaming ---------------------------------------------------------------------------

    def _due(self, xdi: int, hz: int, tick: int) -> bool:
        return hz == EVERY or tick % max(1, self.max_rate_hz // hz) == 0

    def _payload(self, tick: int, *, all_items: bool = False) -> bytes:
        t = tick / self.max_rate_hz
        q = self.motion(t)
        items: list[tuple[int, Any]] = []
        due = [(xdi, hz) for xdi, hz in self._outputs if all_items or self._due(xdi, hz, tick)]
        if all(hz == EVERY for _, hz in due):
            return b""
        for xdi, hz in due:
            dt = 1.0 / (self.max_rate_hz if hz == EVERY else hz)
            items.append((xdi, self._value(xdi, q, t, dt)))
        return b"".join(encode_item(xdi, v) for xdi, v in items)

    def _value(self, xdi: int, q: Quat, t: float, dt: float) -> Any:
        base = xdi & TYPE_MASK
        frame = {0: "ENU", 4: "NED", 8: "NWU"}[xdi & 0xC]
        if xdi == XDI_BY_NAME["packet_counter"]:
            return self._counter
        if xdi == XDI_BY_NAME["sample_time_fine"]:
            return self._stf
        if xdi == XDI_BY_NAME["sample_time_coarse"]:
            return self._stf // 10_000
        if xdi in (XDI_BY_NAME["status_word"], XDI_BY_NAME["status_byte"]):
            return 0x03  # self-test OK, filter valid
        if xdi == XDI_UTC_TIME:
            wall = time.time()
            g = time.gmtime(wall)
            return (int(wall % 1 * 1e9), g.tm_year, g.tm_mon, g.tm_mday, g.tm_hour, g.tm_min, g.tm_sec, 0x04)
        q_local = from_enu(q, frame)
        q_prev = self.motion(max(0.0, t - dt))
        step = multiply(conjugate(q_prev), q)  # rotation over dt in the sensor frame
        if base == 0x2010:
            return q_local
        if base == 0x2020:
            return column_major_from_quaternion(q_local)
        if base == 0x2030:
            return euler_deg_from_quaternion(q_local)
        specific_force = rotate(conjugate(q), (0.0, 0.0, GRAVITY))  # at rest the up axis reads +g
        if base == 0x4020:
            return specific_force
        if base == 0x4010:
            return tuple(a * dt for a in specific_force)
        if base == 0x4030:
            return (0.0, 0.0, 0.0)
        if base == 0x8020:
            sign = 1.0 if step[0] >= 0 else -1.0
            return tuple(sign * 2.0 * c / dt for c in step[1:])
        if base == 0x8030:
            return step
        if base == 0xC020:
            return rotate(conjugate(q), (0.0, 0.42, -0.9))  # earth field: north and down, a.u.
        if base == 0x0810:
            return 31.5 + 0.1 * math.sin(t / 60.0)
        raise AssertionError(f"no value for 0x{xdi:04X}")

    def _emit(self) -> None:
        payload = self._payload(self._tick)
        if not payload:
            return
        frame = build_frame(m.MTDATA2, payload)
        counter, stf = self._counter, self._stf
        self._counter = (self._counter + 1) & 0xFFFF
        while self._garbage:
            self._write(self._garbage.pop(0))
        intact = True
        if self._corrupt:
            self._corrupt -= 1
            frame = frame[:-1] + bytes(((frame[-1] + 1 + self._rng.randrange(255)) & 0xFF,))
            intact = False
        elif self._truncate:
            self._truncate -= 1
            frame = frame[: self._rng.randrange(4, len(frame) - 1)]
            intact = False
        ok = self._write(frame)
        with self._lock:
            self.sent.append(SentPacket(counter, stf, time.monotonic_ns(), intact and ok))
