"""The service's configuration: one YAML file loaded into strict pydantic models.

An unknown key or an out-of-range value is a `ConfigError` naming the key and what is allowed.
"""

from __future__ import annotations

import datetime
import os
import reprlib
import types
import typing
from pathlib import Path
from types import UnionType
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator

from efrs_service.errors import ConfigError

_PACKAGE_DIR = Path(__file__).resolve().parent
# The root that the default config and every relative path in a config are read from. A checkout
# (or editable install) is its own root and never holds `_bundled/`; a regular install has no checkout
# beside it, so its build (setup.py) copies the root's files into `_bundled/` with the same layout.
_BUNDLED = _PACKAGE_DIR / "_bundled"
PROJECT_ROOT = _BUNDLED if _BUNDLED.is_dir() else _PACKAGE_DIR.parent
DEFAULT_CONFIG_PATH = PROJECT_ROOT / "config.yaml"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# Default mount: optical axis = IMU +x, camera right = IMU -y, camera down = IMU -z.
# Columns are the camera's x, y, z axes expressed in the IMU frame.
DEFAULT_CAMERA_TO_IMU = ((0.0, 0.0, 1.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0))


Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def _is_rotation(value: Any) -> bool:
    try:
        r = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return False
    return (r.shape == (3, 3) and bool(np.all(np.isfinite(r))) and np.allclose(r @ r.T, np.eye(3), atol=1e-3)
            and bool(np.isclose(np.linalg.det(r), 1.0, atol=1e-3)))  # fmt: skip


class MountRefineConfig(_Strict):
    """The pitch correction learnt on level ground while walking (perception/mount_refine.py)."""

    enabled: bool = True
    gain: float = Field(0.02, gt=0.0, le=1.0, description="share of a level frame's seen slope corrected per frame")
    max_deg: float = Field(3.5, gt=0.0, le=15.0, description="bound on the correction, and on a slope taken as level")
    min_belief: float = Field(0.95, ge=0.0, le=1.0, description="the filter's belief in level ground a frame needs")
    min_window_m: float = Field(0.6, gt=0.0, le=5.0, description="the near part of the window measured, which must be filled")
    max_residual_m: float = Field(0.01, gt=0.0, le=0.2, description="rms of the window about its line a frame may have")


class MountConfig(_Strict):
    camera_to_imu: Matrix3 = Field(DEFAULT_CAMERA_TO_IMU,
                                   description="rotation matrix taking camera-frame vectors to the IMU frame")  # fmt: skip
    calibration: Path | None = Field(
        None, description="calibration file written by `efrs calibrate` (relative to the working directory): its "
        "corrected mount replaces camera_to_imu, which must be the mount it was calibrated from")  # fmt: skip
    refine: MountRefineConfig = Field(default_factory=MountRefineConfig)

    @field_validator("camera_to_imu")
    @classmethod
    def _must_be_rotation(cls, value: Any) -> Any:
        if not _is_rotation(value):
            raise ValueError("must be a proper rotation matrix (orthonormal rows, determinant +1)")
        return value

    # The mount a calibration corrects: the config's own, before a calibration file replaced it.
    _uncalibrated: Matrix3 | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _apply_calibration(self) -> MountConfig:
        self._uncalibrated = self.camera_to_imu
        if self.calibration is not None:
            calibrated = read_mount_calibration(self.calibration, self.camera_to_imu)
            object.__setattr__(self, "camera_to_imu", calibrated)  # frozen: set once, while validating
        return self

    def with_rotation(self, camera_to_imu: Matrix3) -> MountConfig:
        """This mount with another rotation in use (a calibration's result); what it corrects stays."""
        mount = self.model_copy(update={"camera_to_imu": camera_to_imu})
        mount._uncalibrated = self.uncalibrated
        return mount

    @property
    def uncalibrated(self) -> Matrix3:
        """The mount a calibration corrects: the config's own, or the one its calibration file corrected."""
        return self._uncalibrated if self._uncalibrated is not None else self.camera_to_imu


