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
pub mod export;
pub mod retag;
pub mod schema;
pub mod search;
pub mod split;
pub mod stats;

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

pub use build::{build, rebuild, write_scored, BuildOptions, BuildProgress, BuildReport, ScoredLog};
pub use search::{Hit, IndexedLog, SearchOptions, SearchResult, Searcher};
pub use split::{merge, publish, PublishReport, Shard};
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
/// Published splits, one tantivy index directory each (`index publish`).
const SPLITS_DIR: &str = "splits";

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
    /// Where the learned tagger's map tags came from (`rule`: the map; `learned`: the
    /// network); absent for the track taggers.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map_tags: Option<crate::tagger::MapTags>,
    /// The log directories the index was built from (what `index rebuild` rescans).
    pub roots: Vec<PathBuf>,
    /// An `index rebuild` that has not finished: the next one with the same tagger, model
    /// and log directories goes on from its last commit instead of starting over.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rebuilding: Option<Rebuilding>,
    /// The point-cloud topic and frame names the logs were read with (`--lidar-topic`,
    /// `--map-frame`, ...): later builds and rebuilds read them so unless given others.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lidar_topic: Option<String>,
    #[serde(default, skip_serializing_if = "crate::log::read::FrameOptions::is_empty")]
    pub frames: crate::log::read::FrameOptions,
    /// Splits published into this index (`index publish`): parts of the index beside the
    /// current generation, each a tantivy index under `splits/`, no log in two parts.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub splits: Vec<split::SplitRef>,
    /// On a split being built (`index build --shard I/N`): the shard it holds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
}

/// A generation being rebuilt (see [`Manifest::rebuilding`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rebuilding {
    pub generation: String,
    pub tagger: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map_tags: Option<crate::tagger::MapTags>,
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
        // A generation is a directory of this index, never a path elsewhere: a manifest
        // edited to `../other/gen-000001` must not make a build write into another index.
        for generation in std::iter::once(&m.generation).chain(m.rebuilding.as_ref().map(|r| &r.generation)) {
            if !is_generation_name(generation) {
                bail!(
                    "{}: names generation `{generation}`, which is not a generation of this index \
                     (gen-NNNNNN); the manifest is corrupt: run `sdvsearch index rebuild --index {}`",
                    path.display(),
                    dir.display()
                );
            }
        }
        for sp in &m.splits {
            if !split::is_split_name(&sp.name) {
                bail!(
                    "{}: names split `{}`, which is not a split of this index; the manifest is corrupt: run \
                     `sdvsearch index rebuild --index {}`",
                    path.display(),
                    sp.name,
                    dir.display()
                );
            }
        }
        Ok(Some(m))
    }

    /// Replaces the manifest atomically (write a temporary file, sync, rename, sync dir).
    fn write(&self, dir: &Path) -> Result<()> {
        write_atomic(&Manifest::path(dir), serde_json::to_string_pretty(self)?.as_bytes())
    }
}

/// Replaces a file atomically: writes a hidden `.NAME.partial` beside it, syncs it, renames
/// it into place and syncs the directory.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().context("a file in a directory")?;
    let name = path.file_name().context("a file name")?.to_string_lossy();
    let tmp = dir.join(format!(".{name}.partial"));
    let mut f = File::create(&tmp).with_context(|| format!("{}: cannot create", tmp.display()))?;
    f.write_all(bytes).with_context(|| format!("{}: cannot write", tmp.display()))?;
    f.sync_all()?;
    fs::rename(&tmp, path).with_context(|| format!("{}: cannot replace", path.display()))?;
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// The generation directory name for number `n`.
fn generation_name(n: u64) -> String {
    format!("gen-{n:06}")
}

fn generation_number(name: &str) -> Option<u64> {
    name.strip_prefix("gen-")?.parse().ok()
}

/// Whether `name` is exactly what [`generation_name`] writes.
fn is_generation_name(name: &str) -> bool {
    generation_number(name).is_some_and(|n| generation_name(n) == name)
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
fn remove_stale_generations(dir: &Path, keep: &[&str]) {
    let Ok(entries) = fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if generation_number(&name).is_some() && !keep.contains(&name.as_str()) {
            let _ = fs::remove_dir_all(e.path());
        }
    }
}

