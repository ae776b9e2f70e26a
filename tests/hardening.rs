//! What a hostile user tries, run by the real binary: logs that expand enormously (written
//! byte by byte by `tests/scripts/hostile_logs.py`, not by us) under a memory limit, a map
//! vertex a million kilometres away, FIFOs named like logs, outputs that name their input,
//! read-only and damaged indexes, and builds and rebuilds killed at random moments.

use std::io::Read;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::util::{bin, fleet, fleet_index, python, run, s, script, text};
use rand::{Rng, SeedableRng};

fn fleet_logs() -> Vec<PathBuf> {
    sdvsearch::inspect::find_logs(fleet()).unwrap()
}

/// A finished command: exit code (`None`: killed by a signal), output, peak resident
/// memory in bytes.
struct Finished {
    code: Option<i32>,
    stdout: String,
    stderr: String,
    peak_rss: u64,
}

/// Runs the binary with its address space limited to `limit` bytes and a wall-clock
/// deadline (killed past it, which the caller sees as `code: None`), and measures its peak
/// resident memory.
fn run_bounded(args: &[&str], limit: u64, deadline: Duration) -> Finished {
    let mut cmd = bin();
    cmd.args(args).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    // SAFETY: setrlimit is async-signal-safe, and the closure touches no memory of the
    // parent beyond the copied `limit`.
    unsafe {
        cmd.pre_exec(move || {
            let rlim = libc::rlimit { rlim_cur: limit, rlim_max: limit };
            if libc::setrlimit(libc::RLIMIT_AS, &rlim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    // Reaped by wait4 below (for its resource usage), not by `Child::wait`.
    #[allow(clippy::zombie_processes)]
    let mut child = cmd.spawn().expect("the binary starts");
    let pid = child.id() as libc::pid_t;
    let mut out = child.stdout.take().unwrap();
    let mut err = child.stderr.take().unwrap();
    let readers = [
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = out.read_to_string(&mut s);
            s
        }),
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = err.read_to_string(&mut s);
            s
        }),
    ];
    let started = Instant::now();
    let (status, usage) = loop {
        let mut status = 0;
        // SAFETY: `usage` is plain old data that wait4 fills in.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        // SAFETY: waits for our own child; the pointers are to live locals.
        let r = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut usage) };
        if r == pid {
            break (status, usage);
        }
        assert!(r == 0, "wait4 failed: {}", std::io::Error::last_os_error());
        if started.elapsed() > deadline {
            // SAFETY: signals our own child, which has not been reaped yet.
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let [stdout, stderr] = readers.map(|r| r.join().unwrap());
    let code = libc::WIFEXITED(status).then(|| libc::WEXITSTATUS(status));
    Finished { code, stdout, stderr, peak_rss: usage.ru_maxrss as u64 * 1024 }
}

const GIB: u64 = 1 << 30;

#[test]
fn amplifying_logs_are_refused_in_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    python(&[s(&script("hostile_logs.py")), s(dir.path()), "400"]);
    let logs = sdvsearch::inspect::find_logs(dir.path()).unwrap();
    assert_eq!(logs.len(), 5, "{logs:?}");
    for log in &logs {
        assert!(std::fs::metadata(log).unwrap().len() < 10 << 20, "{} is a small file", log.display());
        let index = dir.path().join("index");
        let export = dir.path().join("export.mcap");
        let commands: [Vec<&str>; 3] = [
            vec!["inspect", s(log)],
            vec!["index", "build", "--logs", s(log), "--index", s(&index), "--tagger", "learned"],
            vec!["export", s(log), "--out", s(&export)],
        ];
        for args in &commands {
            // Under 1.5 GiB of address space (the learned tagger included): an allocation
            // of gigabytes would abort; the peak must stay under 1 GiB.
            let f = run_bounded(args, 3 * GIB / 2, Duration::from_secs(120));
            let what = format!("sdvsearch {}:\n{}{}", args.join(" "), f.stdout, f.stderr);
            assert_eq!(f.code, Some(2), "{what}");
            assert!(!f.stderr.contains("panicked") && !f.stderr.contains("memory allocation"), "{what}");
            let name = log.file_name().unwrap().to_str().unwrap();
            assert!(
                f.stderr
                    .lines()
                    .any(|l| (l.starts_with("error: ") || l.starts_with("skipped: ")) && l.contains(name)),
                "one line names the log: {what}"
            );
            assert!(f.peak_rss < GIB, "peak memory {} MB: {what}", f.peak_rss >> 20);
        }
    }
}

