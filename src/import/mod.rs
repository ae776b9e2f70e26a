//! Importers: logs of public datasets converted into the project's log format, so that
//! every other command reads them as it reads its own.
//!
//! [`av2`] takes Argoverse 2 sensor-dataset logs (feather tables through [`feather`], the
//! vector map JSON) and writes them with [`crate::log::write`]. Readers here do their own
//! file IO; every error names the file it is about.

pub mod av2;
pub mod feather;

use std::path::PathBuf;

/// Why an input could not be imported: the file (or directory) and what is wrong with it.
#[derive(Debug, thiserror::Error)]
#[error("{}: {what}", path.display())]
pub struct ImportError {
    pub path: PathBuf,
    pub what: String,
}
