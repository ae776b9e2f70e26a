"""Writes small MCAP files that expand enormously when read: the hostile half of the
hardening tests (tests/hardening.rs). The records are written here byte by byte, following
the MCAP specification, so that declared sizes can lie; nothing of sdvsearch's is used.

usage: hostile_logs.py OUT_DIR [MB]
       hostile_logs.py far-vertex IN.mcap OUT.mcap
       hostile_logs.py many-frames IN.mcap OUT.mcap FRAMES

MB (default 400) is the size of the zero-filled point clouds. Writes:
  zeros-foxglove.mcap  12 zstd chunks, each one foxglove.PointCloud of MB of zeros with a
                       1-byte stride and uint8 fields (16 decoded bytes per input byte)
  zeros-ros2.mcap      the same as sensor_msgs/msg/PointCloud2 (CDR)
  declared-1gib.mcap   one chunk that declares 1 GiB uncompressed, over the reader's limit
  at-limit.mcap        12 chunks that each declare and hold 512 MiB of zeros
  many-chunks.mcap     20,000 chunks of 1 MiB of zeros each (a chunk small enough for any
                       ratio, many times over)

far-vertex copies a log (with the `mcap` package) and moves the first centerline point of
its map's first lane to (1e12, -1e12).

many-frames writes a valid log with IN's map and metadata and FRAMES frames at 10 Hz, each
a one-point sweep, a pose, one actor and its tags: a few bytes per frame on disk, a grid of
every attribute per frame for a tagger.
"""
import os
import struct
import sys
import zlib

import zstandard
from foxglove.messages import PackedElementField, PackedElementFieldNumericType, PointCloud

MAGIC = b"\x89MCAP0\r\n"
MIB = 1 << 20


def record(opcode, body):
    return struct.pack("<BQ", opcode, len(body)) + body


def string(s):
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def header():
    return record(0x01, string("") + string("hostile_logs.py"))


def schema(sid, name, encoding, data):
    return record(0x03, struct.pack("<H", sid) + string(name) + string(encoding) + struct.pack("<I", len(data)) + data)


def channel(cid, sid, topic, encoding):
    return record(0x04, struct.pack("<HH", cid, sid) + string(topic) + string(encoding) + struct.pack("<I", 0))


def message_header(cid, t, payload_len):
    """The opcode, length and fixed fields of a message record whose payload follows."""
    return struct.pack("<BQHIQQ", 0x05, 2 + 4 + 8 + 8 + payload_len, cid, 0, t, t)


def footer():
    return record(0x0F, struct.pack("<I", 0)) + record(0x02, struct.pack("<QQI", 0, 0, 0))


def zeros_chunk(prefix, zeros, t):
    """A zstd chunk whose records are `prefix` followed by `zeros` zero bytes."""
    comp = zstandard.ZstdCompressor(level=1).compressobj()
    out = [comp.compress(prefix)]
    crc = zlib.crc32(prefix)
    block = bytes(MIB)
    left = zeros
    while left:
        n = min(left, MIB)
        out.append(comp.compress(block[:n]))
        crc = zlib.crc32(block[:n], crc)
        left -= n
    out.append(comp.flush())
    data = b"".join(out)
    size = len(prefix) + zeros
    body = struct.pack("<QQQI", t, t, size, crc) + string("zstd") + struct.pack("<Q", len(data)) + data
    return record(0x06, body)


def foxglove_cloud_prefix(n):
    """A foxglove.PointCloud message of `n` points of one byte (its data, zeros, follows)."""
    u8 = PackedElementFieldNumericType.Uint8
    head = PointCloud(frame_id="lidar", point_stride=1,
                      fields=[PackedElementField(name=c, offset=0, type=u8) for c in "xyz"]).encode()
    # Field 6 (data), length-delimited, appended: protobuf fields may come in any order.
    varint, v = b"", n
    while True:
        byte, v = v & 0x7F, v >> 7
        varint += bytes([byte | (0x80 if v else 0)])
        if not v:
            break
    return head + b"\x32" + varint