#[test]
fn many_frames_in_a_small_file_are_indexed_in_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("logs/many.mcap");
    std::fs::create_dir_all(log.parent().unwrap()).unwrap();
    // 20,000 frames (33 minutes) of one-point sweeps and one actor: about 2 MB on disk, and
    // a grid of every attribute per frame (about 0.7 MB each) for the tagger.
    python(&[s(&script("hostile_logs.py")), "many-frames", s(&fleet_logs()[0]), s(&log), "20000"]);
    assert!(std::fs::metadata(&log).unwrap().len() < 10 << 20);
    let index = dir.path().join("index");
    let args = ["index", "build", "--logs", s(&log), "--index", s(&index), "--tagger", "track"];
    let f = run_bounded(&args, 3 * GIB / 2, Duration::from_secs(300));
    assert_eq!(f.code, Some(0), "{}{}", f.stdout, f.stderr);
    assert!(f.stdout.contains("20000 timesteps"), "{}", f.stdout);
    assert!(f.peak_rss < GIB, "index build: peak memory {} MB", f.peak_rss >> 20);
    let out = dir.path().join("export.mcap");
    let f = run_bounded(
        &["export", s(&log), "--out", s(&out), "--tag", "stopped"],
        3 * GIB / 2,
        Duration::from_secs(300),
    );
    assert_eq!(f.code, Some(0), "{}{}", f.stdout, f.stderr);
    assert!(f.stdout.contains("20000 tag grids"), "{}", f.stdout);
    assert!(f.peak_rss < GIB, "export: peak memory {} MB", f.peak_rss >> 20);
}

#[test]
fn a_map_vertex_a_million_kilometres_away_costs_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let far = dir.path().join("logs/far.mcap");
    std::fs::create_dir_all(far.parent().unwrap()).unwrap();
    python(&[s(&script("hostile_logs.py")), "far-vertex", s(&fleet_logs()[0]), s(&far)]);
    let frames = dir.path().join("far.frames");
    // Rasterizing draws the map around the SDV at every frame, with the code the learned
    // tagger draws it with (without the network's cost).
    let f = run_bounded(
        &["rasterize", "--logs", s(&far), "--out", s(&frames), "--frame-stride", "1"],
        8 * GIB,
        Duration::from_secs(300),
    );
    assert_eq!(f.code, Some(0), "{}{}", f.stdout, f.stderr);
    assert!(f.stdout.contains("frames from 1 logs"), "{}", f.stdout);
}

/// Runs the binary with a deadline; panics when it is still running past it.
fn run_within(args: &[&str], deadline: Duration) -> Finished {
    let f = run_bounded(args, u64::MAX, deadline);
    assert!(f.code.is_some(), "sdvsearch {} hung (killed after {deadline:?})", args.join(" "));
    f
}

#[test]
fn fifos_named_like_logs_or_queries_are_reported_not_read() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    std::fs::copy(&fleet_logs()[0], logs.join("good.mcap")).unwrap();
    let fifo = logs.join("fifo.mcap");
    let made = Command::new("mkfifo").arg(&fifo).status().unwrap();
    assert!(made.success());
    let index = dir.path().join("index");
    let minute = Duration::from_secs(60);

    let f = run_within(
        &["index", "build", "--logs", s(&logs), "--index", s(&index), "--tagger", "track"],
        minute,
    );
    assert_eq!(f.code, Some(2), "{}{}", f.stdout, f.stderr);
    assert!(f.stdout.contains("1 added"), "{}", f.stdout);
    assert!(
        f.stderr.contains("fifo.mcap") && f.stderr.contains("not a regular file (a FIFO)"),
        "{}",
        f.stderr
    );

    let f = run_within(&["inspect", s(&fifo)], minute);
    assert_eq!(f.code, Some(2), "{}", f.stderr);
    assert!(f.stderr.starts_with("error: ") && f.stderr.contains("a FIFO"), "{}", f.stderr);

    let f = run_within(&["stats", s(&logs)], minute);
    assert!(f.stderr.contains("fifo.mcap"), "{}{}", f.stdout, f.stderr);
}

