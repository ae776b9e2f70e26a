//! `sdvsearch import av2`: Argoverse 2 sensor logs written by pyarrow in the schema av2-api
//! documents (`tests/scripts/write_av2_log.py`), imported, and read back by the Python
//! `mcap` packages (`tests/scripts/read_av2_import.py`) and by our own commands.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

use crate::util::{fresh, ok, python, run, s, script, text};

/// A fixture log directory named `name` under `root`; `args` go to the writer.
fn av2_log(root: &Path, name: &str, args: &[&str]) -> PathBuf {
    let dir = root.join(name);
    let writer = script("write_av2_log.py");
    let mut all = vec![s(&writer), s(&dir)];
    all.extend_from_slice(args);
    python(&all);
    dir
}

fn read_back(log: &Path) -> Value {
    let o =
        Command::new("python3").arg(script("read_av2_import.py")).arg(log).output().expect("python3 runs");
    assert!(o.status.success(), "read_av2_import.py: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("the reader prints JSON")
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("{v} is a number"))
}

fn near(v: &Value, want: f64, tol: f64) -> bool {
    (f(v) - want).abs() <= tol
}

#[test]
fn an_av2_log_imports_with_sweeps_poses_actors_and_map() {
    let root = fresh("av2");
    let log_id = "0a1b2c3d-0000-4000-8000-000000000001";
    let dir = av2_log(&root, log_id, &["--sweeps", "5", "--points", "400"]);
    let out = root.join("logs");
    let stdout = ok(&["import", "av2", s(&dir), "--out", s(&out), "--split", "val"]);
    assert!(stdout.contains("1 imported, 0 failed"), "{stdout}");
    assert!(
        stdout.contains("5 sweeps, 5 actor frames, 2 tracks (10 cuboids of other categories left out)"),
        "{stdout}"
    );
    let log = out.join(format!("{log_id}.mcap"));
    // Written atomically: nothing half-written is left beside it.
    let names: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec![format!("{log_id}.mcap")]);

    let v = read_back(&log);
    let meta = &v["metadata"]["sdvsearch.log"];
    assert_eq!(meta["log_id"], log_id);
    assert_eq!(meta["simulator"], "argoverse2");
    assert_eq!(meta["network"], "PIT");
    assert_eq!(meta["split"], "val");
    assert_eq!(meta["start_time"], "315968112400000000");
    assert_eq!(meta["duration"], "400000000");
    assert_eq!(v["topics"]["/lidar"], 5);
    assert_eq!(v["topics"]["/tf"], 5);
    assert_eq!(v["topics"]["/ground_truth/actors"], 5);

    // Sweeps in the up_lidar frame: the ego point (5, 0, 0) from a sensor mounted at
    // (1.35, 0, 1.64) unrotated is (3.65, 0, -1.64); intensity 51 of 255 is 0.2.
    let sweeps = v["sweeps"].as_array().unwrap();
    for (k, sw) in sweeps.iter().enumerate() {
        assert_eq!(sw["frame_id"], "lidar");
        assert_eq!(sw["points"], 400);
        assert_eq!(sw["time"].as_u64().unwrap(), 315968112400000000 + k as u64 * 100_000_000);
        let p = &sw["first"];
        assert!(near(&p[0], 3.65, 1e-4) && near(&p[1], 0.0, 1e-4) && near(&p[2], -1.64, 1e-4), "{p}");
        assert!(near(&p[3], 0.2, 1e-6), "{p}");
    }

    // Poses: map -> ego at each sweep, north at 10 m/s; ego -> lidar the mounting.
    for (k, tf) in v["tf"].as_array().unwrap().iter().enumerate() {
        let t = &tf["transforms"];
        assert_eq!((t[0]["parent"].as_str(), t[0]["child"].as_str()), (Some("map"), Some("ego")));
        assert!(near(&t[0]["translation"][0], 100.0, 1e-9), "{tf}");
        assert!(near(&t[0]["translation"][1], 200.0 + k as f64, 1e-9), "{tf}");
        assert!(near(&t[0]["rotation"][2], std::f64::consts::FRAC_1_SQRT_2, 1e-9), "{tf}");
        assert_eq!((t[1]["parent"].as_str(), t[1]["child"].as_str()), (Some("ego"), Some("lidar")));
        assert!(near(&t[1]["translation"][0], 1.35, 1e-9) && near(&t[1]["translation"][2], 1.64, 1e-9));
    }

    // Actors in the map frame: the car 10 + 0.5 k m ahead of an SDV heading north is at
    // (100, 210 + 1.5 k), moving north at 15 m/s; the pedestrian 5 - k m to its left is at
    // (95 + k, 200 + k), moving at (10, 10) m/s. Bollards and parked bicycles are left out.
    for (k, frame) in v["actors"].as_array().unwrap().iter().enumerate() {
        let e = frame["entities"].as_array().unwrap();
        assert_eq!(e.len(), 2, "{frame}");
        let (car, ped) = (&e[0], &e[1]);
        assert_eq!(car["id"], "car-1");
        assert_eq!(car["frame_id"], "map");
        assert_eq!(car["metadata"]["class"], "vehicle");
        assert_eq!(car["metadata"]["is_sdv"], "false");
        let kf = k as f64;
        assert!(
            near(&car["position"][0], 100.0, 1e-4) && near(&car["position"][1], 210.0 + 1.5 * kf, 1e-4),
            "{car}"
        );
        assert!(near(&car["position"][2], 0.8, 1e-6), "{car}");
        assert!(near(&car["size"][0], 4.5, 1e-6) && near(&car["size"][1], 1.9, 1e-6), "{car}");
        let vx: f64 = car["metadata"]["velocity_x"].as_str().unwrap().parse().unwrap();
        let vy: f64 = car["metadata"]["velocity_y"].as_str().unwrap().parse().unwrap();
        assert!(vx.abs() < 1e-3 && (vy - 15.0).abs() < 1e-3, "{car}");
        assert_eq!(ped["id"], "ped-1");
        assert_eq!(ped["metadata"]["class"], "pedestrian");
        assert!(
            near(&ped["position"][0], 95.0 + kf, 1e-4) && near(&ped["position"][1], 200.0 + kf, 1e-4),
            "{ped}"
        );
        let pvx: f64 = ped["metadata"]["velocity_x"].as_str().unwrap().parse().unwrap();
        assert!((pvx - 10.0).abs() < 1e-3, "{ped}");
    }

    // The map: every lane, the crossing and the drivable area; one three-way intersection
    // of the three junction lanes; the reference cut off by the local map dropped; the
    // layers AV2 lacks marked absent.
    let m = &v["map"];
    assert_eq!(m["format"], "sdvsearch-vector-map");
    assert_eq!(m["lane_segments"], 8);
    assert_eq!(m["intersection_lanes"], serde_json::json!([10, 11, 12]));
    assert_eq!(m["intersections"], serde_json::json!([{"arm_count": 3, "lanes": [10, 11, 12]}]));
    assert_eq!(m["pedestrian_crossings"], 1);
    assert_eq!(m["drivable_areas"], 1);
    assert_eq!(
        m["absent_layers"],
        serde_json::json!(["sidewalks", "traffic_lights", "stop_lines", "buildings", "speed_limits"])
    );
    assert_eq!(m["lane_2_successors"], serde_json::json!([]));
    assert_eq!(m["lane_11_turn"], "right");
    assert_eq!(m["lane_5_marks"], serde_json::json!(["SOLID_YELLOW", "NONE"]));
    let c = m["lane_10_centerline"].as_array().unwrap();
    assert!(near(&c[0][0], 90.0, 1e-9) && near(&c[0][1], 228.5, 1e-9), "{c:?}");
    assert!(near(&m["lane_10_width"], 3.0, 1e-9));

    // `inspect` reads it as it reads our own logs, and says what the map lacks.
    let o = ok(&["inspect", s(&log)]);
    assert!(o.contains("argoverse2"), "{o}");
    assert!(o.contains("5 sweeps, 400 points per sweep, intensity yes"), "{o}");
    assert!(o.contains("1 3-way"), "{o}");
    assert!(o.contains("sidewalks absent") && o.contains("buildings absent"), "{o}");
    assert!(
        o.contains("absent from the source: sidewalks, traffic_lights, stop_lines, buildings, speed_limits"),
        "{o}"
    );
    assert!(o.contains("1 pedestrian") && o.contains("1 vehicle"), "{o}");

    // Importing again replaces the log; the inputs are untouched.
    let before = std::fs::read(dir.join("annotations.feather")).unwrap();
    ok(&["import", "av2", s(&dir), "--out", s(&out)]);
    assert_eq!(std::fs::read(dir.join("annotations.feather")).unwrap(), before);
}