/// A generation's files where they cannot be written (a read-only file system, a
/// snapshot, another user's index). Tantivy's reader takes `.tantivy-meta.lock` so that a
/// writer's garbage collection cannot delete segment files while they are opened; it
/// cannot create that file here, and where nothing can be written no writer can collect
/// either, so the lock is granted without a file. Everything else goes to the directory.
#[derive(Clone, Debug)]
struct ReadOnlyDirectory(tantivy::directory::MmapDirectory);

impl tantivy::Directory for ReadOnlyDirectory {
    fn get_file_handle(
        &self,
        path: &Path,
    ) -> Result<std::sync::Arc<dyn tantivy::directory::FileHandle>, tantivy::directory::error::OpenReadError>
    {
        self.0.get_file_handle(path)
    }

    fn delete(&self, path: &Path) -> Result<(), tantivy::directory::error::DeleteError> {
        self.0.delete(path)
    }

    fn exists(&self, path: &Path) -> Result<bool, tantivy::directory::error::OpenReadError> {
        self.0.exists(path)
    }

    fn open_write(
        &self,
        path: &Path,
    ) -> Result<tantivy::directory::WritePtr, tantivy::directory::error::OpenWriteError> {
        self.0.open_write(path)
    }

    fn atomic_read(&self, path: &Path) -> Result<Vec<u8>, tantivy::directory::error::OpenReadError> {
        self.0.atomic_read(path)
    }

    fn atomic_write(&self, path: &Path, data: &[u8]) -> std::io::Result<()> {
        self.0.atomic_write(path, data)
    }

    fn sync_directory(&self) -> std::io::Result<()> {
        Ok(())
    }

    fn acquire_lock(
        &self,
        _lock: &tantivy::directory::Lock,
    ) -> Result<tantivy::directory::DirectoryLock, tantivy::directory::error::LockError> {
        Ok(tantivy::directory::DirectoryLock::from(Box::new(())))
    }

    fn watch(
        &self,
        callback: tantivy::directory::WatchCallback,
    ) -> tantivy::Result<tantivy::directory::WatchHandle> {
        self.0.watch(callback)
    }
}

/// The tantivy index directories of an index: the current generation, then each
/// published split in manifest order.
fn part_dirs(dir: &Path, manifest: &Manifest) -> Vec<PathBuf> {
    std::iter::once(dir.join(&manifest.generation))
        .chain(manifest.splits.iter().map(|s| dir.join(SPLITS_DIR).join(&s.name)))
        .collect()
}

/// Opens every part of an index for reading, at its last commit. Where the reader's lock
/// file cannot be created (a read-only index), a part is opened without it.
fn open_parts(dir: &Path, manifest: &Manifest) -> Result<Vec<(tantivy::IndexReader, schema::Fields)>> {
    let mut out = Vec::new();
    for part in part_dirs(dir, manifest) {
        let opened = open_reader(dir, &part)?;
        if let Some((_, first)) = out.first() {
            if opened.1 != *first {
                bail!(
                    "{}: its schema differs from the index's; run `sdvsearch index rebuild --index {}`",
                    part.display(),
                    dir.display()
                );
            }
        }
        out.push(opened);
    }
    Ok(out)
}

/// Opens one part (a tantivy index directory) of the index at `dir` for reading.
fn open_reader(dir: &Path, part: &Path) -> Result<(tantivy::IndexReader, schema::Fields)> {
    let reader = |index: &tantivy::Index| {
        index.reader_builder().reload_policy(tantivy::ReloadPolicy::Manual).try_into()
    };
    let (index, fields) = open_tantivy(dir, part)?;
    match reader(&index) {
        Ok(r) => Ok((r, fields)),
        Err(tantivy::TantivyError::LockFailure(tantivy::directory::error::LockError::IoError(_), _)) => {
            let mmap = tantivy::directory::MmapDirectory::open(part)
                .with_context(|| format!("{}: cannot open the index generation", part.display()))?;
            let index = tantivy::Index::open(ReadOnlyDirectory(mmap))
                .with_context(|| format!("{}: cannot open the index generation", part.display()))?;
            let r = reader(&index).with_context(|| format!("{}: cannot read the index", dir.display()))?;
            Ok((r, fields))
        }
        Err(e) => Err(e).with_context(|| format!("{}: cannot read the index", dir.display())),
    }
}

