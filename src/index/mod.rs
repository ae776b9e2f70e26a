//! The search index: every (log, timestep)'s pooled scores in tantivy. This is the only
//! module that knows tantivy.
//!
//! An index directory holds a manifest, `sdvsearch-index.json` (schema version, tagger,
//! the log directories it was built from, and which generation is current), and one
//! tantivy index per generation (`gen-000001/`, ...). `index build` adds to the current
//! generation and commits every few logs; `index rebuild` writes a new generation and
//! swaps the manifest (an atomic rename) only when it is complete. Readers open the
//! generation the manifest names, at its last commit.
//!
//! Writers take `.lock` in the index directory (an OS file lock, released if the process
//! dies), so two jobs never write one index.

pub mod build;
pub mod retag;
pub mod schema;
pub mod search;
pub mod stats;

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

pub use build::{build, rebuild, write_scored, BuildOptions, BuildProgress, BuildReport, ScoredLog};
pub use search::{Hit, IndexedLog, SearchOptions, SearchResult, Searcher};
pub use stats::{index_stats, IndexStats};

/// Where `sdvsearch` looks for the index without `--index`.
pub const DEFAULT_DIR: &str = "index";
/// Environment variable naming the index directory.
pub const ENV: &str = "SDVSEARCH_INDEX";

const MANIFEST: &str = "sdvsearch-index.json";
const FORMAT: &str = "sdvsearch-index";
const LOCK: &str = ".lock";
/// Stored embeddings, one `.sdve` file per log (`index build --keep-embeddings`).
pub const EMBEDDINGS_DIR: &str = "embeddings";

/// The index directory's manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub schema_version: u32,
    /// The current generation's directory name.
    pub generation: String,
    /// The tagger that produced the scores (`track`, ...).
    pub tagger: String,
    /// The attributes that tagger produces.
    pub attributes: Vec<String>,
    /// The model behind the scores beyond the tagger's name (the learned tagger's backbone
    /// hash): `index retag` checks stored embeddings and checkpoints against it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// The log directories the index was built from (what `index rebuild` rescans).
    pub roots: Vec<PathBuf>,
}

impl Manifest {
    fn path(dir: &Path) -> PathBuf {
        dir.join(MANIFEST)
    }

    /// The manifest of the index at `dir`; `None` when there is none.
    pub fn read(dir: &Path) -> Result<Option<Manifest>> {
        let path = Manifest::path(dir);
        let text = match fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("{}: cannot read", path.display())),
        };
        let m: Manifest = serde_json::from_str(&text)
            .with_context(|| format!("{}: not an sdvsearch index manifest", path.display()))?;
        if m.format != FORMAT {
            bail!("{}: format is `{}`, expected `{FORMAT}`", path.display(), m.format);
        }
        if m.schema_version != schema::SCHEMA_VERSION {
            bail!(
                "{}: the index has schema version {}, this sdvsearch reads version {}; rebuild it with \
                 `sdvsearch index rebuild --index {}`",
                dir.display(),
                m.schema_version,
                schema::SCHEMA_VERSION,
                dir.display()
            );
        }
        Ok(Some(m))
    }

    /// Replaces the manifest atomically (write a temporary file, sync, rename, sync dir).
    fn write(&self, dir: &Path) -> Result<()> {
        let path = Manifest::path(dir);
        let tmp = dir.join(format!(".{MANIFEST}.partial"));
        let mut f = File::create(&tmp).with_context(|| format!("{}: cannot create", tmp.display()))?;
        f.write_all(serde_json::to_string_pretty(self)?.as_bytes())?;
        f.sync_all()?;
        fs::rename(&tmp, &path).with_context(|| format!("{}: cannot replace", path.display()))?;
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(())
    }
}

/// The generation directory name for number `n`.
fn generation_name(n: u64) -> String {
    format!("gen-{n:06}")
}

fn generation_number(name: &str) -> Option<u64> {
    name.strip_prefix("gen-")?.parse().ok()
}

/// The exclusive writer lock of an index directory, held while alive.
struct DirLock {
    _file: File,
}

impl DirLock {
    fn acquire(dir: &Path) -> Result<DirLock> {
        fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create the index directory", dir.display()))?;
        let path = dir.join(LOCK);
        let file = File::options()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .with_context(|| format!("{}: cannot open", path.display()))?;
        match file.try_lock() {
            Ok(()) => Ok(DirLock { _file: file }),
            Err(std::fs::TryLockError::WouldBlock) => {
                bail!("{}: another `sdvsearch index` job is writing this index", dir.display())
            }
            Err(std::fs::TryLockError::Error(e)) => {
                Err(e).with_context(|| format!("{}: cannot lock", path.display()))
            }
        }
    }
}

/// Removes generation directories the manifest does not name (left by a killed
/// rebuild or an interrupted swap). Call with the lock held.
fn remove_stale_generations(dir: &Path, current: Option<&str>) {
    let Ok(entries) = fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if generation_number(&name).is_some() && Some(name.as_str()) != current {
            let _ = fs::remove_dir_all(e.path());
        }
    }
}

/// Opens the tantivy index of a generation.
fn open_generation(dir: &Path, manifest: &Manifest) -> Result<(tantivy::Index, schema::Fields)> {
    let gen = dir.join(&manifest.generation);
    let index = tantivy::Index::open_in_dir(&gen)
        .with_context(|| format!("{}: cannot open the index generation", gen.display()))?;
    let fields = schema::fields(&index.schema()).map_err(|e| anyhow::anyhow!("{}: {e}", gen.display()))?;
    Ok((index, fields))
}
