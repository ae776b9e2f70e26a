//! What a missing SUMO installation looks like: `SumoTools::locate_in` in an empty world
//! (no PATH, no SUMO_HOME, a Python without the `sumo` package, no system locations), so
//! the answer does not depend on what this machine has installed.

use sdvsearch::sim::sumo::{SumoError, SumoSearch, SumoTools};

#[test]
fn missing_sumo_says_how_to_install_it() {
    let empty = tempfile::tempdir().unwrap();
    let search = SumoSearch {
        path: Some(empty.path().as_os_str().to_owned()),
        sumo_home: Some(empty.path().join("no-sumo-here").into_os_string()),
        // A program that runs but is no Python with SUMO: `import sumo` finds nothing.
        python: Some("/bin/false".into()),
        system_homes: Vec::new(),
    };
    let err = SumoTools::locate_in(&search).expect_err("no SUMO can be found in an empty world");
    assert!(matches!(err, SumoError::NotFound { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("a SUMO installation"), "{msg}");
    assert!(msg.contains("scripts/install-deps.sh") && msg.contains("eclipse-sumo==1.28.0"), "{msg}");
    // The same search with the real environment finds the installed SUMO.
    let found =
        SumoTools::locate_in(&SumoSearch::from_env()).expect("SUMO is installed (scripts/install-deps.sh)");
    assert!(found.version_number().starts_with("1."), "{}", found.version);
}
