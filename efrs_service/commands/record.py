"""`efrs record --out FILE`: depth frames and IMU samples into an MCAP recording until stopped.

Sources: `live` (the pico flexx and the Xsens MTi named in the config's live source),
`simulated` (the walk simulator, paced in real time unless --fast) or `replay` (a recording
played back through the replay fakes). Stops on Ctrl-C, SIGTERM or --duration, and always
closes the file properly. A status line (frames, rate, size) goes to stderr at most twice a second.

Each frame's estimate goes in too (`/efrs/estimate`, so Foxglove plots the mode and the next
change beside the cloud), unless --no-estimates: after its depth, so the lossless data never
waits for the pipeline.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.config import Config, LiveSource, ReplaySource, load_config
from efrs_service.errors import UsageError

if TYPE_CHECKING:
    from efrs_service.perception.step import PerceptionStep

log = logging.getLogger(__name__)

_STATUS_PERIOD_S = 0.5
_PLAIN_STATUS_PERIOD_S = 5.0  # when stderr is not a terminal: whole lines, less often
_FRAME_TIMEOUT_S = 1.0


class _Camera(Protocol):
    def wait_next(self, timeout_s: float) -> DepthFrame: ...
    def close(self) -> None: ...


class _Imu(Protocol):
    def history(self) -> list[ImuSample]: ...
    def close(self) -> None: ...


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("record", help="record depth frames and IMU samples to an MCAP file")
    p.add_argument("--out", type=Path, required=True, help="recording to write (.mcap)")
    p.add_argument("--source", choices=("live", "simulated", "replay"), default=None,
                   help="default: live if the config's source is live, else simulated")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--scenario", default="level_stairs_up_level_ramp_down", help="simulated walk scenario")
    p.add_argument("--seed", type=int, default=None, help="simulated walk seed (default: the config's)")
    p.add_argument("--fast", action="store_true", help="simulated: do not pace to real time")
    p.add_argument("--replay", type=Path, default=None, help="replay source: the recording to play")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--viewable", action=argparse.BooleanOptionalAction, default=None,
                   help="write the Foxglove-viewable channels (default: service.viewable.enabled)")
    p.add_argument("--no-estimates", action="store_true",
                   help="record the sensors only, without running the pipeline on each frame")
    p.set_defaults(func=run)


class StatusLine:
    """frames, rate and file size on stderr, rewritten in place on a terminal."""

    def __init__(self, path: Path, stream: Any = None) -> None:
        self._path = path
        self._stream = stream if stream is not None else sys.stderr
        self._tty = bool(getattr(self._stream, "isatty", lambda: False)())
        self._period = _STATUS_PERIOD_S if self._tty else _PLAIN_STATUS_PERIOD_S
        self._t0 = time.monotonic()
        self._last = -1e9
        self._rate_mark = (self._t0, 0)
        self.rate = 0.0

    def update(self, frames: int, imu: int, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < self._period:
            return
        mark_t, mark_frames = self._rate_mark
        if now > mark_t:
            self.rate = (frames - mark_frames) / (now - mark_t)
        self._rate_mark = (now, frames)
        self._last = now
        size = self._path.stat().st_size / 1e6 if self._path.exists() else 0.0
        text = (f"recording {self._path.name}: {frames} frames, {imu} IMU samples, "
                f"{self.rate:5.1f} fps, {size:7.2f} MB, {now - self._t0:6.1f} s")
        if self._tty:
            self._stream.write("\r" + text + "\x1b[K")
        else:
            self._stream.write(text + "\n")
        self._stream.flush()

    def finish(self) -> None:
        if self._tty:
            self._stream.write("\n")
            self._stream.flush()


def record_sensors(
    writer: Any, camera: _Camera, imu: _Imu, stop: threading.Event, duration_s: float | None,
    on_progress: Callable[[int, int], None] = lambda frames, imu: None, estimates: EstimateRecorder | None = None,
) -> tuple[int, int]:
    """Write every frame the camera delivers and every IMU sample (taken from the IMU's
    history, so none is lost between frames) until `stop` or `duration_s`; with `estimates`, each
    frame's estimate after it."""
    frames = samples = 0
    cursor = 0
    deadline = None if duration_s is None else time.monotonic() + duration_s

    def drain_imu() -> None:
        nonlocal cursor, samples
        batch = imu.drain(cursor)
        cursor = batch.cursor
        if batch.missed:
            log.warning("recording missed %d IMU samples (drained too late)", batch.missed)
        for s in batch.samples:
            writer.write_imu(s)
            if estimates is not None:
                estimates.add_imu(s)
            samples += 1

    while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
        try:
            frame = camera.wait_next(_FRAME_TIMEOUT_S if deadline is None
                                     else max(0.01, min(_FRAME_TIMEOUT_S, deadline - time.monotonic())))
        except TimeoutError:
            drain_imu()
            on_progress(frames, samples)
            continue
        except EOFError:  # a replay played to its end
            break
        drain_imu()
        writer.write_depth(frame)
        if estimates is not None:
            estimates.frame(frame)
        frames += 1
        on_progress(frames, samples)
    drain_imu()
    return frames, samples


