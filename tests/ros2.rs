//! ROS 2 recordings, as a recorder writes them (by the Python `mcap-ros2-support` writer,
//! not ours): PointCloud2 sweeps in the sensor's frame, `/tf` and `/tf_static` (or
//! odometry), no HD map, no ground truth. They must index with the learned tagger, search,
//! and say what they lack; a recording with dropped sweeps must not be tagged from stale
//! sweeps.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::util::{fleet, fresh, ok, python, run, s, script, text};

/// The first 8 s of the shared fleet's first log, recorded the ROS 2 way with `flags`.
fn recording(name: &str, flags: &[&str]) -> PathBuf {
    let src = first_log(fleet());
    let out = fresh("ros2").join(format!("{name}.mcap"));
    let writer = script("ros2_recording.py");
    let mut args = vec![s(&writer), s(&src), s(&out), "--seconds", "8"];
    args.extend_from_slice(flags);
    python(&args);
    out
}

/// The plain recording (PointCloud2, /tf, /tf_static) and its learned index, made once.
fn plain() -> &'static (PathBuf, PathBuf, String) {
    static PLAIN: OnceLock<(PathBuf, PathBuf, String)> = OnceLock::new();
    PLAIN.get_or_init(|| {
        let log = recording("plain", &[]);
        let index = fresh("ros2-plain").join("index");
        let built = ok(&["index", "build", "--logs", s(&log), "--index", s(&index)]);
        (log, index, built)
    })
}

/// The timesteps an `index build` says it wrote.
fn steps_written(out: &str) -> Option<u64> {
    out.split("; ").nth(1)?.split(' ').next()?.parse().ok()
}

fn first_log(dir: &Path) -> PathBuf {
    let mut logs: Vec<PathBuf> =
        walk(dir).into_iter().filter(|p| p.extension().is_some_and(|e| e == "mcap")).collect();
    logs.sort();
    logs.into_iter().next().expect("the fleet has logs")
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// `index build` of one log with the learned tagger: its stdout+stderr and how many of its
/// timesteps were skipped.
fn build(log: &Path, extra: &[&str]) -> (bool, String, usize) {
    let index = fresh("ros2-index").join("index");
    let mut args = vec!["index", "build", "--logs", s(log), "--index", s(&index)];
    args.extend_from_slice(extra);
    let o = run(&args);
    let (out, err) = text(&o);
    let skipped = err
        .lines()
        .find_map(|l| l.split(": ").nth(2).and_then(|r| r.split(' ').next()).and_then(|n| n.parse().ok()))
        .unwrap_or(0);
    (o.status.success(), format!("{out}{err}"), skipped)
}

#[test]
fn a_ros2_recording_without_a_map_indexes_with_the_lidar_only_model_and_searches() {
    let (log, index, built) = plain();
    let inspect = ok(&["inspect", s(log)]);
    assert!(inspect.contains("/velodyne_points"), "{inspect}");
    assert!(inspect.contains("(base_link in map, LiDAR in velodyne)"), "{inspect}");
    assert!(built.contains("1 added"), "{built}");
    // The first 1.8 s have no whole sweep history: skipped, and said so.
    assert!(
        built.contains("before its first whole sweep history, is not tagged (18 timesteps in 1 logs)"),
        "{built}"
    );
    assert_eq!(steps_written(built), Some(80 - 18), "{built}");

    let stats = ok(&["index", "stats", "--index", s(index)]);
    assert!(stats.contains("no map      1 logs"), "{stats}");
    let meta =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/models/lidar-only/model.json"))
            .expect("the built-in LiDAR-only model's record");
    let meta: serde_json::Value = serde_json::from_str(&meta).expect("JSON");
    let lidar_only = meta["backbone_id"].as_str().expect("a backbone id");
    assert!(stats.contains(&format!("{lidar_only}: 1")), "the index records the LiDAR-only model:\n{stats}");

    // What LiDAR shows is searchable: the fleet's SDV drives in traffic.
    let found = ok(&["vehicle_density >= 1", "--index", s(index)]);
    assert!(found.contains("1 logs indexed"), "{found}");
    assert!(!found.starts_with("0 hits"), "{found}");
    // What needs the map is refused, saying why.
    let o = run(&["four_way", "--index", s(index)]);
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(err.contains("the query needs the HD map (four_way)"), "{err}");
    let o = run(&["stopped IN intersection", "--index", s(index)]);
    assert!(text(&o).1.contains("needs the HD map (IN intersection)"), "{}", text(&o).1);
}

#[test]
fn odometry_gives_the_same_poses_as_tf() {
    let (_, _, with_tf) = plain();
    let (ok_odom, with_odom, _) = build(&recording("odom", &["--odometry"]), &[]);
    assert!(ok_odom, "{with_odom}");
    assert_eq!(steps_written(with_tf), steps_written(&with_odom), "{with_tf}\n{with_odom}");
}

#[test]
fn a_missing_lidar_mounting_is_an_error_that_says_what_to_record() {
    let log = recording("no-static", &["--no-tf-static", "--seconds", "3"]);
    let (built, out, _) = build(&log, &[]);
    assert!(!built, "{out}");
    assert!(out.contains(s(&log)), "the message names the file:\n{out}");
    assert!(
        out.contains(
            "has /velodyne_points (PointCloud2) and /tf with frames base_link, map, odom; no transform from \
                      base_link to velodyne: record /tf_static or pass --lidar-frame"
        ),
        "{out}"
    );
    // Told where the sweeps are, the frames resolve and the log indexes; the index
    // remembers the option, so a rebuild reads the log the same way.
    let inspect = ok(&["inspect", s(&log), "--lidar-frame", "base_link"]);
    assert!(inspect.contains("(base_link in map, LiDAR in base_link)"), "{inspect}");
    assert!(!inspect.contains("no transform"), "{inspect}");
    let index = fresh("ros2-frames").join("index");
    let built =
        ok(&["index", "build", "--logs", s(&log), "--index", s(&index), "--lidar-frame", "base_link"]);
    assert!(built.contains("1 added"), "{built}");
    let rebuilt = ok(&["index", "rebuild", "--index", s(&index)]);
    assert!(rebuilt.contains("1 added") && rebuilt.contains("0 failed"), "{rebuilt}");
}

#[test]
fn dropped_sweeps_skip_the_frames_whose_history_they_break() {
    let (_, _, full) = plain();
    assert!(!full.contains("timesteps not tagged"), "no gap in the plain recording:\n{full}");
    let (ok_drop, out_drop, skipped) = build(&recording("dropped", &["--drop", "30", "33"]), &[]);
    assert!(ok_drop, "{out_drop}");
    // Sweeps 30-33 dropped (3.0-3.3 s): every frame from 3.4 to 5.1 s has one of them in
    // its 10-sweep history (0.2 s apart), so those 18 are skipped, never drawn from the
    // sweep before or after the gap.
    assert_eq!(skipped, 18, "{out_drop}");
    assert!(
        out_drop.contains("no sweep near 3.200 s (history sweep 1)"),
        "the reason names the missing sweep:\n{out_drop}"
    );
    assert_eq!(steps_written(&out_drop), steps_written(full).map(|n| n - 4 - 18), "{full}\n{out_drop}");
}
