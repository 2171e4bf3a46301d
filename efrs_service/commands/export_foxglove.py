"""`efrs export-foxglove IN.mcap OUT.mcap`: a copy of a recording with the Foxglove-viewable
channels added (the depth as an image, a decimated cloud, the levelled slab, the CNN's image and
the transforms), at the config's `service.viewable` decimation unless --rate / --stride say
otherwise. The input's channels are copied unchanged; viewable channels it had are made again."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from efrs_service.config import Matrix3, MountConfig, ViewableChannelsConfig, load_config
from efrs_service.errors import UsageError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("export-foxglove", help="copy a recording with Foxglove-viewable channels added")
    p.add_argument("input", type=Path, help="an EFRS recording (.mcap)")
    p.add_argument("output", type=Path, help="the copy to write (.mcap); never the input")
    p.add_argument("--rate", type=float, default=None,
                   help="frames a second that carry them (default: service.viewable.cloud_rate_hz)")
    p.add_argument("--stride", type=int, default=None,
                   help="cloud pixel and slab point stride (default: service.viewable.cloud_stride)")
    p.add_argument("--force", action="store_true", help="overwrite OUTPUT if it exists")
    p.set_defaults(func=run)


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return b.exists() and os.path.samefile(a, b)  # a hard link, say
    except OSError:
        return False


def _check_paths(source: Path, target: Path, force: bool) -> None:
    if not source.exists():
        raise UsageError(f"{source}: no such recording")
    if not source.is_file():
        raise UsageError(f"{source} is not a file")
    if _same_file(source, target):
        raise UsageError(f"{target} is the input recording; write the export to another file")
    if target.is_dir():
        raise UsageError(f"{target} is a directory; give the file to write")
    if target.exists() and not force:
        raise UsageError(f"{target} exists; pass --force to overwrite it")
    if not target.parent.is_dir():
        raise UsageError(f"{target.parent} is not a directory")


def _viewable_config(configured: ViewableChannelsConfig, rate: float | None,
                     stride: int | None) -> ViewableChannelsConfig:  # fmt: skip
    overrides = {k: v for k, v in (("cloud_rate_hz", rate), ("cloud_stride", stride)) if v is not None}
    try:
        return ViewableChannelsConfig.model_validate({**configured.model_dump(), **overrides})
    except ValidationError as exc:
        flags = {"cloud_rate_hz": "--rate", "cloud_stride": "--stride"}
        problems = "; ".join(f"{flags.get(str(e['loc'][0]), e['loc'][0])}: {e['msg']}" for e in exc.errors())
        raise UsageError(problems) from None


def recorded_mount(metadata: dict[str, dict[str, Any]]) -> Matrix3 | None:
    """The mount the recording was made with (its efrs.config), if it holds a valid one."""
    pipeline = metadata.get("efrs.config", {}).get("pipeline")
    mount = pipeline.get("mount") if isinstance(pipeline, dict) else None
    if not isinstance(mount, dict) or mount.get("camera_to_imu") is None:
        return None
    try:
        return MountConfig(camera_to_imu=mount["camera_to_imu"]).camera_to_imu
    except (ValidationError, TypeError, ValueError):
        return None


def run(args: argparse.Namespace) -> int:
    from efrs_service.recording import RecordingError, RecordingReader
    from efrs_service.recording.export import export_file
    from efrs_service.recording.viewable import ViewableChannels

    config = load_config(args.config)
    source, target = args.input, args.output
    _check_paths(source, target, args.force)
    viewable = _viewable_config(config.service.viewable, args.rate, args.stride)
    try:
        reader = RecordingReader(source)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    # The frames are levelled with the mount they were recorded with, not today's.
    mount = recorded_mount(reader.metadata())
    reader.close()
    pipeline = config.pipeline.with_mount(mount) if mount is not None else config.pipeline
    try:
        result = export_file(source, target, ViewableChannels(viewable, pipeline))
    except ValueError as exc:
        raise UsageError(f"{source}: {exc}") from None
    except OSError as exc:
        print(f"efrs export-foxglove: cannot write {target}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    notes = []
    if result.replaced:
        notes.append(f"{result.replaced} viewable messages it had were made again")
    if result.undecodable:
        notes.append(f"{result.undecodable} messages did not decode and have no view")
    if result.damage:
        notes.append(f"the input was cut off ({result.damage}): copied up to there")
    print(f"exported {result.frames} frames ({result.viewable_frames} with viewable channels at "
          f"{viewable.cloud_rate_hz:g} Hz, stride {viewable.cloud_stride}) from {source} to {target}"
          + "".join(f"; {n}" for n in notes), file=sys.stderr)  # fmt: skip
    return 0