def ros2_cloud_prefix(n):
    """A sensor_msgs/msg/PointCloud2 (CDR, little-endian) of `n` one-byte points."""
    b = bytearray(b"\x00\x01\x00\x00")

    def align(k):
        while (len(b) - 4) % k:
            b.append(0)

    def u32(v):
        align(4)
        b.extend(struct.pack("<I", v))

    def text(s):
        u32(len(s) + 1)
        b.extend(s.encode() + b"\x00")

    u32(0), u32(0), text("lidar")
    u32(1), u32(n)
    u32(3)
    for c in "xyz":
        text(c), u32(0)
        b.append(2)  # UINT8
        u32(1)
    b.append(0)  # is_bigendian
    u32(1), u32(n)
    u32(n)  # data length; the data follows
    return bytes(b)


def write_clouds(path, kind, mb, chunks=12):
    n = mb * MIB
    if kind == "foxglove":
        sch = schema(1, "foxglove.PointCloud", "protobuf", PointCloud.get_schema().data)
        enc, prefix = "protobuf", foxglove_cloud_prefix(n)
    else:
        sch = schema(1, "sensor_msgs/msg/PointCloud2", "ros2msg", b"")
        enc, prefix = "cdr", ros2_cloud_prefix(n)
    with open(path, "wb") as f:
        f.write(MAGIC + header() + sch + channel(1, 1, "/lidar", enc))
        chunk = zeros_chunk(message_header(1, 0, len(prefix) + n) + prefix, n, 0)
        for _ in range(chunks):
            f.write(chunk)
        f.write(footer() + MAGIC)


def write_declared(path, declared):
    data = zstandard.ZstdCompressor().compress(bytes(4096))
    body = struct.pack("<QQQI", 0, 0, declared, 0) + string("zstd") + struct.pack("<Q", len(data)) + data
    with open(path, "wb") as f:
        f.write(MAGIC + header() + record(0x06, body) + footer() + MAGIC)


def write_blob_chunks(path, chunk_bytes, chunks):
    """`chunks` zstd chunks of `chunk_bytes` uncompressed each, one zero-filled message in
    each (zeros alone are not records)."""
    sch = schema(1, "bytes", "", b"")
    payload = chunk_bytes - 9 - 2 - 4 - 8 - 8
    chunk = zeros_chunk(message_header(1, 0, payload), payload, 0)
    with open(path, "wb") as f:
        f.write(MAGIC + header() + sch + channel(1, 1, "/blob", "binary"))
        for _ in range(chunks):
            f.write(chunk)
        f.write(footer() + MAGIC)


