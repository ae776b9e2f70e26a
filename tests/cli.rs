//! The real binary on real files: a small simulated fleet (real SUMO runs), `inspect` and
//! `stats` on it, and bad input of every kind.

use std::path::{Path, PathBuf};
use std::process::Output;

use crate::util::{bin, run, text, SPLIT_FLEET};
use sdvsearch::labels::Attribute;
use sdvsearch::log::read::{read_log, ReadOptions};

/// `sdvsearch sim` with the split fleet's arguments ([`SPLIT_FLEET`]) into `out`, with
/// `extra` (which splits, how many jobs).
fn run_sim(out: &Path, extra: &[&str]) -> Output {
    let out = ["--out", out.to_str().unwrap()];
    run(&SPLIT_FLEET.args().iter().chain(&out).chain(extra).copied().collect::<Vec<_>>())
}

/// The split fleet: 6 logs of 6 s on 5 grid networks (4 train, 1 val, 1 test).
fn fleet() -> &'static Path {
    crate::util::split_fleet()
}

fn logs_in(dir: &Path) -> Vec<PathBuf> {
    sdvsearch::inspect::find_logs(dir).unwrap()
}

#[test]
fn sim_writes_logs_split_by_network() {
    let out = fleet();
    let mut networks = std::collections::BTreeMap::<String, std::collections::BTreeSet<String>>::new();
    for split in ["train", "val", "test"] {
        let logs = logs_in(&out.join(split));
        assert!(!logs.is_empty(), "no {split} logs");
        for path in logs {
            let log = read_log(&path, &ReadOptions::default()).unwrap();
            assert_eq!(log.meta.split, split);
            assert_eq!(log.meta.simulator, "sumo");
            assert!(log.meta.duration >= 5_000_000_000, "{}", log.meta.duration);
            assert!(log.sweeps.len() >= 50 && log.sweeps.len() == log.ego_poses.len());
            assert_eq!(log.actors.len(), log.tags.len());
            assert!(log.map.as_ref().is_some_and(|m| !m.intersections.is_empty()));
            assert!(log.actors.iter().all(|f| f.actors.iter().filter(|a| a.is_sdv).count() == 1));
            assert!(log.sweeps.iter().all(|s| !s.points.is_empty()));
            networks.entry(split.to_string()).or_default().insert(log.meta.network.clone());
        }
    }
    assert!(networks["test"].is_disjoint(&networks["train"]), "{networks:?}");
    assert!(networks["val"].is_disjoint(&networks["train"]), "{networks:?}");
    assert!(networks["test"].is_disjoint(&networks["val"]), "{networks:?}");
    // Nothing in progress is left behind: no partial logs, no per-log work directories.
    for split in ["train", "val", "test"] {
        for e in std::fs::read_dir(out.join(split)).unwrap() {
            let name = e.unwrap().file_name().to_string_lossy().into_owned();
            assert!(name.ends_with(".mcap") && !name.starts_with('.'), "{name}");
        }
    }
    for e in std::fs::read_dir(out.join(".work")).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().into_owned();
        assert!(name.starts_with("network-"), "left behind: {name}");
    }
}

/// The test split's log simulated again, by another run on one job: the same log.
#[test]
fn sim_is_deterministic_for_a_seed() {
    let out = fleet();
    let first = logs_in(&out.join("test")).remove(0);
    let dir = tempfile::tempdir().unwrap();
    let again = dir.path().join("again");
    let o = run_sim(&again, &["--only-splits", "test", "--jobs", "1"]);
    assert!(o.status.success(), "{:?}", text(&o));
    assert_same_log(&first, &again.join("test").join(first.file_name().unwrap()));
}

/// Two logs hold the same content (meta, sweeps, tags, map).
fn assert_same_log(a: &Path, b: &Path) {
    let (a, b) =
        (read_log(a, &ReadOptions::default()).unwrap(), read_log(b, &ReadOptions::default()).unwrap());
    assert_eq!(a.meta, b.meta);
    assert_eq!(a.sweeps, b.sweeps);
    assert_eq!(a.tags, b.tags);
    assert_eq!(a.map, b.map);
}

