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