def far_vertex(src, dst):
    import json

    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(f_out)
        writer.start()
        schemas, channels = {}, {}
        for sch, ch, msg in reader.iter_messages():
            if sch is not None and sch.id not in schemas:
                schemas[sch.id] = writer.register_schema(sch.name, sch.encoding, sch.data)
            if ch.id not in channels:
                channels[ch.id] = writer.register_channel(
                    ch.topic, ch.message_encoding, schemas.get(ch.schema_id, 0), ch.metadata)
            writer.add_message(channels[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        for a in reader.iter_attachments():
            data = a.data
            if a.name == "hd_map.json":
                m = json.loads(data)
                lane = next(iter(m["lane_segments"].values()))
                lane["centerline"][0] = {"x": 1e12, "y": -1e12, "z": 0.0}
                data = json.dumps(m).encode()
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, data)
        for md in reader.iter_metadata():
            writer.add_metadata(md.name, md.metadata)
        writer.finish()


def many_frames(src, dst, frames):
    import json

    from foxglove.messages import (
        CubePrimitive, FrameTransform, FrameTransforms, KeyValuePair, Pose, Quaternion, SceneEntity,
        SceneUpdate, Timestamp, Vector3,
    )
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f_in:
        reader = make_reader(f_in)
        attachments = list(reader.iter_attachments())
        meta = next(md for md in reader.iter_metadata() if md.name == "sdvsearch.log")
        start = int(meta.metadata["start_time"])
    metadata = dict(meta.metadata, duration=str((frames - 1) * 100_000_000), log_id="many-frames")
    f32 = PackedElementFieldNumericType.Float32
    with open(dst, "wb") as f_out:
        w = Writer(f_out, compression=CompressionType.ZSTD, chunk_size=4 << 20)
        w.start()
        ids = {}
        for topic, cls in [("/lidar", PointCloud), ("/tf", FrameTransforms), ("/ground_truth/actors", SceneUpdate)]:
            sch = cls.get_schema()
            ids[topic] = w.register_channel(topic, "protobuf", w.register_schema(sch.name, sch.encoding, sch.data))
        tags_schema = w.register_schema("sdvsearch.GroundTruthTags", "jsonschema", b'{"type": "object"}')
        ids["/ground_truth/tags"] = w.register_channel("/ground_truth/tags", "json", tags_schema)
        for a in attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        w.add_metadata("sdvsearch.log", metadata)
        q = Quaternion(x=0, y=0, z=0, w=1)
        for i in range(frames):
            t = start + i * 100_000_000
            ts = Timestamp(sec=t // 1_000_000_000, nsec=t % 1_000_000_000)
            cloud = PointCloud(timestamp=ts, frame_id="lidar", point_stride=12, data=struct.pack("<fff", 5.0, 0.0, 0.0),
                               fields=[PackedElementField(name=c, offset=4 * k, type=f32) for k, c in enumerate("xyz")])
            w.add_message(ids["/lidar"], t, cloud.encode(), t)
            tf = FrameTransforms(transforms=[
                FrameTransform(timestamp=ts, parent_frame_id="map", child_frame_id="ego",
                               translation=Vector3(x=100.0, y=100.0, z=0.0), rotation=q),
                FrameTransform(timestamp=ts, parent_frame_id="ego", child_frame_id="lidar",
                               translation=Vector3(x=1.0, y=0.0, z=1.9), rotation=q)])
            w.add_message(ids["/tf"], t, tf.encode(), t)
            actors = SceneUpdate(entities=[SceneEntity(
                timestamp=ts, frame_id="map", id="veh1",
                metadata=[KeyValuePair(key="class", value="vehicle"), KeyValuePair(key="is_sdv", value="false")],
                cubes=[CubePrimitive(pose=Pose(position=Vector3(x=110.0, y=100.0, z=0.8), orientation=q),
                                     size=Vector3(x=4.5, y=1.8, z=1.5))])])
            w.add_message(ids["/ground_truth/actors"], t, actors.encode(), t)
            tags = {"timestamp_ns": t, "actors": [{"track_id": "veh1", "tags": {"stopped": 1.0, "speed": 0.0}}]}
            w.add_message(ids["/ground_truth/tags"], t, json.dumps(tags).encode(), t)
        w.finish()


def main():
    if sys.argv[1] == "many-frames":
        many_frames(sys.argv[2], sys.argv[3], int(sys.argv[4]))
        return
    if sys.argv[1] == "far-vertex":
        far_vertex(sys.argv[2], sys.argv[3])
        return
    out = sys.argv[1]
    mb = int(sys.argv[2]) if len(sys.argv) > 2 else 400
    os.makedirs(out, exist_ok=True)
    write_clouds(os.path.join(out, "zeros-foxglove.mcap"), "foxglove", mb)
    write_clouds(os.path.join(out, "zeros-ros2.mcap"), "ros2", mb)
    write_declared(os.path.join(out, "declared-1gib.mcap"), 1 << 30)
    write_blob_chunks(os.path.join(out, "at-limit.mcap"), 512 * MIB, 12)
    write_blob_chunks(os.path.join(out, "many-chunks.mcap"), MIB, 20_000)


if __name__ == "__main__":
    main()