fn sha(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap()
}

#[test]
fn outputs_never_replace_their_input() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("log.mcap");
    std::fs::copy(&fleet_logs()[0], &log).unwrap();
    let alias = dir.path().join("alias.mcap");
    std::fs::hard_link(&log, &alias).unwrap();
    let before = sha(&log);
    for out in [&log, &alias] {
        for args in
            [vec!["export", s(&log), "--out", s(out)], vec!["render", s(&log), "--at", "1", "--out", s(out)]]
        {
            let o = run(&args);
            let (stdout, stderr) = text(&o);
            assert_eq!(o.status.code(), Some(2), "{args:?}: {stdout}{stderr}");
            assert!(stderr.starts_with("error: ") && stderr.contains("is the input"), "{stderr}");
        }
    }
    assert!(sha(&log) == before, "the log is unchanged");
}

/// A copy of the fleet's track index ([`fleet_index`]) in `dir`, for a test that changes it.
fn track_index(dir: &Path) -> PathBuf {
    let index = dir.join("index");
    copy_dir(fleet_index(), &index);
    index
}

/// The hits of `query` as (log id, rank, score), without timing.
fn hits(index: &Path, query: &str) -> Vec<(String, u64, String)> {
    let o = run(&[query, "--index", s(index), "--json"]);
    let (stdout, stderr) = text(&o);
    assert!(matches!(o.status.code(), Some(0 | 1)), "{stdout}{stderr}");
    stdout
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["log_id"].as_str().unwrap().to_string(), v["rank"].as_u64().unwrap(), v["score"].to_string())
        })
        .collect()
}

#[test]
fn a_read_only_index_is_searched_without_a_lock() {
    let dir = tempfile::tempdir().unwrap();
    let index = track_index(dir.path());
    let expected = hits(&index, "stopped IN front");
    assert!(!expected.is_empty());
    let exe = env!("CARGO_BIN_EXE_sdvsearch");
    let inside = format!(
        "mount --bind -o ro {i} {i} && if touch {i}/probe 2>/dev/null; then echo writable; exit 3; fi; \
         {exe} 'stopped IN front' --index {i} --json && {exe} index stats --index {i}",
        i = s(&index)
    );
    // A read-only bind mount in a private mount namespace (root), else the directory
    // made unwritable (any other user); never a test that passes without either.
    let o = Command::new("unshare").args(["-m", "sh", "-c", &inside]).output().unwrap();
    let (stdout, stderr) = if o.status.code() == Some(0) {
        text(&o)
    } else {
        assert!(!String::from_utf8_lossy(&o.stdout).contains("writable"), "the mount is read-only");
        let chmod = Command::new("chmod").args(["-R", "a-w", s(&index)]).status().unwrap();
        assert!(chmod.success());
        let probe = std::fs::File::create(index.join("probe"));
        assert!(
            probe.is_err(),
            "cannot make a read-only index here: unshare -m failed ({:?}) and chmod does not bind",
            text(&o)
        );
        let o = run(&["stopped IN front", "--index", s(&index), "--json"]);
        let stats = run(&["index", "stats", "--index", s(&index)]);
        let _ = Command::new("chmod").args(["-R", "u+w", s(&index)]).status();
        assert!(stats.status.success(), "{:?}", text(&stats));
        text(&o)
    };
    assert!(stderr.is_empty(), "{stderr}");
    let got: Vec<_> = stdout
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["log_id"].as_str().unwrap().to_string(), v["rank"].as_u64().unwrap(), v["score"].to_string())
        })
        .collect();
    assert_eq!(got, expected);
}

