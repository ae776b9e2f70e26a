//! Building the index: scan log directories, tag and pool each new or changed log in
//! parallel, and write its documents in one batch.
//!
//! - Incremental: a log whose size and modification time match its log document is
//!   skipped; a changed one is deleted and re-added in the same batch (never duplicated);
//!   one that disappeared from a scanned directory is deleted.
//! - Crash-safe: commits every few logs; a log's documents go in one batch, so a commit
//!   has all of a log or none of it. Killed at any point, the index opens at its last
//!   commit and the next `index build` does the rest.
//! - A log that cannot be read or tagged is reported and skipped.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use tantivy::indexer::UserOperation;
use tantivy::schema::Value;
use tantivy::{IndexWriter, TantivyDocument, Term};

use super::schema::{self, Fields};
use super::search::IndexedLog;
use super::{
    generation_name, generation_number, remove_stale_generations, DirLock, Manifest, EMBEDDINGS_DIR, FORMAT,
};
use crate::log::read::{read_log, FrameOptions, ReadOptions};
use crate::pool::{pool_log, Column, FrameScores};
use crate::tagger::Tagger;

#[derive(Clone, Debug)]
pub struct BuildOptions {
    /// Directories (searched recursively for `*.mcap`) or single log files.
    pub logs: Vec<PathBuf>,
    /// Logs tagged in parallel.
    pub jobs: usize,
    /// Commit after this many logs ...
    pub commit_every: usize,
    /// ... or this much time, whichever comes first.
    pub commit_interval: Duration,
    /// Memory of tantivy's indexing thread, in bytes.
    pub writer_memory: usize,
    /// Keep each log's stored embeddings (`embeddings/` in the index directory) for
    /// `index retag`; only taggers with embeddings have any.
    pub keep_embeddings: bool,
    /// The point-cloud topic, and the frame names, to read the logs with
    /// ([`crate::log::read::ReadOptions`]).
    pub lidar_topic: Option<String>,
    pub frames: FrameOptions,
    /// Index only this shard's logs (`--shard I/N`, by content identity) and, when the
    /// build is complete, write the split manifest ([`super::split`]).
    pub shard: Option<super::Shard>,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions {
            logs: Vec::new(),
            jobs: std::thread::available_parallelism().map_or(1, |n| n.get()),
            commit_every: 16,
            commit_interval: Duration::from_secs(10),
            writer_memory: 64 << 20,
            keep_embeddings: false,
            lidar_topic: None,
            frames: FrameOptions::default(),
            shard: None,
        }
    }
}

/// Told about each log as the build goes (the CLI shows a progress bar).
pub trait BuildProgress: Sync {
    /// The number of logs to tag (after skipping unchanged ones).
    fn start(&self, _to_tag: usize) {}
    /// One log is done (indexed or failed).
    fn done(&self, _path: &Path, _ok: bool) {}
}

/// No progress reporting.
pub struct Quiet;
impl BuildProgress for Quiet {}

/// What a build did.
#[derive(Clone, Debug, Default)]
pub struct BuildReport {
    pub scanned: usize,
    pub unchanged: usize,
    pub added: usize,
    pub replaced: usize,
    pub removed: usize,
    /// Logs found at a new path with the content of an indexed log gone from its old one:
    /// their documents moved to the new path, not tagged again.
    pub moved: usize,
    /// Logs found that belong to other shards (`--shard`), left to them.
    pub other_shards: usize,
    /// Logs that could not be indexed, with the reason (one line each).
    pub failed: Vec<(PathBuf, String)>,
    /// Step documents written.
    pub steps: u64,
    /// Logs with timesteps the tagger left out (frames without their whole sweep
    /// history), with how many, how many of them at the log's start, and why the first of
    /// the others was.
    pub skipped: Vec<(PathBuf, crate::tagger::Skipped)>,
    pub commits: usize,
    /// Seconds spent reading and tagging (summed over workers) and writing (main thread).
    pub tag_s: f64,
    pub write_s: f64,
    pub elapsed_s: f64,
}