def write_mount_calibration(path: Path, result: dict[str, Any], calibrated_from: Any, source: str) -> dict[str, Any]:
    """The file `read_mount_calibration` reads: `result` (camera_to_imu and the fit's figures),
    the mount it corrects, the date and the source; written whole or not at all."""
    document = {
        **result,
        "calibrated_from": [[float(v) for v in row] for row in np.asarray(calibrated_from, dtype=float)],
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "source": source,
    }
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("# written by `efrs calibrate`; point pipeline.mount.calibration at this file\n"
                   + yaml.safe_dump(document, sort_keys=False), encoding="utf-8")  # fmt: skip
    tmp.replace(path)
    return document


def read_mount_calibration(path: Path, configured: Matrix3) -> Matrix3:
    """The corrected mount of an `efrs calibrate` file, checked against the mount it corrects."""
    where = f"calibration file {path}"
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"{where}: cannot read it ({exc.strerror}); run `efrs calibrate` to make one") from None
    except (UnicodeDecodeError, yaml.YAMLError, RecursionError) as exc:
        raise ValueError(f"{where}: not a calibration file ({type(exc).__name__})") from None
    if not isinstance(data, dict) or not _is_rotation(data.get("camera_to_imu")):
        raise ValueError(f"{where}: needs camera_to_imu, a 3 x 3 rotation matrix")
    if not _is_rotation(data.get("calibrated_from")):
        raise ValueError(f"{where}: needs calibrated_from, the 3 x 3 mount it corrects")
    if not np.allclose(np.asarray(data["calibrated_from"], dtype=float), np.asarray(configured), atol=1e-6):
        raise ValueError(f"{where} corrects another mount than pipeline.mount.camera_to_imu: recalibrate with this "
                         "mount, or set camera_to_imu to the file's calibrated_from")  # fmt: skip
    return tuple(tuple(float(v) for v in row) for row in data["camera_to_imu"])  # type: ignore[return-value]


class GeometryConfig(_Strict):
    slab_half_width_m: float = Field(0.1, gt=0.0, le=0.5, description="eq. 2: keep |y| below this")
    window_m: float = Field(1.0, gt=0.1, le=3.0, description="eq. 3: side of the square window ahead")
    pixel_m: float = Field(0.01, gt=0.001, le=0.1, description="eq. 3: size of one image pixel")
    min_slab_points: int = Field(50, ge=3, le=100_000, description="fewer slab points -> invalid estimate")
    max_range_m: float = Field(4.0, gt=0.1, le=10.0, description="points farther than this are dropped")
    flying_pixel_jump: float = Field(
        0.05, ge=0.0, le=1.0, description="depth jump (fraction of depth) to both neighbours marking a mixed pixel; 0 = off"
    )

    @property
    def image_size(self) -> int:
        return round(self.window_m / self.pixel_m)


class FlightConfig(_Strict):
    """The flight's height and width from its frames so far (perception/flight.py)."""

    enabled: bool = True
    window_s: float = Field(3.0, gt=0.0, le=60.0, description="measurements older than this are not used")
    max_gap_s: float = Field(
        0.5, gt=0.0, le=10.0, description="frames further apart than this belong to different flights"
    )
    max_measurements: int = Field(128, ge=1, le=10_000, description="at most this many kept per feature")


class StairsConfig(_Strict):
    inlier_distance_m: float = Field(0.02, gt=0.0, le=0.1, description="eq. 5: d, half-height of a tread band")
    min_line_points: int = Field(10, ge=2, le=100_000, description="fewer inliers than this -> no stair estimate")
    flight: FlightConfig = FlightConfig()


class UnknownConfig(_Strict):
    """When to answer `unknown` instead of a class (perception/unknown.py)."""

    enabled: bool = True
    max_face_m: float = Field(0.26, gt=0.0, le=2.0, description="a vertical face taller than this is no riser")
    min_floor_depth_m: float = Field(
        0.15, ge=0.0, le=2.0, description="the window's nearest points must lie at least this far below the camera"
    )
    min_window_m: float = Field(0.2, ge=0.0, le=2.0, description="a window shorter than this (horizontally) is too little")
    max_fall_m: float = Field(0.08, gt=0.0, le=1.0, description="up stairs never fall this far below a height reached")
    min_step_run_m: float = Field(
        0.45, gt=0.0, le=2.0, description="one step and then this much flat with no second one: a curb, not stairs"
    )
    stairs_memory_s: float = Field(
        3.0, ge=0.0, le=60.0, description="seconds after a flight was in view in which a single step is its last"
    )
    min_belief: float = Field(0.25, ge=0.0, le=1.0, description="the filter's belief in its class below this: unknown")
    release_frames: int = Field(10, ge=1, le=100, description="clean frames before an unknown is lifted")


