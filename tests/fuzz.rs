//! The fuzz targets of `tests/fuzz_targets/mod.rs` for a fixed number of cases (the long runs are
//! `cargo bench --bench fuzz`).

use crate::fuzz_targets as fuzz;

#[test]
fn the_query_language_never_panics_and_prints_what_it_parses() {
    let run = fuzz::run_queries(1, 20_000, None);
    assert_eq!(run.cases, 20_000);
    assert!(run.failures.is_empty(), "{} cases failed:\n{}", run.failures.len(), run.failures.join("\n"));
    // Both sides of the parser are reached: queries that parse and queries that do not.
    assert!(run.accepted > 1_000 && run.accepted < 19_000, "{} of 20,000 parsed", run.accepted);
}

#[test]
fn damaged_mcap_files_are_one_line_errors_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    let run = fuzz::run_mcap(1, 1_500, None, dir.path());
    assert_eq!(run.cases, 1_500);
    assert!(run.failures.is_empty(), "{} cases failed:\n{}", run.failures.len(), run.failures.join("\n"));
    // Damage the reader survives (in attachments, padding, unread channels) and damage it
    // refuses are both reached.
    assert!(run.accepted > 50 && run.accepted < 1_450, "{} of 1,500 read", run.accepted);
}

#[test]
fn damaged_feather_files_are_one_line_errors_never_panics() {
    let run = fuzz::run_feather(1, 3_000, None);
    assert_eq!(run.cases, 3_000);
    assert!(run.failures.is_empty(), "{} cases failed:\n{}", run.failures.len(), run.failures.join("\n"));
    assert!(run.accepted > 30 && run.accepted < 2_970, "{} of 3,000 read", run.accepted);
}
