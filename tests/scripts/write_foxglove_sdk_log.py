"""Writes a small log in the sdvsearch format with the Foxglove Python SDK, an MCAP writer
that is not ours. tests/log_format.rs reads the result with sdvsearch and checks every value.

usage: write_foxglove_sdk_log.py OUT.mcap MAP.json COMPRESSION(zstd|lz4|none)
"""
import json
import struct
import sys

import foxglove
from foxglove.channels import FrameTransformsChannel, PointCloudChannel, SceneUpdateChannel
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from foxglove.messages import (
    CubePrimitive, FrameTransform, FrameTransforms, KeyValuePair, PackedElementField,
    PackedElementFieldNumericType, PointCloud, Pose, Quaternion, SceneEntity, SceneUpdate,
    Timestamp, Vector3,
)

out, map_path, compression = sys.argv[1], sys.argv[2], sys.argv[3]
comp = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}[compression]
START = 1_700_000_000_000_000_000
writer = foxglove.open_mcap(out, allow_overwrite=True, writer_options=MCAPWriteOptions(compression=comp))
writer.write_metadata("sdvsearch.log", {
    "log_id": "foxglove-sdk-log", "simulator": "foxglove-sdk", "simulator_version": "0.30.3",
    "network": "handmade", "seed": "7", "split": "test", "start_time": str(START),
    "duration": str(900_000_000),
})
with open(map_path, "rb") as f:
    writer.attach(log_time=START, create_time=START, name="hd_map.json",
                  media_type="application/json", data=f.read())

lidar = PointCloudChannel(topic="/lidar")
tf = FrameTransformsChannel(topic="/tf")
actors = SceneUpdateChannel(topic="/ground_truth/actors")
tags = foxglove.Channel(topic="/ground_truth/tags", message_encoding="json", schema=foxglove.Schema(
    name="sdvsearch.GroundTruthTags", encoding="jsonschema", data=b'{"type": "object"}'))

F32 = PackedElementFieldNumericType.Float32
for i in range(10):
    t = START + i * 100_000_000
    ts = Timestamp(sec=t // 1_000_000_000, nsec=t % 1_000_000_000)
    # Point k of sweep i: (i + k, -k, 0.5 * k), intensity k / 10.
    data = b"".join(struct.pack("<ffff", i + k, -k, 0.5 * k, k / 10) for k in range(11))
    lidar.log(PointCloud(timestamp=ts, frame_id="lidar", point_stride=16, fields=[
        PackedElementField(name=n, offset=4 * j, type=F32) for j, n in enumerate("x y z intensity".split())
    ], data=data), log_time=t)
    tf.log(FrameTransforms(transforms=[
        FrameTransform(timestamp=ts, parent_frame_id="map", child_frame_id="ego",
                       translation=Vector3(x=2.0 * i, y=1.0, z=0.0),
                       rotation=Quaternion(x=0, y=0, z=0, w=1)),
        FrameTransform(timestamp=ts, parent_frame_id="ego", child_frame_id="lidar",
                       translation=Vector3(x=1.0, y=0.0, z=1.9),
                       rotation=Quaternion(x=0, y=0, z=0, w=1)),
    ]), log_time=t)
    actors.log(SceneUpdate(entities=[SceneEntity(
        timestamp=ts, frame_id="map", id="car-1",
        metadata=[KeyValuePair(key="class", value="vehicle"), KeyValuePair(key="velocity_x", value="3.5"),
                  KeyValuePair(key="velocity_y", value="0"), KeyValuePair(key="is_sdv", value="false")],
        cubes=[CubePrimitive(pose=Pose(position=Vector3(x=10.0 + 0.35 * i, y=-2.0, z=0.8),
                                       orientation=Quaternion(x=0, y=0, z=0, w=1)),
                             size=Vector3(x=4.5, y=1.8, z=1.6))],
    )]), log_time=t)
    tags.log(json.dumps({"timestamp_ns": t, "actors": [
        {"track_id": "car-1", "tags": {"speed": 3.5, "braking": 0.0}}]}).encode(), log_time=t)
writer.close()