class CountdownConfig(_Strict):
    """Distance and time to the next terrain change, tracked over frames (perception/countdown.py)."""

    enabled: bool = True
    search_m: float = Field(2.0, gt=0.2, le=5.0, description="how far past the window's start the profile is searched")
    min_break_deg: float = Field(3.0, gt=0.0, le=20.0, description="a slope change this large is a ramp's edge")
    accel_sd_mps2: float = Field(0.5, gt=0.0, le=10.0, description="how fast the camera's speed may change")
    speed_drift_mps2: float = Field(
        0.1, ge=0.0, le=10.0, description="how fast the pace on one terrain may drift between two changes"
    )
    gate_sd: float = Field(4.0, gt=0.0, le=50.0, description="an edge further than this from the track is another")
    confirm_hits: int = Field(3, ge=1, le=100, description="frames that must see a change before it is reported")
    coast_s: float = Field(1.5, gt=0.0, le=10.0, description="how long a change out of view is followed")
    lost_in_view_s: float = Field(0.4, gt=0.0, le=10.0, description="a change in view but not seen this long is dropped")
    replace_after_s: float = Field(0.3, gt=0.0, le=10.0, description="another change replaces one unseen this long")
    settled_speed_sd_mps: float = Field(0.08, gt=0.0, le=2.0, description="the speed's sd below which a time is given")
    min_speed_mps: float = Field(0.2, gt=0.0, le=5.0, description="slower than this, no time is given")
    time_model_sd: float = Field(
        0.1, ge=0.0, le=1.0, description="the published time's sd adds this fraction of the time: a walker's pace "
        "changes before the change is reached, which a constant-velocity filter does not know"
    )
    distance_model_sd: float = Field(
        0.02, ge=0.0, le=1.0, description="the published distance's sd adds this fraction of the distance (levelling "
        "and range-scale errors the filter does not know)"
    )
    resync_s: float = Field(1.5, gt=0.0, le=60.0, description="the filter's class, held this long with no change "
                                                             "tracked, is taken as the terrain underfoot")


