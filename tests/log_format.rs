//! The MCAP log format: round trips through our writer and reader, logs from writers that
//! are not ours (the Foxglove Python SDK, real ROS 2 PointCloud2 recordings), and bad files.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use sdvsearch::geom::{Point, Pose3};
use sdvsearch::log::map::{Intersection, MAP_FORMAT};
use sdvsearch::log::read::{read_log, read_log_detailed, ReadOptions};
use sdvsearch::log::write::{write_log, Compression, WriteOptions};
use sdvsearch::log::*;

const START: u64 = 1_700_000_000_000_000_000;

fn small_map() -> HdMap {
    let mut map = HdMap::new("handmade");
    let square =
        |c: f64| vec![Point::new(c - 5.0, -5.0), Point::new(c + 5.0, -5.0), Point::new(c + 5.0, 5.0)];
    map.intersections.insert(
        1,
        Intersection {
            id: 1,
            polygon: square(0.0),
            arm_count: 4,
            has_traffic_light: true,
            lane_segment_ids: vec![],
        },
    );
    map.intersections.insert(
        2,
        Intersection {
            id: 2,
            polygon: square(50.0),
            arm_count: 3,
            has_traffic_light: false,
            lane_segment_ids: vec![],
        },
    );
    map
}

fn sample_log(sweeps: usize) -> Log {
    let mut log = Log {
        meta: LogMeta {
            log_id: "test-log".into(),
            simulator: "sumo".into(),
            simulator_version: "1.28.0".into(),
            network: "grid-v0".into(),
            seed: 42,
            split: "train".into(),
            start_time: START,
            duration: (sweeps as u64).saturating_sub(1) * 100_000_000,
        },
        map: Some(small_map()),
        ego_from_lidar: Pose3::from_xyz_yaw(1.0, 0.0, 1.9, 0.0),
        ..Log::default()
    };
    for i in 0..sweeps {
        let t = START + i as u64 * 100_000_000;
        let points: Vec<[f32; 3]> =
            (0..500).map(|k| [k as f32 * 0.1, i as f32, -(k as f32) * 0.01]).collect();
        let intensity = Some((0..500).map(|k| (k % 100) as f32 / 100.0).collect());
        log.sweeps.push(Sweep { time: t, points, intensity });
        log.ego_poses
            .push(EgoPose { time: t, map_from_ego: Pose3::from_xyz_yaw(i as f64, 2.0, 0.0, 0.1 * i as f64) });
        log.actors.push(ActorFrame {
            time: t,
            actors: vec![ActorState {
                track_id: "veh.7".into(),
                class: ActorClass::Vehicle,
                x: 10.0 + i as f64,
                y: -3.0,
                z: 0.75,
                yaw: 0.5,
                size: [4.5, 1.8, 1.5],
                velocity: [10.0, -0.25],
                is_sdv: false,
            }],
        });
        let mut tags = BTreeMap::new();
        tags.insert("speed".to_string(), 10.0);
        tags.insert("braking".to_string(), (i % 2) as f32);
        log.tags
            .push(TagFrame { timestamp_ns: t, actors: vec![ActorTags { track_id: "veh.7".into(), tags }] });
    }
    log
}

fn assert_logs_match(a: &Log, b: &Log) {
    assert_eq!(a.meta, b.meta);
    assert_eq!(a.map, b.map);
    assert_eq!(a.sweeps, b.sweeps);
    assert_eq!(a.tags, b.tags);
    assert_eq!(a.ego_poses.len(), b.ego_poses.len());
    for (p, q) in a.ego_poses.iter().zip(&b.ego_poses) {
        assert_eq!(p.time, q.time);
        assert!((p.map_from_ego.translation[0] - q.map_from_ego.translation[0]).abs() < 1e-9);
        assert!((p.map_from_ego.yaw() - q.map_from_ego.yaw()).abs() < 1e-9);
    }
    assert_eq!(a.actors.len(), b.actors.len());
    for (f, g) in a.actors.iter().zip(&b.actors) {
        assert_eq!(f.time, g.time);
        for (x, y) in f.actors.iter().zip(&g.actors) {
            assert_eq!(x.track_id, y.track_id);
            assert_eq!(x.class, y.class);
            assert!((x.x - y.x).abs() < 1e-9 && (x.y - y.y).abs() < 1e-9);
            assert!((x.yaw - y.yaw).abs() < 1e-9);
            assert_eq!(x.size, y.size);
            assert!((x.velocity[0] - y.velocity[0]).abs() < 1e-3);
        }
    }
    assert!((a.ego_from_lidar.translation[2] - b.ego_from_lidar.translation[2]).abs() < 1e-12);
}