/// Adds new and changed logs under `opts.logs` to the index at `dir` (created if missing).
pub fn build(
    dir: &Path,
    tagger: &dyn Tagger,
    opts: &BuildOptions,
    progress: &dyn BuildProgress,
) -> Result<BuildReport> {
    let roots = canonical_roots(&opts.logs)?;
    let _lock = DirLock::acquire(dir)?;
    let mut manifest = match Manifest::read(dir)? {
        Some(m) => {
            if let (Some(was), Some(now)) = (m.map_tags, tagger.map_tags()) {
                if was != now && m.tagger == tagger.name() && m.model == tagger.model_id() {
                    bail!(
                        "{}: the index holds map tags by `{}`; to switch to `{}`, run `sdvsearch index rebuild \
                         --index {} --map-tags {}`",
                        dir.display(),
                        was.name(),
                        now.name(),
                        dir.display(),
                        now.name()
                    );
                }
            }
            if m.tagger != tagger.name() || m.model != tagger.model_id() {
                bail!(
                    "{}: the index holds scores of the `{}` tagger{}; to switch to `{}`{}, run `sdvsearch index \
                     rebuild --index {} --tagger {}`",
                    dir.display(),
                    m.tagger,
                    m.model.as_ref().map(|id| format!(" (model {id})")).unwrap_or_default(),
                    tagger.name(),
                    tagger.model_id().map(|id| format!(" (model {id})")).unwrap_or_default(),
                    dir.display(),
                    tagger.name()
                );
            }
            if m.shard != opts.shard {
                let what = |s: Option<super::Shard>| {
                    s.map_or("the whole index".to_string(), |s| format!("shard {s}"))
                };
                bail!(
                    "{}: holds {}, not {}; build each shard into its own directory",
                    dir.display(),
                    what(m.shard),
                    what(opts.shard)
                );
            }
            // Writing into a damaged generation would bury the damage under new commits.
            super::verify_generation(dir, &m)?;
            // Splits are immutable: new and changed logs go into one generation, so the
            // parts are merged into it first.
            super::split::merge_locked(dir, m)?
        }
        None => {
            remove_stale_generations(dir, &[]);
            let mut m = new_manifest(tagger, 1, opts.shard);
            create_generation(dir, &m)?;
            // Published before the first log: each commit of a killed first build is kept
            // (the next build skips what it holds).
            m.roots = roots.clone();
            m.write(dir)?;
            m
        }
    };
    let rebuilding = manifest.rebuilding.as_ref().map(|r| r.generation.as_str());
    remove_stale_generations(
        dir,
        &[manifest.generation.as_str()].into_iter().chain(rebuilding).collect::<Vec<_>>(),
    );
    let opts = &read_as_recorded(opts, &mut manifest);
    if manifest.shard.is_some() {
        super::split::retract_split_manifest(dir)?;
    }
    let report = build_into(dir, &manifest, tagger, &roots, opts, progress)?;
    for r in roots {
        if !manifest.roots.contains(&r) {
            manifest.roots.push(r);
        }
    }
    manifest.write(dir)?;
    if manifest.shard.is_some() {
        super::split::write_split_manifest(dir, &manifest)?;
    }
    Ok(report)
}

