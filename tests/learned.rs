//! The learned tagger end to end with the real binary on real SUMO logs, at the `small`
//! preset so that it runs in seconds: training is deterministic and resumes exactly,
//! continual learning leaves the old model alone, the learned tagger indexes logs and keeps
//! their embeddings, `index retag` from stored embeddings gives the scores full tagging
//! gives (with calibrated thresholds), and bad inputs get clear errors.

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::util::{run, s, text};
use sdvsearch::index::Searcher;
use sdvsearch::labels::{Attribute, Region};
use sdvsearch::model::Checkpoint;
use sdvsearch::pool::Column;

fn ok(args: &[&str]) -> String {
    let o = run(args);
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "sdvsearch {}:\n{out}\n{err}", args.join(" "));
    format!("{out}{err}")
}

/// The split fleet (train 4, val 1, test 1).
fn fleet() -> &'static Path {
    crate::util::split_fleet()
}

/// The val and test logs: the logs the default checkpoint's index is built on.
fn held_out() -> [PathBuf; 2] {
    [fleet().join("val"), fleet().join("test")]
}

/// The default checkpoint's index of [`held_out`], built once per run for the tests that
/// search it or start from a copy of it.
fn default_index() -> &'static Path {
    static INDEX: OnceLock<PathBuf> = OnceLock::new();
    INDEX.get_or_init(|| {
        let index = crate::util::scratch("learned-index").join("index");
        let [val, test] = held_out();
        ok(&["index", "build", "--logs", s(&val), s(&test), "--index", s(&index)]);
        index
    })
}

fn train_small(out: &Path, steps: &str, extra: &[&str]) -> String {
    let train = fleet().join("train");
    let mut args = vec!["train", "--preset", "small", "--logs", s(&train), "--out", s(out)];
    args.extend(["--batch", "2", "--stage1-steps", "2", "--stage2-steps", steps, "--warmup-steps", "1"]);
    args.extend(["--frame-stride", "3", "--save-every", "2"]);
    if !extra.contains(&"--seed") {
        args.extend(["--seed", "7"]);
    }
    args.extend_from_slice(extra);
    ok(&args)
}

fn weights(dir: &Path) -> Vec<(String, Vec<f32>)> {
    let c = Checkpoint::load(dir).unwrap();
    c.net.params().iter().map(|(k, v)| (k.clone(), v.flatten_all().unwrap().to_vec1().unwrap())).collect()
}