fn write(dir: &Path, name: &str, log: &Log, options: &WriteOptions) -> PathBuf {
    let path = dir.join(name);
    write_log(&path, log, options).unwrap();
    path
}

#[test]
fn round_trip_every_compression_with_and_without_summary() {
    let dir = tempfile::tempdir().unwrap();
    let log = sample_log(12);
    for compression in [Compression::Zstd, Compression::Lz4, Compression::None] {
        for (summary, chunked) in [(true, true), (false, true), (false, false)] {
            let options = WriteOptions {
                compression,
                summary,
                chunked,
                chunk_size: 64 << 10,
                ..WriteOptions::default()
            };
            let path =
                write(dir.path(), &format!("{compression:?}-{summary}-{chunked}.mcap"), &log, &options);
            let back = read_log_detailed(&path, &ReadOptions::default()).unwrap();
            assert_logs_match(&log, &back.log);
            let lidar = back.topics.iter().find(|t| t.topic == "/lidar").unwrap();
            assert_eq!(lidar.messages, 12);
            assert_eq!(lidar.schema, "foxglove.PointCloud");
            assert!((lidar.rate_hz().unwrap() - 10.0).abs() < 1e-6);
        }
    }
    // No partial file is left beside the log.
    assert!(std::fs::read_dir(dir.path()).unwrap().all(|e| !e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .ends_with(".partial")));
}

#[test]
fn reading_without_lidar_skips_sweeps_only() {
    let dir = tempfile::tempdir().unwrap();
    let log = sample_log(5);
    let path = write(dir.path(), "a.mcap", &log, &WriteOptions::default());
    let back = read_log(&path, &ReadOptions::without_lidar()).unwrap();
    assert!(back.sweeps.is_empty());
    assert_eq!(back.actors.len(), 5);
    assert_eq!(back.tags, log.tags);
}

#[test]
fn truncated_logs_give_one_line_errors_at_every_cut() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(
        dir.path(),
        "full.mcap",
        &sample_log(6),
        &WriteOptions { chunk_size: 16 << 10, ..Default::default() },
    );
    let bytes = std::fs::read(&path).unwrap();
    let cut_path = dir.path().join("cut.mcap");
    let step = (bytes.len() / 97).max(1);
    for cut in (0..bytes.len() - 1).step_by(step) {
        std::fs::write(&cut_path, &bytes[..cut]).unwrap();
        let err = read_log(&cut_path, &ReadOptions::default()).expect_err("a truncated log must not read");
        let msg = err.to_string();
        assert!(msg.starts_with(&cut_path.display().to_string()), "{msg}");
        assert!(!msg.contains('\n'), "{msg}");
        assert!(
            msg.contains("truncated") || msg.contains("magic") || msg.contains("corrupt"),
            "cut {cut}: {msg}"
        );
    }
}

#[test]
fn corrupted_bytes_are_reported_not_panicked_on() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(
        dir.path(),
        "full.mcap",
        &sample_log(6),
        &WriteOptions { chunk_size: 16 << 10, ..Default::default() },
    );
    let bytes = std::fs::read(&path).unwrap();
    let bad_path = dir.path().join("bad.mcap");
    let mut errors = 0;
    for i in (8..bytes.len() - 8).step_by(bytes.len() / 50) {
        let mut bad = bytes.clone();
        for b in &mut bad[i..i + 4] {
            *b ^= 0xA5;
        }
        std::fs::write(&bad_path, &bad).unwrap();
        if let Err(e) = read_log(&bad_path, &ReadOptions::default()) {
            assert!(e.to_string().contains("bad.mcap"));
            errors += 1;
        }
    }
    // Chunk CRCs catch flips inside chunks; most flips must be detected.
    assert!(errors > 25, "only {errors} of 50 corruptions detected");
}

#[test]
fn a_huge_record_length_is_refused_before_allocating() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "full.mcap", &sample_log(3), &WriteOptions::default());
    let options = ReadOptions { record_length_limit: 1024, ..ReadOptions::default() };
    let err = read_log(&path, &options).unwrap_err().to_string();
    assert!(err.contains("exceeds limit"), "{err}");
}