/// Builds a new generation from scratch from `opts.logs` (or, when empty, the
/// directories the index was built from) and swaps it in only when it is complete. The
/// manifest records the generation being built, so a rebuild that is killed or fails is
/// resumed from its last commit by the next one with the same tagger and directories.
pub fn rebuild(
    dir: &Path,
    tagger: &dyn Tagger,
    opts: &BuildOptions,
    progress: &dyn BuildProgress,
) -> Result<BuildReport> {
    let _lock = DirLock::acquire(dir)?;
    // An unreadable manifest is what a rebuild repairs: start from nothing.
    let old = Manifest::read(dir).ok().flatten();
    let roots = if opts.logs.is_empty() {
        match &old {
            Some(m) if !m.roots.is_empty() => m.roots.clone(),
            _ => bail!("{}: no log directories recorded; give them with --logs", dir.display()),
        }
    } else {
        canonical_roots(&opts.logs)?
    };
    let Some(mut old) = old else {
        // Nothing to keep searchable meanwhile: a first build.
        remove_stale_generations(dir, &[]);
        let mut manifest = new_manifest(tagger, 1, opts.shard);
        create_generation(dir, &manifest)?;
        manifest.roots = roots.clone();
        let opts = &read_as_recorded(opts, &mut manifest);
        manifest.write(dir)?;
        if manifest.shard.is_some() {
            super::split::retract_split_manifest(dir)?;
        }
        let report = build_into(dir, &manifest, tagger, &roots, opts, progress)?;
        if manifest.shard.is_some() {
            super::split::write_split_manifest(dir, &manifest)?;
        }
        return Ok(report);
    };
    if old.shard != opts.shard {
        bail!(
            "{}: holds {}; rebuild it with the same --shard, or into another directory",
            dir.display(),
            old.shard.map_or("the whole index".to_string(), |s| format!("shard {s}"))
        );
    }
    if old.shard.is_some() {
        super::split::retract_split_manifest(dir)?;
    }
    let resumable = |r: &&super::Rebuilding| {
        r.tagger == tagger.name()
            && r.model == tagger.model_id()
            && r.map_tags == tagger.map_tags()
            && r.roots == roots
            && r.generation != old.generation
            && dir.join(&r.generation).join("meta.json").is_file()
    };
    let generation = match old.rebuilding.as_ref().filter(resumable) {
        Some(r) => r.generation.clone(),
        None => {
            let newest = [Some(&old.generation), old.rebuilding.as_ref().map(|r| &r.generation)]
                .into_iter()
                .flatten()
                .filter_map(|g| generation_number(g))
                .max()
                .unwrap_or(0);
            remove_stale_generations(dir, &[old.generation.as_str()]);
            let generation = generation_name(newest + 1);
            create_generation(dir, &new_manifest(tagger, newest + 1, opts.shard))?;
            generation
        }
    };
    remove_stale_generations(dir, &[old.generation.as_str(), generation.as_str()]);
    old.rebuilding = Some(super::Rebuilding {
        generation: generation.clone(),
        tagger: tagger.name().to_string(),
        model: tagger.model_id(),
        map_tags: tagger.map_tags(),
        roots: roots.clone(),
    });
    old.write(dir)?;
    let mut manifest =
        new_manifest(tagger, generation_number(&generation).expect("a generation name"), opts.shard);
    manifest.lidar_topic = old.lidar_topic.clone();
    manifest.frames = old.frames.clone();
    let opts = &read_as_recorded(opts, &mut manifest);
    let report = build_into(dir, &manifest, tagger, &roots, opts, progress)?;
    manifest.roots = roots;
    // The new generation holds every log: published splits are dropped with the old one.
    manifest.write(dir)?;
    let _ = fs::remove_dir_all(dir.join(&old.generation));
    let _ = fs::remove_dir_all(dir.join(super::SPLITS_DIR));
    if manifest.shard.is_some() {
        super::split::write_split_manifest(dir, &manifest)?;
    }
    Ok(report)
}

/// Creates the empty tantivy index of a manifest's generation.
pub(crate) fn create_generation(dir: &Path, manifest: &Manifest) -> Result<()> {
    let gen = dir.join(&manifest.generation);
    fs::create_dir_all(&gen).with_context(|| format!("{}: cannot create", gen.display()))?;
    tantivy::Index::create_in_dir(&gen, schema::build().0)
        .with_context(|| format!("{}: cannot create the index", gen.display()))?;
    Ok(())
}

fn new_manifest(tagger: &dyn Tagger, generation: u64, shard: Option<super::Shard>) -> Manifest {
    Manifest {
        format: FORMAT.to_string(),
        schema_version: schema::SCHEMA_VERSION,
        generation: generation_name(generation),
        tagger: tagger.name().to_string(),
        attributes: tagger.attributes().iter().map(|a| a.name().to_string()).collect(),
        model: tagger.model_id(),
        map_tags: tagger.map_tags(),
        roots: Vec::new(),
        rebuilding: None,
        lidar_topic: None,
        frames: FrameOptions::default(),
        splits: Vec::new(),
        shard,
    }
}

/// `opts` reading the logs as `manifest` records unless `opts` names a topic or frame;
/// what it then reads them with is recorded in `manifest`.
fn read_as_recorded(opts: &BuildOptions, manifest: &mut Manifest) -> BuildOptions {
    let mut opts = opts.clone();
    if opts.lidar_topic.is_none() && opts.frames.is_empty() {
        opts.lidar_topic = manifest.lidar_topic.clone();
        opts.frames = manifest.frames.clone();
    }
    manifest.lidar_topic = opts.lidar_topic.clone();
    manifest.frames = opts.frames.clone();
    opts
}