#[test]
fn damaged_index_files_are_errors_that_name_them() {
    let dir = tempfile::tempdir().unwrap();
    let good = fleet_index();
    let gen = good.join("gen-000001");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(32);
    let files: Vec<PathBuf> = std::fs::read_dir(&gen)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.extension().is_some_and(|e| {
                ["fast", "idx", "store", "term", "pos", "fieldnorm"].contains(&e.to_str().unwrap())
            })
        })
        .collect();
    assert!(files.len() >= 6, "{files:?}");
    let copy = dir.path().join("damaged");
    for (i, file) in files.iter().flat_map(|f| [f; 3]).enumerate() {
        let _ = std::fs::remove_dir_all(&copy);
        copy_dir(good, &copy);
        let target = copy.join("gen-000001").join(file.file_name().unwrap());
        let mut bytes = std::fs::read(&target).unwrap();
        // A byte of the file's body, which its footer's checksum covers; the footer itself
        // (JSON with tantivy's version and the checksum, its length, a magic number) has
        // bytes a flip leaves meaning the same (`"patch":0` to `"patch":1`).
        let n = bytes.len();
        let footer = 8 + u32::from_le_bytes(bytes[n - 8..n - 4].try_into().unwrap()) as usize;
        let at = rng.gen_range(0..n - footer);
        bytes[at] ^= 1 << (i % 8);
        std::fs::write(&target, bytes).unwrap();
        let o = run(&["index", "stats", "--index", s(&copy)]);
        let (stdout, stderr) = text(&o);
        assert_eq!(o.status.code(), Some(2), "{}: {stdout}{stderr}", target.display());
        assert!(
            stderr.starts_with("error: ") && stderr.contains(target.file_name().unwrap().to_str().unwrap()),
            "{stderr}"
        );
        for query in
            ["stopped IN front", "blocked_by AND four_way IN front", "braking THEN stopped WITHIN 5s"]
        {
            let o = run(&[query, "--index", s(&copy)]);
            let (stdout, stderr) = text(&o);
            assert!(matches!(o.status.code(), Some(0..=2)), "{query}: {stdout}{stderr}");
            assert!(!stderr.contains("panicked"), "{query}: {stderr}");
        }
    }
    // A segment's document count edited in meta.json.
    let _ = std::fs::remove_dir_all(&copy);
    copy_dir(good, &copy);
    let meta_path = copy.join("gen-000001/meta.json");
    let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&meta_path).unwrap()).unwrap();
    meta["segments"][0]["max_doc"] = serde_json::json!(3);
    std::fs::write(&meta_path, serde_json::to_vec(&meta).unwrap()).unwrap();
    for args in [
        vec!["index", "stats", "--index", s(&copy)],
        vec!["index", "build", "--logs", s(fleet()), "--index", s(&copy), "--tagger", "track"],
    ] {
        let o = run(&args);
        let (stdout, stderr) = text(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {stdout}{stderr}");
        assert!(stderr.starts_with("error: ") && stderr.contains("meta.json"), "{stderr}");
    }
    // A manifest that names a generation outside the index.
    let other = dir.path().join("other");
    copy_dir(good, &other);
    let before = sha(&other.join("gen-000001/meta.json"));
    let manifest = copy.join("sdvsearch-index.json");
    let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(&manifest).unwrap()).unwrap();
    m["generation"] = serde_json::json!("../other/gen-000001");
    std::fs::write(&manifest, serde_json::to_vec(&m).unwrap()).unwrap();
    let o = run(&["index", "build", "--logs", s(fleet()), "--index", s(&copy), "--tagger", "track"]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("not a generation of this index"), "{stderr}");
    assert!(sha(&other.join("gen-000001/meta.json")) == before, "the other index is untouched");
}

fn copy_dir(from: &Path, to: &Path) {
    let o = Command::new("cp").args(["-a", s(from), s(to)]).status().unwrap();
    assert!(o.success());
}

/// What `index stats --json` says: (logs, timesteps), or `None` when there is no index.
fn committed(index: &Path) -> Option<(u64, u64)> {
    let o = run(&["index", "stats", "--index", s(index), "--json"]);
    let (stdout, stderr) = text(&o);
    if !o.status.success() {
        assert!(stderr.contains("no index"), "a killed build leaves an index or none: {stderr}");
        return None;
    }
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    Some((v["logs"].as_u64().unwrap(), v["timesteps"].as_u64().unwrap()))
}

/// The `N unchanged` of a build's report line.
fn unchanged(stdout: &str) -> u64 {
    let before = stdout.split(" unchanged").next().unwrap();
    before.rsplit(' ').next().unwrap().parse().unwrap_or_else(|_| panic!("no unchanged count in {stdout}"))
}