class FilterConfig(_Strict):
    kind: Literal["raw", "median_causal", "median_centred", "hmm"] = Field(
        "hmm", description="hmm: causal Bayesian forward filter (default); median_centred is offline only"
    )
    environment: Literal["indoor", "outdoor"] = "indoor"
    median_window_indoor: int = Field(7, ge=1, le=51, description="frames, odd")
    median_window_outdoor: int = Field(11, ge=1, le=51, description="frames, odd")
    hmm_switch_probability: float = Field(
        0.012, gt=0.0, lt=0.5, description="hmm: prior chance per frame that the terrain class ahead changes"
    )
    hmm_min_likelihood: float = Field(
        0.002, gt=0.0, le=1.0, description="hmm: floor added to each class probability (caps one frame's evidence)"
    )
    hmm_blind_reach_m: float = Field(
        0.8, ge=0.0, le=5.0, description="hmm: a window ending this close ahead of the camera carries no evidence"
    )
    hmm_full_reach_m: float = Field(
        1.2, ge=0.0, le=5.0, description="hmm: a window reaching this far counts fully (0 = every frame counts fully)"
    )
    hmm_weighting: Literal["none", "reach", "pitch"] = Field(
        "pitch", description="hmm: what tempers a frame's evidence when the camera looks at the feet: the camera's "
        "pitch by the IMU (default), the window's reach (hmm_*_reach_m), or nothing")  # fmt: skip
    hmm_full_pitch_deg: float = Field(40.0, ge=0.0, le=90.0,
                                      description="hmm: camera pitch below the horizon up to which a frame counts fully")  # fmt: skip
    hmm_blind_pitch_deg: float = Field(55.0, ge=0.0, le=90.0,
                                       description="hmm: camera pitch from which a frame carries no evidence")  # fmt: skip
    hmm_change_prior: float = Field(
        0.2, ge=0.0, lt=0.5, description="hmm: while the countdown tracks a change to another class within "
        "hmm_change_within_m, that class's prior is at least this (0: the countdown is not used; below 0.5, so "
        "that the CNN's evidence must still make the switch)"
    )
    hmm_change_within_m: float = Field(1.6, ge=0.0, le=5.0, description="hmm: how near that change must be (m)")
    hmm_burst_start: float = Field(
        0.0005, ge=0.0, lt=0.5, description="hmm: per-frame chance that the CNN starts a burst of errors, in which its "
        "scores say nothing of the class (0: no bursts; perception/filters.py)"
    )
    hmm_burst_continue: float = Field(0.5, ge=0.0, lt=1.0, description="hmm: chance that a burst goes on a frame more")
    hmm_burst_likelihood: float = Field(
        0.8, gt=0.0, le=1.0, description="hmm: every class's likelihood inside a burst"
    )
    hmm_hold_within_m: float = Field(
        1.0, ge=0.0, le=5.0, description="hmm: once switched to the class of a change the countdown tracks at most "
        "this far ahead, frames leave the belief as it is (0: never held; perception/filters.py)"
    )
    hmm_hold_within_s: float = Field(2.0, ge=0.0, le=10.0,
                                     description="hmm: ... and at most this soon at the walking speed (s)")  # fmt: skip
    hmm_hold_frames: int = Field(24, ge=0, le=1000, description="hmm: ... for at most this many frames after the switch")

    @field_validator("median_window_indoor", "median_window_outdoor")
    @classmethod
    def _odd(cls, value: int) -> int:
        if value % 2 == 0:
            raise ValueError("must be an odd number of frames")
        return value

    @model_validator(mode="after")
    def _reach_order(self) -> FilterConfig:
        if self.hmm_full_reach_m > 0 and self.hmm_blind_reach_m > self.hmm_full_reach_m:
            raise ValueError("hmm_blind_reach_m must not exceed hmm_full_reach_m")
        if self.hmm_full_pitch_deg >= self.hmm_blind_pitch_deg:
            raise ValueError("hmm_full_pitch_deg must be below hmm_blind_pitch_deg")
        if self.hmm_weighting == "reach" and self.hmm_full_reach_m <= 0:
            raise ValueError("hmm_weighting reach needs hmm_full_reach_m > 0")
        return self

    @property
    def median_window(self) -> int:
        return self.median_window_indoor if self.environment == "indoor" else self.median_window_outdoor


class SyncConfig(_Strict):
    method: Literal["latest", "slerp"] = Field(
        "slerp", description="latest: newest IMU sample (paper); slerp: orientation at the frame's timestamp"
    )
    imu_max_age_ms: float = Field(50.0, gt=0.0, le=1000.0, description="older IMU data -> stale IMU")
    clock_window_s: float = Field(
        10.0, gt=0.0, le=600.0, description="sliding window of the device-to-host clock offset estimate"
    )
    # The clock estimates map a device time to its earliest possible receipt; these fixed
    # latencies (from the event to that receipt) are invisible to them and must be calibrated.
    camera_latency_ms: float = Field(
        0.0, ge=0.0, le=200.0, description="fixed delay from a frame's exposure to its fastest receipt"
    )
    imu_latency_ms: float = Field(
        0.0, ge=0.0, le=200.0, description="fixed delay from an IMU sample to its fastest receipt"
    )


SHIPPED_MODELS = {"fp32": Path("models/efrs_cnn.onnx"), "int8": Path("models/efrs_cnn_int8.onnx")}