#[test]
fn sim_only_splits_writes_the_logs_a_full_run_writes() {
    let out = fleet();
    let full = logs_in(&out.join("val")).remove(0);
    let dir = tempfile::tempdir().unwrap();
    let part = dir.path().join("part");
    let o = run_sim(&part, &["--only-splits", "val"]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stdout}\n{stderr}");
    assert!(stdout.contains("1 logs written"), "{stdout}");
    assert!(logs_in(&part.join("train")).is_empty() && logs_in(&part.join("test")).is_empty());
    let kept = logs_in(&part.join("val"));
    assert_eq!(kept.len(), 1);
    assert_eq!(kept[0].file_name(), full.file_name());
    assert_same_log(&full, &kept[0]);
}

#[test]
fn inspect_summarises_a_log() {
    let log = logs_in(&fleet().join("train")).remove(0);
    let o = run(&["inspect", log.to_str().unwrap()]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    for needle in ["/lidar", "foxglove.PointCloud", "10.0 Hz", "intersections:", "3-way", "crossings", "tags"]
    {
        assert!(stdout.contains(needle), "missing {needle:?} in\n{stdout}");
    }
    for a in Attribute::ALL {
        assert!(stdout.contains(a.name()), "missing {} in\n{stdout}", a.name());
    }
    let o = run(&["inspect", log.to_str().unwrap(), "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["sweeps"].as_u64(), v["ego_poses"].as_u64());
}

#[test]
fn stats_reports_positive_rates_per_split_and_skips_bad_logs() {
    let dir = tempfile::tempdir().unwrap();
    // A copy of the fleet plus one truncated log.
    let copy = dir.path().join("fleet");
    for log in logs_in(fleet()) {
        let rel = log.strip_prefix(fleet()).unwrap();
        std::fs::create_dir_all(copy.join(rel).parent().unwrap()).unwrap();
        std::fs::copy(&log, copy.join(rel)).unwrap();
    }
    let victim = logs_in(&copy.join("train")).remove(0);
    let bytes = std::fs::read(&victim).unwrap();
    std::fs::write(&victim, &bytes[..bytes.len() / 2]).unwrap();

    let o = run(&["stats", copy.to_str().unwrap()]);
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(2), "a bad log makes the batch exit 2");
    assert!(stderr.contains(victim.to_str().unwrap()) && stderr.contains("truncated"), "{stderr}");
    assert!(stdout.contains("5 logs"), "{stdout}");
    for a in Attribute::ALL {
        assert!(stdout.contains(a.name()), "{stdout}");
    }

    let o = run(&["stats", fleet().to_str().unwrap(), "--json"]);
    assert!(o.status.success());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let train = &v["train"];
    assert_eq!(train["logs"], 4);
    // The common attributes occur even in a small fleet.
    for name in ["vehicle_density", "pedestrian_density", "speed", "stopped", "keeping_lane"] {
        assert!(train["positive_frames"][name].as_u64().unwrap() > 0, "{name}: {train}");
    }
}

#[test]
fn bad_input_gets_one_line_errors_and_exit_code_2() {
    let dir = tempfile::tempdir().unwrap();
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["inspect".into(), dir.path().join("missing.mcap").display().to_string()], "cannot open"),
        (
            vec![
                "sim".into(),
                "--network".into(),
                "atlantis".into(),
                "--out".into(),
                dir.path().display().to_string(),
            ],
            "atlantis",
        ),
        (vec!["sim".into(), "--sensor".into(), "lidar9000".into()], "unknown sensor"),
        (vec!["sim".into(), "--seconds=-3".into()], "--seconds"),
        (vec!["sim".into(), "--only-splits".into(), "train,holdout".into()], "holdout"),
        (
            vec!["sim".into(), "--vehicle-density".into(), "500".into()],
            "--vehicle-density must be within [0, 140]",
        ),
        (
            vec!["sim".into(), "--parked-fraction".into(), "NaN".into()],
            "--parked-fraction must be within [0, 1]",
        ),
        (
            vec![
                "sim".into(),
                "--network".into(),
                "berlin".into(),
                "--only-splits".into(),
                "train".into(),
                "--out".into(),
                dir.path().join("none").display().to_string(),
            ],
            "none of the 20 logs",
        ),
        (vec!["stats".into(), dir.path().display().to_string()], "no .mcap logs"),
    ];
    for (args, needle) in cases {
        let o = bin().args(&args).output().unwrap();
        let (_, stderr) = text(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
    // A corrupt log: the message names the file and the byte.
    let bad = dir.path().join("bad.mcap");
    let log = logs_in(&fleet().join("val")).remove(0);
    let mut bytes = std::fs::read(log).unwrap();
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 64] {
        *b = !*b;
    }
    std::fs::write(&bad, &bytes).unwrap();
    let o = run(&["inspect", bad.to_str().unwrap()]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("bad.mcap: at byte"), "{stderr}");
}

#[test]
fn sim_takes_a_relative_output_directory() {
    // SUMO's tools run in scratch directories; a relative --out must still work.
    let dir = tempfile::tempdir().unwrap();
    let o = bin()
        .current_dir(dir.path())
        .args(["sim", "--network", "grid", "--logs", "1", "--networks", "1", "--seconds", "2"])
        .args(["--sensor", "test", "--out", "out/nested/logs"])
        .output()
        .unwrap();
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stdout}\n{stderr}");
    assert_eq!(logs_in(&dir.path().join("out/nested/logs")).len(), 1);
}

