//! An index built in shards: `index build --shard I/N` splits, `index publish`, searches
//! over the parts, `index merge`, and the Ray driver on a real local cluster
//! (scripts/ray_index.py), with a worker killed mid-task.

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::util::{bin, fleet, fleet_index, fresh, ok, run, s, text};

/// The names of the repository's saved queries.
fn saved_queries() -> Vec<String> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("queries");
    let mut names: Vec<String> = fs::read_dir(dir)
        .unwrap()
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.strip_suffix(".toml").map(str::to_string))
        .collect();
    names.sort();
    assert!(names.len() >= 10, "{names:?}");
    names
}

/// Every saved query's hits on an index, as `--json` prints them (hits, spans, scores,
/// places, in ranked order).
fn answers(index: &Path) -> Vec<(String, String)> {
    answers_with(index, &[])
}

/// [`answers`], with environment variables set.
fn answers_with(index: &Path, env: &[(&str, &str)]) -> Vec<(String, String)> {
    saved_queries()
        .into_iter()
        .map(|q| {
            let o = bin()
                .args(["--saved", &q, "--json", "--limit", "1000", "--index", s(index)])
                .envs(env.iter().copied())
                .output()
                .unwrap();
            let (out, err) = text(&o);
            assert!(matches!(o.status.code(), Some(0 | 1)), "{q}: {err}");
            (q, out)
        })
        .collect()
}

fn assert_same_answers(index: &Path, reference: &[(String, String)]) {
    let got = answers(index);
    assert!(reference.iter().any(|(_, a)| !a.trim().is_empty()), "the fleet has hits");
    for ((q, want), (_, have)) in reference.iter().zip(&got) {
        assert_eq!(have, want, "saved query {q}: {} differs from one index", index.display());
    }
}

fn stats(index: &Path) -> serde_json::Value {
    serde_json::from_str(&ok(&["index", "stats", "--json", "--index", s(index)])).unwrap()
}

/// The logs a shard's split manifest lists.
fn split_logs(shard_dir: &Path) -> serde_json::Value {
    let text = fs::read_to_string(shard_dir.join("sdvsearch-split.json")).unwrap();
    serde_json::from_str::<serde_json::Value>(&text).unwrap()["logs"].clone()
}

/// Builds shard `i` of `n` of the fleet with the track tagger into `dir`.
fn build_shard(dir: &Path, i: u32, n: u32) -> String {
    ok(&[
        "index",
        "build",
        "--tagger",
        "track",
        "--shard",
        &format!("{i}/{n}"),
        "--logs",
        s(fleet()),
        "--index",
        s(dir),
    ])
}

fn added(report: &str) -> u64 {
    let at = report.find(" added").unwrap_or_else(|| panic!("{report}"));
    report[..at].rsplit(' ').next().unwrap().parse().unwrap()
}

/// A part's search runs in chunks of whole logs in parallel; cut into chunks of a log or two
/// (4 per thread; the fleet's index is one chunk by default), every saved query gives the
/// same answer.
#[test]
fn a_search_in_chunks_answers_as_one_pass() {
    let reference = answers(fleet_index());
    assert!(reference.iter().any(|(_, a)| !a.trim().is_empty()), "the fleet has hits");
    for threads in ["1", "3"] {
        let got =
            answers_with(fleet_index(), &[("SDVSEARCH_SEARCH_CHUNK", "1"), ("RAYON_NUM_THREADS", threads)]);
        for ((q, want), (_, have)) in reference.iter().zip(&got) {
            assert_eq!(have, want, "saved query {q} in small chunks on {threads} threads");
        }
    }
}