class EstimateRecorder:
    """Each frame's estimate after its depth. A pipeline failure costs that estimate only: the
    sensors' data, already written, is what a recording is for."""

    def __init__(self, writer: Any, step: PerceptionStep) -> None:
        self.writer, self.step = writer, step
        self.failures = 0

    def add_imu(self, sample: ImuSample) -> None:
        self.step.add_imu(sample)

    def frame(self, frame: DepthFrame) -> None:
        try:
            estimate = self.step.process(frame)
        except Exception as exc:  # the pipeline's bug must not end a recording
            self.failures += 1
            log.log(logging.WARNING if self.failures <= 3 or self.failures % 100 == 0 else logging.DEBUG,
                    "frame %d: no estimate recorded (the pipeline failed, %d so far: %s)", frame.sequence,
                    self.failures, exc)  # fmt: skip
            return
        self.writer.write_estimate(estimate)


def _record_simulated(writer: Any, config: Config, args: argparse.Namespace, stop: threading.Event,
                      status: StatusLine, estimates: EstimateRecorder | None) -> tuple[int, int]:
    from efrs_service.simulation.walk import WalkPlan, scenario

    source = config.source
    seed = args.seed if args.seed is not None else getattr(source, "seed", 0)
    environment = getattr(source, "environment", "indoor")
    plan = WalkPlan(scenario(args.scenario, np.random.default_rng(seed), environment=environment), seed,
                    duration_s=args.duration)
    frames = samples = 0
    t0_wall = time.monotonic_ns()
    t0_host: int | None = None
    for walk_step in plan.steps():
        if stop.is_set():
            break
        if t0_host is None:
            t0_host = walk_step.frame.host_time_ns
        if not args.fast:
            due = t0_wall + (walk_step.frame.host_time_ns - t0_host)
            if stop.wait(max(0.0, (due - time.monotonic_ns()) / 1e9)):
                break
        for s in walk_step.imu:
            writer.write_imu(s)
            if estimates is not None:
                estimates.add_imu(s)
        samples += len(walk_step.imu)
        writer.write_depth(walk_step.frame)
        if estimates is not None:
            estimates.frame(walk_step.frame)
        writer.write_truth(walk_step.truth.to_dict(), walk_step.frame.host_time_ns)
        frames += 1
        status.update(frames, samples)
    return frames, samples


def _install_sigterm(stop: threading.Event) -> Callable[[], None]:
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    return lambda: signal.signal(signal.SIGTERM, previous)


def run(args: argparse.Namespace) -> int:
    from efrs_service.recording import RecordingWriter
    from efrs_service.recording.schemas import TOPIC_DEPTH, TOPIC_IMU

    config = load_config(args.config)
    kind = args.source or ("live" if isinstance(config.source, LiveSource) else "simulated")
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration must be > 0 s, got {args.duration}")
    if args.out.exists() and not args.force:
        raise UsageError(f"{args.out} exists; pass --force to overwrite it")
    if not args.out.parent.is_dir():
        raise UsageError(f"{args.out.parent} is not a directory")
    camera = imu = None
    sensors: dict[str, Any] = {}
    if kind in ("live", "replay"):
        from efrs_service.sensing.factory import SensorSetupError, open_sensors

        if kind == "live":
            source = config.source if isinstance(config.source, LiveSource) else LiveSource()
        else:
            path = args.replay or (config.source.resolved_path if isinstance(config.source, ReplaySource) else None)
            if path is None:
                raise UsageError("--source replay needs --replay FILE (or a replay source in the config)")
            source = ReplaySource(path=Path(path).resolve(), timing="realtime")
        try:
            pair = open_sensors(source)
        except SensorSetupError as exc:
            raise UsageError(str(exc)) from None
        camera, imu, sensors = pair.camera, pair.imu, pair.description
    stop = threading.Event()
    restore = _install_sigterm(stop)
    status = StatusLine(args.out)
    try:
        if camera is not None and imu is not None:
            try:
                camera.connect()
                imu.connect()
            except Exception as exc:
                print(f"efrs record: cannot start the {kind} sensors: {exc}", file=sys.stderr)
                return 1
        viewable = None
        if config.service.viewable.enabled if args.viewable is None else args.viewable:
            from efrs_service.recording.viewable import ViewableChannels

            viewable = ViewableChannels(config.service.viewable, config.pipeline)
        step = None
        if not args.no_estimates:
            from efrs_service.perception.step import PerceptionStep

            step = PerceptionStep(config.pipeline)
        with RecordingWriter(args.out, source=kind, sensors=sensors,
                             config=config.model_dump(mode="json"), viewable=viewable) as writer:
            estimates = EstimateRecorder(writer, step) if step is not None else None
            try:
                if camera is not None and imu is not None:
                    record_sensors(writer, camera, imu, stop, args.duration, status.update, estimates)
                else:
                    _record_simulated(writer, config, args, stop, status, estimates)
            except KeyboardInterrupt:
                log.debug("stopped by Ctrl-C")  # a normal way to end a recording
            frames, samples = writer.counts.get(TOPIC_DEPTH, 0), writer.counts.get(TOPIC_IMU, 0)
    finally:
        for device in (camera, imu):
            if device is not None:
                device.close()
        restore()
    status.update(frames, samples, force=True)
    status.finish()
    print(f"recorded {frames} frames and {samples} IMU samples to {args.out}", file=sys.stderr)
    return 0
