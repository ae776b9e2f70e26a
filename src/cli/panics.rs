//! A panic is a bug or a damaged index, never a way to report bad input: it ends as one
//! `error:` line with exit code 2, like every other failure, instead of a backtrace or an
//! abort. When the command had opened an index, the index is checked and, if it is damaged,
//! the error names the damaged file.

use std::panic::{self, AssertUnwindSafe};
use std::sync::Mutex;

use anyhow::anyhow;

use super::Outcome;

/// The first panic's message and place, recorded by the hook.
static PANIC: Mutex<Option<String>> = Mutex::new(None);

/// Runs a command, turning a panic into an error.
pub(crate) fn catching(run: impl FnOnce() -> anyhow::Result<Outcome>) -> anyhow::Result<Outcome> {
    let default = panic::take_hook();
    // `RUST_BACKTRACE` asks for the usual report as well (for whoever debugs the panic).
    let verbose = std::env::var_os("RUST_BACKTRACE").is_some_and(|v| v != "0");
    panic::set_hook(Box::new(move |info| {
        let message = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic".to_string());
        let at = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
        if let Ok(mut first) = PANIC.lock() {
            first.get_or_insert(format!("{message}{at}"));
        }
        if verbose {
            default(info);
        }
    }));
    match panic::catch_unwind(AssertUnwindSafe(run)) {
        Ok(result) => result,
        Err(_) => {
            if let Some(damage) = crate::index::diagnose() {
                return Err(damage);
            }
            let what = PANIC.lock().ok().and_then(|p| p.clone()).unwrap_or_else(|| "a panic".to_string());
            Err(anyhow!(
                "internal error: {what} (a bug in sdvsearch; please report it with the command line)"
            ))
        }
    }
}