class ClassifierConfig(_Strict):
    precision: Literal["fp32", "int8"] = Field(
        "fp32", description="fp32: the network as trained; int8: its static int8 quantization (models/README.md)"
    )
    model: Path = Field(
        SHIPPED_MODELS["fp32"], description="ONNX model, relative paths from the project root (default: the shipped "
        "model of `precision`); its metadata must state the same precision"
    )
    metadata: Path | None = Field(None, description="the model's JSON metadata (default: the model path with .json)")
    intra_op_threads: int = Field(1, ge=1, le=64, description="onnxruntime threads for one inference")
    engine: Literal["onnxruntime", "sparse"] = Field(
        "onnxruntime", description="onnxruntime: the model as a whole graph; sparse: the network computed only where "
        "the binary image has something (perception/sparse_cnn.py), onnxruntime's probabilities to float32 rounding "
        "(int8: as onnxruntime computes it on x86-64 with AVX2, on every CPU)"
    )

    @model_validator(mode="before")
    @classmethod
    def _shipped_model_of_precision(cls, data: Any) -> Any:
        # One key switches precision; an explicit model is another file (a retrained one, say) instead.
        # A string, as a file would give it: parse_config's strict JSON validation takes no Path.
        if isinstance(data, dict) and data.get("model") is None:
            precision = data.get("precision", "fp32")
            if isinstance(precision, str) and precision in SHIPPED_MODELS:
                return {**data, "model": str(SHIPPED_MODELS[precision])}
        return data

    @property
    def model_path(self) -> Path:
        return self.model if self.model.is_absolute() else PROJECT_ROOT / self.model

    @property
    def metadata_path(self) -> Path:
        if self.metadata is None:
            return self.model_path.with_suffix(".json")
        return self.metadata if self.metadata.is_absolute() else PROJECT_ROOT / self.metadata


class PipelineConfig(_Strict):
    mount: MountConfig = MountConfig()
    geometry: GeometryConfig = GeometryConfig()
    stairs: StairsConfig = StairsConfig()
    filter: FilterConfig = FilterConfig()
    sync: SyncConfig = SyncConfig()
    classifier: ClassifierConfig = ClassifierConfig()
    unknown: UnknownConfig = UnknownConfig()
    countdown: CountdownConfig = CountdownConfig()
    frame_rate_hz: float = Field(25.0, gt=0.0, le=60.0, description="nominal camera rate, for delays in seconds")

    def with_mount(self, camera_to_imu: Matrix3) -> PipelineConfig:
        """This configuration with another mount rotation in use (a calibration's result)."""
        return self.model_copy(update={"mount": self.mount.with_rotation(camera_to_imu)})

    def with_precision(self, precision: Literal["fp32", "int8"],
                       engine: Literal["onnxruntime", "sparse"] = "onnxruntime") -> PipelineConfig:  # fmt: skip
        """This configuration with the shipped model of `precision` as its CNN, run by `engine`."""
        classifier = ClassifierConfig.model_validate({
            **self.classifier.model_dump(), "precision": precision, "model": str(SHIPPED_MODELS[precision]),
            "metadata": None, "engine": engine,
        })  # fmt: skip
        return self.model_copy(update={"classifier": classifier})


class SimulatedSource(_Strict):
    kind: Literal["simulated"] = "simulated"
    seed: int = Field(0, ge=0)
    duration_s: float = Field(20.0, gt=0.0, le=600.0)
    environment: Literal["indoor", "outdoor"] = "indoor"
    scenario: str = Field("level_stairs_up_level_ramp_down", min_length=1, description="built-in walk scenario")
    timing: Literal["realtime", "fast", "stepped"] = "realtime"
    loop: bool = Field(False, description="walk it again at the end (serving)")


class ReplaySource(_Strict):
    kind: Literal["replay"] = "replay"
    path: Path = Field(description="recording (.mcap) or simulated walk (.npz); relative paths from the project root")
    timing: Literal["realtime", "fast", "stepped"] = "realtime"
    loop: bool = Field(False, description="start again at the end (serving); the filter and sync reset at each wrap")

    @property
    def resolved_path(self) -> Path:
        return self.path if self.path.is_absolute() else PROJECT_ROOT / self.path


class RrfSource(_Strict):
    """A Royale recording (.rrf) played through pmd's SDK, which must be installed (docs/royale-driver.md)."""

    kind: Literal["rrf"] = "rrf"
    path: Path = Field(description="the Royale recording (.rrf); relative paths from the project root")
    imu: Path | None = Field(
        None, description="a companion EFRS recording (.mcap) whose /efrs/imu samples are aligned to the frames by "
        "Unix time; null: no IMU (frames are stale_imu, unless assume_level)")  # fmt: skip
    assume_level: bool = Field(
        False, description="no IMU, on a fixed mount: a level, identity-orientation IMU sample stands in for it"
    )
    timing: Literal["realtime", "fast"] = "realtime"
    loop: bool = Field(False, description="start again at the end (serving); the filter and sync reset at each wrap")

    @model_validator(mode="after")
    def _one_imu(self) -> RrfSource:
        if self.imu is not None and self.assume_level:
            raise ValueError("imu and assume_level exclude each other: a companion IMU, or a level stand-in")
        return self

    @property
    def resolved_path(self) -> Path:
        return self.path if self.path.is_absolute() else PROJECT_ROOT / self.path

    @property
    def resolved_imu(self) -> Path | None:
        if self.imu is None:
            return None
        return self.imu if self.imu.is_absolute() else PROJECT_ROOT / self.imu