#[test]
fn missing_lidar_and_bad_map_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let mut log = sample_log(2);
    log.sweeps.clear();
    let path = write(dir.path(), "nolidar.mcap", &log, &WriteOptions::default());
    // The channel exists but has no messages: that is an empty log, not an error...
    assert!(read_log(&path, &ReadOptions::default()).unwrap().sweeps.is_empty());
    // ...whereas a topic that does not exist is.
    let options = ReadOptions { lidar_topic: Some("/velodyne_points".into()), ..ReadOptions::default() };
    let err = read_log(&path, &options).unwrap_err().to_string();
    assert!(err.contains("no topic /velodyne_points") && err.contains("/lidar"), "{err}");

    // A map attachment that is not our map format.
    let mut log = sample_log(2);
    log.map.as_mut().unwrap().format = "lanelet2".into();
    let path = write(dir.path(), "badmap.mcap", &log, &WriteOptions::default());
    let err = read_log(&path, &ReadOptions::default()).unwrap_err().to_string();
    assert!(err.contains("map attachment does not parse") && err.contains(MAP_FORMAT), "{err}");

    // Not an MCAP file at all.
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"this is not an mcap file, just text").unwrap();
    let err = read_log(&junk, &ReadOptions::default()).unwrap_err().to_string();
    assert!(err.contains("junk.mcap") && err.contains("magic"), "{err}");
}

fn real_pointcloud2() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/real-lidar-pointcloud2.mcap")
}

#[test]
fn real_ros2_pointcloud2_sweeps_read_with_their_own_field_layouts() {
    let path = real_pointcloud2();
    for (topic, points, has_intensity) in
        [("/vlp16/points", 14_831, true), ("/xt32/points", 63_021, false), ("/qt128/points", 73_560, false)]
    {
        let options = ReadOptions { lidar_topic: Some(topic.into()), ..ReadOptions::default() };
        let read = read_log_detailed(&path, &options).unwrap();
        assert_eq!(read.lidar_topic.as_deref(), Some(topic));
        assert_eq!(read.log.sweeps.len(), 1, "{topic}");
        let sweep = &read.log.sweeps[0];
        // Real drivers may mark missing returns with NaN; those are dropped.
        assert!(
            sweep.points.len() <= points && sweep.points.len() > points * 9 / 10,
            "{topic}: {}",
            sweep.points.len()
        );
        assert_eq!(sweep.intensity.is_some(), has_intensity, "{topic}");
        // Indoor scenes: every point within 30 m of the sensor, and not all at the origin.
        let far = sweep
            .points
            .iter()
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
            .fold(0.0f32, f32::max);
        assert!(far > 1.0 && far < 30.0, "{topic}: farthest point {far}");
        if let Some(i) = &sweep.intensity {
            assert!(i.iter().all(|v| (0.0..=1.0).contains(v)));
            assert!(i.iter().any(|v| *v > 0.0));
        }
    }
    // Without a configured topic there is no `/lidar`, and three candidates.
    let err = read_log(&path, &ReadOptions::default());
    assert!(err.is_ok(), "the first point-cloud channel is taken when there is no /lidar");
}