#[test]
fn training_is_deterministic_resumes_exactly_and_continual_learning_keeps_the_old_model() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    let log = train_small(&a, "4", &[]);
    assert!(log.contains("trained 6 steps"), "{log}");
    train_small(&b, "4", &[]);
    assert_eq!(weights(&a), weights(&b), "same seed, same weights");
    // Stopped after 3 steps (as an interrupted run would be), then resumed: the same
    // weights as the uninterrupted run.
    let log = train_small(&c, "4", &["--stop-after", "3"]);
    assert!(log.contains("trained 3 steps"), "{log}");
    let state: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(c.join("trainer.json")).unwrap()).unwrap();
    assert_eq!(state["step"], 3);
    let log = train_small(&c, "4", &["--resume"]);
    assert!(log.contains("trained 3 steps (resumed at 3)"), "{log}");
    assert_eq!(weights(&a), weights(&c), "resumed = uninterrupted");
    // Resuming with other settings is refused.
    let o =
        run(&["train", "--preset", "small", "--logs", s(&fleet().join("train")), "--out", s(&c), "--resume"]);
    assert_eq!(o.status.code(), Some(2));
    // ... and the message names what differs (the steps: the default schedule, not 4).
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("other settings") && err.contains("steps:") && err.contains(" there, "), "{err}");

    // Continual learning: four new rows; everything else bit for bit the same.
    let f = dir.path().join("f");
    let log = ok(&["train", "--logs", s(&fleet().join("train")), "--out", s(&f), "--from", s(&a)]
        .into_iter()
        .chain(["--add", "causes_blocked,causes_braking,causes_sdv_blocked,causes_sdv_braking"])
        .chain(["--batch", "2", "--stage2-steps", "3", "--warmup-steps", "1", "--frame-stride", "3"])
        .collect::<Vec<_>>());
    assert!(log.contains("trained 3 steps"), "{log}");
    let (old, new) = (weights(&a), weights(&f));
    for (name, w) in &old {
        let (_, w2) = new.iter().find(|(n, _)| n == name).unwrap();
        assert_eq!(w, w2, "{name} changed during continual learning");
    }
    assert_eq!(new.len(), old.len() + 4);
    let (ca, cf) = (Checkpoint::load(&a).unwrap(), Checkpoint::load(&f).unwrap());
    assert_eq!(ca.meta.backbone_id, cf.meta.backbone_id);
    assert_eq!(cf.net.attributes().len(), 19);

    // --init: a further run on every weight of a checkpoint, its attributes kept (here
    // also reviving its dead channels, which the model's unit tests check in detail).
    let i = dir.path().join("i");
    let log = ok(&["train", "--logs", s(&fleet().join("train")), "--out", s(&i), "--init", s(&a)]
        .into_iter()
        .chain(["--batch", "2", "--stage1-steps", "0", "--stage2-steps", "2", "--warmup-steps", "1"])
        .chain(["--frame-stride", "3", "--revive-dead"])
        .collect::<Vec<_>>());
    assert!(log.contains("trained 2 steps"), "{log}");
    assert!(
        log.contains("no dead channels") || log.contains("channels were dead; revived"),
        "--revive-dead reports what it found: {log}"
    );
    let ci = Checkpoint::load(&i).unwrap();
    assert_eq!(ci.net.attributes(), ca.net.attributes());
    assert_ne!(ci.meta.backbone_id, ca.meta.backbone_id, "the backbone trained on");
    assert_eq!(ci.meta.training.from.as_deref(), Some(s(&a)));

    // --init with wider stages: the network grows, its other widths kept.
    let w = dir.path().join("w");
    let log = ok(&["train", "--logs", s(&fleet().join("train")), "--out", s(&w), "--init", s(&a)]
        .into_iter()
        .chain(["--batch", "2", "--stage1-steps", "0", "--stage2-steps", "2", "--warmup-steps", "1"])
        .chain(["--frame-stride", "3", "--lidar-widths", "16,16,24,24"])
        .collect::<Vec<_>>());
    assert!(log.contains("widened lidar.stage0.down from 6 -> 8 to 6 -> 16 channels"), "{log}");
    let cw = Checkpoint::load(&w).unwrap();
    assert_eq!(cw.net.config.lidar_widths, vec![16, 16, 24, 24]);
    assert_eq!(cw.net.config.map_widths, ca.net.config.map_widths);
    assert!(cw.net.num_params() > ca.net.num_params());
    // --init --drop-map: a LiDAR-only network from a trained one, trained on from there;
    // it tags a log without reading its map. Dropping it twice is refused.
    let l = dir.path().join("l");
    let log = ok(&["train", "--logs", s(&fleet().join("train")), "--out", s(&l), "--init", s(&a)]
        .into_iter()
        .chain(["--batch", "2", "--stage1-steps", "0", "--stage2-steps", "2", "--warmup-steps", "1"])
        .chain(["--frame-stride", "3", "--drop-map"])
        .collect::<Vec<_>>());
    assert!(log.contains("dropped the map backbone") && log.contains("trained 2 steps"), "{log}");
    let cl = Checkpoint::load(&l).unwrap();
    assert_eq!(cl.net.config.inputs_name(), "lidar");
    assert!(cl.net.params().keys().all(|n| !n.starts_with("map.")));
    assert_eq!(cl.net.config.lidar_widths, ca.net.config.lidar_widths);
    assert_eq!(cl.net.attributes(), ca.net.attributes());
    let o = run(&["train", "--logs", s(&fleet().join("train")), "--out", s(&dir.path().join("m"))]
        .into_iter()
        .chain(["--init", s(&l), "--drop-map", "--stage1-steps", "0", "--stage2-steps", "1"])
        .collect::<Vec<_>>());
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("this one reads lidar"), "{}", text(&o).1);
    // Narrower than the checkpoint is refused, naming both.
    let o = run(&["train", "--logs", s(&fleet().join("train")), "--out", s(&dir.path().join("n"))]
        .into_iter()
        .chain(["--init", s(&a), "--lidar-widths", "4,16,16,16"])
        .collect::<Vec<_>>());
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("cannot widen") && err.contains("[8, 16, 16, 16]"), "{err}");

    // Bad inputs.
    let o = run(&[
        "train",
        "--logs",
        s(&fleet().join("train")),
        "--out",
        s(&dir.path().join("g")),
        "--from",
        s(&a),
        "--add",
        "parked",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("already has embeddings"));
    let o = run(&[
        "train",
        "--logs",
        s(&fleet().join("train")),
        "--out",
        s(&dir.path().join("g")),
        "--attributes",
        "parkd",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("parked"), "suggests the name");
}

/// A frames file (`sdvsearch rasterize`) is the training set the logs give: training from
/// it gives bit for bit the weights training from the logs gives. One made on another grid,
/// or a damaged one, is refused.
#[test]
fn training_from_a_frames_file_matches_training_from_its_logs() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("train.frames");
    let train = fleet().join("train");
    let log = ok(&["rasterize", "--preset", "small", "--logs", s(&train), "--out", s(&frames)]
        .into_iter()
        .chain(["--frame-stride", "3"])
        .collect::<Vec<_>>());
    assert!(log.contains("from 4 logs into"), "{log}");
    let schedule = ["--batch", "2", "--stage1-steps", "2", "--stage2-steps", "3", "--warmup-steps", "1"];
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let from_logs =
        ok(&["train", "--preset", "small", "--logs", s(&train), "--out", s(&a), "--frame-stride", "3"]
            .into_iter()
            .chain(schedule)
            .collect::<Vec<_>>());
    // A directory holding the frames file is searched for it, as for logs.
    let from_frames = ok(&["train", "--preset", "small", "--logs", s(dir.path()), "--out", s(&b)]
        .into_iter()
        .chain(schedule)
        .collect::<Vec<_>>());
    assert!(from_frames.contains("0 logs, 1 frames files"), "{from_frames}");
    let count = |log: &str| {
        log.lines()
            .find(|l| l.starts_with("training set:"))
            .map(|l| l.split(" from ").next().unwrap().to_string())
    };
    assert_eq!(count(&from_logs), count(&from_frames), "{from_logs}\n{from_frames}");
    assert_eq!(weights(&a), weights(&b), "the frames file is the logs' training set");

    // The paper network's grid is not the small preset's.
    let o = run(&["train", "--logs", s(&frames), "--out", s(&dir.path().join("c"))]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("train.frames") && err.contains("`small` preset"), "{err}");
    // A truncated file names itself and where it ends.
    let bytes = fs::read(&frames).unwrap();
    let cut = dir.path().join("cut.frames");
    fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let o = run(&["train", "--preset", "small", "--logs", s(&cut), "--out", s(&dir.path().join("d"))]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("cut.frames") && err.contains("truncated at byte"), "{err}");
    assert!(!dir.path().join("d").join("model.safetensors").exists());
    // Beside an intact one, the damaged file is skipped and reported, and training goes on
    // with the rest: the same frames, so the same weights as from the intact file alone.
    // Exit code 2, as for every batch job that skipped an input, once the rest is done.
    let e = dir.path().join("e");
    let o = run(&["train", "--preset", "small", "--logs", s(&cut), s(&frames), "--out", s(&e)]
        .into_iter()
        .chain(schedule)
        .collect::<Vec<_>>());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.lines().any(|l| l.starts_with("skipped: ") && l.contains("cut.frames: truncated at byte")),
        "{err}"
    );
    assert_eq!(count(&err), count(&from_frames), "{err}");
    assert_eq!(weights(&e), weights(&b));
}