class LiveSource(_Strict):
    kind: Literal["live"] = "live"
    imu_port: str = Field("/dev/ttyUSB0", min_length=1, description="pyserial URL of the Xsens MTi")
    imu_baudrate: int = Field(115200, gt=0)
    imu_rate_hz: int = Field(100, ge=1, le=400)
    imu_outputs: tuple[
        Literal[
            "quaternion", "rotation_matrix", "euler_angles", "acceleration", "free_acceleration", "rate_of_turn",
            "magnetic_field", "delta_v", "delta_q", "temperature", "utc_time", "status_byte", "status_word",
        ],
        ...,
    ] = Field(
        ("quaternion", "acceleration", "rate_of_turn"),
        description="MTData2 outputs at imu_rate_hz (PacketCounter and SampleTimeFine are always added)",
    )  # fmt: skip
    imu_precision: Literal["float32", "fp1220", "fp1632", "float64"] = "float32"
    imu_frame: Literal["ENU", "NED", "NWU"] = Field("ENU", description="device's local frame; samples are ENU")
    imu_request_timeout_s: float = Field(0.5, gt=0.0, le=10.0, description="per Xbus request")
    imu_config_timeout_s: float = Field(3.0, gt=0.0, le=30.0, description="GoToConfig retries for this long")
    imu_stall_timeout_s: float = Field(1.0, gt=0.0, le=30.0, description="no frame this long -> restart the IMU")
    imu_stale_after_s: float | None = Field(
        None, gt=0.0, le=30.0, description="no sample this long -> status stale; null: 3 sample periods (3 / rate)"
    )
    imu_reconnect_backoff_s: tuple[float, float] = Field(
        (0.1, 2.0), description="first and longest delay between failed start-ups; a missing port is polled every 50 ms"
    )
    imu_history_s: float = Field(2.0, gt=0.0, le=60.0, description="IMU samples kept for interpolation")
    camera_id: str | None = None
    camera_use_case: str | None = Field(
        None, description="Royale use case; default: 45 fps, or what a roypy without numpy can copy in time"
    )
    camera_exposure: Literal["auto", "manual"] | Annotated[int, Field(gt=0, le=1_000_000)] = Field(
        "auto", description="auto, manual, or an exposure time in us (> 0)"
    )
    camera_watchdog_s: float = Field(1.0, gt=0.0, le=30.0, description="no frame this long -> reopen the camera")
    camera_reconnect_backoff_s: tuple[float, float] = Field(
        (0.2, 1.0),
        description="first and longest delay between failed opens of a listed camera; an absent one is looked for "
        "every min(first, 0.1) s",
    )

    @field_validator("imu_outputs")
    @classmethod
    def _needs_orientation(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        if not {"quaternion", "rotation_matrix", "euler_angles"} & set(value):
            raise ValueError("needs one of quaternion, rotation_matrix, euler_angles")
        return value

    @field_validator("imu_reconnect_backoff_s", "camera_reconnect_backoff_s")
    @classmethod
    def _backoff_order(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 < value[0] <= value[1] <= 60.0:
            raise ValueError("must be (first, longest) with 0 < first <= longest <= 60 s")
        return value

    @model_validator(mode="after")
    def _stale_before_stall(self) -> LiveSource:
        stale_s = self.imu_stale_after_s if self.imu_stale_after_s is not None else 3 / self.imu_rate_hz
        if stale_s >= self.imu_stall_timeout_s:
            raise ValueError(
                f"imu_stale_after_s ({stale_s:g} s; null means 3 sample periods) must be shorter than "
                f"imu_stall_timeout_s ({self.imu_stall_timeout_s:g} s)"
            )
        return self


Source = Annotated[SimulatedSource | ReplaySource | RrfSource | LiveSource, Field(discriminator="kind")]


class ViewableChannelsConfig(_Strict):
    """Foxglove-viewable channels beside the lossless ones (recording/viewable.py, docs/recording-format.md)."""

    enabled: bool = Field(True, description="recordings (efrs record, the API's) carry them; the lossless channels always")
    cloud_rate_hz: float = Field(
        5.0, gt=0.0, le=60.0, description="the depth image, cloud, slab, CNN image and transforms at most this often"
    )
    cloud_stride: int = Field(
        4, ge=1, le=32, description="the cloud keeps every n-th pixel of every n-th row, the slab every n-th point"
    )
    live_port: int | None = Field(
        None, ge=0, le=65535, description="efrs serve: the live Foxglove WebSocket server's port on 127.0.0.1 "
        "(0: any free port); null: none (`efrs serve --foxglove` sets it)")  # fmt: skip


class ServiceConfig(_Strict):
    host: str = Field("127.0.0.1", min_length=1, description="address to bind; anything but loopback is said at start-up")
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0: any free port)")
    max_rate_hz: float = Field(40.0, gt=0.0, le=200.0, description="the loop processes at most this many frames a second")
    max_age_ms: float = Field(
        100.0, gt=0.0, le=5000.0, description="an estimate older than this is never served as valid (reason 'stale')"
    )
    view_max_hz: float = Field(10.0, gt=0.0, le=30.0, description="the page's side view is rebuilt at most this often")
    long_poll_max_ms: int = Field(10_000, ge=1, le=60_000, description="longest timeout_ms a long-poll may ask for")
    ws_ping_s: float = Field(5.0, gt=0.0, le=300.0, description="WebSocket keep-alive ping interval")
    recordings_dir: Path = Field(Path("recordings"), description="where recordings are written; relative to the working directory")
    max_recording_s: float = Field(3600.0, gt=0.0, le=86_400.0, description="longest recording one request may ask for")
    viewable: ViewableChannelsConfig = ViewableChannelsConfig()
    api_token: str | None = Field(
        None, min_length=16, description="bearer token for state-changing endpoints (EFRS_API_TOKEN wins); none: disabled"
    )
    cors_origins: tuple[str, ...] = Field((), description="origins allowed by CORS; empty: closed")


class Config(_Strict):
    source: Source = SimulatedSource()
    pipeline: PipelineConfig = PipelineConfig()
    service: ServiceConfig = ServiceConfig()


_UNION = object()  # a plain union: pydantic names the member tried next in the location, not a key
_MAX_VALUES = 100_000  # a YAML alias bomb expands to billions of values on the way to the models
_MAX_DEPTH = 32


def _node(field: Any) -> Any:
    """What a field's value is, for walking an error location: a model, {tag: model} for a
    tagged union, _UNION, or None (a leaf)."""
    annotation = field.annotation
    members = [a for a in get_args(annotation) if a is not type(None)] if get_origin(annotation) in (
        Union, UnionType) else [annotation]  # fmt: skip
    if field.discriminator is not None:
        return {m.model_fields[field.discriminator].default: m for m in members}
    if len(members) > 1:
        return _UNION
    return members[0] if isinstance(members[0], type) and issubclass(members[0], BaseModel) else None


def _key(loc: tuple[Any, ...], model: type[BaseModel]) -> tuple[str, Any]:
    """The dotted key as the file spells it, and what sits there. A tagged union's tag
    (`source.live.imu_port`) and a union member's label are pydantic's, never the file's."""
    parts: list[str] = []
    node: Any = model
    for part in loc:
        if isinstance(node, type) and issubclass(node, BaseModel) and part in node.model_fields:
            parts.append(str(part))
            node = _node(node.model_fields[part])
        elif isinstance(node, dict):
            node = node.get(part)
        elif node is _UNION:
            node = None
        else:
            parts.append(str(part))
            node = None
    return ".".join(parts) or "(top level)", node


def _describe(error: dict[str, Any], model: type[BaseModel]) -> str:
    key, _ = _key(tuple(error["loc"]), model)
    if error["type"] in ("union_tag_invalid", "union_tag_not_found"):  # the tag's own key is at fault
        tag = str(error["ctx"]["discriminator"]).strip("'")
        key = f"{key}.{tag}"
    if error["type"] == "extra_forbidden":
        _, parent = _key(tuple(error["loc"][:-1]), model)
        if isinstance(parent, dict):
            parent = None
        allowed = ", ".join(parent.model_fields) if isinstance(parent, type) else "see config.yaml"
        return f"unknown key '{key}' (allowed here: {allowed})"
    # reprlib: the offending value is shown, never all of a huge one
    return f"{key}: {error['msg']} (got {reprlib.repr(error.get('input'))})"


def _plain(value: Any, key: str, origin: str, seen: list[int], depth: int = 0) -> Any:
    """The YAML data as JSON values, or a ConfigError naming the first value no key can hold (a
    YAML date would otherwise pass as a string), or one that is nested or aliased out of bounds."""
    seen[0] += 1
    if seen[0] > _MAX_VALUES or depth > _MAX_DEPTH:
        raise ConfigError(f"{origin}: {key or '(top level)'}: more than {_MAX_VALUES} values or {_MAX_DEPTH} levels "
                          "of nesting; a configuration is far smaller (a YAML alias loop or bomb?)")  # fmt: skip
    if isinstance(value, dict):
        return {str(k): _plain(v, f"{key}.{k}" if key else str(k), origin, seen, depth + 1) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v, f"{key}.{i}", origin, seen, depth + 1) for i, v in enumerate(value)]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise ConfigError(f"{origin}: {key or '(top level)'}: a {type(value).__name__} is no configuration value "
                      f"(got {reprlib.repr(value)}); quote it if a string is meant")  # fmt: skip