/// Every option of every command says what it does in `--help`, and no help text carries
/// notes meant for contributors.
#[test]
fn every_option_has_a_description() {
    let commands: &[&[&str]] = &[
        &[],
        &["sim"],
        &["inspect"],
        &["stats"],
        &["queries"],
        &["index", "build"],
        &["index", "rebuild"],
        &["index", "retag"],
        &["index", "stats"],
        &["index", "doc-mapping"],
        &["eval-queries"],
        &["render"],
        &["export"],
        &["rasterize"],
        &["train"],
        &["eval"],
        &["calibrate"],
    ];
    for cmd in commands {
        let o = bin().args(*cmd).arg("--help").output().unwrap();
        let (stdout, stderr) = text(&o);
        assert!(o.status.success(), "{cmd:?}: {stderr}");
        assert!(!stdout.contains("Boxed"), "{cmd:?}: {stdout}");
        let lines: Vec<&str> = stdout.lines().collect();
        for (i, line) in lines.iter().enumerate() {
            let t = line.trim_start();
            let indent = line.len() - t.len();
            // An option's line (`  -s, --saved <NAME>`).
            if indent == 0 || indent > 6 || !t.starts_with('-') {
                continue;
            }
            // The description follows on the same line, or on the next lines indented
            // deeper (clap's long form).
            let same_line = t.split_once("  ").is_some_and(|(_, rest)| !rest.trim().is_empty());
            let next = lines.get(i + 1).copied().unwrap_or("");
            let next_indent = next.len() - next.trim_start().len();
            assert!(
                same_line || (!next.trim().is_empty() && next_indent > indent),
                "{cmd:?}: option without a description: {t}\n{stdout}"
            );
        }
    }
}

/// Query errors that say what was probably meant: a quoted query split into words, a saved
/// query's name typed as a query; one error with its hint, exit code 2.
#[test]
fn query_errors_hint_at_the_intent() {
    let queries = Path::new(env!("CARGO_MANIFEST_DIR")).join("queries");
    let cases: &[(&[&str], &str)] = &[
        (&["braking", "AND", "stopped"], "quote it as one: sdvsearch \"braking AND stopped\""),
        (&["gridlock"], "`gridlock` is a saved query"),
        (&["gridlock"], "run it with `sdvsearch --saved gridlock-4way-front`"),
        (&["stopped > 5s"], "write `stopped FOR 5s`"),
        (&["braking AT intersection"], "did you mean `IN`?"),
    ];
    for (args, needle) in cases {
        let o = bin()
            .args(*args)
            .arg("--queries")
            .arg(&queries)
            .args(["--index", "/nonexistent"])
            .output()
            .unwrap();
        let (_, stderr) = text(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
        assert_eq!(stderr.lines().filter(|l| l.starts_with("error:")).count(), 1, "{args:?}: {stderr}");
        assert!(stderr.lines().count() <= 4, "one error, the query underlined, one hint: {stderr}");
    }
}