fn canonical_roots(logs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    if logs.is_empty() {
        bail!("no log directory given (--logs DIR)");
    }
    logs.iter()
        .map(|p| {
            fs::canonicalize(p).with_context(|| format!("{}: no such log file or directory", p.display()))
        })
        .collect()
}

/// Every `*.mcap` under `root` (or `root` itself when it is a file), as
/// [`crate::inspect::find_logs`] finds them: hidden files and directories (the
/// simulator's `.partial` files and `.work` directory) are skipped.
pub fn find_logs(root: &Path) -> Result<Vec<PathBuf>> {
    // Anything but a directory is one log (a FIFO or a device is refused when it is read).
    if !root.is_dir() {
        return Ok(vec![root.to_path_buf()]);
    }
    crate::inspect::find_logs(root).with_context(|| format!("{}: cannot list", root.display()))
}

/// Size and modification time (ns since the epoch) of a file.
fn fingerprint(path: &Path) -> Result<(u64, u64)> {
    let m = fs::metadata(path).with_context(|| format!("{}: cannot stat", path.display()))?;
    let mtime =
        m.modified().ok().and_then(|t| t.duration_since(UNIX_EPOCH).ok()).map_or(0, |d| d.as_nanos() as u64);
    Ok((m.len(), mtime))
}

/// The logs an index holds: key -> its log document.
pub(crate) fn indexed_logs(
    searcher: &tantivy::Searcher,
    fields: &Fields,
) -> Result<BTreeMap<String, IndexedLog>> {
    let query = tantivy::query::TermQuery::new(
        Term::from_field_text(fields.kind, schema::KIND_LOG),
        tantivy::schema::IndexRecordOption::Basic,
    );
    let addresses = searcher.search(&query, &tantivy::collector::DocSetCollector)?;
    let mut out = BTreeMap::new();
    for addr in addresses {
        let doc: TantivyDocument = searcher.doc(addr)?;
        let meta =
            doc.get_first(fields.meta).and_then(|v| v.as_str()).context("a log document without metadata")?;
        let log: IndexedLog =
            serde_json::from_str(meta).context("a log document with unreadable metadata")?;
        out.insert(log.key.clone(), log);
    }
    Ok(out)
}

/// A log to read, tag and (re)write.
struct Job {
    path: PathBuf,
    key: String,
    size: u64,
    mtime_ns: u64,
    /// The index holds an older version of it.
    replaces: bool,
    /// Its content identity, where the build has read it already (to pick its shard or to
    /// match it against logs gone from their paths).
    content_id: Option<String>,
}

/// What a worker hands the writer for one log.
type Tagged = (PathBuf, Result<(Vec<UserOperation>, u64, crate::tagger::Skipped, bool)>, f64);

