"""`efrs calibrate [INPUT] --out calibration.yaml`: the mount's pitch and roll from standing still
on level ground, written to a calibration file that `pipeline.mount.calibration` points at.

INPUT is a recording or a simulated walk (`efrs simulate stand`); without it, the configured
source is read for `--seconds`. The frames are paired with the IMU as the pipeline pairs them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.config import Config, load_config, write_mount_calibration
from efrs_service.errors import UsageError

_FRAME_TIMEOUT_S = 1.0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("calibrate", help="calibrate the camera-to-IMU mount standing on level ground")
    p.add_argument("input", type=Path, nargs="?", default=None,
                   help="a recording (.mcap) or simulated walk (.npz); default: the configured source")
    p.add_argument("--out", type=Path, default=Path("calibration.yaml"), help="calibration file to write")
    p.add_argument("--seconds", type=float, default=3.0, help="how long to stand still (default 3)")
    p.add_argument("--skip", type=float, default=0.0, help="seconds of INPUT to skip first")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.set_defaults(func=run)


def _from_input(path: Path, config: Config, skip_s: float, seconds: float) -> list[tuple[DepthFrame, ImuSample]]:
    from efrs_service.offline.inputs import InputError, open_input
    from efrs_service.perception.calibration import EvenSample
    from efrs_service.perception.step import paired_frames
    from efrs_service.sensing.sync import Synchroniser

    try:
        stream = open_input(path)
        pairs, t0 = EvenSample(), None
        for frame, imu in paired_frames(stream.items, Synchroniser(config.pipeline.sync)):
            t0 = frame.host_time_ns if t0 is None else t0
            t = (frame.host_time_ns - t0) / 1e9
            if t >= skip_s + seconds:
                break
            if t >= skip_s and imu is not None:
                pairs.offer((frame, imu))
    except InputError as exc:
        raise UsageError(str(exc)) from None
    return pairs


def _from_source(config: Config, seconds: float) -> list[tuple[DepthFrame, ImuSample]]:
    from drivers.sensor import SensorClosedError, SensorFinishedError
    from efrs_service.perception.calibration import EvenSample
    from efrs_service.sensing.factory import SensorSetupError, open_sensors
    from efrs_service.sensing.sync import Synchroniser

    try:
        sensors = open_sensors(config.source)
    except SensorSetupError as exc:
        raise UsageError(f"cannot open the {config.source.kind} source: {exc}") from None
    synchroniser = Synchroniser(config.pipeline.sync)
    pairs = EvenSample()  # bounded: a minute of 45 fps frames would be 1.3 GB
    cursor = 0
    try:
        try:
            sensors.imu.connect()
            sensors.camera.connect()
        except (OSError, RuntimeError) as exc:  # each driver's own "cannot open the device"
            raise UsageError(f"cannot connect the {config.source.kind} sensors: {exc}") from None
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                frame = sensors.camera.wait_next(_FRAME_TIMEOUT_S)
            except TimeoutError:
                raise UsageError(f"no depth frame for {_FRAME_TIMEOUT_S:g} s from the {config.source.kind} camera") from None
            batch = sensors.imu.drain(cursor)
            cursor = batch.cursor
            for sample in batch.samples:
                synchroniser.add_imu(sample)
            imu = synchroniser.pair(frame)
            if imu is not None:
                pairs.offer((frame, imu))
    except (SensorClosedError, SensorFinishedError) as exc:
        raise UsageError(f"the {config.source.kind} source stopped during the calibration ({exc}); "
                         f"{len(pairs)} frames were read") from None  # fmt: skip
    finally:
        sensors.close()
    return pairs


def run(args: argparse.Namespace) -> int:
    from efrs_service.perception.calibration import CalibrationError, calibrate_mount

    config = load_config(args.config)
    if not 0.2 <= args.seconds <= 60:
        raise UsageError(f"--seconds must lie in [0.2, 60], got {args.seconds:g}")
    if args.out.exists() and not args.force:
        raise UsageError(f"{args.out} exists; pass --force to overwrite it")
    # With a calibration already applied, correct the mount it was made from, afresh.
    calibrated_from = np.asarray(config.pipeline.mount.uncalibrated, dtype=float)
    if args.input is not None:
        pairs, source = _from_input(args.input, config, args.skip, args.seconds), str(args.input)
    else:
        pairs, source = _from_source(config, args.seconds), f"{config.source.kind} source"
    try:
        result = calibrate_mount(pairs, calibrated_from, config.pipeline.geometry.max_range_m)
    except CalibrationError as exc:
        raise UsageError(f"calibration refused: {exc}") from None
    write_mount_calibration(args.out, result.to_dict(), calibrated_from, source)
    print(f"wrote {args.out}: mount corrected by {result.pitch_deg:+.2f} deg pitch, {result.roll_deg:+.2f} deg roll "
          f"(floor and IMU were {result.residual_deg:.2f} deg apart; floor rms {result.floor_rms_m * 1000:.1f} mm, "
          f"camera {result.camera_height_m:.2f} m above it, {result.frames} frames). To use it, set "
          f"pipeline.mount.calibration: {args.out}", file=sys.stderr)  # fmt: skip
    return 0