#[test]
fn shards_published_answer_every_saved_query_as_one_index() {
    let reference = answers(fleet_index());
    let want = stats(fleet_index());
    let root = fresh("shards");
    let shards: Vec<PathBuf> = (0..3).map(|i| root.join(format!("shard-{i}"))).collect();
    let mut total = 0;
    for (i, dir) in shards.iter().enumerate() {
        let report = build_shard(dir, i as u32, 3);
        total += added(&report);
        assert!(dir.join("sdvsearch-split.json").is_file(), "{report}");
    }
    assert_eq!(total, 6, "every log in exactly one shard");

    let index = root.join("index");
    let shard_args: Vec<&str> = shards.iter().map(|p| s(p)).collect();
    let publish = |extra: &[&str]| {
        let mut args = vec!["index", "publish", "--index", s(&index)];
        args.extend(extra);
        args.extend(&shard_args);
        run(&args)
    };
    let o = publish(&[]);
    assert!(o.status.success(), "{:?}", text(&o));
    assert!(text(&o).0.contains("published 3 splits (0 replaced, 0 already there)"), "{:?}", text(&o));
    let st = stats(&index);
    assert_eq!((&st["logs"], &st["timesteps"]), (&want["logs"], &want["timesteps"]));
    assert_eq!(st["published_splits"], 3);
    assert_same_answers(&index, &reference);

    // Idempotent: a shard built again ends with the same split, and publishing it again
    // changes nothing.
    let before = split_logs(&shards[1]);
    let report = build_shard(&shards[1], 1, 3);
    assert_eq!(added(&report), 0, "{report}");
    assert_eq!(split_logs(&shards[1]), before);
    let (out, _) = text(&publish(&[]));
    assert!(out.contains("published 0 splits (0 replaced, 3 already there)"), "{out}");
    assert_same_answers(&index, &reference);

    // A shard of another index is not this one's; a half-built split is not published.
    let o = run(&[
        "index",
        "build",
        "--tagger",
        "track",
        "--shard",
        "0/4",
        "--logs",
        s(fleet()),
        "--index",
        s(&shards[0]),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("holds shard 0/3, not shard 0/4"), "{:?}", text(&o));
    let half = root.join("half");
    fs::create_dir_all(&half).unwrap();
    let o = run(&["index", "publish", "--index", s(&index), s(&half)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("not a finished split"), "{:?}", text(&o));

    // A damaged copy is refused before anything changes.
    let copy = root.join("copy");
    copy_dir(&shards[2], &copy);
    let gen =
        fs::read_dir(&copy).unwrap().flatten().find(|e| e.file_name().to_string_lossy().starts_with("gen-"));
    let gen = gen.unwrap().path();
    let victim = fs::read_dir(&gen)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "fast"))
        .unwrap();
    let mut bytes = fs::read(&victim).unwrap();
    bytes[0] ^= 0x40;
    fs::write(&victim, bytes).unwrap();
    // Publishing an id already there reads nothing, so the damage shows where the split is
    // new: an index holding the other two shards.
    let (out, _) = text(&run(&["index", "publish", "--index", s(&index), s(&copy)]));
    assert!(out.contains("published 0 splits (0 replaced, 1 already there)"), "{out}");
    let partial = root.join("partial");
    ok(&["index", "publish", "--index", s(&partial), s(&shards[0]), s(&shards[1])]);
    let o = run(&["index", "publish", "--index", s(&partial), s(&copy)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("does not match the split manifest"), "{:?}", text(&o));
    assert_eq!(stats(&partial)["published_splits"], 2);
    let leftovers: Vec<_> = fs::read_dir(partial.join("splits"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    assert_same_answers(&index, &reference);

    // Merged into one generation: the same answers, and the splits gone.
    let (out, _) = text(&run(&["index", "merge", "--index", s(&index)]));
    assert!(out.contains("merged 4 parts"), "{out}");
    assert!(!index.join("splits").exists());
    assert_eq!(stats(&index)["published_splits"], 0);
    assert_same_answers(&index, &reference);

    // Its logs are in the generation now: publishing a split of them again would put a
    // log in two parts.
    let o = run(&["index", "publish", "--index", s(&index), s(&shards[0])]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("a log is in one part of an index"), "{:?}", text(&o));

    // An incremental build on an index of splits keeps its meaning (the splits are merged
    // first): nothing to tag.
    let index2 = root.join("index2");
    let o = run(&["index", "publish", "--index", s(&index2), s(&shards[0]), s(&shards[1]), s(&shards[2])]);
    assert!(o.status.success(), "{:?}", text(&o));
    let (out, _) =
        text(&run(&["index", "build", "--tagger", "track", "--logs", s(fleet()), "--index", s(&index2)]));
    assert!(out.contains("0 added, 0 replaced, 6 unchanged"), "{out}");
    assert_same_answers(&index2, &reference);
}

fn copy_dir(from: &Path, to: &Path) {
    fs::create_dir_all(to).unwrap();
    for e in fs::read_dir(from).unwrap().flatten() {
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

/// A local Ray cluster (a head and one worker node, one CPU each) for one test; stopped
/// when dropped.
struct RayCluster {
    address: String,
    temp: PathBuf,
}

impl RayCluster {
    fn start() -> RayCluster {
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        // Ray's socket paths must be short: a directory of its own under /tmp.
        let temp = PathBuf::from(format!("/tmp/sdvray-{}", std::process::id()));
        let address = format!("127.0.0.1:{port}");
        let common = ["--num-cpus=1", "--object-store-memory=100000000", "--disable-usage-stats"];
        let head: Vec<String> = ["start", "--head", &format!("--port={port}"), "--include-dashboard=false"]
            .iter()
            .map(|a| a.to_string())
            .chain(common.iter().map(|a| a.to_string()))
            .chain([format!("--temp-dir={}", temp.display())])
            .collect();
        ray(&head);
        let worker: Vec<String> = ["start".to_string(), format!("--address={address}")]
            .into_iter()
            .chain(common.iter().map(|a| a.to_string()))
            .collect();
        ray(&worker);
        RayCluster { address, temp }
    }
}

impl Drop for RayCluster {
    fn drop(&mut self) {
        let _ = Command::new("ray")
            .args(["stop", "--force"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        let _ = fs::remove_dir_all(&self.temp);
    }
}

/// Runs the `ray` command line; fails the test if it fails.
fn ray(args: &[String]) {
    let o = Command::new("ray")
        .args(args)
        .env("RAY_USAGE_STATS_ENABLED", "0")
        .output()
        .expect("`ray` runs (scripts/install-deps.sh installs it)");
    assert!(o.status.success(), "ray {args:?}:\n{}", String::from_utf8_lossy(&o.stderr));
}

/// Starts the Ray driver: 4 shards of the fleet with the track tagger, one commit per log.
fn driver(cluster: &RayCluster, index: &Path, work: &Path) -> Child {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/ray_index.py");
    Command::new("python3")
        .arg(script)
        .args(["--address", &cluster.address, "--shards", "4", "--retries", "3"])
        .args(["--logs", s(fleet()), "--index", s(index), "--work", s(work)])
        .args(["--bin", env!("CARGO_BIN_EXE_sdvsearch")])
        .args(["--", "--tagger", "track", "--commit-every", "1"])
        .env("RAY_USAGE_STATS_ENABLED", "0")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 runs")
}

/// The process running `sdvsearch index build --shard` under `work`, if any: (its pid,
/// its parent's, the Ray worker's).
fn shard_build(work: &Path) -> Option<(u32, u32)> {
    for e in fs::read_dir("/proc").ok()?.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|n| n.parse::<u32>().ok()) else { continue };
        let Ok(cmd) = fs::read(e.path().join("cmdline")) else { continue };
        let cmd = String::from_utf8_lossy(&cmd).into_owned();
        let argv: Vec<&str> = cmd.split('\0').collect();
        let ours = argv[0] == env!("CARGO_BIN_EXE_sdvsearch") && argv.contains(&"--shard");
        if !(ours && argv.iter().any(|a| a.starts_with(s(work)))) {
            continue;
        }
        let status = fs::read_to_string(e.path().join("status")).ok()?;
        let ppid = status.lines().find_map(|l| l.strip_prefix("PPid:"))?.trim().parse().ok()?;
        return Some((pid, ppid));
    }
    None
}

#[test]
fn ray_builds_the_shards_and_a_killed_worker_loses_and_duplicates_nothing() {
    let reference = answers(fleet_index());
    let want = stats(fleet_index());
    let cluster = RayCluster::start();
    let root = fresh("ray");
    let (index, work) = (root.join("index"), root.join("work"));

    // Kill the Ray worker running the first shard build seen, once its split has started.
    let mut child = driver(&cluster, &index, &work);
    let deadline = Instant::now() + Duration::from_secs(120);
    let killed = loop {
        if let Some((pid, worker)) = shard_build(&work) {
            let shard_dir = fs::read_to_string(format!("/proc/{pid}/cmdline")).unwrap_or_default();
            let started = shard_dir
                .split('\0')
                .skip_while(|a| *a != "--index")
                .nth(1)
                .is_some_and(|d| Path::new(d).join("sdvsearch-index.json").is_file());
            if started {
                let _ = Command::new("kill").args(["-9", &worker.to_string()]).status();
                break true;
            }
        }
        if Instant::now() > deadline || child.try_wait().unwrap().is_some() {
            break false;
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    let out = child.wait_with_output().unwrap();
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "driver failed:\n{stdout}\n{stderr}");
    assert!(killed, "no shard build was seen running to kill:\n{stdout}");
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert!(summary["retried"].as_u64().unwrap() >= 1, "{stdout}");
    let st = stats(&index);
    assert_eq!(
        (&st["logs"], &st["timesteps"]),
        (&want["logs"], &want["timesteps"]),
        "nothing lost or doubled"
    );
    assert_eq!(st["published_splits"], 4);
    assert_same_answers(&index, &reference);

    // Run again: every shard finds its logs indexed and ends with the same split.
    let out = driver(&cluster, &index, &work).wait_with_output().unwrap();
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "driver failed:\n{stdout}\n{stderr}");
    assert!(stdout.contains("published 0 splits (0 replaced, 4 already there)"), "{stdout}");
    assert_same_answers(&index, &reference);
}
