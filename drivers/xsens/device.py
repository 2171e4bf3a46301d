"""`XsensImu`: configures an MTi over Xbus and streams `ImuSample`s from an acquisition thread."""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import replace

from drivers.sensor import ImuBatch, SensorClosedError, batch_after, fresh_or_raise
from drivers.threads import join_bounded
from drivers.types import ImuSample, SensorState, SensorStatus
from drivers.xsens import messages as m
from drivers.xsens.errors import MTData2Error, XsensConnectionError, XsensError
from drivers.xsens.framing import XbusFrame
from drivers.xsens.mtdata2 import FRAMES, PRECISIONS, XDI_BY_NAME, MTData2Packet, decode_mtdata2
from drivers.xsens.orientation import quaternion_from_column_major, quaternion_from_euler_deg, to_enu
from drivers.xsens.session import EVERY_PACKET_HZ, DeviceInfo, XbusSession

log = logging.getLogger(__name__)

DEFAULT_OUTPUTS = ("quaternion", "acceleration", "rate_of_turn")
ORIENTATION_OUTPUTS = ("quaternion", "rotation_matrix", "euler_angles")
SELECTABLE_OUTPUTS = (
    *ORIENTATION_OUTPUTS, "acceleration", "free_acceleration", "rate_of_turn", "magnetic_field",
    "delta_v", "delta_q", "temperature", "utc_time", "status_byte", "status_word",
)  # fmt: skip
_INTEGER_OUTPUTS = ("utc_time", "status_byte", "status_word")
TICKS_NS = 100_000  # SampleTimeFine counts at 10 kHz
STALE_PERIODS = 3  # default stale_after_s, in sample periods
# A vanished device node is checked for this often: a stat is cheap, and growing the retry delay while
# the cable is out would only make the recovery after a replug later.
PORT_PROBE_S = 0.05


def output_entries(outputs: Sequence[str], rate_hz: int, precision: str, frame: str) -> list[tuple[int, int]]:
    """The SetOutputConfiguration list: PacketCounter and SampleTimeFine first, then `outputs`."""
    unknown = [o for o in outputs if o not in SELECTABLE_OUTPUTS]
    if unknown:
        raise ValueError(f"unknown IMU outputs {unknown}; choose from {list(SELECTABLE_OUTPUTS)}")
    if not any(o in ORIENTATION_OUTPUTS for o in outputs):
        raise ValueError(f"IMU outputs need one orientation output of {list(ORIENTATION_OUTPUTS)}")
    if precision not in PRECISIONS or frame not in FRAMES:
        raise ValueError(f"precision must be one of {list(PRECISIONS)} and frame one of {list(FRAMES)}")
    entries = [(XDI_BY_NAME["packet_counter"], EVERY_PACKET_HZ), (XDI_BY_NAME["sample_time_fine"], EVERY_PACKET_HZ)]
    for name in dict.fromkeys(outputs):
        xdi = XDI_BY_NAME[name]
        if name in _INTEGER_OUTPUTS:
            entries.append((xdi, EVERY_PACKET_HZ if name != "utc_time" else rate_hz))
            continue
        bits = PRECISIONS[precision] | (FRAMES[frame] if name in ORIENTATION_OUTPUTS else 0)
        entries.append((xdi | bits, rate_hz))
    return entries


def orientation_enu(packet: MTData2Packet) -> tuple[float, float, float, float] | None:
    """q_ENU_S from whichever orientation item the packet carries (quaternion preferred)."""
    if packet.quaternion is not None:
        return to_enu(packet.quaternion, packet.frames.get("quaternion", "ENU"))
    if packet.rotation_matrix is not None:
        return to_enu(quaternion_from_column_major(packet.rotation_matrix), packet.frames["rotation_matrix"])
    if packet.euler_angles is not None:
        return to_enu(quaternion_from_euler_deg(*packet.euler_angles), packet.frames["euler_angles"])
    return None


_SPLITTER_COUNTERS = ("checksum_errors", "garbage_bytes", "length_errors", "header_errors", "malformed", "superseded")


class _TickUnwrapper:
    """SampleTimeFine is a 32-bit counter (wraps after ~5 days); keep it monotonic."""

    def __init__(self) -> None:
        self._epoch = 0
        self._last: int | None = None

    def __call__(self, ticks: int) -> int:
        if self._last is not None and ticks < self._last and self._last - ticks > 1 << 31:
            self._epoch += 1 << 32
        self._last = ticks
        return self._epoch + ticks


