//! The search path end to end with the real binary: a simulated fleet (real SUMO runs),
//! `index build` (incremental, bad logs, killed builds), searches, saved queries and
//! `eval-queries` against the fleet's ground truth.

use crate::util::{bin, fleet, fleet_index, run, s, text};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

fn logs_of(dir: &Path) -> Vec<PathBuf> {
    sdvsearch::inspect::find_logs(dir).unwrap()
}

/// A copy of the fleet's logs (optionally `copies` times each) in a fresh directory.
fn copy_fleet(copies: usize) -> PathBuf {
    let dir = crate::util::fresh("copy").join("logs");
    fs::create_dir_all(&dir).unwrap();
    for (i, log) in logs_of(fleet()).iter().enumerate() {
        for c in 0..copies {
            fs::copy(log, dir.join(format!("log{i}-copy{c}.mcap"))).unwrap();
        }
    }
    dir
}

fn build(logs: &Path, index: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["index", "build", "--tagger", "track", "--logs", s(logs), "--index", s(index)];
    args.extend_from_slice(extra);
    run(&args)
}

fn stats(index: &Path) -> serde_json::Value {
    let o = run(&["index", "stats", "--index", s(index), "--json"]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "stats failed: {stderr}");
    serde_json::from_str(&stdout).unwrap()
}

/// Timesteps of the logs in `dir`, as the index counts them (one per actor frame).
fn expected_timesteps(dir: &Path) -> u64 {
    logs_of(dir)
        .iter()
        .map(|p| {
            let log = sdvsearch::log::read::read_log(p, &sdvsearch::log::read::ReadOptions::without_lidar())
                .unwrap();
            log.actors.len() as u64
        })
        .sum()
}

/// The track tagger on every actor against the ground truth of every actor, and on the
/// observed actors against the observed ones (`eval-queries`' default).
#[test]
fn eval_queries_with_the_track_tagger_is_perfect() {
    let all = fleet_index();
    let tmp = tempfile::tempdir().unwrap();
    let observed = tmp.path().join("index");
    let o =
        run(&["index", "build", "--tagger", "track-observed", "--logs", s(fleet()), "--index", s(&observed)]);
    assert!(o.status.success(), "{:?}", text(&o));
    let mut positives = Vec::new();
    for (index, truth) in [(all, "0"), (observed.as_path(), "1")] {
        let o = run(&[
            "eval-queries",
            "--logs",
            s(fleet()),
            "--index",
            s(index),
            "--min-lidar-points",
            truth,
            "--json",
        ]);
        positives.push(check_perfect(&o));
    }
    assert_ne!(positives[0], positives[1], "hidden actors change some queries' positive timestamps");
}

/// Asserts that an `eval-queries` report is perfect; returns its positive timestamps.
fn check_perfect(o: &Output) -> u64 {
    let (stdout, stderr) = text(o);
    assert!(o.status.success(), "{stdout}\n{stderr}");
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(report["logs"], 6);
    let mut total = 0;
    let queries = report["queries"].as_array().unwrap();
    assert!(queries.len() >= 10, "{queries:?}");
    let mut with_positives = 0;
    for q in queries {
        let tp = q["timestamps"]["tp"].as_u64().unwrap();
        for (level, positives) in
            [("log_balanced_accuracy", "logs"), ("timestamp_balanced_accuracy", "timestamps")]
        {
            if q[positives]["tp"].as_u64().unwrap() + q[positives]["fn_"].as_u64().unwrap() == 0 {
                // Nothing to retrieve: no balanced accuracy (n/a), not a perfect score.
                assert!(q[level].is_null(), "{}: {level} = {}", q["name"], q[level]);
                continue;
            }
            let ba = q[level].as_f64().unwrap();
            assert!(ba > 0.999_999, "{}: {level} = {ba}", q["name"]);
        }
        total += tp;
        if tp > 0 {
            with_positives += 1;
        }
    }
    // The check means something only if the queries find things in the fleet.
    assert!(with_positives >= 5, "only {with_positives} saved queries have positives: {stdout}");
    total
}

