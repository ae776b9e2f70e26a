//! What a missing SUMO installation looks like. A test binary of its own: it changes the
//! process environment, which would race with the tests that do find SUMO.

use sdvsearch::sim::sumo::{SumoError, SumoTools};

#[test]
fn missing_sumo_says_how_to_install_it() {
    let empty = tempfile::tempdir().unwrap();
    std::env::set_var("PATH", empty.path());
    std::env::set_var("SUMO_HOME", empty.path().join("no-sumo-here"));
    std::env::remove_var("PYTHON");
    let err = match SumoTools::locate() {
        // A system-wide SUMO in a fixed location (/usr/share/sumo, /opt/sumo) is still found.
        Ok(t) if !t.sumo_home.starts_with(empty.path()) && t.sumo.is_absolute() => {
            assert!(t.sumo_home.starts_with("/usr") || t.sumo_home.starts_with("/opt"), "{t:?}");
            return;
        }
        Ok(t) => panic!("found SUMO without PATH or SUMO_HOME: {t:?}"),
        Err(e) => e,
    };
    assert!(matches!(err, SumoError::NotFound { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("scripts/install-deps.sh") && msg.contains("eclipse-sumo==1.28.0"), "{msg}");
}
