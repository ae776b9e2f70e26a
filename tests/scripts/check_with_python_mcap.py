"""Reads an sdvsearch log with the Python `mcap` package and Google's protobuf runtime,
decoding every protobuf message from the schema stored in the file (readers that are not
ours), and prints what it found as JSON: per-topic counts and schemas, attachments,
metadata, and details of the first point cloud, transform and scene update. Used by
tests/log_format.rs.

usage: check_with_python_mcap.py LOG.mcap
"""
import json
import sys

from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


class JsonDecoderFactory(McapDecoderFactory):
    def decoder_for(self, message_encoding, schema):
        if message_encoding == "json":
            return lambda data: json.loads(data)
        return None


path = sys.argv[1]
out = {"topics": {}, "attachments": [], "metadata": {}}
with open(path, "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
    for schema, channel, message, decoded in reader.iter_decoded_messages():
        t = out["topics"].setdefault(channel.topic, {"schema": schema.name, "encoding": channel.message_encoding, "count": 0})
        t["count"] += 1
        if channel.topic == "/lidar" and "cloud" not in out:
            out["cloud"] = {
                "frame_id": decoded.frame_id,
                "fields": [(fld.name, fld.offset, fld.type) for fld in decoded.fields],
                "points": len(decoded.data) // decoded.point_stride,
                "stamp_ns": decoded.timestamp.seconds * 1_000_000_000 + decoded.timestamp.nanos,
                "log_time": message.log_time,
            }
        if channel.topic == "/tf" and "tf" not in out:
            out["tf"] = [(t.parent_frame_id, t.child_frame_id, t.translation.x, t.translation.y) for t in decoded.transforms]
        if channel.topic == "/ground_truth/actors" and "actors" not in out:
            e = decoded.entities[0]
            out["actors"] = {"id": e.id, "size": [e.cubes[0].size.x, e.cubes[0].size.y, e.cubes[0].size.z],
                             "metadata": {kv.key: kv.value for kv in e.metadata}}
        if channel.topic == "/ground_truth/tags" and "tags" not in out:
            out["tags"] = decoded
        if schema.name == "foxglove.Grid":
            g = out.setdefault("grids", {}).setdefault(channel.topic, {
                "frame_id": decoded.frame_id, "column_count": decoded.column_count,
                "cell_size": [decoded.cell_size.x, decoded.cell_size.y],
                "origin": [decoded.pose.position.x, decoded.pose.position.y],
                "row_stride": decoded.row_stride, "cell_stride": decoded.cell_stride,
                "fields": [(fld.name, fld.offset, fld.type) for fld in decoded.fields],
                "bytes": len(decoded.data), "log_times": [], "max": 0.0})
            g["log_times"].append(message.log_time)
            import struct
            values = struct.unpack("<%df" % (len(decoded.data) // 4), decoded.data)
            g["max"] = max(g["max"], max(values) if values else 0.0)
        if channel.topic == "/sdvsearch/hit_place":
            hp = out.setdefault("hit_place", {"schema": schema.name, "count": 0, "entities": []})
            hp["count"] += 1
            for e in decoded.entities:
                hp["entities"].append({"id": e.id, "frame_id": e.frame_id, "log_time": message.log_time,
                                       "x": e.cubes[0].pose.position.x, "y": e.cubes[0].pose.position.y,
                                       "metadata": {kv.key: kv.value for kv in e.metadata}})
        if schema.name == "foxglove.Log":
            out.setdefault("notes", []).append({"topic": channel.topic, "log_time": message.log_time, "message": decoded.message})
    for a in reader.iter_attachments():
        out["attachments"].append({"name": a.name, "media_type": a.media_type, "bytes": len(a.data)})
    for m in reader.iter_metadata():
        out["metadata"][m.name] = dict(m.metadata)
print(json.dumps(out))