#[test]
fn bad_av2_logs_are_reported_in_one_line_naming_the_file_and_the_rest_imported() {
    let root = fresh("av2-bad");
    let good = av2_log(&root, "good", &["--sweeps", "3", "--points", "50"]);
    let cases: [(&str, &str, &str); 4] = [
        ("missing-column", "sensors/lidar/315968112500000000.feather", "missing column `y`"),
        ("truncated", "sensors/lidar/315968112600000000.feather", "truncated"),
        ("no-calibration", "calibration", "missing directory"),
        ("wrong-dtype", "city_SE3_egovehicle.feather", "column `tx_m` is Utf8, expected a number"),
    ];
    let mut dirs = vec![s(&good).to_string()];
    for (kind, _, _) in &cases {
        let d = av2_log(&root, kind, &["--sweeps", "3", "--points", "50", "--bad", kind]);
        dirs.push(s(&d).to_string());
    }
    let missing = root.join("no-such-log");
    dirs.push(s(&missing).to_string());
    let out = root.join("logs");
    let mut args = vec!["import", "av2"];
    args.extend(dirs.iter().map(|d| d.as_str()));
    args.extend(["--out", s(&out)]);
    let o = run(&args);
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{stdout}{stderr}");
    assert!(stdout.contains("1 imported, 5 failed"), "{stdout}");
    assert!(out.join("good.mcap").is_file());
    assert!(!stderr.contains("panicked"), "{stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.starts_with("note: ")).collect();
    assert_eq!(lines.len(), 5, "one line per bad log: {stderr}");
    for (kind, file, what) in cases {
        let path = root.join(kind).join(file);
        let line = lines.iter().find(|l| l.contains(s(&path))).unwrap_or_else(|| panic!("{kind}: {stderr}"));
        assert!(line.starts_with("skipped: ") && line.contains(what), "{kind}: {line}");
        assert!(!out.join(format!("{kind}.mcap")).exists());
    }
    assert!(lines.iter().any(|l| l.contains(s(&missing)) && l.contains("missing directory")), "{stderr}");

    // Only bad logs: nothing imported, exit 2 all the same.
    let o = run(&["import", "av2", s(&missing), "--out", s(&out)]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn an_imported_av2_log_indexes_with_the_learned_tagger_and_renders() {
    let root = fresh("av2-e2e");
    let dir = av2_log(&root, "e2e-log", &["--sweeps", "30", "--points", "3000"]);
    let out = root.join("logs");
    ok(&["import", "av2", s(&dir), "--out", s(&out)]);
    let index = root.join("index");
    let built = ok(&["index", "build", "--logs", s(&out), "--index", s(&index), "--tagger", "learned"]);
    assert!(built.contains("1 added"), "{built}");
    // 30 sweeps at 10 Hz: the first 18 frames have no whole 10-sweep history (1.8 s).
    assert!(built.contains("is not tagged (18 timesteps in 1 logs)"), "{built}");
    let stats = ok(&["index", "stats", "--index", s(&index)]);
    assert!(stats.contains("tagger learned") && stats.contains("timesteps   12"), "{stats}");
    let png = root.join("moment.png");
    let log = out.join("e2e-log.mcap");
    ok(&["render", s(&log), "--at", "0.5", "--out", s(&png)]);
    let bytes = std::fs::read(&png).unwrap();
    assert!(bytes.starts_with(b"\x89PNG"), "a PNG");
    // The learned tagger's counts against AV2's annotations of what the LiDAR saw (the
    // fixture's points are not a real scene: only that the comparison is made is checked).
    let md = root.join("eval.md");
    ok(&["eval", "--logs", s(&out), "--frame-stride", "1", "--out", s(&md)]);
    let text = std::fs::read_to_string(&md).unwrap();
    assert!(text.contains("1 held-out logs (1 networks: PIT), 12 timesteps"), "{text}");
    assert!(text.contains("Ground truth: the actors with a LiDAR return on them"), "{text}");
    assert!(text.lines().any(|l| l.starts_with("| all | ")), "{text}");
}