#[test]
fn learned_index_keeps_embeddings_and_retag_matches_full_tagging() {
    let dir = tempfile::tempdir().unwrap();
    let (base, full) = (dir.path().join("base"), dir.path().join("full"));
    train_small(&base, "3", &[]);
    ok(&["train", "--logs", s(&fleet().join("train")), "--out", s(&full), "--from", s(&base)]
        .into_iter()
        .chain(["--add", "causes_blocked,causes_braking,causes_sdv_blocked,causes_sdv_braking"])
        .chain(["--batch", "2", "--stage2-steps", "2", "--warmup-steps", "1", "--frame-stride", "3"])
        .collect::<Vec<_>>());

    // Calibrate both checkpoints on the val split (one pass): thresholds in model.json, the
    // backbone untouched, and the old attributes, which continual learning left alone,
    // calibrated alike. One offset of a new attribute is then set by hand so that the
    // comparison below sees a non-zero one whatever the tiny model's thresholds came out as.
    let backbone = Checkpoint::load(&full).unwrap().meta.backbone_id;
    let val = fleet().join("val");
    let out = ok(&["calibrate", "--checkpoint", s(&base), "--checkpoint", s(&full), "--logs", s(&val)]
        .into_iter()
        .chain(["--frame-stride", "3"])
        .collect::<Vec<_>>());
    assert!(out.contains("threshold") && out.matches("calibrated on 1 logs").count() == 2, "{out}");
    let (cb, cf) = (Checkpoint::load(&base).unwrap(), Checkpoint::load(&full).unwrap());
    for &a in cb.net.attributes() {
        assert_eq!(cb.net.logit_offset(a), cf.net.logit_offset(a), "{a}");
    }
    // And the vehicle threshold: only the original vehicle tags choose it, so the continued
    // checkpoint reads vehicles where its base does.
    let tau = |c: &Checkpoint| c.net.calibration.as_ref().and_then(|c| c.vehicle_threshold);
    assert!(tau(&cb).is_some_and(|t| t > 0.0), "{:?}", tau(&cb));
    assert_eq!(tau(&cb), tau(&cf));
    let meta_path = full.join("model.json");
    let mut meta: serde_json::Value = serde_json::from_str(&fs::read_to_string(&meta_path).unwrap()).unwrap();
    assert_eq!(meta["backbone_id"], backbone.as_str());
    assert_eq!(meta["calibration"]["logs"], 1);
    meta["calibration"]["attributes"]["causes_blocked"] =
        serde_json::json!({"logit_offset": -1.5, "threshold": 0.18, "f1_before": 0.0, "f1_after": 0.0});
    fs::write(&meta_path, serde_json::to_string_pretty(&meta).unwrap()).unwrap();
    assert_eq!(Checkpoint::load(&full).unwrap().net.logit_offset(Attribute::CausesBlocked), -1.5);

    // Index with the base model, keeping embeddings; then retag the new attributes from
    // the continued checkpoint.
    let (retagged, reference) = (dir.path().join("retagged"), dir.path().join("reference"));
    let logs = fleet();
    let out = ok(&[
        "index",
        "build",
        "--logs",
        s(logs),
        "--index",
        s(&retagged),
        "--checkpoint",
        s(&base),
        "--keep-embeddings",
    ]);
    assert!(out.contains("0 failed"), "{out}");
    let n_files = fs::read_dir(retagged.join("embeddings")).unwrap().count();
    assert_eq!(n_files, 6, "one embeddings file per log");
    let new = "causes_blocked,causes_braking,causes_sdv_blocked,causes_sdv_braking";
    let out = ok(&["index", "retag", "--index", s(&retagged), "--attr", new, "--checkpoint", s(&full)]);
    assert!(out.contains("in 6 logs") && out.contains("0 failed"), "{out}");
    assert!(!out.contains("note:"), "the continued checkpoint reads vehicles where its base did: {out}");
    // The same logs tagged in full by the continued checkpoint.
    ok(&["index", "build", "--logs", s(logs), "--index", s(&reference), "--checkpoint", s(&full)]);

    let (a, b) = (Searcher::open(&retagged).unwrap(), Searcher::open(&reference).unwrap());
    let key = |s: &Searcher| {
        let mut v: Vec<_> = s.log_refs().unwrap().into_iter().map(|r| (s.log(r).unwrap().key, r)).collect();
        v.sort();
        v
    };
    let (ka, kb) = (key(&a), key(&b));
    assert_eq!(ka.len(), 6);
    let mut compared = 0;
    let mut max_step_diff = 0u32;
    for ((k1, r1), (k2, r2)) in ka.iter().zip(&kb) {
        assert_eq!(k1, k2);
        let (x, y) = (a.all_columns(*r1).unwrap(), b.all_columns(*r2).unwrap());
        assert_eq!(x.times_ms, y.times_ms);
        for &attr in Attribute::ALL {
            for &region in Region::ALL {
                let slot = Column::Score(attr, region).slot();
                for (p, q) in x.values[slot].iter().zip(&y.values[slot]) {
                    // Stored quantized: at most one quantization step apart (summation
                    // order), and nearly always equal.
                    let step =
                        if attr.kind() == sdvsearch::labels::AttributeKind::Discrete { 0.01 } else { 0.25 };
                    assert!((p - q).abs() <= step + 1e-6, "{k1} {attr} {region}: {p} vs {q}");
                    if p != q {
                        max_step_diff += 1;
                    }
                    compared += 1;
                }
            }
        }
    }
    assert!(compared > 1000);
    assert!(max_step_diff * 100 < compared, "{max_step_diff} of {compared} values differ");
    let manifest: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(retagged.join("sdvsearch-index.json")).unwrap()).unwrap();
    assert!(manifest["attributes"].as_array().unwrap().iter().any(|a| a == "causes_sdv_braking"));

    // A checkpoint recalibrated to another vehicle threshold: retagging still works (the
    // files' flags decide), and says that those logs follow the index's threshold.
    let recal = dir.path().join("recal");
    fs::create_dir_all(&recal).unwrap();
    for f in ["model.json", "model.safetensors"] {
        fs::copy(full.join(f), recal.join(f)).unwrap();
    }
    let mut meta: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(recal.join("model.json")).unwrap()).unwrap();
    meta["calibration"]["vehicle_threshold"] = serde_json::json!(0.5);
    fs::write(recal.join("model.json"), serde_json::to_string_pretty(&meta).unwrap()).unwrap();
    let retag = |attr: &str, ckpt: &Path| {
        run(&["index", "retag", "--index", s(&retagged), "--attr", attr, "--checkpoint", s(ckpt)])
    };
    let o = retag("causes_blocked", &recal);
    let out = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success() && out.contains("note: 6 logs") && out.contains("0.50000"), "{out}");

    // A corrupt embeddings file: that log is skipped and reported, the rest retagged.
    let victim = fs::read_dir(retagged.join("embeddings")).unwrap().next().unwrap().unwrap().path();
    let bytes = fs::read(&victim).unwrap();
    fs::write(&victim, &bytes[..bytes.len() / 2]).unwrap();
    let o = retag("causes_blocked", &full);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(victim.file_name().unwrap().to_str().unwrap()), "{err}");
    assert!(String::from_utf8_lossy(&o.stdout).contains("in 5 logs"));
    // A checkpoint with another backbone is refused, naming both.
    let other = dir.path().join("other");
    train_small(&other, "2", &["--seed", "99"]);
    let o = retag("parked", &other);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("backbone"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // An index of another tagger cannot be searched as if it were this one's.
    let o = run(&["index", "build", "--logs", s(logs), "--index", s(&retagged), "--tagger", "track"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("rebuild"));

    // eval writes the paper's tables for the held-out split.
    let md = dir.path().join("RESULTS.md");
    ok(&["eval", "--logs", s(&fleet().join("test")), "--checkpoint", s(&full), "--base", s(&base)]
        .into_iter()
        .chain(["--train-logs", s(&fleet().join("train")), "--frame-stride", "3", "--out", s(&md)])
        .collect::<Vec<_>>());
    let text = fs::read_to_string(&md).unwrap();
    for needle in [
        "## Scene tagging, by region",
        "| crosswalk |",
        "dataset statistics",
        "baseline in the same regions",
        "paper (Full)",
        "Continual learning",
        "largest change of any table-1 score in any region is 0.000",
        "Ground truth: the actors with a LiDAR return on them (`--min-lidar-points 1`)",
        "% of the vehicles and",
        "## Vehicles by distance from the SDV",
        "| 50 m and more |",
        "## Speed by the true speed (region `full`)",
        "| 14 m/s and more |",
        "## How often each tag is on (region `full`)",
        "| attribute | ground truth | model | model F1 | F1 of every timestep positive (the statistics row) |",
        "## How often each vehicle tag is on at intersections and crosswalks",
        "| braking | ",
        "| every decision positive | positive at the threshold | truly positive |",
    ] {
        assert!(text.contains(needle), "{needle} missing from:\n{text}");
    }
    // The counts in all: the bands' sums, and the model's share of the truth.
    let all = text.lines().find(|l| l.starts_with("| all |")).expect("a row of all distances");
    let cells: Vec<&str> = all.split('|').map(str::trim).collect();
    let (t, m): (f64, f64) = (cells[2].parse().unwrap(), cells[3].parse().unwrap());
    if t > 0.0 {
        assert_eq!(cells[5], format!("{:.0} %", 100.0 * m / t), "{all}");
    }
    // Each tag's row counts the test logs where the ground truth has it: K of every log.
    let test_logs = fs::read_dir(fleet().join("test"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "mcap"))
        .count();
    let how_often = text.split("## How often each tag is on").nth(1).unwrap().split("\n## ").next().unwrap();
    let rows: Vec<&str> =
        how_often.lines().filter(|l| l.starts_with("| ") && !l.starts_with("| attribute")).collect();
    assert!(!rows.is_empty(), "{how_often}");
    for row in rows {
        let last = row.trim_end_matches(" |").rsplit(" | ").next().unwrap();
        let (k, n) = last.split_once(" of ").unwrap_or_else(|| panic!("no log count in {row}"));
        let (k, n): (usize, usize) = (k.parse().unwrap(), n.parse().unwrap());
        assert!(n == test_logs && k <= n, "{row}: {test_logs} test logs");
    }
}

/// `--keep-embeddings` on a build whose logs are unchanged tags nothing and so keeps
/// nothing: the build says so, and `index retag` says why a log has no embeddings.
#[test]
fn keep_embeddings_on_unchanged_logs_says_what_it_kept() {
    let dir = tempfile::tempdir().unwrap();
    let index = dir.path().join("index");
    let copied = std::process::Command::new("cp").args(["-a", s(default_index()), s(&index)]).status();
    assert!(copied.unwrap().success());
    let [val, test] = held_out();
    let out = ok(&["index", "build", "--logs", s(&val), s(&test), "--index", s(&index), "--keep-embeddings"]);
    assert!(out.contains("2 unchanged"), "{out}");
    assert!(
        out.contains("note: 2 unchanged logs were not tagged, so their embeddings were not kept"),
        "{out}"
    );
    assert!(out.contains("index rebuild --keep-embeddings"), "{out}");
    let o = run(&["index", "retag", "--index", s(&index), "--attr", "causes_blocked"]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert_eq!(stderr.matches("no stored embeddings for this log").count(), 2, "{stderr}");
    assert!(!stderr.contains("was the index built with"), "{stderr}");
    // The rebuild keeps every log's, and the retag then works.
    let out = ok(&["index", "rebuild", "--index", s(&index), "--keep-embeddings"]);
    assert!(!out.contains("embeddings were not kept"), "{out}");
    let out = ok(&["index", "retag", "--index", s(&index), "--attr", "causes_blocked"]);
    assert!(out.contains("in 2 logs") && out.contains("0 failed"), "{out}");
}

/// A search without hits on a learned index (fractional scores) says how close the nearest
/// miss came: a minimum score just below it finds hits, one just above it none.
#[test]
fn zero_hits_report_the_nearest_miss() {
    let index = default_index();
    let query = "(stopped AND NOT parked) IN front";
    let o = run(&[query, "--index", s(index), "--min-score", "1"]);
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    let miss: f32 = stderr
        .split("the nearest miss scores ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .unwrap_or_else(|| panic!("no nearest miss in {stderr}"))
        .parse()
        .unwrap();
    assert!(miss > 0.0 && miss < 1.0, "{stderr}");
    assert!(stderr.contains(" s (") && stderr.contains(".mcap)"), "names the log and time: {stderr}");
    assert!(
        stderr.contains("try: --min-score") && stderr.contains("a wider region than `IN front`"),
        "{stderr}"
    );
    let below = format!("{:.3}", miss - 0.0015);
    let o = run(&[query, "--index", s(index), "--min-score", &below, "--json"]);
    assert_eq!(o.status.code(), Some(0), "a hit at {below}: {}", String::from_utf8_lossy(&o.stderr));
    let above = format!("{:.3}", miss + 0.0015);
    let o = run(&[query, "--index", s(index), "--min-score", &above]);
    assert_eq!(o.status.code(), Some(1), "nothing at {above}: {}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn map_tags_come_from_the_map_unless_asked_for_the_network() {
    // The default index reads three_way / four_way off the map: the very columns the track
    // tagger writes for the same logs, at every timestep the learned tagger tags.
    let [val, test] = held_out();
    let dir = tempfile::tempdir().unwrap();
    let track = dir.path().join("track");
    ok(&["index", "build", "--logs", s(&val), s(&test), "--index", s(&track), "--tagger", "track"]);
    let (learned, truth) = (Searcher::open(default_index()).unwrap(), Searcher::open(&track).unwrap());
    assert_eq!(learned.manifest().map_tags, Some(sdvsearch::tagger::MapTags::Rule));
    assert_eq!(truth.manifest().map_tags, None);
    let mut compared = 0;
    let mut positive = 0;
    for r in learned.log_refs().unwrap() {
        let key = learned.log(r).unwrap().key;
        let t = truth.find_log(&key).unwrap().expect("the same log in both indexes");
        let (x, y) = (learned.all_columns(r).unwrap(), truth.all_columns(t).unwrap());
        for attr in [Attribute::ThreeWay, Attribute::FourWay] {
            for &region in Region::ALL {
                let slot = Column::Score(attr, region).slot();
                for (i, ms) in x.times_ms.iter().enumerate() {
                    let j = y.times_ms.iter().position(|m| m == ms).expect("the track index has every frame");
                    assert_eq!(x.values[slot][i], y.values[slot][j], "{key} {attr} {region} at {ms} ms");
                    compared += 1;
                    positive += usize::from(x.values[slot][i] > 0.5);
                }
            }
        }
    }
    assert!(compared > 100 && positive > 0, "{positive} of {compared}");

    // The network's own map tags on request, recorded in the manifest; an incremental
    // build with the other source is refused, and so is retagging a map tag of an index
    // that reads them off the map.
    let net = dir.path().join("net");
    ok(&["index", "build", "--logs", s(&test), "--index", s(&net), "--map-tags", "learned"]);
    assert_eq!(Searcher::open(&net).unwrap().manifest().map_tags, Some(sdvsearch::tagger::MapTags::Learned));
    let o = run(&["index", "build", "--logs", s(&val), "--index", s(&net), "--map-tags", "rule"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("map tags by `learned`") && err.contains("--map-tags rule"),
        "{err}"
    );
    // Without --map-tags, the incremental build keeps the index's source.
    ok(&["index", "build", "--logs", s(&val), "--index", s(&net)]);
    let o = run(&["index", "retag", "--index", s(default_index()), "--attr", "four_way"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("off the map") && err.contains("--map-tags learned"),
        "{err}"
    );
    let o = run(&[
        "index",
        "build",
        "--logs",
        s(&val),
        "--index",
        s(&track),
        "--tagger",
        "track",
        "--map-tags",
        "rule",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("--map-tags is for the learned tagger"));
}