/// Runs the Foxglove Python SDK (an MCAP writer that is not ours) to write a log in our
/// format, then reads it back.
#[test]
fn log_written_by_the_foxglove_python_sdk_reads_correctly() {
    let dir = tempfile::tempdir().unwrap();
    let map_path = dir.path().join("map.json");
    std::fs::write(&map_path, small_map().to_json()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scripts/write_foxglove_sdk_log.py");
    for compression in ["zstd", "lz4", "none"] {
        let out = dir.path().join(format!("sdk-{compression}.mcap"));
        let status = Command::new("python3")
            .arg(&script)
            .arg(&out)
            .arg(&map_path)
            .arg(compression)
            .status()
            .expect("python3 must be installed (scripts/install-deps.sh)");
        assert!(status.success(), "the foxglove-sdk writer failed; run scripts/install-deps.sh");
        let log = read_log(&out, &ReadOptions::default()).unwrap();
        assert_eq!(log.meta.log_id, "foxglove-sdk-log");
        assert_eq!(log.meta.seed, 7);
        assert_eq!(log.map, Some(small_map()));
        assert_eq!(log.sweeps.len(), 10);
        for (i, s) in log.sweeps.iter().enumerate() {
            assert_eq!(s.time, START + i as u64 * 100_000_000);
            assert_eq!(s.points.len(), 11);
            assert_eq!(s.points[3], [i as f32 + 3.0, -3.0, 1.5]);
            assert!((s.intensity.as_ref().unwrap()[3] - 0.3).abs() < 1e-6);
        }
        assert_eq!(log.ego_poses.len(), 10);
        assert_eq!(log.ego_poses[4].map_from_ego.translation, [8.0, 1.0, 0.0]);
        assert_eq!(log.ego_from_lidar.translation, [1.0, 0.0, 1.9]);
        let car = &log.actors[2].actors[0];
        assert_eq!((car.track_id.as_str(), car.class), ("car-1", ActorClass::Vehicle));
        assert!((car.x - 10.7).abs() < 1e-9 && (car.velocity[0] - 3.5).abs() < 1e-9);
        assert_eq!(car.size, [4.5, 1.8, 1.6]);
        assert_eq!(log.tags.len(), 10);
        assert_eq!(log.tags[0].actors[0].tags["speed"], 3.5);
    }
}

/// Our logs read with the Python `mcap` package and Google's protobuf runtime, decoding each
/// message from the schema stored in the file: what Foxglove itself relies on.
#[test]
fn our_logs_read_correctly_with_an_independent_reader() {
    let dir = tempfile::tempdir().unwrap();
    let log = sample_log(7);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scripts/check_with_python_mcap.py");
    for compression in [Compression::Zstd, Compression::Lz4, Compression::None] {
        let path = write(
            dir.path(),
            &format!("{compression:?}.mcap"),
            &log,
            &WriteOptions { compression, ..Default::default() },
        );
        let out = Command::new("python3").arg(&script).arg(&path).output().expect("python3 runs");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        for (topic, schema) in [
            ("/lidar", "foxglove.PointCloud"),
            ("/tf", "foxglove.FrameTransforms"),
            ("/ground_truth/actors", "foxglove.SceneUpdate"),
            ("/ground_truth/tags", "sdvsearch.GroundTruthTags"),
        ] {
            assert_eq!(v["topics"][topic]["schema"], schema, "{v}");
            assert_eq!(v["topics"][topic]["count"], 7, "{v}");
        }
        let cloud = &v["cloud"];
        assert_eq!(cloud["frame_id"], "lidar");
        assert_eq!(cloud["points"], 500);
        assert_eq!(cloud["stamp_ns"], cloud["log_time"]);
        assert_eq!(
            cloud["fields"],
            serde_json::json!([["x", 0, 7], ["y", 4, 7], ["z", 8, 7], ["intensity", 12, 7]])
        );
        assert_eq!(v["tf"][0], serde_json::json!(["map", "ego", 0.0, 2.0]));
        assert_eq!(v["tf"][1], serde_json::json!(["ego", "lidar", 1.0, 0.0]));
        assert_eq!(v["actors"]["id"], "veh.7");
        assert_eq!(v["actors"]["size"], serde_json::json!([4.5, 1.8, 1.5]));
        assert_eq!(v["actors"]["metadata"]["class"], "vehicle");
        assert_eq!(v["tags"]["actors"][0]["tags"]["speed"], 10.0);
        assert_eq!(v["attachments"][0]["name"], "hd_map.json");
        assert_eq!(v["metadata"]["sdvsearch.log"]["log_id"], "test-log");
        assert_eq!(v["metadata"]["sdvsearch.log"]["seed"], "42");
    }
}

/// Point clouds are decoded on other threads while the reader goes on; with many bad ones,
/// the error is still the first in the file, at its position.
#[test]
fn the_first_bad_point_cloud_in_the_file_is_the_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad-clouds.mcap");
    {
        let mut w =
            mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&path).unwrap())).unwrap();
        let schema = w.add_schema("foxglove.PointCloud", "protobuf", b"").unwrap();
        let channel = w.add_channel(schema, "/lidar", "protobuf", &Default::default()).unwrap();
        for i in 0..64u32 {
            // Not a protobuf message: field 15, wire type 7 (invalid), then noise.
            let data = [0x7f, 0xff, 0xff, 0xff, i as u8];
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: i,
                log_time: 1_000 + u64::from(i),
                publish_time: 1_000 + u64::from(i),
            };
            w.write_to_known_channel(&header, &data).unwrap();
        }
        w.finish().unwrap();
    }
    for _ in 0..5 {
        let e = read_log(&path, &ReadOptions::default()).unwrap_err().to_string();
        assert!(e.contains("bad-clouds.mcap"), "{e}");
        assert!(e.contains("message at log time 1000 on /lidar"), "{e}");
    }
}