class XsensImu:
    """An Xsens MTi on a serial port (pyserial URL). Nothing is opened until `connect()`."""

    def __init__(
        self,
        port_url: str,
        *,
        baudrate: int = 115200,
        rate_hz: int = 100,
        outputs: Sequence[str] = DEFAULT_OUTPUTS,
        precision: str = "float32",
        frame: str = "ENU",
        history_s: float = 2.0,
        request_timeout_s: float = 0.5,
        config_timeout_s: float = 3.0,
        stall_timeout_s: float = 1.0,
        reconnect_backoff_s: tuple[float, float] = (0.1, 2.0),
        stale_after_s: float | None = None,
    ) -> None:
        if not 1 <= rate_hz <= 0xFFFE:
            raise ValueError(f"rate_hz {rate_hz} must be 1..65534")
        if not 0 < reconnect_backoff_s[0] <= reconnect_backoff_s[1]:
            raise ValueError(f"reconnect_backoff_s {reconnect_backoff_s} must be (first > 0, max >= first)")
        stale_s = STALE_PERIODS / rate_hz if stale_after_s is None else stale_after_s
        if not 0 < stale_s < stall_timeout_s:
            raise ValueError(
                f"stale_after_s {stale_s:g} s (default: {STALE_PERIODS} sample periods) must be > 0 and shorter "
                f"than stall_timeout_s {stall_timeout_s:g} s"
            )
        self.port_url = port_url
        self.baudrate = baudrate
        self.rate_hz = rate_hz
        self._entries = output_entries(outputs, rate_hz, precision, frame)
        self._request_timeout_s = request_timeout_s
        self._config_timeout_s = config_timeout_s
        self._stall_ns = int(stall_timeout_s * 1e9)
        self._stale_ns = int(stale_s * 1e9)
        self._backoff = reconnect_backoff_s
        self._cond = threading.Condition()
        self._latest: ImuSample | None = None
        self._seq = 0
        self._history: deque[ImuSample] = deque(maxlen=max(2, int(history_s * rate_hz)))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session: XbusSession | None = None
        self._status = SensorStatus(source=f"xsens:{port_url}")
        self._counts = dict.fromkeys(
            ("gaps", "lost_packets", "decode_errors", "incomplete_packets", "device_errors", "internal_errors",
             "stale_events"), 0,
        )  # fmt: skip
        self._base_errors = dict.fromkeys(_SPLITTER_COUNTERS, 0)
        self._device: DeviceInfo | None = None
        self._reset_stream_state()

    # -- lifecycle ---------------------------------------------------------------------------

    def connect(self) -> XsensImu:
        """Open the port, configure the device and start streaming; raises XsensError on failure."""
        if self._thread is not None:
            return self
        self._stop.clear()
        try:
            self._session = self._start_session()
        except XsensError as exc:
            self._set_state(SensorState.FAILED, str(exc))
            raise
        self._set_state(SensorState.STREAMING)
        self._thread = threading.Thread(target=self._run, name=f"xsens-{self.port_url}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            thread, self._thread = self._thread, None
            self._latest = None  # nothing a closed sensor holds may pass for its newest sample
            self._cond.notify_all()  # a caller in wait_next learns of the close at once
        if thread is not None:
            join_bounded(thread, 2.0, f"{self.port_url}: acquisition thread")
        session, self._session = self._session, None
        if session is not None:
            session.close()
        self._set_state(SensorState.CLOSED)

    def __enter__(self) -> XsensImu:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- consumers ---------------------------------------------------------------------------

    def read_latest(self, max_age_s: float | None = None) -> ImuSample:
        with self._cond:
            sample = self._latest
            state = self._status.state
        return fresh_or_raise(sample, time.monotonic_ns(), max_age_s, self._status.source, "IMU sample", state)

    def wait_next(self, timeout_s: float) -> ImuSample:
        with self._cond:
            seq = self._seq
            if self._thread is None:
                raise SensorClosedError(f"{self._status.source}: IMU is not connected")
            if not self._cond.wait_for(lambda: self._seq != seq or self._thread is None, timeout=timeout_s):
                raise TimeoutError(
                    f"{self._status.source}: no new IMU sample within {timeout_s:g} s "
                    f"(state {self._status.state.value})"
                )
            if self._seq == seq:
                raise SensorClosedError(f"{self._status.source}: IMU closed while waiting")
            assert self._latest is not None
            return self._latest

    def history(self) -> list[ImuSample]:
        with self._cond:
            return list(self._history)

    def drain(self, cursor: int = 0) -> ImuBatch:
        """The samples delivered after sample number `cursor` (1-based), oldest first."""
        with self._cond:
            return batch_after(list(self._history), self._seq, cursor)

    @property
    def is_connected(self) -> bool:
        return self._thread is not None

    @property
    def device(self) -> DeviceInfo | None:
        return self._device

    @property
    def status(self) -> SensorStatus:
        with self._cond:
            s = self._status
            extra: dict[str, object] = dict(self._counts)
            if self._session is not None:
                c = self._session.splitter.counters
                extra.update({k: self._base_errors[k] + getattr(c, k) for k in _SPLITTER_COUNTERS})
            else:
                extra.update(self._base_errors)
            if self._device is not None:
                extra.update(product_code=self._device.product_code, device_id=f"{self._device.device_id:08X}",
                             firmware=str(self._device.firmware))  # fmt: skip
            extra["fps"] = round(self._measured_rate_hz(time.monotonic_ns()), 2)
            return replace(s, extra=extra)

    def _measured_rate_hz(self, now_ns: int) -> float:
        """Samples a second over the last second of receipts (the key the camera uses too); 0 once
        the newest sample is stale, so a stalled IMU never shows its old rate."""
        if len(self._history) < 2 or now_ns - self._history[-1].host_time_ns > self._stale_ns:
            return 0.0
        newest = self._history[-1].host_time_ns
        recent = [smp.host_time_ns for smp in self._history if newest - smp.host_time_ns <= 1_000_000_000]
        span_s = (recent[-1] - recent[0]) / 1e9
        return (len(recent) - 1) / span_s if len(recent) >= 2 and span_s > 0 else 0.0

    # -- acquisition thread --------------------------------------------------------------------

    def _start_session(self) -> XbusSession:
        session = XbusSession(self.port_url, self.baudrate)
        session.open()
        try:
            self._device = session.start_up(
                self._entries, timeout_s=self._request_timeout_s, config_timeout_s=self._config_timeout_s
            )
        except BaseException:
            session.close()
            raise
        self._reset_stream_state()
        return session

    def _reset_stream_state(self) -> None:
        self._unwrap = _TickUnwrapper()
        self._last_counter: int | None = None
        self._last_rx_ns = time.monotonic_ns()
        self._last_sample_ns = self._last_rx_ns

    def _retire_session(self, reason: str, state: SensorState) -> None:
        session, self._session = self._session, None
        if session is not None:
            c = session.splitter.counters
            with self._cond:
                for k in _SPLITTER_COUNTERS:
                    self._base_errors[k] += getattr(c, k)
            session.close()
        self._set_state(state, reason)

    def _port_missing(self) -> bool:
        """True if the port is a device path that does not exist; a URL (socket://...) never is."""
        return os.path.isabs(self.port_url) and not os.path.exists(self.port_url)

    def _run(self) -> None:
        try:
            delay = self._backoff[0]
            while not self._stop.is_set():
                if self._session is None:
                    if self._port_missing():
                        self._set_state(
                            SensorState.RECONNECTING,
                            f"cannot open IMU port {self.port_url!r}: it does not exist (unplugged?); "
                            f"checking for it every {PORT_PROBE_S:g} s",
                        )
                        delay = self._backoff[0]
                        if self._stop.wait(PORT_PROBE_S):
                            break
                        continue
                    if self._stop.wait(delay):
                        break
                    try:
                        session = self._start_session()
                    except XsensError as exc:
                        if not self._port_missing():  # it vanished again meanwhile: that is no reason to wait longer
                            delay = min(delay * 2, self._backoff[1])
                        self._set_state(SensorState.RECONNECTING, str(exc))
                        log.debug("%s: reconnect failed: %s", self.port_url, exc)
                        continue
                    with self._cond:
                        self._session = session
                        self._status.reconnects += 1
                        self._history.clear()  # the device clock may have restarted
                    self._set_state(SensorState.STREAMING)
                    log.info("%s: IMU reconnected", self.port_url)
                    delay = self._backoff[0]
                    continue
                self._step(self._session)
        finally:
            session, self._session = self._session, None
            if session is not None:
                session.close()

    def _step(self, session: XbusSession) -> None:
        try:
            chunk = session.read_chunk()
        except XsensConnectionError as exc:
            log.warning("%s: IMU connection lost: %s", self.port_url, exc)
            self._retire_session(str(exc), SensorState.RECONNECTING)
            return
        now = time.monotonic_ns()
        frames = session.splitter.feed(chunk) if chunk else []
        if frames:
            self._last_rx_ns = now
            try:
                for frame in frames:
                    self._handle(frame, now)
            except Exception as exc:  # a bug here must not kill acquisition; count it and keep reading
                with self._cond:
                    self._counts["internal_errors"] += 1
                log.exception("%s: unexpected error handling IMU data: %s", self.port_url, exc)
        # Noise alone (wrong baud rate, a hung device echoing junk) counts as silence.
        if now - self._last_rx_ns > self._stall_ns:
            msg = f"no frame from the IMU for {(now - self._last_rx_ns) / 1e9:.2f} s; restarting it"
            log.warning("%s: %s", self.port_url, msg)
            self._retire_session(msg, SensorState.RECONNECTING)
            return
        # Consumers are told within a few sample periods; restarting the device waits for the stall timeout.
        if now - self._last_sample_ns > self._stale_ns:
            self._mark_stale(now)

    def _mark_stale(self, now: int) -> None:
        with self._cond:
            if self._status.state is not SensorState.STREAMING:
                return
            age = (now - self._last_sample_ns) / 1e9
            self._status.state = SensorState.STALE
            self._status.last_error = f"no IMU sample for {age:.3f} s (stale after {self._stale_ns / 1e9:g} s)"
            self._counts["stale_events"] += 1
        log.debug("%s: IMU stale: no sample for %.3f s", self.port_url, age)

    def _handle(self, frame: XbusFrame, host_ns: int) -> None:
        if frame.mid == m.MTDATA2:
            try:
                packet = decode_mtdata2(frame.data)
                sample = self._sample(packet, host_ns)
            except (MTData2Error, ValueError) as exc:
                with self._cond:
                    self._counts["decode_errors"] += 1
                    self._status.last_error = f"bad MTData2: {exc}"
                return
            if sample is not None:
                self._publish(sample)
        elif frame.mid == m.ERROR:
            text = str(m.decode_error(frame.data)) if frame.data else "Error without code"
            log.warning("%s: device reported %s", self.port_url, text)
            with self._cond:
                self._counts["device_errors"] += 1
                self._status.last_error = f"device reported {text}"
        elif frame.mid == m.WAKEUP:
            # The MT rebooted (power dip): left alone it enters Measurement with its stored settings.
            log.warning("%s: IMU sent WakeUp (it restarted)", self.port_url)
            self._unwrap = _TickUnwrapper()
            self._last_counter = None

    def _sample(self, packet: MTData2Packet, host_ns: int) -> ImuSample | None:
        q = orientation_enu(packet)
        if q is None or packet.sample_time_fine is None:
            with self._cond:
                self._counts["incomplete_packets"] += 1
            return None
        for name in ("acceleration", "rate_of_turn"):
            values = getattr(packet, name)
            if values is not None and not all(math.isfinite(v) for v in values):
                raise ValueError(f"non-finite {name} {values}")
        pc = packet.packet_counter
        if pc is not None:
            if self._last_counter is not None:
                missing = (pc - self._last_counter - 1) & 0xFFFF
                if missing:
                    with self._cond:
                        self._counts["gaps"] += 1
                        self._counts["lost_packets"] += missing
            self._last_counter = pc
        return ImuSample(
            device_time_ns=self._unwrap(packet.sample_time_fine) * TICKS_NS,
            host_time_ns=host_ns,
            quaternion=q,
            acceleration=packet.acceleration,  # type: ignore[arg-type]
            rate_of_turn=packet.rate_of_turn,  # type: ignore[arg-type]
            packet_counter=pc,
        )

    def _publish(self, sample: ImuSample) -> None:
        self._last_sample_ns = sample.host_time_ns
        with self._cond:
            self._latest = sample
            self._history.append(sample)
            self._seq += 1
            self._status.frames += 1
            if self._status.state is not SensorState.STREAMING:
                self._status.state = SensorState.STREAMING
            self._cond.notify_all()

    def _set_state(self, state: SensorState, error: str | None = None) -> None:
        with self._cond:
            self._status.state = state
            if error is not None:
                self._status.last_error = error