/// The index directories this process has opened, for [`diagnose`].
static OPENED: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

/// Checks the current generation of the index at `dir`: every file's checksum, and that
/// each segment's document count (in `meta.json`) agrees with its columns. Tantivy trusts
/// its files, so damage that these checks find would otherwise show as a panic or as
/// wrong scores. The error names the damaged file.
pub fn verify(dir: &Path) -> Result<()> {
    let Some(manifest) = Manifest::read(dir)? else {
        bail!("no index at {}", dir.display());
    };
    verify_generation(dir, &manifest)
}

fn verify_generation(dir: &Path, manifest: &Manifest) -> Result<()> {
    for part in part_dirs(dir, manifest) {
        verify_part(dir, &part)?;
    }
    Ok(())
}

/// [`verify`] of one part (a tantivy index directory of the index at `dir`).
fn verify_part(dir: &Path, gen: &Path) -> Result<()> {
    let fix = format!("the index is corrupt: run `sdvsearch index rebuild --index {}`", dir.display());
    let (index, _) = open_tantivy(dir, gen)?;
    let damaged =
        index.validate_checksum().with_context(|| format!("{}: cannot check the index", gen.display()))?;
    if let Some(first) = damaged.iter().min() {
        bail!("{}: checksum mismatch ({} damaged files); {fix}", gen.join(first).display(), damaged.len());
    }
    for segment in index.searchable_segments().with_context(|| format!("{}: {fix}", gen.display()))? {
        let id = segment.id().uuid_string();
        let reader = tantivy::SegmentReader::open(&segment)
            .with_context(|| format!("{}: segment {id} does not open; {fix}", gen.display()))?;
        let rows = reader
            .fast_fields()
            .u64(schema::ROW)
            .with_context(|| {
                format!("{}: segment {id} has no `{}` column; {fix}", gen.display(), schema::ROW)
            })?
            .num_docs();
        if rows != reader.max_doc() {
            bail!(
                "{}: segment {id} is said to hold {} documents, its columns hold {rows}; {fix}",
                gen.join("meta.json").display(),
                reader.max_doc()
            );
        }
    }
    Ok(())
}

/// After a panic: what [`verify`] finds wrong with an index this process opened, if
/// anything (the likely cause of a panic inside tantivy).
pub fn diagnose() -> Option<anyhow::Error> {
    let dirs = OPENED.lock().map(|d| d.clone()).unwrap_or_default();
    dirs.iter().find_map(|dir| match std::panic::catch_unwind(|| verify(dir)) {
        Ok(Ok(())) => None,
        Ok(Err(e)) => Some(e),
        Err(_) => Some(anyhow::anyhow!(
            "{}: the index is corrupt (checking it fails): run `sdvsearch index rebuild --index {}`",
            dir.display(),
            dir.display()
        )),
    })
}

/// Opens the tantivy index of a generation.
fn open_generation(dir: &Path, manifest: &Manifest) -> Result<(tantivy::Index, schema::Fields)> {
    open_tantivy(dir, &dir.join(&manifest.generation))
}

/// Opens one part (a tantivy index directory) of the index at `dir`.
fn open_tantivy(dir: &Path, gen: &Path) -> Result<(tantivy::Index, schema::Fields)> {
    if let Ok(mut opened) = OPENED.lock() {
        if !opened.iter().any(|d| d == dir) {
            opened.push(dir.to_path_buf());
        }
    }
    let index = tantivy::Index::open_in_dir(gen)
        .with_context(|| format!("{}: cannot open the index generation", gen.display()))?;
    let fields = schema::fields(&index.schema()).map_err(|e| anyhow::anyhow!("{}: {e}", gen.display()))?;
    Ok((index, fields))
}
