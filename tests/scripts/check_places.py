"""An independent check of per-place hits: reads an sdvsearch log with the Python `mcap`
packages (ground-truth actors, tags and the HD map, none of it through sdvsearch) and a
search's hits, and finds, for every hit frame, whether one vehicle satisfies every
conjunct of a composition; and, for every frame where one clearly does, whether it is a
hit. Used by tests/search.rs.

usage: check_places.py LOG.mcap HITS.jsonl SPEC.json [HITS.jsonl SPEC.json ...]
(the log is read once for every pair of hits and spec)

SPEC: {"tags": [attribute, ...], "not_tags": [...], "map": "four_way" | "three_way" | null,
       "in_intersection": bool, "region": "front" | "behind" | "around" | "full"}

Prints a line of JSON per pair: {"frames": N, "hit_frames": H, "unsupported": [t_s, ...],
              "clear": C, "missed": [t_s, ...]}. A hit frame is unsupported when no
vehicle, with a tolerance of 1.5 m (a grid cell and a half), satisfies the spec; a frame is clear when
a vehicle satisfies it with a margin of 1.5 m, and missed when such a frame is no hit.
"""
import json
import math
import os
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

log_path, pairs = sys.argv[1], sys.argv[2:]
if not pairs or len(pairs) % 2:
    sys.exit("usage: check_places.py LOG.mcap HITS.jsonl SPEC.json [HITS.jsonl SPEC.json ...]")

actors_by_t, tags_by_t, hd_map, start = {}, {}, None, None
with open(log_path, "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for att in reader.iter_attachments():
        if att.name == "hd_map.json":
            hd_map = json.loads(att.data)
    f.seek(0)
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message in reader.iter_messages(topics=["/ground_truth/tags"]):
        d = json.loads(message.data)
        tags_by_t[d["timestamp_ns"]] = {a["track_id"]: a["tags"] for a in d["actors"]}
    f.seek(0)
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, up in reader.iter_decoded_messages(topics=["/ground_truth/actors"]):
        frame = []
        for e in up.entities:
            c = e.cubes[0]
            q = c.pose.orientation
            yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
            meta = {kv.key: kv.value for kv in e.metadata}
            frame.append({"id": e.id, "x": c.pose.position.x, "y": c.pose.position.y, "yaw": yaw,
                          "len": c.size.x, "wid": c.size.y, "class": meta.get("class"),
                          "sdv": meta.get("is_sdv") == "true"})
        actors_by_t[message.log_time] = frame

times = sorted(actors_by_t)
start = times[0]


def inside(pt, poly):
    x, y = pt
    n, hit = len(poly), False
    for i in range(n):
        (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % n]
        if (y1 > y) != (y2 > y) and x < (x2 - x1) * (y - y1) / (y2 - y1) + x1:
            hit = not hit
    return hit


def edge_distance(pt, poly):
    best = float("inf")
    for i in range(len(poly)):
        (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % len(poly)]
        dx, dy = x2 - x1, y2 - y1
        t = 0.0 if dx == dy == 0 else max(0.0, min(1.0, ((pt[0] - x1) * dx + (pt[1] - y1) * dy) / (dx * dx + dy * dy)))
        best = min(best, math.hypot(pt[0] - x1 - t * dx, pt[1] - y1 - t * dy))
    return best


polys = []
for ix in (hd_map or {}).get("intersections", {}).values():
    polys.append(([(p["x"], p["y"]) for p in ix["polygon"]], ix["arm_count"]))


def in_intersection(pt, margin, arms=None):
    """Inside (margin > 0: by at least margin; margin < 0: within -margin of) a polygon."""
    for poly, n in polys:
        if arms is not None and n != arms:
            continue
        d = edge_distance(pt, poly)
        if inside(pt, poly) and (margin <= 0 or d >= margin):
            return True
        if margin < 0 and d <= -margin:
            return True
    return False


def in_region(p, region, margin):
    """Inside the region by at least `margin` metres (a negative margin: within -margin)."""
    x, y = p
    if region == "front":
        return margin <= x <= 40 - margin and abs(y) <= 10 - margin
    if region == "behind":
        return -40 + margin <= x <= -margin and abs(y) <= 10 - margin
    if region == "around":
        return math.hypot(x, y) <= 20 - margin
    return True


ARMS = {"four_way": 4, "three_way": 3}


def satisfied(spec, t, tolerant):
    """Whether one vehicle at log time t satisfies the spec (tolerant: 1.5 m slack; else a
    1.5 m margin)."""
    frame, tags = actors_by_t[t], tags_by_t.get(t, {})
    sdv = next((a for a in frame if a["sdv"]), None)
    if sdv is None:
        return False
    cs, sn = math.cos(sdv["yaw"]), math.sin(sdv["yaw"])
    margin = -1.5 if tolerant else 1.5
    for a in frame:
        if a["sdv"] or a["class"] != "vehicle":
            continue
        at = tags.get(a["id"], {})
        if any(at.get(k, 0.0) <= 0.5 for k in spec.get("tags", [])):
            continue
        if any(at.get(k, 0.0) > 0.5 for k in spec.get("not_tags", [])):
            continue
        # Points of the box (the centre only, for the strict check).
        if tolerant:
            c, s = math.cos(a["yaw"]), math.sin(a["yaw"])
            pts = [(a["x"] + c * u * a["len"] - s * v * a["wid"], a["y"] + s * u * a["len"] + c * v * a["wid"])
                   for u in (k / 8 - 0.5 for k in range(9)) for v in (k / 4 - 0.5 for k in range(5))]
        else:
            pts = [(a["x"], a["y"])]
        def sdv_frame(p):
            dx, dy = p[0] - sdv["x"], p[1] - sdv["y"]
            return (cs * dx + sn * dy, -sn * dx + cs * dy)
        region = spec.get("region", "full")
        if tolerant:
            ok_region = any(in_region(sdv_frame(p), region, margin) for p in pts)
            arms = ARMS.get(spec.get("map"))
            ok_map = spec.get("map") is None or any(in_intersection(p, margin, arms) for p in pts)
            ok_ix = not spec.get("in_intersection") or any(in_intersection(p, margin) for p in pts)
        else:
            ok_region = all(in_region(sdv_frame(p), region, margin) for p in pts)
            arms = ARMS.get(spec.get("map"))
            ok_map = spec.get("map") is None or all(in_intersection(p, margin, arms) for p in pts)
            ok_ix = not spec.get("in_intersection") or all(in_intersection(p, margin) for p in pts)
        if ok_region and ok_map and ok_ix:
            return True
    return False


def check(hits_path, spec):
    hit = set()
    for line in open(hits_path):
        line = line.strip()
        if not line:
            continue
        h = json.loads(line)
        if os.path.basename(h["path"]) != os.path.basename(log_path):
            continue
        for t in times:
            ms = (t - start) / 1e6
            if h["start_ms"] - 1e-3 <= ms < h["end_ms"] - 1e-3:
                hit.add(t)
    unsupported = [round((t - start) / 1e9, 3) for t in sorted(hit) if not satisfied(spec, t, True)]
    clear = [t for t in times if satisfied(spec, t, False)]
    missed = [round((t - start) / 1e9, 3) for t in clear if t not in hit]
    return {"frames": len(times), "hit_frames": len(hit), "unsupported": unsupported,
            "clear": len(clear), "missed": missed}


for hits_path, spec_path in zip(pairs[0::2], pairs[1::2]):
    print(json.dumps(check(hits_path, json.load(open(spec_path)))))
