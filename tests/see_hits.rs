//! Seeing hits: `render` pictures, `export` to MCAP for Foxglove (checked with the Python
//! `mcap` package as well as our reader) and `--report` pages opened in headless Chromium.
//! On the shared simulated fleet (real SUMO runs).

use crate::util::{run, s, text};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The shared fleet and its track index ([`crate::util::fleet`]).
fn fleet() -> &'static (PathBuf, PathBuf) {
    static FLEET: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    FLEET.get_or_init(|| (crate::util::fleet().to_path_buf(), crate::util::fleet_index().to_path_buf()))
}

fn first_log() -> PathBuf {
    sdvsearch::inspect::find_logs(&fleet().0).unwrap().remove(0)
}

/// Width and height from a PNG's IHDR.
fn png_size(bytes: &[u8]) -> (u32, u32) {
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "not a PNG");
    let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}

#[test]
fn render_draws_map_points_boxes_and_heat_maps() {
    let log = first_log();
    let out = fleet().0.parent().unwrap().join("moment.png");
    let o = run(&[
        "render",
        s(&log),
        "--at",
        "5",
        "--tag",
        "vehicle_density",
        "--tag",
        "pedestrian_density",
        "--tag",
        "stopped",
        "--out",
        s(&out),
        "--size",
        "800",
    ]);
    assert!(o.status.success(), "{:?}", text(&o));
    let bytes = fs::read(&out).unwrap();
    assert_eq!(png_size(&bytes), (800, 800));
    let pm = tiny_skia::Pixmap::decode_png(&bytes).unwrap();
    // Many colours (map, points, boxes, heat maps, text), not a blank canvas.
    let mut colours = std::collections::BTreeSet::new();
    for p in pm.pixels() {
        colours.insert((p.red() / 8, p.green() / 8, p.blue() / 8));
    }
    assert!(colours.len() > 200, "only {} colours", colours.len());
    // Vehicle-density heat (the first colour, red) is somewhere on the map view.
    let reddish = pm.pixels().iter().filter(|p| p.red() > 180 && p.green() < 120 && p.blue() < 120).count();
    assert!(reddish > 20, "no red heat-map cells ({reddish})");

    // Bad input: a clear error, exit code 2.
    let o = run(&["render", s(&log), "--at", "300", "--out", s(&out)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("outside the log"), "{:?}", text(&o));
    let o = run(&["render", s(&log), "--at", "1", "--tag", "brakng"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("did you mean `braking`"), "{:?}", text(&o));
    let o = run(&["render", "/nonexistent.mcap", "--at", "1"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn export_writes_a_span_with_grid_topics_that_an_independent_reader_decodes() {
    let log = first_log();
    let out = fleet().0.parent().unwrap().join("span.mcap");
    let o = run(&[
        "export",
        s(&log),
        "--span",
        "2-4.5",
        "--tag",
        "vehicle_density",
        "--tag",
        "stopped",
        "--note",
        "stopped IN front",
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{:?}", text(&o));
    // Our reader: the log's own topics for the span.
    let original = sdvsearch::log::read::read_log(&log, &Default::default()).unwrap();
    let exported = sdvsearch::log::read::read_log(&out, &Default::default()).unwrap();
    let t0 = original.actors[0].time;
    let (a, b) = (t0 + 2_000_000_000, t0 + 4_500_000_000);
    let expected = original.actors.iter().filter(|f| f.time >= a && f.time <= b).count();
    assert_eq!(exported.actors.len(), expected);
    assert!(exported.sweeps.len() >= expected - 1 && !exported.sweeps.is_empty());
    assert!(exported.map.is_some());

    // The Python `mcap` package with the protobuf schemas stored in the file.
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scripts/check_with_python_mcap.py");
    let py = Command::new("python3").arg(&script).arg(&out).output().expect("python3 runs");
    assert!(py.status.success(), "{}", String::from_utf8_lossy(&py.stderr));
    let v: serde_json::Value = serde_json::from_slice(&py.stdout).unwrap();
    let grids = v["grids"].as_object().expect("grid topics");
    assert_eq!(grids.len(), 2, "{grids:?}");
    for topic in ["/tags/vehicle_density", "/tags/stopped"] {
        let g = &grids[topic];
        assert_eq!(g["frame_id"], "ego");
        assert_eq!(g["column_count"], 140);
        assert_eq!(g["cell_size"], serde_json::json!([1.0, 1.0]));
        assert_eq!(g["bytes"], 140 * 80 * 4);
        assert_eq!(g["origin"], serde_json::json!([-70.0, -40.0]));
        let times: Vec<u64> =
            g["log_times"].as_array().unwrap().iter().map(|t| t.as_u64().unwrap()).collect();
        assert_eq!(times.len(), expected, "one grid per timestep of the span");
        // The grids line up in time with the span's actor frames.
        let frames: Vec<u64> = original.actors.iter().map(|f| f.time).filter(|&t| t >= a && t <= b).collect();
        assert_eq!(times, frames);
    }
    assert!(grids["/tags/vehicle_density"]["max"].as_f64().unwrap() > 0.0);
    let notes = v["notes"].as_array().expect("hit annotations");
    assert_eq!(notes.len(), 2);
    assert!(notes[0]["message"].as_str().unwrap().contains("stopped IN front"));

    // A span outside the log is an error.
    let o = run(&["export", s(&log), "--span", "50-60", "--out", s(&out)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("outside the log"), "{:?}", text(&o));
}

/// A hit's place: its vehicle outlined in `render --index --query`, a `SceneUpdate` entity
/// at its position in `export --index --query`, and a `where` row in the report.
#[test]
fn a_hit_is_outlined_exported_and_reported_at_its_vehicle() {
    let (_, index) = fleet();
    let query = "keeping_lane IN front";
    let o = run(&[query, "--index", s(index), "--json", "--limit", "1"]);
    assert_eq!(o.status.code(), Some(0), "{:?}", text(&o));
    let hit: serde_json::Value = serde_json::from_str(text(&o).0.lines().next().unwrap()).unwrap();
    let place = &hit["place"];
    let track = place["track_id"].as_str().expect("a tracked vehicle").to_string();
    let (x, y) = (place["sdv_frame"]["x_m"].as_f64().unwrap(), place["sdv_frame"]["y_m"].as_f64().unwrap());
    let (mx, my) = (place["map_frame"]["x_m"].as_f64().unwrap(), place["map_frame"]["y_m"].as_f64().unwrap());
    let best = hit["best_ms"].as_u64().unwrap() as f64 / 1e3;
    let log = PathBuf::from(hit["path"].as_str().unwrap());
    assert!((0.0..=40.0).contains(&x) && y.abs() <= 11.0, "{hit}");

    // The picture: the outline's blue around the vehicle, none without --query.
    let out = index.parent().unwrap().join("outlined.png");
    let at = format!("{best:.1}");
    let blue_near = |query: Option<&str>| {
        let mut args =
            vec!["render", s(&log), "--at", &at, "--index", s(index), "--out", s(&out), "--size", "700"];
        if let Some(q) = query {
            args.extend(["--query", q]);
        }
        let o = run(&args);
        assert!(o.status.success(), "{:?}", text(&o));
        let pm = tiny_skia::Pixmap::decode_png(&fs::read(&out).unwrap()).unwrap();
        let scale = 700.0 / 140.0;
        let (cx, cy) = ((40.0 - y) * scale, (70.0 - x) * scale);
        let r = 5.0 * scale;
        let mut n = 0;
        for py in ((cy - r).max(0.0) as u32)..((cy + r).min(699.0) as u32) {
            for px in ((cx - r).max(0.0) as u32)..((cx + r).min(399.0) as u32) {
                let p = pm.pixel(px, py).unwrap();
                if p.blue() > 200 && p.red() < 60 && (120..230).contains(&p.green()) {
                    n += 1;
                }
            }
        }
        n
    };
    let with = blue_near(Some(query));
    assert!(with > 30, "no outline around the vehicle ({with} blue pixels)");
    assert_eq!(blue_near(None), 0);

    // The export: the place as a SceneUpdate entity on /sdvsearch/hit_place, in the map frame.
    let mcap = index.parent().unwrap().join("hit.mcap");
    let span = format!("{:.1}-{:.1}", ms(&hit["start_ms"]), ms(&hit["end_ms"]).min(9.5));
    let o =
        run(&["export", s(&log), "--span", &span, "--index", s(index), "--query", query, "--out", s(&mcap)]);
    assert!(o.status.success(), "{:?}", text(&o));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scripts/check_with_python_mcap.py");
    let py = Command::new("python3").arg(&script).arg(&mcap).output().expect("python3 runs");
    assert!(py.status.success(), "{}", String::from_utf8_lossy(&py.stderr));
    let v: serde_json::Value = serde_json::from_slice(&py.stdout).unwrap();
    let hp = &v["hit_place"];
    assert_eq!(hp["schema"], "foxglove.SceneUpdate", "{v}");
    let entities = hp["entities"].as_array().unwrap();
    assert!(!entities.is_empty());
    let at_best = entities.iter().find(|e| {
        e["id"] == track.as_str()
            && (e["x"].as_f64().unwrap() - mx).hypot(e["y"].as_f64().unwrap() - my) < 1.0
    });
    assert!(at_best.is_some(), "no entity of {track} at ({mx:.1}, {my:.1}): {entities:?}");
    assert_eq!(entities[0]["frame_id"], "map");
    assert_eq!(entities[0]["metadata"]["query"], "(keeping_lane > 0.5 IN front)");

    // The report: a `where` row naming the vehicle.
    let dir = index.parent().unwrap().join("report-where");
    let o = run(&[query, "--index", s(index), "--limit", "1", "--report", s(&dir), "--thumb-size", "400"]);
    assert_eq!(o.status.code(), Some(0), "{:?}", text(&o));
    let html = fs::read_to_string(dir.join("index.html")).unwrap();
    assert!(html.contains("<td>where</td>") && html.contains(&track), "no place in the report");
}

#[test]
fn report_page_loads_in_headless_chromium_with_every_thumbnail() {
    let (_, index) = fleet();
    let dir = index.parent().unwrap().join("report");
    let o = run(&[
        "pedestrian_density IN crosswalk",
        "--index",
        s(index),
        "--limit",
        "3",
        "--report",
        s(&dir),
        "--thumb-size",
        "500",
    ]);
    assert_eq!(o.status.code(), Some(0), "{:?}", text(&o));
    let page = dir.join("index.html");
    let html = fs::read_to_string(&page).unwrap();
    let (stdout, _) = text(&o);
    let hits: usize = stdout.split_whitespace().next().unwrap().parse().unwrap();
    let n = hits.min(3);
    assert!(n >= 1, "{stdout}");
    let thumbs: Vec<_> = fs::read_dir(dir.join("thumbs")).unwrap().collect();
    assert_eq!(thumbs.len(), n);
    assert!(
        html.contains("sdvsearch render") && html.contains("sdvsearch export"),
        "no commands in the page"
    );
    assert_eq!(html.matches("<img ").count(), n);

    let chromium = ["chromium", "chromium-browser"]
        .into_iter()
        .find(|c| Command::new(c).arg("--version").output().is_ok_and(|o| o.status.success()))
        .expect("chromium must be installed (scripts/install-deps.sh installs Debian's chromium)");
    let profile = tempfile::tempdir().unwrap();
    let common = [
        "--headless".to_string(),
        "--no-sandbox".into(),
        "--disable-gpu".into(),
        "--disable-quic".into(),
        "--no-first-run".into(),
        "--disable-background-networking".into(),
        "--disable-component-update".into(),
        "--disable-sync".into(),
        "--allow-file-access-from-files".into(),
        format!("--user-data-dir={}", profile.path().display()),
        "--virtual-time-budget=10000".into(),
    ];
    let url = format!("file://{}", page.display());
    let dom = Command::new(chromium).args(&common).arg("--dump-dom").arg(&url).output().unwrap();
    let dom = String::from_utf8_lossy(&dom.stdout);
    assert!(dom.contains(r#"data-ready="yes""#), "the page's load handler did not run:\n{dom}");
    assert!(
        dom.contains(&format!(r#"data-images="{n}""#))
            && dom.contains(&format!(r#"data-images-loaded="{n}""#)),
        "thumbnails did not load"
    );
    assert!(dom.contains(r#"data-errors="0""#), "the page raised errors");
    let shot = dir.join("screenshot.png");
    let o = Command::new(chromium)
        .args(&common)
        .arg(format!("--screenshot={}", shot.display()))
        .arg("--window-size=1200,1600")
        .arg(&url)
        .output()
        .unwrap();
    assert!(o.status.success() || shot.exists(), "{}", String::from_utf8_lossy(&o.stderr));
    let bytes = fs::read(&shot).expect("a screenshot");
    assert_eq!(png_size(&bytes), (1200, 1600));
}

/// A JSON time in ms as seconds.
fn ms(v: &serde_json::Value) -> f64 {
    v.as_u64().expect("whole milliseconds") as f64 / 1e3
}