fn build_into(
    dir: &Path,
    manifest: &Manifest,
    tagger: &dyn Tagger,
    roots: &[PathBuf],
    opts: &BuildOptions,
    progress: &dyn BuildProgress,
) -> Result<BuildReport> {
    let started = Instant::now();
    let (index, fields) = super::open_generation(dir, manifest)?;
    let mut writer: IndexWriter = index
        .writer_with_num_threads(1, opts.writer_memory.max(15 << 20))
        .with_context(|| format!("{}: cannot open the index for writing", dir.display()))?;
    let reader = index.reader()?;
    let existing = indexed_logs(&reader.searcher(), &fields)?;

    let mut report = BuildReport::default();
    let mut jobs = Vec::new();
    let mut seen = BTreeSet::new();
    for root in roots {
        for path in find_logs(root)? {
            report.scanned += 1;
            let key = path.to_string_lossy().into_owned();
            seen.insert(key.clone());
            let (size, mtime_ns) = match fingerprint(&path) {
                Ok(f) => f,
                Err(e) => {
                    report.failed.push((path, format!("{e:#}")));
                    continue;
                }
            };
            match existing.get(&key) {
                Some(old) if old.file_size == size && old.mtime_ns == mtime_ns => report.unchanged += 1,
                old => {
                    jobs.push(Job { path, key, size, mtime_ns, replaces: old.is_some(), content_id: None })
                }
            }
        }
    }
    // A shard's logs: those whose content identity hashes to it. One whose identity
    // cannot be read goes by its path, so exactly one shard reports it.
    if let Some(shard) = opts.shard {
        jobs.retain_mut(|job: &mut Job| {
            job.content_id = crate::log::identity::content_id(&job.path).ok();
            let mine = shard.holds(job.content_id.as_deref().unwrap_or(&job.key));
            if !mine {
                report.other_shards += 1;
                if job.replaces {
                    // Changed into another shard's log: that shard indexes it now.
                    writer.delete_term(Term::from_field_text(fields.log_key, &job.key));
                    let _ = fs::remove_file(embeddings_path(dir, &job.key));
                    report.removed += 1;
                }
            }
            mine
        });
    }
    // Logs that were under a scanned directory and are gone; and those gone from
    // elsewhere, which are left alone unless they turn up under a new path.
    let (mut gone, mut elsewhere): (Vec<&IndexedLog>, Vec<&IndexedLog>) = (Vec::new(), Vec::new());
    for (key, old) in &existing {
        let path = Path::new(key);
        if seen.contains(key) || path.exists() {
            continue;
        }
        if roots.iter().any(|r| path.starts_with(r)) {
            writer.delete_term(Term::from_field_text(fields.log_key, key));
            gone.push(old);
        } else {
            elsewhere.push(old);
        }
    }
    // A new path with the content of a log that is gone: the log was moved (or its
    // directory mounted elsewhere). Its documents are rewritten under the new path from
    // the index's own columns, and its stored embeddings renamed; nothing is tagged.
    let mut moves = Vec::new();
    if gone.iter().chain(&elsewhere).any(|g| !g.content_id.is_empty()) {
        jobs.retain_mut(|job: &mut Job| {
            if job.replaces {
                return true;
            }
            if job.content_id.is_none() {
                job.content_id = crate::log::identity::content_id(&job.path).ok();
            }
            let Some(id) = job.content_id.as_deref() else { return true };
            let same = |g: &&IndexedLog| g.content_id == id && g.file_size == job.size;
            let old = match gone.iter().position(same) {
                Some(i) => gone.swap_remove(i),
                None => match elsewhere.iter().position(same) {
                    Some(i) => {
                        let old = elsewhere.swap_remove(i);
                        writer.delete_term(Term::from_field_text(fields.log_key, &old.key));
                        old
                    }
                    None => return true,
                },
            };
            moves.push((old.clone(), job.path.clone(), job.key.clone(), job.mtime_ns));
            false
        });
    }
    if !moves.is_empty() {
        let searcher = super::Searcher::open(dir)?;
        for (old, path, key, mtime_ns) in moves {
            let r = searcher
                .find_log(&old.key)?
                .with_context(|| format!("{}: its log document vanished during the build", old.key))?;
            let meta = IndexedLog { key: key.clone(), path, mtime_ns, ..old.clone() };
            let (ops, steps) = stored_log_operations(&searcher, r, &meta)?;
            writer.run(ops)?;
            report.steps += steps;
            let (from, to) = (embeddings_path(dir, &old.key), embeddings_path(dir, &key));
            if from.exists() {
                fs::rename(&from, &to).with_context(|| format!("{}: cannot rename", from.display()))?;
            }
            report.moved += 1;
        }
    }
    for old in gone {
        let _ = fs::remove_file(embeddings_path(dir, &old.key));
        report.removed += 1;
    }

    progress.start(jobs.len());
    let (tx, rx) = mpsc::sync_channel::<Tagged>(opts.jobs.max(1) * 2);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.jobs.max(1))
        .build()
        .context("cannot start the tagging threads")?;
    let tagger_name = tagger.name().to_string();
    let mut last_commit = Instant::now();
    let mut since_commit = 0usize;
    let write_result: Result<()> = std::thread::scope(|scope| {
        scope.spawn(|| {
            pool.install(|| {
                jobs.into_par_iter().for_each_with(tx, |tx, job| {
                    let t0 = Instant::now();
                    let (path, replaces) = (job.path.clone(), job.replaces);
                    let keep = opts.keep_embeddings.then_some(dir);
                    let read = ReadOptions {
                        lidar_topic: opts.lidar_topic.clone(),
                        frames: opts.frames.clone(),
                        ..tagger.read_options()
                    };
                    let out = tag_log(job, tagger, &tagger_name, &fields, keep, &read)
                        .map(|(ops, steps, skipped)| (ops, steps, skipped, replaces));
                    let _ = tx.send((path, out, t0.elapsed().as_secs_f64()));
                });
            });
        });
        for (path, out, tag_s) in rx {
            report.tag_s += tag_s;
            match out {
                Ok((ops, steps, skipped, replaces)) => {
                    if skipped.count > 0 {
                        report.skipped.push((path.clone(), skipped));
                    }
                    let t0 = Instant::now();
                    writer
                        .run(ops)
                        .with_context(|| format!("{}: cannot write to the index", dir.display()))?;
                    report.write_s += t0.elapsed().as_secs_f64();
                    report.steps += steps;
                    if replaces {
                        report.replaced += 1;
                    } else {
                        report.added += 1;
                    }
                    since_commit += 1;
                    progress.done(&path, true);
                }
                Err(e) => {
                    report.failed.push((path.clone(), format!("{e:#}")));
                    progress.done(&path, false);
                }
            }
            if since_commit >= opts.commit_every
                || (since_commit > 0 && last_commit.elapsed() >= opts.commit_interval)
            {
                let t0 = Instant::now();
                writer.commit().with_context(|| format!("{}: commit failed", dir.display()))?;
                report.write_s += t0.elapsed().as_secs_f64();
                report.commits += 1;
                since_commit = 0;
                last_commit = Instant::now();
            }
        }
        Ok(())
    });
    write_result?;
    let t0 = Instant::now();
    writer.commit().with_context(|| format!("{}: commit failed", dir.display()))?;
    report.commits += 1;
    writer.wait_merging_threads().with_context(|| format!("{}: merging segments failed", dir.display()))?;
    report.write_s += t0.elapsed().as_secs_f64();
    report.elapsed_s = started.elapsed().as_secs_f64();
    Ok(report)
}

