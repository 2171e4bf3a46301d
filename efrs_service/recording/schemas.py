"""Topics, encodings and JSON schemas of an EFRS recording (see docs/recording-format.md)."""

from __future__ import annotations

import json

PROFILE = "efrs"

TOPIC_DEPTH = "/efrs/depth"
TOPIC_RAYS = "/efrs/camera/rays"
TOPIC_IMU = "/efrs/imu"
TOPIC_ESTIMATE = "/efrs/estimate"
TOPIC_TRUTH = "/efrs/truth"

# Foxglove-viewable channels (recording/viewable.py): derived from the lossless ones, for viewing only.
TOPIC_VIEWABLE_PREFIX = "/efrs/foxglove/"
TOPIC_VIEWABLE_DEPTH = "/efrs/foxglove/depth"  # foxglove.RawImage 16UC1, mm
TOPIC_VIEWABLE_CLOUD = "/efrs/foxglove/cloud"  # foxglove.PointCloud, camera frame
TOPIC_VIEWABLE_SLAB = "/efrs/foxglove/slab"  # foxglove.PointCloud, ground frame
TOPIC_VIEWABLE_IMAGE = "/efrs/foxglove/cnn_image"  # foxglove.RawImage mono8
TOPIC_VIEWABLE_TF = "/efrs/foxglove/tf"  # foxglove.FrameTransforms ground -> imu -> camera
VIEWABLE_ENCODING = "protobuf"  # schemas: foxglove-sdk's FileDescriptorSets (schema encoding protobuf)

DEPTH_ENCODING = "efrs-depth-zrp1"
RAYS_ENCODING = "efrs-rays-1"
BINARY_SCHEMA_ENCODING = "efrs-binary"  # schema data is a human-readable layout description

META_RECORDING = "efrs.recording"
META_SENSORS = "efrs.sensors"
META_CONFIG = "efrs.config"
META_WALK = "efrs.walk"
META_SUMMARY = "efrs.summary"

DEPTH_LAYOUT = """efrs.DepthFrame (zrp1), little-endian:
header 44 bytes (<4sHHHHqqqII): char[4] 'EFD1'; u16 version=1; u16 flags=0; u16 width; u16 height;
 i64 device_time_ns; i64 host_time_ns (monotonic at receipt); i64 sequence; u32 rays_id; u32 body_length
body: zstd frame -> 7*W*H bytes: low bytes then high bytes of three u16 planes P0,P1,P2 (each H rows x W),
 then confidence u8 (H x W).
decode: s = unzigzag(P) (u16 -> int: (u>>1) ^ -(u&1)); all sums mod 2^16.
 z_mm[r,c] = sum_{k<=c} s0[r,k] (u16); x_mm = int16(s1 + rint(f32(z_mm) * rx)); y_mm = int16(s2 + rint(f32(z_mm) * ry))
 with (rx, ry) the ray table rays_id from /efrs/camera/rays; points = f32(mm) / 1000 metres."""

RAYS_LAYOUT = """efrs.RayTable, little-endian:
header 20 bytes: char[4] 'EFR1'; u16 version=1; u16 flags=0; u16 width; u16 height; u32 rays_id; u32 body_length
body: zstd frame -> float32 [2][H][W]: x/z then y/z per pixel (a predictor only)."""

_VEC3 = {"type": ["array", "null"], "items": {"type": "number"}, "minItems": 3, "maxItems": 3}

IMU_SCHEMA = {
    "title": "efrs.ImuSample",
    "type": "object",
    "properties": {
        "device_time_ns": {"type": "integer", "description": "IMU clock, unwrapped"},
        "host_time_ns": {"type": "integer", "description": "host time.monotonic_ns() at receipt"},
        "quaternion": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4,
                       "description": "w, x, y, z; rotates sensor vectors into ENU"},
        "acceleration": {**_VEC3, "description": "m/s^2, sensor frame"},
        "rate_of_turn": {**_VEC3, "description": "rad/s, sensor frame"},
        "packet_counter": {"type": ["integer", "null"]},
    },
    "required": ["device_time_ns", "host_time_ns", "quaternion"],
}

ESTIMATE_SCHEMA = {
    "title": "efrs.Estimate",
    "type": "object",
    "description": "efrs_service.perception.estimate.Estimate.to_dict()",
    "properties": {
        "sequence": {"type": "integer"},
        "frame_device_time_ns": {"type": "integer"},
        "frame_host_time_ns": {"type": "integer"},
        "valid": {"type": "boolean"},
        "reason": {"type": ["string", "null"]},
    },
    "required": ["valid"],
}

TRUTH_SCHEMA = {
    "title": "efrs.Truth",
    "type": "object",
    "description": "simulator ground truth for the frame received at host_time_ns",
    "properties": {"host_time_ns": {"type": "integer", "description": "receipt time of the frame"},
                   "truth": {"type": "object", "description": "the simulator's FrameTruth.to_dict()"}},
    "required": ["host_time_ns", "truth"],
}


def schema_bytes(schema: dict) -> bytes:
    return json.dumps(schema, indent=1).encode()
