//! Indexing a ROS 2 recording against indexing the log it was made from.
//!
//! `cargo bench --bench ros2`. Simulates one log of 25 s (VLP-32C, 10 Hz) with SUMO,
//! records it the ROS 2 way with `tests/scripts/ros2_recording.py` (the Python
//! `mcap-ros2-support` writer: PointCloud2 in `velodyne`, `/tf` map -> odom -> base_link,
//! `/tf_static`, no map), then times side by side, round robin, median of 3:
//! - reading each (`log::read`: CDR decoding and the frame tree against protobuf and
//!   our transforms);
//! - `index build` of each with the learned tagger (the ROS 2 one by the LiDAR-only
//!   model, the original by the default), in log seconds per wall second.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use sdvsearch::index::{build::Quiet, BuildOptions};
use sdvsearch::log::read::{read_log, ReadOptions};
use sdvsearch::model::Checkpoint;
use sdvsearch::tagger::LearnedTagger;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod common;
use common::median;

fn main() {
    sdvsearch::keep_freed_memory();
    let dir = tempfile::tempdir().unwrap();
    let original = common::grid_logs(dir.path(), 1, 25.0).remove(0);
    let ros2_dir = dir.path().join("ros2");
    std::fs::create_dir_all(&ros2_dir).unwrap();
    let ros2 = ros2_dir.join("recording.mcap");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scripts/ros2_recording.py");
    let o = Command::new("python3").arg(&script).arg(&original).arg(&ros2).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let orig_dir = dir.path().join("original");
    std::fs::create_dir_all(&orig_dir).unwrap();
    std::fs::copy(&original, orig_dir.join("log.mcap")).unwrap();
    let mb = |p: &Path| std::fs::metadata(p).unwrap().len() as f64 / 1e6;
    let log_s = {
        let log = read_log(&original, &ReadOptions::default()).unwrap();
        let (a, b) = log.time_range().unwrap();
        (b - a) as f64 / 1e9
    };
    println!(
        "logs: original {:.1} MB, ROS 2 recording {:.1} MB, {log_s:.1} s each",
        mb(&original),
        mb(&ros2)
    );

    let tagger = LearnedTagger::new(Checkpoint::default_model().unwrap())
        .with_map_less(Checkpoint::lidar_only_model().unwrap());
    let (mut read_orig, mut read_ros2, mut build_orig, mut build_ros2) = (vec![], vec![], vec![], vec![]);
    for round in 0..3 {
        let t = Instant::now();
        std::hint::black_box(read_log(&original, &ReadOptions::default()).unwrap());
        read_orig.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let log = read_log(&ros2, &ReadOptions::default()).unwrap();
        read_ros2.push(t.elapsed().as_secs_f64());
        assert!(log.pose_note.is_none() && !log.ego_poses.is_empty(), "{:?}", log.pose_note);
        for (k, (logs, times)) in
            [(&orig_dir, &mut build_orig), (&ros2_dir, &mut build_ros2)].into_iter().enumerate()
        {
            let index = dir.path().join(format!("index-{round}-{k}"));
            let opts = BuildOptions { logs: vec![logs.to_path_buf()], ..Default::default() };
            let t = Instant::now();
            let report = sdvsearch::index::build(&index, &tagger, &opts, &Quiet).unwrap();
            times.push(t.elapsed().as_secs_f64());
            assert_eq!(report.added, 1, "{:?}", report.failed);
        }
    }
    let (ro, rr) = (median(read_orig), median(read_ros2));
    println!(
        "read: original {ro:.2} s ({:.0} MB/s), ROS 2 {rr:.2} s ({:.0} MB/s); ROS 2 / original {:.2}",
        mb(&original) / ro,
        mb(&ros2) / rr,
        rr / ro
    );
    let (bo, br) = (median(build_orig), median(build_ros2));
    println!(
        "index build, learned tagger: original {bo:.2} s ({:.1} log-s/wall-s, default model), ROS 2 {br:.2} s \
         ({:.1} log-s/wall-s, LiDAR-only model); ROS 2 / original {:.2}",
        log_s / bo,
        log_s / br,
        br / bo
    );
}
