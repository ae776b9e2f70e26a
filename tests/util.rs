//! What the integration tests share: running the real binary, the scratch directory that
//! shared fleets live in, and the Python tools that write or read files independently of
//! us.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

/// The binary, with no index chosen by the environment, the repository's saved queries,
/// and no `RUST_BACKTRACE` (which asks it to print panics in full).
pub fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sdvsearch"));
    c.env_remove("SDVSEARCH_INDEX")
        .env_remove("RUST_BACKTRACE")
        .env("SDVSEARCH_QUERIES", Path::new(env!("CARGO_MANIFEST_DIR")).join("queries"));
    c
}

pub fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("the binary runs")
}

/// Runs the binary and returns its stdout and stderr; fails the test if it fails.
pub fn ok(args: &[&str]) -> String {
    let o = run(args);
    let (out, err) = text(&o);
    assert!(o.status.success(), "sdvsearch {}:\n{out}\n{err}", args.join(" "));
    format!("{out}{err}")
}

pub fn text(o: &Output) -> (String, String) {
    (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A script under `tests/scripts/`.
pub fn script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scripts").join(name)
}

/// Runs `python3 ARGS`; fails the test if it fails.
pub fn python(args: &[&str]) {
    let o = Command::new("python3").args(args).output().expect("python3 runs");
    assert!(o.status.success(), "python3 {args:?} failed:\n{}", String::from_utf8_lossy(&o.stderr));
}

/// A fresh directory for this run's shared fixtures (fleets, indexes), named `name`: under
/// cargo's `CARGO_TARGET_TMPDIR`, one directory per test process. The directories of earlier
/// runs are removed by the next run, so nothing piles up and nothing is left in `/tmp`.
pub fn scratch(name: &str) -> PathBuf {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    let run = RUN.get_or_init(|| {
        let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("sdvsearch-tests");
        let me = std::process::id();
        if let Ok(entries) = std::fs::read_dir(&root) {
            for e in entries.flatten() {
                let pid = e.file_name().to_str().and_then(|n| n.parse::<u32>().ok());
                // Another run still going keeps its directory.
                if pid.is_some_and(|p| p != me && !Path::new(&format!("/proc/{p}")).exists()) {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        let dir = root.join(me.to_string());
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("the scratch directory is writable");
        dir
    });
    let dir = run.join(name);
    std::fs::create_dir_all(&dir).expect("the scratch directory is writable");
    dir
}

/// A fresh directory under [`scratch`] each call, for tests that make many.
pub fn fresh(prefix: &str) -> PathBuf {
    static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    scratch(&format!("{prefix}-{n}"))
}

/// The track tagger's index of [`fleet`], built once per run (for tests that only read it).
pub fn fleet_index() -> &'static Path {
    static INDEX: OnceLock<PathBuf> = OnceLock::new();
    INDEX.get_or_init(|| {
        let index = scratch("fleet-index").join("index");
        let o = run(&["index", "build", "--tagger", "track", "--logs", s(fleet()), "--index", s(&index)]);
        let (stdout, stderr) = text(&o);
        assert!(o.status.success(), "build failed:\n{stdout}\n{stderr}");
        assert!(stdout.contains("6 added"), "{stdout}");
        index
    })
}

/// A simulated fleet of six logs on grid networks, with the quick test sensor.
pub struct Fleet {
    pub networks: &'static str,
    pub seconds: &'static str,
    pub seed: &'static str,
}

impl Fleet {
    /// Its `sim` arguments, without `--out`.
    pub fn args(&self) -> Vec<&'static str> {
        let Fleet { networks, seconds, seed } = *self;
        vec!["sim", "--network", "grid", "--logs", "6", "--networks", networks, "--seconds", seconds]
            .into_iter()
            .chain(["--sensor", "test", "--seed", seed])
            .collect()
    }

    /// Simulates it into `scratch(name)`.
    fn simulate(&self, name: &str) -> PathBuf {
        let out = scratch(name).join("logs");
        let stdout = ok(&self.args().into_iter().chain(["--out", s(&out)]).collect::<Vec<_>>());
        assert!(stdout.contains("6 logs written"), "{stdout}");
        out
    }
}

/// [`fleet`]: 12 s logs on three networks (two SDVs per network, all in the train split).
pub const FLEET: Fleet = Fleet { networks: "3", seconds: "12", seed: "11" };

/// [`split_fleet`]: 6 s logs on five networks (train 4, val 1, test 1).
pub const SPLIT_FLEET: Fleet = Fleet { networks: "5", seconds: "6", seed: "5" };

/// The fleet of the search, hardening, viewing and raster tests ([`FLEET`]), simulated
/// once per run.
pub fn fleet() -> &'static Path {
    static LOGS: OnceLock<PathBuf> = OnceLock::new();
    LOGS.get_or_init(|| FLEET.simulate("fleet"))
}

/// A fleet with every split ([`SPLIT_FLEET`]), for the tests of splits (`sim`, `stats`) and
/// of training and evaluating the learned tagger, simulated once per run.
pub fn split_fleet() -> &'static Path {
    static LOGS: OnceLock<PathBuf> = OnceLock::new();
    LOGS.get_or_init(|| SPLIT_FLEET.simulate("split-fleet"))
}
