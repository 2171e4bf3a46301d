"""What both Foxglove channel tests check against: the viewable channels' well-known schema
names, and a protobuf message class built from a schema's FileDescriptorSet alone (as a viewer
builds it). protobuf is a test dependency (pyproject's test extra)."""

from __future__ import annotations

from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from efrs_service.recording import schemas

VIEWABLE_SCHEMAS = {
    schemas.TOPIC_VIEWABLE_DEPTH: "foxglove.RawImage",
    schemas.TOPIC_VIEWABLE_CLOUD: "foxglove.PointCloud",
    schemas.TOPIC_VIEWABLE_SLAB: "foxglove.PointCloud",
    schemas.TOPIC_VIEWABLE_IMAGE: "foxglove.RawImage",
    schemas.TOPIC_VIEWABLE_TF: "foxglove.FrameTransforms",
}


def message_class(name: str, descriptor_set: bytes) -> Any:
    """The protobuf class of message `name` in a serialised FileDescriptorSet."""
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(descriptor_set).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
