"""Writes a small Argoverse 2 sensor-dataset log in the layout and schema av2-api documents
(feather tables written by pyarrow, the vector map JSON), for tests/av2.rs.

The SDV drives north at 10 m/s from (100, 200) in the city frame; a car 10 m ahead (in the
ego frame) pulls away at 5 m/s relative; a pedestrian stands 5 m to the left; a bollard
and a parked bicycle stand by. Sweeps are at 10 Hz with points in the ego frame. The map
is a T junction centred at (100, 230): roads west, east and south, with one crossing and
one drivable area, and a successor outside the local map (lane 999).

usage: write_av2_log.py OUT_DIR [--sweeps N] [--points N] [--bad KIND]
  KIND: missing-column (a sweep without `y`), truncated (a sweep cut short),
        no-calibration (no calibration/ directory), wrong-dtype (poses' `tx_m` as strings)
"""
import argparse
import json
import math
import os

import random
import pyarrow as pa
import pyarrow.feather as feather

T0 = 315968112400000000
STEP = 100_000_000


def ego_pose(t_ns):
    s = (t_ns - T0) / 1e9
    return (100.0, 200.0 + 10.0 * s, 0.0)


def quat_wxyz(yaw):
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--sweeps", type=int, default=5)
    ap.add_argument("--points", type=int, default=400)
    ap.add_argument("--bad", default="")
    a = ap.parse_args()
    log = a.out
    os.makedirs(os.path.join(log, "sensors", "lidar"), exist_ok=True)
    os.makedirs(os.path.join(log, "map"), exist_ok=True)
    times = [T0 + k * STEP for k in range(a.sweeps)]

    # Ego poses at 20 Hz (AV2's poses are denser than its sweeps), heading north.
    pose_times = [T0 + k * STEP // 2 for k in range(2 * a.sweeps - 1)]
    qw, qx, qy, qz = quat_wxyz(math.pi / 2)
    tx = [ego_pose(t)[0] for t in pose_times]
    poses = {
        "timestamp_ns": pa.array(pose_times, pa.int64()),
        "qw": pa.array([qw] * len(pose_times), pa.float64()),
        "qx": pa.array([qx] * len(pose_times), pa.float64()),
        "qy": pa.array([qy] * len(pose_times), pa.float64()),
        "qz": pa.array([qz] * len(pose_times), pa.float64()),
        "tx_m": pa.array([str(v) for v in tx]) if a.bad == "wrong-dtype" else pa.array(tx, pa.float64()),
        "ty_m": pa.array([ego_pose(t)[1] for t in pose_times], pa.float64()),
        "tz_m": pa.array([ego_pose(t)[2] for t in pose_times], pa.float64()),
    }
    feather.write_feather(pa.table(poses), os.path.join(log, "city_SE3_egovehicle.feather"), compression="uncompressed")

    if a.bad != "no-calibration":
        os.makedirs(os.path.join(log, "calibration"), exist_ok=True)
        # up_lidar: 1.35 m ahead of the ego origin, 1.64 m up, not rotated; down_lidar
        # upside down; one camera row as in the real files.
        calib = pa.table({
            "sensor_name": ["ring_front_center", "up_lidar", "down_lidar"],
            "qw": [0.502809, 1.0, 0.0], "qx": [-0.499689, 0.0, -0.994497],
            "qy": [0.500147, 0.0, 0.104767], "qz": [-0.497340, 0.0, 0.0],
            "tx_m": [1.631216, 1.35, 1.355162], "ty_m": [0.0, 0.0, 0.000133], "tz_m": [1.43278, 1.64, 1.565252],
        })
        feather.write_feather(calib, os.path.join(log, "calibration", "egovehicle_SE3_sensor.feather"))

    # Sweeps: the first point of each is (5, 0, 0) in the ego frame (exact in float16), then
    # a ring of returns; LZ4-compressed as the real files are.
    rng = random.Random(7)
    for k, t in enumerate(times):
        n = a.points
        ang = [rng.uniform(0, 2 * math.pi) for _ in range(n)]
        r = [rng.uniform(3, 60) for _ in range(n)]
        x = [ri * math.cos(ai) for ri, ai in zip(r, ang)]
        y = [ri * math.sin(ai) for ri, ai in zip(r, ang)]
        z = [rng.uniform(-1.8, 2.0) for _ in range(n)]
        x[0], y[0], z[0] = 5.0, 0.0, 0.0
        cols = {
            "x": pa.array(x, pa.float16()),
            "y": pa.array(y, pa.float16()),
            "z": pa.array(z, pa.float16()),
            "intensity": pa.array([51] * n, pa.uint8()),
            "laser_number": pa.array([i % 64 for i in range(n)], pa.uint8()),
            "offset_ns": pa.array([i * 99_000_000 // max(n - 1, 1) for i in range(n)], pa.uint32()),
        }
        if a.bad == "missing-column" and k == 1:
            del cols["y"]
        path = os.path.join(log, "sensors", "lidar", f"{t}.feather")
        feather.write_feather(pa.table(cols), path, compression="lz4")
        if a.bad == "truncated" and k == 2:
            size = os.path.getsize(path)
            with open(path, "r+b") as f:
                f.truncate(size // 2)

    # Annotations in the ego frame, ZSTD-compressed.
    rows = []
    for k, t in enumerate(times):
        rows.append(("car-1", "REGULAR_VEHICLE", 10.0 + 0.5 * k, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0))
        rows.append(("ped-1", "PEDESTRIAN", 0.0, 5.0 - 1.0 * k, 0.9, 0.6, 0.6, 1.8, 0.0))
        rows.append(("bollard-1", "BOLLARD", 3.0, -4.0, 0.5, 0.3, 0.3, 1.0, 0.0))
        rows.append(("bike-1", "BICYCLE", 6.0, -5.0, 0.5, 1.8, 0.6, 1.1, 0.0))
    ann = {
        "timestamp_ns": pa.array([t for t in times for _ in range(4)], pa.int64()),
        "track_uuid": [r[0] for r in rows],
        "category": [r[1] for r in rows],
        "length_m": pa.array([r[5] for r in rows], pa.float32()),
        "width_m": pa.array([r[6] for r in rows], pa.float32()),
        "height_m": pa.array([r[7] for r in rows], pa.float32()),
        "qw": pa.array([1.0] * len(rows), pa.float32()),
        "qx": pa.array([0.0] * len(rows), pa.float32()),
        "qy": pa.array([0.0] * len(rows), pa.float32()),
        "qz": pa.array([0.0] * len(rows), pa.float32()),
        "tx_m": pa.array([r[2] for r in rows], pa.float32()),
        "ty_m": pa.array([r[3] for r in rows], pa.float32()),
        "tz_m": pa.array([r[4] for r in rows], pa.float32()),
        "num_interior_pts": pa.array([20] * len(rows), pa.uint32()),
    }
    feather.write_feather(pa.table(ann), os.path.join(log, "annotations.feather"), compression="zstd")

    # The vector map: a T junction at (100, 230).
    cx, cy = 100.0, 230.0

    def pts(line, off=(0.0, 0.0)):
        return [{"x": cx + x + off[0], "y": cy + y + off[1], "z": 0.0} for x, y in line]

    def lane(lid, line, normal, inter, pred, succ, marks=("SOLID_WHITE", "DASHED_WHITE")):
        nx, ny = normal
        return {
            "id": lid, "is_intersection": inter, "lane_type": "VEHICLE",
            "left_lane_boundary": pts(line, (1.5 * nx, 1.5 * ny)),
            "right_lane_boundary": pts(line, (-1.5 * nx, -1.5 * ny)),
            "left_lane_mark_type": marks[0], "right_lane_mark_type": marks[1],
            "predecessors": pred, "successors": succ,
            "left_neighbor_id": None, "right_neighbor_id": None,
        }

    lanes = [
        lane(1, [(-40, -1.5), (-10, -1.5)], (0, 1), False, [], [10, 11]),
        lane(2, [(10, 1.5), (40, 1.5)], (0, 1), False, [10, 12], [999]),
        lane(3, [(40, -1.5), (10, -1.5)], (0, -1), False, [], []),
        lane(4, [(1.5, -40), (1.5, -10)], (-1, 0), False, [], [12]),
        lane(5, [(-1.5, -10), (-1.5, -40)], (1, 0), False, [11], [], ("DOUBLE_SOLID_YELLOW", "NONE")),
        lane(10, [(-10, -1.5), (10, 1.5)], (0, 1), True, [1], [2]),
        lane(11, [(-10, -1.5), (-5, -3), (-1.5, -10)], (0.5, 0.5), True, [1], [5]),
        lane(12, [(1.5, -10), (3, -5), (10, 1.5)], (-0.5, 0.5), True, [4], [2]),
    ]
    vector_map = {
        "lane_segments": {str(l["id"]): l for l in lanes},
        "pedestrian_crossings": {"7": {"id": 7, "edge1": pts([(-3, -12), (3, -12)]), "edge2": pts([(-3, -15), (3, -15)])}},
        "drivable_areas": {"8": {"id": 8, "area_boundary": pts([(-40, -4), (40, -4), (40, 4), (-40, 4)])}},
    }
    name = os.path.basename(os.path.normpath(log))
    with open(os.path.join(log, "map", f"log_map_archive_{name}____PIT_city_31785.json"), "w") as f:
        json.dump(vector_map, f)


main()