/// Compositions hold at one vehicle: every hit frame of the track tagger's index has a
/// vehicle that satisfies every conjunct, and every frame where one clearly does is a hit,
/// by `tests/scripts/check_places.py`, which reads the logs with the Python `mcap`
/// packages and applies the tags and the map itself.
#[test]
fn compositions_hold_at_one_vehicle_by_an_independent_check() {
    let index = fleet_index();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scripts/check_places.py");
    let work = tempfile::tempdir().unwrap();
    let specs = [
        (
            "(blocked_by AND four_way) IN front",
            r#"{"tags": ["blocked_by"], "map": "four_way", "region": "front"}"#,
        ),
        (
            "blocked_by AND 4-way IN front",
            r#"{"tags": ["blocked_by"], "map": "four_way", "region": "front"}"#,
        ),
        ("(stopped AND four_way) IN front", r#"{"tags": ["stopped"], "map": "four_way", "region": "front"}"#),
        (
            "(stopped AND NOT parked) IN front",
            r#"{"tags": ["stopped"], "not_tags": ["parked"], "region": "front"}"#,
        ),
        ("stopped AND braking", r#"{"tags": ["stopped", "braking"], "region": "full"}"#),
        (
            "braking_for AND intersection",
            r#"{"tags": ["braking_for"], "in_intersection": true, "region": "full"}"#,
        ),
        (
            "(keeping_lane AND intersection) IN behind",
            r#"{"tags": ["keeping_lane"], "in_intersection": true, "region": "behind"}"#,
        ),
    ];
    // Every query's hits, and its spec, in files; then each log is checked once for all.
    let mut pairs = Vec::new();
    for (i, (query, spec)) in specs.iter().enumerate() {
        let o = run(&[query, "--index", s(index), "--json", "--gap", "0", "--limit", "100000"]);
        let (stdout, stderr) = text(&o);
        assert!(o.status.code() == Some(0) || o.status.code() == Some(1), "{query}: {stdout}\n{stderr}");
        let hits = work.path().join(format!("hits{i}.jsonl"));
        let spec_path = work.path().join(format!("spec{i}.json"));
        fs::write(&hits, &stdout).unwrap();
        fs::write(&spec_path, spec).unwrap();
        pairs.extend([hits, spec_path]);
        // Every hit names its place: a vehicle with a track, in front where asked.
        for line in stdout.lines() {
            let h: serde_json::Value = serde_json::from_str(line).unwrap();
            let place = &h["place"];
            assert_eq!(place["kind"], "vehicle", "{query}: {h}");
            assert!(place["track_id"].is_string(), "{query}: {h}");
            assert!(place["score"].as_f64().unwrap() >= 0.5, "{query}: {h}");
            if query.contains("IN front") {
                assert!(place["regions"].as_array().unwrap().iter().any(|r| r == "front"), "{query}: {h}");
            }
        }
    }
    let (mut hit_frames, mut clear) = (0, 0);
    for log in logs_of(fleet()) {
        let o = Command::new("python3").arg(&script).arg(&log).args(&pairs).output().unwrap();
        let (out, err) = text(&o);
        assert!(o.status.success(), "{out}\n{err}");
        let results: Vec<serde_json::Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(results.len(), specs.len(), "{out}");
        for ((query, _), r) in specs.iter().zip(&results) {
            assert_eq!(
                r["unsupported"].as_array().unwrap().len(),
                0,
                "{query} in {}: hit frames with no single vehicle: {r}",
                log.display()
            );
            assert_eq!(
                r["missed"].as_array().unwrap().len(),
                0,
                "{query} in {}: frames with such a vehicle that are no hit: {r}",
                log.display()
            );
            hit_frames += r["hit_frames"].as_u64().unwrap();
            clear += r["clear"].as_u64().unwrap();
        }
    }
    // The check means something only if the fleet has such moments.
    assert!(hit_frames > 50 && clear > 20, "{hit_frames} hit frames, {clear} clear frames");
}

#[test]
fn search_prints_ranked_spans_and_exit_codes_follow_the_outcome() {
    let index = fleet_index();
    // Pedestrians on crosswalks are everywhere in these networks.
    let o = run(&["pedestrian_density IN crosswalk", "--index", s(index), "--json", "--limit", "1000"]);
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{stdout}\n{stderr}");
    let hits: Vec<serde_json::Value> = stdout.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert!(!hits.is_empty());
    let mut last = f64::INFINITY;
    for (i, h) in hits.iter().enumerate() {
        assert_eq!(h["rank"], i as u64 + 1);
        // Whole milliseconds from the log's start, and the same moments in absolute time.
        let ms = |k: &str| h[k].as_u64().unwrap_or_else(|| panic!("{k} is not whole ms: {h}"));
        let (a, b, best) = (ms("start_ms"), ms("end_ms"), ms("best_ms"));
        assert!(a < b && a <= best && best < b, "{h}");
        assert!(b <= 12_500, "{h}");
        let ns = |k: &str| h[k].as_u64().unwrap();
        assert_eq!(ns("best_ns") - ns("start_ns"), (best - a) * 1_000_000, "{h}");
        assert_eq!(ns("end_ns") - ns("start_ns"), (b - a) * 1_000_000, "{h}");
        let time = h["best_time"].as_str().unwrap();
        assert!(time.len() == 24 && time.ends_with('Z') && time.as_bytes()[10] == b'T', "{h}");
        assert_eq!(&time[20..23], format!("{:03}", ns("best_ns") / 1_000_000 % 1000), "{h}");
        let score = h["score"].as_f64().unwrap();
        assert!(score <= last + 1e-9, "not ranked by score: {h}");
        last = score;
        assert!(score >= 0.5);
        assert!(Path::new(h["path"].as_str().unwrap()).exists());
        assert_eq!(h["why"][0]["operand"], "pedestrian_density >= 1 IN crosswalk");
    }
    // Spans of one log do not overlap and are separated by more than the gap.
    let mut by_log = std::collections::BTreeMap::<String, Vec<(f64, f64)>>::new();
    for h in &hits {
        by_log
            .entry(h["log_id"].to_string())
            .or_default()
            .push((h["start_ms"].as_f64().unwrap() / 1e3, h["end_ms"].as_f64().unwrap() / 1e3));
    }
    for spans in by_log.values_mut() {
        spans.sort_by(|a, b| a.0.total_cmp(&b.0));
        for w in spans.windows(2) {
            assert!(w[1].0 - w[0].1 > 0.5 - 1e-9, "{spans:?}");
        }
    }

    // The table.
    let o = run(&["pedestrian_density IN crosswalk", "--index", s(index), "--limit", "2"]);
    let (stdout, _) = text(&o);
    assert!(
        stdout.contains("span (s)") && stdout.contains("pedestrian_density >= 1 IN crosswalk: 1.00"),
        "{stdout}"
    );

    // No hits: exit 1, and stderr says how close the nearest miss came and what to try.
    let o = run(&["vehicle_density >= 5000", "--index", s(index)]);
    assert_eq!(o.status.code(), Some(1), "{:?}", text(&o));
    assert!(text(&o).0.starts_with("0 hits"));
    assert!(text(&o).1.contains("no hits: no frame of the"), "{:?}", text(&o));
    // (The nearest miss itself is tested on a learned index, whose scores are not 0 or 1:
    // tests/learned.rs.) What to try follows the query: its scopes, its strict thresholds.
    let o = run(&["braking > 0.99 IN front WHILE vehicle_density >= 5000", "--index", s(index)]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("a wider region than `IN front`"), "{stderr}");
    assert!(stderr.contains("instead of `braking > 0.99`"), "{stderr}");

    // Errors: exit 2, with the query underlined and a suggestion.
    let o = run(&["braking AND fourway IN front", "--index", s(index)]);
    assert_eq!(o.status.code(), Some(2));
    let (_, stderr) = text(&o);
    assert!(
        stderr.contains("unknown attribute `fourway`")
            && stderr.contains("^^^^^^^")
            && stderr.contains("four_way"),
        "{stderr}"
    );
    let o = run(&["braking AND (stopped", "--index", s(index)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("unclosed"), "{:?}", text(&o));
    let o = run(&["braking", "--index", "/nonexistent/index"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("no index at /nonexistent/index"), "{:?}", text(&o));
    let long = "braking AND ".repeat(500) + "stopped";
    let o = run(&[&long, "--index", s(index)]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn saved_queries_explain_and_the_environment_variable() {
    let index = fleet_index();
    let o = bin()
        .args(["--saved", "pedestrian-cross", "--explain"])
        .env("SDVSEARCH_INDEX", index)
        .output()
        .unwrap();
    let (stdout, stderr) = text(&o);
    assert!(o.status.code() == Some(0) || o.status.code() == Some(1), "{stdout}\n{stderr}");
    assert!(stdout.contains("saved:    pedestrian-crosswalk-front"), "{stdout}");
    assert!(stdout.contains("plan:") && stdout.contains("candidates:"), "{stdout}");
    if o.status.code() == Some(0) {
        assert!(stdout.contains("best hit:"), "{stdout}");
    }
    let o = run(&["--saved", "no-such-query", "--index", s(index)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("no saved query `no-such-query`"), "{:?}", text(&o));
}

/// A log moved within the indexed directory, and then the whole directory moved: the index
/// recognises each log by its content and moves its documents, tagging nothing again; the
/// columns under the new path are the ones indexed under the old.
#[test]
fn moved_logs_are_recognised_by_content_not_tagged_again() {
    let logs = copy_fleet(1);
    let index = logs.parent().unwrap().join("index");
    let total = expected_timesteps(&logs);
    let (stdout, _) = text(&build(&logs, &index, &[]));
    assert!(stdout.contains("6 added"), "{stdout}");
    let columns_of = |key: &str| {
        let searcher = sdvsearch::index::Searcher::open(&index).unwrap();
        let r = searcher.find_log(key).unwrap().unwrap_or_else(|| panic!("{key} not in the index"));
        searcher.all_columns(r).unwrap().values
    };
    let a = fs::canonicalize(&logs_of(&logs)[0]).unwrap();
    let before = columns_of(&a.to_string_lossy());

    fs::create_dir_all(logs.join("moved")).unwrap();
    let moved = logs.join("moved").join(a.file_name().unwrap());
    fs::rename(&a, &moved).unwrap();
    let (stdout, stderr) = text(&build(&logs, &index, &[]));
    assert!(
        stdout.contains("0 added, 0 replaced, 5 unchanged, 0 removed, 1 moved, 0 failed"),
        "{stdout}\n{stderr}"
    );
    let st = stats(&index);
    assert_eq!((st["logs"].as_u64(), st["timesteps"].as_u64()), (Some(6), Some(total)));
    let moved = fs::canonicalize(&moved).unwrap();
    assert_eq!(columns_of(&moved.to_string_lossy()), before);
    let searcher = sdvsearch::index::Searcher::open(&index).unwrap();
    assert!(searcher.find_log(&a.to_string_lossy()).unwrap().is_none(), "the old path is gone");

    // The whole directory under a new name, indexed from there.
    let elsewhere = logs.parent().unwrap().join("logs-elsewhere");
    fs::rename(&logs, &elsewhere).unwrap();
    let (stdout, stderr) = text(&build(&elsewhere, &index, &[]));
    assert!(stdout.contains("0 added") && stdout.contains("6 moved, 0 failed"), "{stdout}\n{stderr}");
    let st = stats(&index);
    assert_eq!((st["logs"].as_u64(), st["timesteps"].as_u64()), (Some(6), Some(total)));
}

#[test]
fn incremental_builds_skip_replace_and_remove() {
    let logs = copy_fleet(1);
    let index = logs.parent().unwrap().join("index");
    let total = expected_timesteps(&logs);
    let (stdout, _) = text(&build(&logs, &index, &[]));
    assert!(stdout.contains("6 added, 0 replaced, 0 unchanged"), "{stdout}");
    let (stdout, _) = text(&build(&logs, &index, &[]));
    assert!(stdout.contains("0 added, 0 replaced, 6 unchanged"), "{stdout}");
    assert_eq!(stats(&index)["timesteps"], total);

    // Replace one log's content with another's: it is re-indexed, not duplicated.
    let all = logs_of(&logs);
    let (a, b) = (&all[0], &all[1]);
    let steps = |p: &Path| {
        sdvsearch::log::read::read_log(p, &sdvsearch::log::read::ReadOptions::without_lidar())
            .unwrap()
            .actors
            .len() as u64
    };
    let new_total = total - steps(a) + steps(b);
    std::thread::sleep(Duration::from_millis(20));
    fs::copy(b, a).unwrap();
    let (stdout, _) = text(&build(&logs, &index, &[]));
    assert!(stdout.contains("0 added, 1 replaced, 5 unchanged"), "{stdout}");
    let st = stats(&index);
    assert_eq!((st["logs"].as_u64(), st["timesteps"].as_u64()), (Some(6), Some(new_total)));

    // A vanished log leaves the index.
    fs::remove_file(&all[2]).unwrap();
    let (stdout, _) = text(&build(&logs, &index, &[]));
    assert!(stdout.contains("1 removed"), "{stdout}");
    assert_eq!(stats(&index)["logs"], 5);

    // Rebuild from the recorded directory: same content, a new generation.
    let before = stats(&index);
    let o = run(&["index", "rebuild", "--tagger", "track", "--index", s(&index)]);
    assert!(o.status.success(), "{:?}", text(&o));
    let after = stats(&index);
    assert_eq!(
        (after["logs"].clone(), after["timesteps"].clone()),
        (before["logs"].clone(), before["timesteps"].clone())
    );
    assert_ne!(after["generation"], before["generation"]);
    assert_eq!(
        fs::read_dir(&index)
            .unwrap()
            .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with("gen-"))
            .count(),
        1
    );
}

#[test]
fn bad_logs_are_reported_and_skipped() {
    let logs = copy_fleet(1);
    let index = logs.parent().unwrap().join("index");
    let good = logs_of(&logs);
    let bytes = fs::read(&good[0]).unwrap();
    fs::write(logs.join("truncated.mcap"), &bytes[..bytes.len() / 2]).unwrap();
    fs::write(logs.join("garbage.mcap"), b"this is not an mcap file at all").unwrap();
    let o = build(&logs, &index, &[]);
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{stdout}\n{stderr}");
    assert!(stdout.contains("6 added") && stdout.contains("2 failed"), "{stdout}");
    assert!(stderr.contains("truncated.mcap") && stderr.contains("garbage.mcap"), "{stderr}");
    // One line per bad log, naming it once, then where and what is wrong.
    let lines: Vec<&str> = stderr.lines().filter(|l| l.starts_with("skipped: ")).collect();
    assert_eq!(lines.len(), 2, "{stderr}");
    for l in &lines {
        assert_eq!(l.matches(".mcap").count(), 1, "{l}");
    }
    assert!(lines.iter().any(|l| l.contains("truncated.mcap: at byte")), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(stats(&index)["logs"], 6);
    // Searching the index still works.
    let o = run(&["pedestrian_density IN crosswalk", "--index", s(&index)]);
    assert_eq!(o.status.code(), Some(0), "{:?}", text(&o));
}

/// `index build` in the background, one log at a time and a commit after each (slow, so
/// that kills and searches land in the middle of it).
fn slow_build(logs: &Path, index: &Path) -> std::process::Child {
    bin()
        .args([
            "index",
            "build",
            "--tagger",
            "track",
            "--logs",
            s(logs),
            "--index",
            s(index),
            "--jobs",
            "1",
            "--commit-every",
            "1",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// Kill the indexer at random moments, over and over; the index must always open at its
/// last commit, and the final build must leave every log exactly once.
#[test]
fn killed_builds_leave_a_consistent_index() {
    let logs = copy_fleet(4); // 24 logs
    let index = logs.parent().unwrap().join("index");
    let total = expected_timesteps(&logs);
    let mut rng_state = 0x2545_f491_u64;
    let mut next = || {
        rng_state ^= rng_state << 13;
        rng_state ^= rng_state >> 7;
        rng_state ^= rng_state << 17;
        rng_state
    };
    let mut last_logs = 0;
    let mut kills = 0;
    for round in 0..12 {
        let mut child = slow_build(&logs, &index);
        let delay = 30 + next() % 400;
        std::thread::sleep(Duration::from_millis(delay));
        if child.try_wait().unwrap().is_none() {
            child.kill().unwrap();
            kills += 1;
        }
        child.wait().unwrap();
        // Whatever was committed is readable and whole.
        if index.join("sdvsearch-index.json").exists() {
            let st = stats(&index);
            let n = st["logs"].as_u64().unwrap();
            assert!(n >= last_logs && n <= 24, "round {round}: {n} logs after {last_logs}");
            last_logs = n;
            // While a build runs, searches answer from the last commit.
            let o = run(&["pedestrian_density IN crosswalk", "--index", s(&index)]);
            assert!(matches!(o.status.code(), Some(0) | Some(1)), "round {round}: {:?}", text(&o));
        }
    }
    assert!(kills >= 3, "only {kills} builds were killed: make the delays shorter");
    let o = build(&logs, &index, &[]);
    assert!(o.status.success(), "{:?}", text(&o));
    let st = stats(&index);
    assert_eq!(st["logs"], 24);
    assert_eq!(st["timesteps"], total);
    // Nothing duplicated: a query that holds on every frame returns every timestep once.
    let o =
        run(&["vehicle_density >= 0", "--index", s(&index), "--json", "--limit", "100000", "--gap", "0ms"]);
    let hits: Vec<serde_json::Value> = text(&o).0.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let mut per_log = std::collections::BTreeMap::<String, usize>::new();
    for h in &hits {
        *per_log.entry(h["path"].as_str().unwrap().to_string()).or_default() += 1;
    }
    assert_eq!(per_log.len(), 24);
    assert!(per_log.values().all(|&n| n == 1), "{per_log:?}");
}

#[test]
fn a_search_during_a_build_reads_the_last_commit() {
    let logs = copy_fleet(3);
    let index = logs.parent().unwrap().join("index");
    // A first, complete build of a subset.
    let first = logs.parent().unwrap().join("first");
    fs::create_dir_all(&first).unwrap();
    for p in logs_of(&logs).iter().take(3) {
        fs::copy(p, first.join(p.file_name().unwrap())).unwrap();
    }
    assert!(build(&first, &index, &[]).status.success());
    let mut child = slow_build(&logs, &index);
    let mut searched = 0;
    while child.try_wait().unwrap().is_none() && searched < 20 {
        let o = run(&["pedestrian_density IN crosswalk", "--index", s(&index), "--json", "--limit", "1"]);
        assert!(matches!(o.status.code(), Some(0) | Some(1)), "{:?}", text(&o));
        searched += 1;
    }
    assert!(child.wait().unwrap().success());
    assert!(searched > 0);
    assert_eq!(stats(&index)["logs"], 3 + 18);
}

/// Runs the binary with stdout a pipe whose reader is already closed (`| head` that has
/// read enough).
fn run_into_closed_pipe(args: &[&str]) -> Output {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    bin().args(args).stdout(writer).stderr(Stdio::piped()).output().unwrap()
}

/// `index export --ndjson`: every document of the index, one JSON object per line, shaped as
/// the Quickwit doc mapping says (arrays where it says `array<...>`, `meta` an object), with
/// the stored values: the score columns read back from the export equal the index's.
#[test]
fn export_ndjson_writes_the_index_documents_in_the_doc_mapping() {
    let index = fleet_index();
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("docs.ndjson");
    let o = run(&["index", "export", "--ndjson", "--index", s(index), "--out", s(&file)]);
    let (_, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    let mapping = sdvsearch::index::schema::quickwit_index_config();
    let fields: std::collections::BTreeMap<String, String> = mapping["doc_mapping"]["field_mappings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f["name"].as_str().unwrap().to_string(), f["type"].as_str().unwrap().to_string()))
        .collect();
    let searcher = sdvsearch::index::Searcher::open(index).unwrap();
    let text = fs::read_to_string(&file).unwrap();
    let docs: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let logs = searcher.num_logs().unwrap();
    assert_eq!(
        docs.len() as u64,
        logs + searcher.num_steps(),
        "a log document and a step document per timestep"
    );
    assert!(stderr.contains(&format!("exported {logs} logs, {} documents", docs.len())), "{stderr}");
    for d in &docs {
        for (name, value) in d.as_object().unwrap() {
            let ty = fields.get(name).unwrap_or_else(|| panic!("`{name}` is not in the doc mapping"));
            match ty.as_str() {
                t if t.starts_with("array<") => assert!(value.is_array(), "{name}: {value}"),
                "u64" => assert!(value.is_u64(), "{name}: {value}"),
                "i64" => assert!(value.is_i64(), "{name}: {value}"),
                "text" => assert!(value.is_string(), "{name}: {value}"),
                "json" => assert!(value.is_object(), "{name}: {value}"),
                other => panic!("{name}: unexpected type {other}"),
            }
        }
    }
    // The stored values: one log's `stopped` in front, step by step, and its present terms.
    let r = searcher.log_refs().unwrap()[0];
    let key = searcher.log(r).unwrap().key;
    let series = searcher.all_columns(r).unwrap();
    let slot = sdvsearch::pool::Column::Score(
        sdvsearch::labels::Attribute::Stopped,
        sdvsearch::labels::Region::Front,
    )
    .slot();
    let steps: Vec<&serde_json::Value> =
        docs.iter().filter(|d| d["log_key"] == key.as_str() && d["row"].as_u64() != Some(0)).collect();
    assert_eq!(steps.len(), series.times_ms.len());
    let head = docs.iter().find(|d| d["log_key"] == key.as_str() && d["row"] == 0).unwrap();
    assert_eq!(head["kind"], "log");
    assert_eq!(head["meta"]["key"], key.as_str());
    let mut on = 0;
    for (k, d) in steps.iter().enumerate() {
        assert_eq!(d["t_ms"].as_u64(), Some(series.times_ms[k]));
        let stored = series.values[slot][k];
        let exported = d["s_stopped_front"].as_u64().unwrap() as f32 * 0.01 / 2.0; // q * step / 2
        assert!((stored - exported).abs() < 1e-4, "step {k}: {stored} vs {exported}");
        let present = d["present"].as_array().is_some_and(|p| p.iter().any(|t| t == "stopped@front"));
        assert_eq!(present, stored > 0.0, "step {k}");
        on += usize::from(present);
    }
    assert!(on > 0, "the log has stopped vehicles in front");
}

/// `sdvsearch QUERY | head -1` and the like: a closed pipe ends the command quietly with
/// exit code 0, as ripgrep does, never with a panic.
#[test]
fn a_closed_stdout_pipe_is_a_quiet_exit() {
    let index = fleet_index();
    let cases: Vec<Vec<&str>> = vec![
        vec!["pedestrian_density IN crosswalk", "--index", s(index)],
        vec!["pedestrian_density IN crosswalk", "--index", s(index), "--json"],
        vec!["pedestrian_density IN crosswalk", "--index", s(index), "--explain"],
        vec!["index", "doc-mapping"],
        vec!["index", "export", "--ndjson", "--index", s(index)],
        vec!["index", "stats", "--index", s(index)],
        vec!["queries"],
    ];
    for args in cases {
        let o = run_into_closed_pipe(&args);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(0), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked") && !stderr.contains("Broken pipe"), "{args:?}: {stderr}");
    }
}

/// The "why" of a hit shows the value behind a score: the count of a density test, the
/// speed in m/s of a speed test, not only the test's 1.00.
#[test]
fn why_shows_the_values_behind_the_scores() {
    let index = fleet_index();
    let o = run(&["vehicle_density >= 2", "--index", s(index), "--json", "--limit", "50"]);
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    for line in stdout.lines() {
        let h: serde_json::Value = serde_json::from_str(line).unwrap();
        let why = &h["why"][0];
        assert_eq!(why["operand"], "vehicle_density >= 2", "{h}");
        assert_eq!(why["attribute"], "vehicle_density", "{h}");
        assert!(why["value"].as_f64().unwrap() >= 2.0 - 1e-6, "{h}");
    }
    let o = run(&["speed > 5 IN front", "--index", s(index), "--json", "--limit", "50"]);
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    for line in stdout.lines() {
        let h: serde_json::Value = serde_json::from_str(line).unwrap();
        let v = h["why"][0]["value"].as_f64().unwrap_or_else(|| panic!("no speed: {h}"));
        assert!(v > 5.0 && v < 40.0, "{h}");
    }
    let o = run(&["speed > 5 IN front", "--index", s(index), "--limit", "1"]);
    let table = text(&o).0;
    assert!(table.contains("speed > 5 IN front: 1.00 (") && table.contains(" m/s)"), "{table}");
    let o = run(&["vehicle_density >= 2 IN front", "--index", s(index), "--explain", "--limit", "1"]);
    let explain = text(&o).0;
    assert!(explain.contains("why:      vehicle_density >= 2 IN front: 1.00 ("), "{explain}");
}