/// Starts `args` and kills it (SIGKILL) after `after`; true when it had finished first.
fn kill_after(args: &[&str], after: Duration) -> bool {
    let mut child = bin().args(args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let started = Instant::now();
    while started.elapsed() < after {
        if child.try_wait().unwrap().is_some() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let _ = child.kill();
    let _ = child.wait();
    false
}

#[test]
fn builds_and_rebuilds_killed_at_any_moment_lose_no_commit() {
    let dir = tempfile::tempdir().unwrap();
    let logs = s(fleet());
    let n_logs = fleet_logs().len() as u64;
    let reference = fleet_index();
    let full = committed(reference).unwrap();
    assert_eq!(full.0, n_logs);
    let query = "stopped IN front";
    let expected = hits(reference, query);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(50);
    let index = dir.path().join("killed");
    let build = [
        "index",
        "build",
        "--logs",
        logs,
        "--index",
        s(&index),
        "--tagger",
        "track",
        "-j",
        "1",
        "--commit-every",
        "1",
    ];
    let mut kills = 0;

    // First builds, each killed once, then finished by the next build.
    for _ in 0..30 {
        let _ = std::fs::remove_dir_all(&index);
        if kill_after(&build, Duration::from_millis(rng.gen_range(20..1200))) {
            continue;
        }
        kills += 1;
        let at_kill = committed(&index);
        if let Some((logs, steps)) = at_kill {
            assert!(logs <= n_logs && steps <= full.1, "{logs} logs, {steps} steps");
        }
        let o = run(&build);
        let (stdout, stderr) = text(&o);
        assert!(o.status.success(), "{stdout}{stderr}");
        // Every log committed before the kill is kept, not tagged again.
        assert_eq!(unchanged(&stdout), at_kill.map_or(0, |c| c.0), "{stdout}");
        assert_eq!(committed(&index), Some(full));
        assert_eq!(hits(&index, query), expected);
    }

    // Rebuilds, killed again and again: the index stays whole and searchable, and each
    // rebuild goes on from the last one's commits.
    let rebuild = [
        "index",
        "rebuild",
        "--logs",
        logs,
        "--index",
        s(&index),
        "--tagger",
        "track",
        "-j",
        "1",
        "--commit-every",
        "1",
    ];
    let mut done_before = 0;
    let mut generation = current_generation(&index);
    while kills < 60 {
        let finished = kill_after(&rebuild, Duration::from_millis(rng.gen_range(20..400)));
        assert_eq!(committed(&index), Some(full), "the current generation is whole");
        assert_eq!(hits(&index, query), expected);
        if finished || current_generation(&index) != generation {
            // A rebuild that got as far as publishing: the next one starts afresh.
            generation = current_generation(&index);
            done_before = 0;
            continue;
        }
        kills += 1;
        let done = rebuilding_logs(&index);
        assert!(done >= done_before, "a rebuild kept {done} logs after one that kept {done_before}");
        done_before = done;
    }
    let o = run(&rebuild);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stdout}{stderr}");
    assert_eq!(unchanged(&stdout), done_before, "{stdout}");
    assert_eq!(committed(&index), Some(full));
    assert_eq!(hits(&index, query), expected);
    assert!(kills >= 50, "{kills} kills");
}

fn current_generation(index: &Path) -> String {
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(index.join("sdvsearch-index.json")).unwrap()).unwrap();
    manifest["generation"].as_str().unwrap().to_string()
}

/// The logs the unfinished rebuild of `index` has committed (0 when there is none): the
/// index directory copied with its manifest pointing at the rebuild's generation.
fn rebuilding_logs(index: &Path) -> u64 {
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(index.join("sdvsearch-index.json")).unwrap()).unwrap();
    let Some(generation) = manifest["rebuilding"]["generation"].as_str() else { return 0 };
    let view = index.with_extension("rebuilding-view");
    let _ = std::fs::remove_dir_all(&view);
    std::fs::create_dir_all(&view).unwrap();
    copy_dir(&index.join(generation), &view.join(generation));
    let mut m = manifest.clone();
    m["generation"] = serde_json::json!(generation);
    m.as_object_mut().unwrap().remove("rebuilding");
    std::fs::write(view.join("sdvsearch-index.json"), serde_json::to_vec(&m).unwrap()).unwrap();
    let logs = committed(&view).map_or(0, |c| c.0);
    std::fs::remove_dir_all(&view).unwrap();
    logs
}