def _members(annotation: Any) -> tuple[Any, ...]:
    if typing.get_origin(annotation) is typing.Annotated:
        return _members(typing.get_args(annotation)[0])
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return tuple(m for arg in typing.get_args(annotation) for m in _members(arg))
    return (annotation,)


def _submodel(annotation: Any, value: Any) -> type[BaseModel] | None:
    models = [m for m in _members(annotation) if isinstance(m, type) and issubclass(m, BaseModel)]
    if len(models) > 1 and isinstance(value, dict):  # a discriminated union: the member its kind names
        models = [m for m in models if m.model_fields.get("kind") and m.model_fields["kind"].default == value.get("kind")]
    return models[0] if len(models) == 1 else None


def _numbers_written_otherwise(data: Any, model: type[BaseModel], prefix: str = "") -> list[str]:
    """Numbers given as booleans or text. YAML 1.1 reads `on`/`yes` as True and a quoted '8000' is
    text; lax validation would take them as 1 and 8000. A number must be written as one."""
    if not isinstance(data, dict):
        return []
    problems = []
    for key, value in data.items():
        field = model.model_fields.get(key) if isinstance(key, str) else None
        if field is None:
            continue
        sub = _submodel(field.annotation, value)
        members = _members(field.annotation)
        if sub is not None:
            problems += _numbers_written_otherwise(value, sub, f"{prefix}{key}.")
        elif bool not in members and any(m in (int, float) for m in members) and (
            isinstance(value, bool)
            or (isinstance(value, str) and not any(m is str or typing.get_origin(m) is Literal for m in members))
        ):
            problems.append(f"{prefix}{key}: must be a number, not {type(value).__name__} {reprlib.repr(value)}")
    return problems


def parse_config(data: dict[str, Any] | None, origin: str = "config") -> Config:
    plain = _plain(data or {}, "", origin, [0])
    written_otherwise = _numbers_written_otherwise(plain, Config)
    if written_otherwise:
        raise ConfigError(f"{origin}: " + "; ".join(written_otherwise))
    try:
        return Config.model_validate(plain)
    except ValidationError as exc:
        problems = "; ".join(_describe(e, Config) for e in exc.errors())
        raise ConfigError(f"{origin}: {problems}") from None


def load_config(path: Path | str | None = None) -> Config:
    given = path is not None
    path = Path(path) if given else DEFAULT_CONFIG_PATH
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        hint = "" if given else " - no config was given and this is the default location; pass --config PATH"
        raise ConfigError(f"{path}: cannot read configuration ({exc.strerror}){hint}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file in UTF-8 ({exc.reason} at byte {exc.start})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    except RecursionError:  # PyYAML composes nested collections recursively
        raise ConfigError(f"{path}: nested too deeply to be a configuration") from None
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping of keys, got {type(data).__name__}")
    return parse_config(data, origin=str(path))
