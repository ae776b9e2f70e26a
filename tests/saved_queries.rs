//! The saved scenario queries shipped in `queries/`: every one loads and parses, and bad
//! files are reported with their path.

use std::path::Path;
use std::process::Command;

use sdvsearch::saved_queries::{find, load_dir, load_file};

fn shipped() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("queries")
}

#[test]
fn every_shipped_query_loads_and_parses() {
    let (queries, bad) = load_dir(&shipped()).unwrap();
    assert!(bad.is_empty(), "{bad:?}");
    assert!(queries.len() >= 10, "{}", queries.len());
    for name in [
        "gridlock-4way-front",
        "pedestrian-crosswalk-front",
        "unprotected-left-turn",
        "cut-in",
        "braking-for-lead",
        "parked-blocking-lane",
    ] {
        let q = find(&queries, name).unwrap_or_else(|| panic!("missing saved query {name}"));
        assert!(!q.description.is_empty());
    }
    // A unique prefix finds a query; an ambiguous one does not.
    assert_eq!(find(&queries, "gridlock").map(|q| q.name.as_str()), Some("gridlock-4way-front"));
    assert!(find(&queries, "sdv-b").is_none());
}

#[test]
fn bad_saved_queries_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        (
            "typo.toml",
            "name = \"typo\"\ndescription = \"d\"\nquery = \"brakin IN front\"\n",
            "does not parse",
        ),
        ("fields.toml", "name = \"fields\"\nquery = \"braking\"\n", "not a saved query"),
        (
            "other.toml",
            "name = \"renamed\"\ndescription = \"d\"\nquery = \"braking\"\n",
            "differs from the file name",
        ),
    ];
    for (file, text, needle) in cases {
        let path = dir.path().join(file);
        std::fs::write(&path, text).unwrap();
        let err = load_file(&path).unwrap_err().to_string();
        assert!(err.contains(file) && err.contains(needle), "{err}");
    }
    let err = load_file(&dir.path().join("typo.toml")).unwrap_err().to_string();
    assert!(err.contains("braking"), "suggests the nearest name: {err}");

    // The CLI lists the good ones and reports the bad ones with exit code 2.
    std::fs::copy(shipped().join("cut-in.toml"), dir.path().join("cut-in.toml")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_sdvsearch"))
        .args(["queries", "--dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert_eq!(out.status.code(), Some(2));
    assert!(stdout.contains("cut-in"), "{stdout}");
    assert_eq!(stderr.lines().count(), 3, "{stderr}");
}

/// The built-in set is the repository's `queries/`, file for file.
#[test]
fn the_built_in_set_is_the_queries_directory() {
    let mut files: Vec<(String, String)> = std::fs::read_dir(shipped())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .map(|p| {
            (p.file_stem().unwrap().to_string_lossy().into_owned(), std::fs::read_to_string(&p).unwrap())
        })
        .collect();
    files.sort();
    let built_in: Vec<(String, String)> =
        sdvsearch::saved_queries::BUILT_IN.iter().map(|(n, t)| (n.to_string(), t.to_string())).collect();
    assert_eq!(built_in, files, "list every file of queries/ in saved_queries::BUILT_IN");
    assert_eq!(sdvsearch::saved_queries::built_in().len(), files.len());
}

/// `sdvsearch` in `dir`, with a home directory of its own and no query or index settings.
fn sdvsearch_in(dir: &Path, home: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sdvsearch"));
    c.current_dir(dir)
        .env("HOME", home)
        .env_remove("XDG_CONFIG_HOME")
        .env_remove("SDVSEARCH_QUERIES")
        .env_remove("SDVSEARCH_INDEX");
    c
}

fn write_query(dir: &Path, name: &str, query: &str) {
    std::fs::create_dir_all(dir).unwrap();
    let text = format!("name = \"{name}\"\ndescription = \"d {name}\"\nquery = \"{query}\"\n");
    std::fs::write(dir.join(format!("{name}.toml")), text).unwrap();
}

/// Outside the checkout the built-in set answers; the index's set, the user's and
/// `./queries` come first, in that order, and `sdvsearch queries` says where each is from.
#[test]
fn saved_queries_are_found_outside_the_checkout_in_order() {
    let tmp = tempfile::tempdir().unwrap();
    let (work, home) = (tmp.path().join("work"), tmp.path().join("home"));
    std::fs::create_dir_all(&work).unwrap();
    let o = sdvsearch_in(&work, &home).arg("queries").output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        stdout.starts_with("built into sdvsearch:") && stdout.contains("gridlock-4way-front"),
        "{stdout}"
    );

    // The same name in the index's, the user's and the working directory's sets.
    write_query(&work.join("index/queries"), "mine", "braking IN front");
    write_query(&home.join(".config/sdvsearch/queries"), "mine", "stopped");
    write_query(&home.join(".config/sdvsearch/queries"), "cut-in", "stopped");
    write_query(&work.join("queries"), "mine", "parked");
    let o = sdvsearch_in(&work, &home).arg("queries").output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let at = |needle: &str| stdout.find(needle).unwrap_or_else(|| panic!("no {needle:?} in\n{stdout}"));
    assert!(at("index/queries (the index's directory):") < at(".config/sdvsearch/queries (the user config"));
    assert!(at("(the user config directory):") < at("queries (the working directory):"));
    assert!(at("(the working directory):") < at("built into sdvsearch:"));
    assert_eq!(stdout.matches("(hidden by the set above)").count(), 3, "{stdout}");

    // --saved takes the first set's: the index's (which has no index, hence the error).
    let o = sdvsearch_in(&work, &home).args(["--saved", "mine", "--explain"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("no index at index"), "{stderr}");
    // XDG_CONFIG_HOME moves the user's set; --queries (or the variable) is the only set.
    let xdg = tmp.path().join("xdg");
    write_query(&xdg.join("sdvsearch/queries"), "elsewhere", "parked");
    let o = sdvsearch_in(&work, &home).env("XDG_CONFIG_HOME", &xdg).arg("queries").output().unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).contains("elsewhere"));
    let o =
        sdvsearch_in(&work, &home).args(["queries", "--queries"]).arg(work.join("queries")).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && stdout.contains("mine") && !stdout.contains("gridlock"), "{stdout}");
}

/// A FIFO named like a query file is reported and skipped: never opened, never a hang.
#[test]
fn a_fifo_among_the_queries_is_skipped() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("q");
    write_query(&dir, "good", "braking");
    let fifo = dir.join("x.toml");
    assert!(Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    for args in [vec!["queries".to_string()], vec!["--saved".to_string(), fifo.display().to_string()]] {
        let mut child = sdvsearch_in(tmp.path(), tmp.path())
            .args(&args)
            .arg("--queries")
            .arg(&dir)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let started = std::time::Instant::now();
        while child.try_wait().unwrap().is_none() {
            if started.elapsed() > std::time::Duration::from_secs(20) {
                child.kill().unwrap();
                panic!("{args:?}: hangs on a FIFO");
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let o = child.wait_with_output().unwrap();
        let (stdout, stderr) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        assert_eq!(o.status.code(), Some(2), "{args:?}: {stdout}\n{stderr}");
        assert!(stderr.contains("x.toml: not a regular file"), "{args:?}: {stderr}");
        if args[0] == "queries" {
            assert!(stdout.contains("good"), "{stdout}");
        }
    }
}