/// Where a log's stored embeddings live under `<index>/embeddings/`.
pub fn embeddings_path(dir: &Path, key: &str) -> PathBuf {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in key.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    dir.join(EMBEDDINGS_DIR).join(format!("{h:016x}.sdve"))
}

/// Reads, tags and pools one log, and turns it into the batch that replaces it. With
/// `keep` (the index directory), writes the log's stored embeddings there first
/// (through a temporary file, so a killed build leaves the old file or none).
fn tag_log(
    job: Job,
    tagger: &dyn Tagger,
    tagger_name: &str,
    fields: &Fields,
    keep: Option<&Path>,
    read: &ReadOptions,
) -> Result<(Vec<UserOperation>, u64, crate::tagger::Skipped)> {
    let Job { path, key, size, mtime_ns, content_id, .. } = job;
    let path = path.as_path();
    let log = read_log(path, read)?;
    let skipped = tagger.skipped(&log);
    // Each batch of frames is pooled as it comes: the grids of a whole log are never held.
    let (grid, tau) = (tagger.grid(), tagger.vehicle_threshold_for(&log));
    let mut scores: Vec<FrameScores> = Vec::new();
    let stored = tagger.tag_batches(&log, keep.is_some(), &mut |frames| {
        scores.extend(pool_log(&grid, &frames, log.map.as_ref(), tau));
    })?;
    if let (Some(index_dir), Some(bytes)) = (keep, stored) {
        let emb_dir = index_dir.join(EMBEDDINGS_DIR);
        fs::create_dir_all(&emb_dir).with_context(|| format!("{}: cannot create", emb_dir.display()))?;
        let target = embeddings_path(index_dir, &key);
        let tmp = target.with_extension("partial");
        fs::write(&tmp, &bytes).with_context(|| format!("{}: cannot write", tmp.display()))?;
        fs::rename(&tmp, &target).with_context(|| format!("{}: cannot write", target.display()))?;
    }
    if scores.is_empty() {
        match &skipped.first {
            Some(why) => bail!(
                "{}: no timesteps to index: the tagger skipped all {} ({why}, and the like)",
                path.display(),
                skipped.count
            ),
            None if skipped.count > 0 => bail!(
                "{}: no timesteps to index: none of its {} has a whole sweep history (the log is shorter \
                 than the history the network reads)",
                path.display(),
                skipped.count
            ),
            None => bail!("{}: no timesteps to index (no tagged frames)", path.display()),
        }
    }
    // Times count from the log's start, not from its first tagged frame, so that indexes
    // of one log by different taggers (one skipping the first frames) agree on them.
    let start = log.time_range().map_or(scores[0].time, |(first, _)| first.min(scores[0].time));
    let times_ms: Vec<u64> = scores.iter().map(|f| f.time.saturating_sub(start) / 1_000_000).collect();
    let frame_ms = crate::query::eval::median_frame_ms(&times_ms);
    let meta = IndexedLog {
        key: key.clone(),
        path: path.to_path_buf(),
        log_id: log.meta.log_id.clone(),
        network: log.meta.network.clone(),
        split: log.meta.split.clone(),
        file_size: size,
        mtime_ns,
        start_ns: start,
        n_steps: scores.len() as u64,
        frame_ms,
        duration_ms: times_ms.last().copied().unwrap_or(0) + frame_ms,
        tagger: tagger_name.to_string(),
        model: tagger.model_for(&log),
        has_map: log.map.is_some(),
        tracks: Vec::new(),
        content_id: match content_id {
            Some(id) => id,
            None => crate::log::identity::content_id(path)
                .with_context(|| format!("{}: cannot read its content identity", path.display()))?,
        },
    };
    Ok((log_operations(fields, &meta, &times_ms, &scores)?, scores.len() as u64, skipped))
}

