"""Turns an sdvsearch log into what a ROS 2 recorder writes, with the Python `mcap` and
`mcap-ros2-support` packages (writers that are not ours): `sensor_msgs/msg/PointCloud2` on
/velodyne_points in frame `velodyne` (x, y, z, intensity as f32 and a u16 ring, 18-byte
points), `tf2_msgs/msg/TFMessage` on /tf (map -> odom and odom -> base_link at each pose)
and /tf_static (base_link -> velodyne, once), header stamps at sensor time and log times
5 ms later. No map, no metadata record, no ground truth: a recording from outside.

usage: ros2_recording.py SRC.mcap OUT.mcap [--seconds S] [--drop FIRST LAST] [--no-tf-static] [--odometry]

--seconds S         keep the first S seconds of the source log

--drop FIRST LAST   leave out the sweeps with index FIRST..=LAST (a dropped-sweep recording)
--no-tf-static      do not record /tf_static (the LiDAR's mounting is then unknown)
--odometry          record odom -> base_link as nav_msgs/msg/Odometry on /odom, not on /tf
"""
import struct
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_ros2.writer import Writer

HEADER = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec"""

POINTCLOUD2 = """std_msgs/Header header
uint32 height
uint32 width
PointField[] fields
bool is_bigendian
uint32 point_step
uint32 row_step
uint8[] data
bool is_dense
""" + HEADER + """
================================================================================
MSG: sensor_msgs/PointField
uint8 INT8=1
uint8 UINT8=2
uint8 INT16=3
uint8 UINT16=4
uint8 INT32=5
uint8 UINT32=6
uint8 FLOAT32=7
uint8 FLOAT64=8
string name
uint32 offset
uint8 datatype
uint32 count"""

QUATERNION = """================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1"""

VECTOR3 = """================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z"""

TRANSFORM = """================================================================================
MSG: geometry_msgs/Transform
Vector3 translation
Quaternion rotation
""" + VECTOR3 + "\n" + QUATERNION

TFMESSAGE = """geometry_msgs/TransformStamped[] transforms
================================================================================
MSG: geometry_msgs/TransformStamped
std_msgs/Header header
string child_frame_id
Transform transform
""" + HEADER + "\n" + TRANSFORM

ODOMETRY = """std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
""" + HEADER + """
================================================================================
MSG: geometry_msgs/PoseWithCovariance
Pose pose
float64[36] covariance
================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
""" + QUATERNION + """
================================================================================
MSG: geometry_msgs/TwistWithCovariance
Twist twist
float64[36] covariance
================================================================================
MSG: geometry_msgs/Twist
Vector3 linear
Vector3 angular
""" + VECTOR3

args = sys.argv[1:]
src, out = args[0], args[1]
drop = range(0)
if "--drop" in args:
    i = args.index("--drop")
    drop = range(int(args[i + 1]), int(args[i + 2]) + 1)
# The last --seconds given wins.
seconds = float(args[len(args) - 1 - args[::-1].index("--seconds") + 1]) if "--seconds" in args else None
with_static = "--no-tf-static" not in args
odometry = "--odometry" in args

# The map -> odom offset a real localizer publishes (odom starts where the SDV started).
ODOM = {"x": 0.0, "y": 0.0}


def stamp(ns):
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def transform(ns, parent, child, t, q):
    return {
        "header": {"stamp": stamp(ns), "frame_id": parent},
        "child_frame_id": child,
        "transform": {"translation": {"x": t[0], "y": t[1], "z": t[2]},
                      "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}},
    }


poses, mounting, clouds = [], None, []
with open(src, "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, m in reader.iter_decoded_messages(topics=["/tf", "/lidar"]):
        if schema.name == "foxglove.FrameTransforms":
            for t in m.transforms:
                ns = t.timestamp.seconds * 1_000_000_000 + t.timestamp.nanos
                tr, q = t.translation, t.rotation
                if (t.parent_frame_id, t.child_frame_id) == ("map", "ego"):
                    poses.append((ns, (tr.x, tr.y, tr.z), (q.x, q.y, q.z, q.w)))
                elif (t.parent_frame_id, t.child_frame_id) == ("ego", "lidar"):
                    mounting = ((tr.x, tr.y, tr.z), (q.x, q.y, q.z, q.w))
        elif schema.name == "foxglove.PointCloud":
            ns = m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos
            # The cloud's own layout (read from its fields) as one struct format.
            names = {f.offset: f.name for f in m.fields if f.name in ("x", "y", "z", "intensity")}
            fmt, at, order = "<", 0, []
            for off in sorted(names):
                fmt += f"{off - at}x" if off > at else ""
                fmt += "f"
                at = off + 4
                order.append(names[off])
            fmt += f"{m.point_stride - at}x" if m.point_stride > at else ""
            pts = []
            for k, vals in enumerate(struct.iter_unpack(fmt, m.data)):
                p = dict(zip(order, vals))
                pts.append((p["x"], p["y"], p["z"], p.get("intensity", 0.0), k % 32))
            clouds.append((ns, pts))
assert poses and mounting and clouds, "the source log has poses, a mounting and sweeps"
if seconds is not None:
    end = poses[0][0] + int(seconds * 1e9)
    poses = [p for p in poses if p[0] < end]
    clouds = [c for c in clouds if c[0] < end]
ODOM["x"], ODOM["y"] = poses[0][1][0], poses[0][1][1]

with open(out, "wb") as f:
    w = Writer(f)
    pc2 = w.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2)
    tfm = w.register_msgdef("tf2_msgs/msg/TFMessage", TFMESSAGE)
    odo = w.register_msgdef("nav_msgs/msg/Odometry", ODOMETRY) if odometry else None
    LATENCY = 5_000_000
    first = poses[0][0]
    if with_static:
        w.write_message("/tf_static", tfm, {"transforms": [
            transform(first, "base_link", "velodyne", mounting[0], mounting[1])]}, log_time=first, publish_time=first)
    events = [(ns, "pose", (t, q)) for ns, t, q in poses]
    events += [(ns, "cloud", (i, pts)) for i, (ns, pts) in enumerate(clouds)]
    for ns, kind, body in sorted(events, key=lambda e: (e[0], e[1])):
        if kind == "pose":
            t, q = body
            odom_t = (t[0] - ODOM["x"], t[1] - ODOM["y"], t[2])
            map_odom = transform(ns, "map", "odom", (ODOM["x"], ODOM["y"], 0.0), (0.0, 0.0, 0.0, 1.0))
            if odometry:
                w.write_message("/tf", tfm, {"transforms": [map_odom]}, log_time=ns + LATENCY, publish_time=ns + LATENCY)
                w.write_message("/odom", odo, {
                    "header": {"stamp": stamp(ns), "frame_id": "odom"}, "child_frame_id": "base_link",
                    "pose": {"pose": {"position": {"x": odom_t[0], "y": odom_t[1], "z": odom_t[2]},
                                      "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}},
                             "covariance": [0.0] * 36},
                    "twist": {"twist": {"linear": {"x": 0.0, "y": 0.0, "z": 0.0},
                                        "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}, "covariance": [0.0] * 36},
                }, log_time=ns + LATENCY, publish_time=ns + LATENCY)
            else:
                w.write_message("/tf", tfm, {"transforms": [
                    map_odom, transform(ns, "odom", "base_link", odom_t, q)]},
                    log_time=ns + LATENCY, publish_time=ns + LATENCY)
        else:
            i, pts = body
            if i in drop:
                continue
            point = struct.Struct("<ffffH")
            data = bytearray(point.size * len(pts))
            for k, p in enumerate(pts):
                point.pack_into(data, k * point.size, *p)
            data = bytes(data)
            fields = [{"name": n, "offset": o, "datatype": dt, "count": 1}
                      for n, o, dt in [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4)]]
            w.write_message("/velodyne_points", pc2, {
                "header": {"stamp": stamp(ns), "frame_id": "velodyne"}, "height": 1, "width": len(pts),
                "fields": fields, "is_bigendian": False, "point_step": 18, "row_step": 18 * len(pts),
                "data": data, "is_dense": True,
            }, log_time=ns + LATENCY, publish_time=ns + LATENCY)
    w.finish()
print(f"{len(clouds) - len([i for i in range(len(clouds)) if i in drop])} sweeps, {len(poses)} poses")
