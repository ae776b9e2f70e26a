"""Reads a log that `sdvsearch import av2` wrote, with the Python `mcap` package and
Google's protobuf runtime (decoding from the schemas stored in the file), and prints what
tests/av2.rs checks as JSON: metadata, per-topic counts, every sweep's point count and
first point, every /tf message, every actor frame, and a summary of the map attachment.

usage: read_av2_import.py LOG.mcap
"""
import json
import struct
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

out = {"topics": {}, "sweeps": [], "tf": [], "actors": [], "metadata": {}}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, decoded in reader.iter_decoded_messages():
        out["topics"][channel.topic] = out["topics"].get(channel.topic, 0) + 1
        if channel.topic == "/lidar":
            fields = {fld.name: fld.offset for fld in decoded.fields}
            x, y, z, i = struct.unpack_from("<4f", decoded.data, 0)
            out["sweeps"].append({"time": message.log_time, "frame_id": decoded.frame_id, "fields": fields,
                                  "points": len(decoded.data) // decoded.point_stride, "first": [x, y, z, i]})
        elif channel.topic == "/tf":
            out["tf"].append({"time": message.log_time, "transforms": [
                {"parent": t.parent_frame_id, "child": t.child_frame_id,
                 "translation": [t.translation.x, t.translation.y, t.translation.z],
                 "rotation": [t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w]} for t in decoded.transforms]})
        elif channel.topic == "/ground_truth/actors":
            out["actors"].append({"time": message.log_time, "entities": [
                {"id": e.id, "frame_id": e.frame_id, "metadata": {kv.key: kv.value for kv in e.metadata},
                 "position": [e.cubes[0].pose.position.x, e.cubes[0].pose.position.y, e.cubes[0].pose.position.z],
                 "size": [e.cubes[0].size.x, e.cubes[0].size.y, e.cubes[0].size.z]} for e in decoded.entities]})
    f.seek(0)
    reader = make_reader(f)
    for m in reader.iter_metadata():
        out["metadata"][m.name] = dict(m.metadata)
    for a in reader.iter_attachments():
        if a.name == "hd_map.json":
            m = json.loads(a.data)
            out["map"] = {
                "format": m["format"],
                "source": m["source"],
                "lane_segments": len(m["lane_segments"]),
                "intersection_lanes": sorted(int(k) for k, l in m["lane_segments"].items() if l["is_intersection"]),
                "intersections": [{"arm_count": i["arm_count"], "lanes": i["lane_segment_ids"]} for i in m["intersections"].values()],
                "pedestrian_crossings": len(m["pedestrian_crossings"]),
                "drivable_areas": len(m["drivable_areas"]),
                "absent_layers": m.get("absent_layers", []),
                "lane_2_successors": m["lane_segments"]["2"]["successors"],
                "lane_11_turn": m["lane_segments"]["11"]["turn_direction"],
                "lane_10_centerline": [[p["x"], p["y"]] for p in m["lane_segments"]["10"]["centerline"]],
                "lane_10_width": m["lane_segments"]["10"]["width"],
                "lane_5_marks": [m["lane_segments"]["5"]["left_lane_mark_type"], m["lane_segments"]["5"]["right_lane_mark_type"]],
            }
print(json.dumps(out))