/// [`log_operations`] for a log already in the index (`r` in `searcher`), its documents
/// rebuilt from the stored columns, places and poses under `meta` (its own, or another path's
/// for a moved log): the quantization is idempotent, so the values are the stored ones.
/// Also the number of step documents.
pub(crate) fn stored_log_operations(
    searcher: &super::Searcher,
    r: super::search::LogRef,
    meta: &IndexedLog,
) -> Result<(Vec<UserOperation>, u64)> {
    let frames = searcher.frame_scores(r)?;
    // `frame_scores` gives each frame its time as the log's start plus the stored offset.
    let times: Vec<u64> = frames.iter().map(|f| f.time.saturating_sub(meta.start_ns) / 1_000_000).collect();
    Ok((log_operations(searcher.fields(), meta, &times, &frames)?, frames.len() as u64))
}

/// The batch for one log: delete whatever the index has under its key, then its log
/// document, then one step document per timestep.
pub(crate) fn log_operations(
    fields: &Fields,
    meta: &IndexedLog,
    times_ms: &[u64],
    scores: &[FrameScores],
) -> Result<Vec<UserOperation>> {
    let columns = Column::all();
    // The log's track ids, in order of first appearance: places refer to them by position.
    let mut meta = meta.clone();
    let mut track_of: HashMap<&str, u64> = HashMap::new();
    meta.tracks.clear();
    for p in scores.iter().flat_map(|f| &f.places) {
        if let Some(t) = p.track_id.as_deref() {
            if !track_of.contains_key(t) {
                track_of.insert(t, meta.tracks.len() as u64 + 1);
                meta.tracks.push(t.to_string());
            }
        }
    }
    let mut ops = Vec::with_capacity(scores.len() + 2);
    ops.push(UserOperation::Delete(Term::from_field_text(fields.log_key, &meta.key)));
    let mut head = TantivyDocument::default();
    head.add_text(fields.log_key, &meta.key);
    head.add_text(fields.kind, schema::KIND_LOG);
    head.add_u64(fields.row, 0);
    // On the log document, `t_ms` is the frame period (what the last frame lasts).
    head.add_u64(fields.t_ms, meta.frame_ms);
    head.add_u64(fields.n_steps, scores.len() as u64);
    head.add_text(fields.meta, serde_json::to_string(&meta)?);
    head.add_u64(fields.key_hash, schema::key_hash(&meta.key));
    if !meta.has_map {
        head.add_text(fields.present, schema::NO_MAP_TERM);
    }
    // Every document has every single-valued column, so that each column is dense.
    for &f in &fields.columns {
        head.add_u64(f, 0);
    }
    head.add_i64(fields.sdv_x_cm, 0);
    head.add_i64(fields.sdv_y_cm, 0);
    head.add_u64(fields.sdv_yaw_mdeg, 0);
    ops.push(UserOperation::Add(head));
    for (k, (frame, &t)) in scores.iter().zip(times_ms).enumerate() {
        let mut doc = TantivyDocument::default();
        doc.add_text(fields.log_key, &meta.key);
        doc.add_u64(fields.row, k as u64 + 1);
        doc.add_u64(fields.t_ms, t);
        doc.add_u64(fields.n_steps, 0);
        for (c, &f) in columns.iter().zip(&fields.columns) {
            let q = schema::quantize(*c, frame.get(*c));
            doc.add_u64(f, q);
            if q > 0 {
                doc.add_text(fields.present, schema::present_term(*c));
            }
        }
        let cm = |v: f64| if v.is_finite() { (v * 100.0).round().clamp(-9e15, 9e15) as i64 } else { 0 };
        doc.add_i64(fields.sdv_x_cm, cm(frame.sdv.x));
        doc.add_i64(fields.sdv_y_cm, cm(frame.sdv.y));
        let yaw = frame.sdv.yaw.to_degrees().rem_euclid(360.0);
        doc.add_u64(
            fields.sdv_yaw_mdeg,
            if yaw.is_finite() { (yaw * 1000.0).round() as u64 % 360_000 } else { 0 },
        );
        for p in &frame.places {
            doc.add_u64(fields.place_where, schema::pack_where(p));
            doc.add_u64(fields.place_geom, schema::pack_geom(p));
            doc.add_u64(fields.place_track, p.track_id.as_deref().map_or(0, |t| track_of[t]));
            for (&a, f) in crate::labels::Attribute::ALL.iter().zip(&fields.place_values) {
                if let Some(f) = f {
                    doc.add_u64(
                        *f,
                        schema::quantize(Column::Score(a, crate::labels::Region::Full), p.value(a)),
                    );
                }
            }
        }
        ops.push(UserOperation::Add(doc));
    }
    Ok(ops)
}

/// A log whose scores were computed elsewhere.
#[derive(Clone, Debug)]
pub struct ScoredLog {
    pub meta: IndexedLog,
    pub frames: Vec<FrameScores>,
}

/// Writes already-pooled logs into a new index at `dir` (which must not hold one), with
/// no tagging: the storage layer alone, for benchmarks and tests. With a shard, the index
/// is a finished split of it (its split manifest written). Returns the number of step
/// documents written.
pub fn write_scored(
    dir: &Path,
    tagger: &str,
    attributes: &[crate::labels::Attribute],
    logs: impl IntoIterator<Item = ScoredLog>,
    commit_every: usize,
    shard: Option<super::Shard>,
) -> Result<u64> {
    let _lock = DirLock::acquire(dir)?;
    if Manifest::read(dir)?.is_some() {
        bail!("{}: already holds an index", dir.display());
    }
    let manifest = Manifest {
        format: FORMAT.to_string(),
        schema_version: schema::SCHEMA_VERSION,
        generation: generation_name(1),
        tagger: tagger.to_string(),
        attributes: attributes.iter().map(|a| a.name().to_string()).collect(),
        model: None,
        map_tags: None,
        roots: Vec::new(),
        rebuilding: None,
        lidar_topic: None,
        frames: FrameOptions::default(),
        splits: Vec::new(),
        shard,
    };
    create_generation(dir, &manifest)?;
    let (index, fields) = super::open_generation(dir, &manifest)?;
    let mut writer: IndexWriter = index.writer_with_num_threads(1, 128 << 20)?;
    let mut steps = 0u64;
    for (i, log) in logs.into_iter().enumerate() {
        let start = log.frames.first().map_or(0, |f| f.time);
        let times: Vec<u64> = log.frames.iter().map(|f| f.time.saturating_sub(start) / 1_000_000).collect();
        writer.run(log_operations(&fields, &log.meta, &times, &log.frames)?)?;
        steps += log.frames.len() as u64;
        if (i + 1) % commit_every.max(1) == 0 {
            writer.commit()?;
        }
    }
    writer.commit()?;
    writer.wait_merging_threads()?;
    manifest.write(dir)?;
    if shard.is_some() {
        super::split::write_split_manifest(dir, &manifest)?;
    }
    Ok(steps)
}
