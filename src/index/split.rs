//! Splits: an index built in shards and put together.
//!
//! - `index build --shard I/N` indexes the logs whose content identity hashes to shard `I`
//!   of `N` ([`Shard::holds`]) into an index directory of its own. When the build is
//!   complete it writes the split manifest, `sdvsearch-split.json` ([`SplitManifest`]: the
//!   shard, tagger and model, schema version, its logs and a checksum of every file).
//!   Re-running the shard builds incrementally into the same directory, so it ends with the
//!   same split; a killed run leaves no split manifest, and the next run goes on from its
//!   last commit.
//! - `index publish` copies finished splits into an index (`splits/<name>/`, the split
//!   manifest beside it as `<name>.json`), checking every file's checksum as it copies
//!   (a split already published, by id, is neither read nor copied again), and lists
//!   them in the index manifest, replaced by one atomic rename: a split replaces the
//!   index's split of the same shard, a published split is never written again, and no log
//!   is in two parts of the index. A search opens the current generation and every split
//!   (its parts) and ranks their hits together.
//! - `index merge` compacts the parts into one new generation (tantivy's segment merger:
//!   documents keep their order, so each log stays one contiguous range).

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::fs::{self, File};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::str::FromStr;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use super::build::indexed_logs;
use super::{
    generation_name, generation_number, open_tantivy, schema, write_atomic, DirLock, Manifest,
    EMBEDDINGS_DIR, FORMAT, SPLITS_DIR,
};

/// The split manifest's file name in a split's directory.
pub const SPLIT_MANIFEST: &str = "sdvsearch-split.json";
const SPLIT_FORMAT: &str = "sdvsearch-split";

/// Shard `index` of `count` (`I/N` on the command line, `0 <= I < N`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl Shard {
    /// The largest shard count.
    pub const MAX_COUNT: u32 = 65_536;

    /// Whether a log with this content identity ([`crate::log::identity::content_id`]) is
    /// in this shard. The hash is of the identity's text, so every machine that reads the
    /// same file puts it in the same shard, whatever its path.
    pub fn holds(&self, content_id: &str) -> bool {
        shard_hash(content_id) % u64::from(self.count) == u64::from(self.index)
    }
}

/// A stable 64-bit hash (the low half of XXH3-128).
fn shard_hash(text: &str) -> u64 {
    twox_hash::XxHash3_128::oneshot(text.as_bytes()) as u64
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> Result<Shard, String> {
        let (i, n) = s.split_once('/').ok_or_else(|| format!("`{s}` is not a shard: write I/N, e.g. 0/4"))?;
        let index: u32 = i.trim().parse().map_err(|_| format!("`{s}`: the shard `{i}` is not a number"))?;
        let count: u32 =
            n.trim().parse().map_err(|_| format!("`{s}`: the shard count `{n}` is not a number"))?;
        if count == 0 || count > Shard::MAX_COUNT {
            return Err(format!("`{s}`: the shard count must be 1 to {}", Shard::MAX_COUNT));
        }
        if index >= count {
            return Err(format!("`{s}`: shards of {count} are numbered 0 to {}", count - 1));
        }
        Ok(Shard { index, count })
    }
}

/// A split as an index manifest lists it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplitRef {
    /// Its directory under `splits/` (`shard-00001-of-00004-<id>`).
    pub name: String,
    pub shard: Shard,
    pub logs: u64,
    pub steps: u64,
    /// What the split holds, hashed ([`SplitManifest::id`]): two splits with the same id
    /// hold the same logs tagged the same way.
    pub id: String,
}

/// One log of a split.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplitLog {
    pub key: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub content_id: String,
    pub steps: u64,
}

/// One file of a split's tantivy index, with its size and XXH3-128.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplitFile {
    pub name: String,
    pub bytes: u64,
    pub xxh3: String,
}

/// What a finished shard build writes beside its index (`sdvsearch-split.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplitManifest {
    pub format: String,
    pub schema_version: u32,
    pub shard: Shard,
    pub tagger: String,
    pub attributes: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map_tags: Option<crate::tagger::MapTags>,
    pub roots: Vec<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lidar_topic: Option<String>,
    #[serde(default, skip_serializing_if = "crate::log::read::FrameOptions::is_empty")]
    pub frames: crate::log::read::FrameOptions,
    /// The generation directory (in the split's index directory) the files are in.
    pub generation: String,
    pub logs: Vec<SplitLog>,
    pub steps: u64,
    pub files: Vec<SplitFile>,
}

impl SplitManifest {
    fn read(path: &Path) -> Result<SplitManifest> {
        let text = fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
        let m: SplitManifest = serde_json::from_str(&text)
            .with_context(|| format!("{}: not an sdvsearch split manifest", path.display()))?;
        if m.format != SPLIT_FORMAT {
            bail!("{}: format is `{}`, expected `{SPLIT_FORMAT}`", path.display(), m.format);
        }
        if m.schema_version != schema::SCHEMA_VERSION {
            bail!(
                "{}: the split has schema version {}, this sdvsearch reads version {}; build the shard again",
                path.display(),
                m.schema_version,
                schema::SCHEMA_VERSION
            );
        }
        if !super::is_generation_name(&m.generation) {
            bail!("{}: names generation `{}`, which is not one (gen-NNNNNN)", path.display(), m.generation);
        }
        Ok(m)
    }

    fn to_json(&self) -> Result<String> {
        Ok(serde_json::to_string_pretty(self)?)
    }

    /// Its id: XXH3-128 of what it holds (shard, tagger, model, schema and the logs with
    /// their content identities), not of its files, so a shard built again from the same
    /// logs is the same split even where a no-op commit rewrote tantivy's `meta.json`.
    fn id(&self) -> Result<String> {
        let mut what = serde_json::to_value(self)?;
        if let Some(o) = what.as_object_mut() {
            for volatile in ["files", "generation", "roots"] {
                o.remove(volatile);
            }
        }
        Ok(format!("{:032x}", twox_hash::XxHash3_128::oneshot(serde_json::to_string(&what)?.as_bytes())))
    }

    /// The split's directory name in an index that publishes it.
    fn name(&self) -> Result<String> {
        Ok(format!("shard-{:05}-of-{:05}-{}", self.shard.index, self.shard.count, &self.id()?[..16]))
    }
}

/// Whether `name` is a split directory name as [`SplitManifest`] makes them.
pub(crate) fn is_split_name(name: &str) -> bool {
    let parts: Vec<&str> = name.split('-').collect();
    matches!(parts.as_slice(), ["shard", i, "of", n, id]
        if i.len() == 5 && n.len() == 5 && id.len() == 16
            && i.bytes().chain(n.bytes()).all(|b| b.is_ascii_digit())
            && id.bytes().all(|b| b.is_ascii_hexdigit()))
}

/// Reads a file through, writing its bytes to `copy` when given: its length and XXH3-128.
fn checksum_copy(path: &Path, mut copy: Option<&mut File>) -> Result<(u64, String)> {
    let mut f = File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let mut hasher = twox_hash::XxHash3_128::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = f.read(&mut buf).with_context(|| format!("{}: cannot read", path.display()))?;
        if n == 0 {
            break;
        }
        hasher.write(&buf[..n]);
        if let Some(out) = copy.as_deref_mut() {
            out.write_all(&buf[..n]).with_context(|| format!("copying {}", path.display()))?;
        }
        bytes += n as u64;
    }
    Ok((bytes, format!("{:032x}", hasher.finish_128())))
}

/// The files of a tantivy index directory that make up its content (not its lock files),
/// sorted by name.
fn index_files(gen: &Path) -> Result<Vec<String>> {
    let mut names = Vec::new();
    for e in fs::read_dir(gen).with_context(|| format!("{}: cannot list", gen.display()))? {
        let e = e.with_context(|| format!("{}: cannot list", gen.display()))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if e.file_type().is_ok_and(|t| t.is_file()) && !name.starts_with(".tantivy-") {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

/// Writes the split manifest of the shard index at `dir` (its build is complete).
/// Call with the index's lock held.
pub(crate) fn write_split_manifest(dir: &Path, manifest: &Manifest) -> Result<()> {
    let shard = manifest.shard.context("not a shard index")?;
    let (index, fields) = open_tantivy(dir, &dir.join(&manifest.generation))?;
    // A split is searched beside many others and never written again: its segments are
    // merged into one first, so that each costs one segment's per-query overhead.
    let segments = index.searchable_segment_ids()?;
    if segments.len() > 1 {
        let mut writer: tantivy::IndexWriter = index
            .writer_with_num_threads(1, 32 << 20)
            .with_context(|| format!("{}: cannot open the split for writing", dir.display()))?;
        writer
            .merge(&segments)
            .wait()
            .with_context(|| format!("{}: merging the split's segments failed", dir.display()))?;
        writer.wait_merging_threads().with_context(|| format!("{}: merging failed", dir.display()))?;
    }
    let reader = index.reader()?;
    let logs: Vec<SplitLog> = indexed_logs(&reader.searcher(), &fields)?
        .into_values()
        .map(|l| SplitLog { key: l.key, content_id: l.content_id, steps: l.n_steps })
        .collect();
    let gen = dir.join(&manifest.generation);
    let files = index_files(&gen)?
        .into_iter()
        .map(|name| {
            let (bytes, xxh3) = checksum_copy(&gen.join(&name), None)?;
            Ok(SplitFile { name, bytes, xxh3 })
        })
        .collect::<Result<_>>()?;
    let m = SplitManifest {
        format: SPLIT_FORMAT.to_string(),
        schema_version: manifest.schema_version,
        shard,
        tagger: manifest.tagger.clone(),
        attributes: manifest.attributes.clone(),
        model: manifest.model.clone(),
        map_tags: manifest.map_tags,
        roots: manifest.roots.clone(),
        lidar_topic: manifest.lidar_topic.clone(),
        frames: manifest.frames.clone(),
        generation: manifest.generation.clone(),
        steps: logs.iter().map(|l| l.steps).sum(),
        logs,
        files,
    };
    write_atomic(&dir.join(SPLIT_MANIFEST), m.to_json()?.as_bytes())
}

/// Removes the split manifest of the shard index at `dir` (a build is about to change it).
pub(crate) fn retract_split_manifest(dir: &Path) -> Result<()> {
    let path = dir.join(SPLIT_MANIFEST);
    match fs::remove_file(&path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(e).with_context(|| format!("{}: cannot remove", path.display())),
    }
}

/// What `index publish` did.
#[derive(Clone, Debug, Default)]
pub struct PublishReport {
    /// Splits copied in.
    pub added: Vec<String>,
    /// Published splits they replaced (the same shards).
    pub replaced: usize,
    /// Splits that were published already (the same id): nothing to do.
    pub unchanged: usize,
    /// Splits in the index afterwards, and their logs and timesteps.
    pub splits: usize,
    pub logs: u64,
    pub steps: u64,
}

/// A finished split to publish: its directory and manifest.
struct Incoming {
    dir: PathBuf,
    manifest: SplitManifest,
    id: String,
    name: String,
}

/// Publishes finished splits (shard index directories) into the index at `dir`, created
/// if missing; see the module documentation.
pub fn publish(dir: &Path, splits: &[PathBuf]) -> Result<PublishReport> {
    if splits.is_empty() {
        bail!("no split given");
    }
    let mut incoming: Vec<Incoming> = Vec::new();
    for s in splits {
        let path = s.join(SPLIT_MANIFEST);
        if !path.is_file() {
            bail!(
                "{}: not a finished split (no {SPLIT_MANIFEST}): its `index build --shard` has not completed; \
                 run it again",
                s.display()
            );
        }
        let manifest = SplitManifest::read(&path)?;
        if let Some(other) = incoming.iter().find(|i| i.manifest.shard == manifest.shard) {
            bail!("{} and {} are both shard {}", other.dir.display(), s.display(), manifest.shard);
        }
        let (id, name) = (manifest.id()?, manifest.name()?);
        incoming.push(Incoming { dir: s.clone(), manifest, id, name });
    }
    let first = &incoming[0].manifest;
    for i in &incoming[1..] {
        let m = &i.manifest;
        if (&m.tagger, &m.model, &m.map_tags, &m.attributes)
            != (&first.tagger, &first.model, &first.map_tags, &first.attributes)
        {
            bail!(
                "{} was tagged by `{}`{} and {} by `{}`{}: one index holds one tagger's scores",
                incoming[0].dir.display(),
                first.tagger,
                first.model.as_ref().map(|m| format!(" (model {m})")).unwrap_or_default(),
                i.dir.display(),
                m.tagger,
                m.model.as_ref().map(|m| format!(" (model {m})")).unwrap_or_default()
            );
        }
    }

    let _lock = DirLock::acquire(dir)?;
    let mut manifest = match Manifest::read(dir)? {
        Some(m) => {
            if (&m.tagger, &m.model, &m.map_tags) != (&first.tagger, &first.model, &first.map_tags) {
                bail!(
                    "{}: the index holds scores of the `{}` tagger{}, the splits of `{}`{}; publish them into \
                     another index",
                    dir.display(),
                    m.tagger,
                    m.model.as_ref().map(|m| format!(" (model {m})")).unwrap_or_default(),
                    first.tagger,
                    first.model.as_ref().map(|m| format!(" (model {m})")).unwrap_or_default()
                );
            }
            if m.shard.is_some() {
                bail!("{}: is a shard being built, not an index to publish into", dir.display());
            }
            super::verify_generation(dir, &m)?;
            m
        }
        None => {
            super::remove_stale_generations(dir, &[]);
            let m = Manifest {
                format: FORMAT.to_string(),
                schema_version: schema::SCHEMA_VERSION,
                generation: generation_name(1),
                tagger: first.tagger.clone(),
                attributes: first.attributes.clone(),
                model: first.model.clone(),
                map_tags: first.map_tags,
                roots: Vec::new(),
                rebuilding: None,
                lidar_topic: first.lidar_topic.clone(),
                frames: first.frames.clone(),
                splits: Vec::new(),
                shard: None,
            };
            super::build::create_generation(dir, &m)?;
            m.write(dir)?;
            m
        }
    };

    // Splits of another shard count are replaced only by a whole new set.
    let count = first.shard.count;
    if let Some(other) = incoming.iter().find(|i| i.manifest.shard.count != count) {
        bail!(
            "{} is shard {}, {} shard {}: publish one set of shards",
            incoming[0].dir.display(),
            first.shard,
            other.dir.display(),
            other.manifest.shard
        );
    }
    let whole_set = incoming.len() as u32 == count;
    if let Some(old) = manifest.splits.iter().find(|s| s.shard.count != count) {
        if !whole_set {
            bail!(
                "{}: holds splits of {} shards ({}), these are of {count}: publish all {count} shards at once to \
                 replace them",
                dir.display(),
                old.shard.count,
                old.name
            );
        }
    }

    let mut report = PublishReport::default();
    let mut keep: Vec<SplitRef> = Vec::new();
    let mut replaced: Vec<SplitRef> = Vec::new();
    for old in &manifest.splits {
        match incoming.iter().find(|i| i.manifest.shard == old.shard) {
            Some(i) if i.id == old.id => {
                report.unchanged += 1;
                keep.push(old.clone());
            }
            Some(_) => replaced.push(old.clone()),
            None if old.shard.count != count => replaced.push(old.clone()),
            None => keep.push(old.clone()),
        }
    }
    let new: Vec<&Incoming> = incoming.iter().filter(|i| !keep.iter().any(|k| k.id == i.id)).collect();

    // No log in two parts: the current generation's, the kept splits' and the new ones'.
    let splits_dir = dir.join(SPLITS_DIR);
    let mut owner: BTreeMap<String, String> = BTreeMap::new();
    let mut by_content: BTreeMap<String, String> = BTreeMap::new();
    let mut claim = |key: &str, content_id: &str, part: &str| -> Result<()> {
        if let Some(was) = owner.insert(key.to_string(), part.to_string()) {
            bail!("{key}: is in {was} and in {part}; a log is in one part of an index");
        }
        if !content_id.is_empty() {
            if let Some(was) = by_content.insert(content_id.to_string(), format!("{part} as {key}")) {
                bail!("{key}: the same log (content {content_id}) is in {was} and in {part}");
            }
        }
        Ok(())
    };
    {
        let (index, fields) = super::open_generation(dir, &manifest)?;
        let reader = index.reader()?;
        let head = format!("the index's generation {}", manifest.generation);
        for l in indexed_logs(&reader.searcher(), &fields)?.values() {
            claim(&l.key, &l.content_id, &head)?;
        }
    }
    for k in &keep {
        let m = SplitManifest::read(&splits_dir.join(format!("{}.json", k.name)))?;
        for l in &m.logs {
            claim(&l.key, &l.content_id, &format!("split {}", k.name))?;
        }
    }
    for i in &new {
        for l in &i.manifest.logs {
            claim(&l.key, &l.content_id, &i.dir.display().to_string())?;
        }
    }

    // Copy the new splits in under hidden names, each file checked against its split
    // manifest as it is copied (a damaged or half-copied split is refused, and nothing of
    // this publish stays); then give them their names.
    fs::create_dir_all(&splits_dir).with_context(|| format!("{}: cannot create", splits_dir.display()))?;
    let staged = |i: &Incoming| splits_dir.join(format!(".{}.partial", i.name));
    for i in &new {
        if let Err(e) = stage(i, &staged(i)) {
            for i in &new {
                let _ = fs::remove_dir_all(staged(i));
            }
            return Err(e);
        }
    }
    for i in &new {
        let target = splits_dir.join(&i.name);
        let _ = fs::remove_dir_all(&target);
        fs::rename(staged(i), &target).with_context(|| format!("{}: cannot rename", staged(i).display()))?;
        write_atomic(&splits_dir.join(format!("{}.json", i.name)), i.manifest.to_json()?.as_bytes())?;
        // Stored embeddings come along, for `index retag` after `index merge`.
        let emb = i.dir.join(EMBEDDINGS_DIR);
        if emb.is_dir() {
            let to = dir.join(EMBEDDINGS_DIR);
            fs::create_dir_all(&to).with_context(|| format!("{}: cannot create", to.display()))?;
            for e in fs::read_dir(&emb).with_context(|| format!("{}: cannot list", emb.display()))?.flatten()
            {
                let name = e.file_name();
                if name.to_string_lossy().ends_with(".sdve") {
                    fs::copy(e.path(), to.join(&name))
                        .with_context(|| format!("{}: cannot copy", e.path().display()))?;
                }
            }
        }
        report.added.push(i.name.clone());
    }
    if let Ok(d) = File::open(&splits_dir) {
        let _ = d.sync_all();
    }
    let mut splits: Vec<SplitRef> = keep;
    splits.extend(new.iter().map(|i| SplitRef {
        name: i.name.clone(),
        shard: i.manifest.shard,
        logs: i.manifest.logs.len() as u64,
        steps: i.manifest.steps,
        id: i.id.clone(),
    }));
    splits.sort_by_key(|s| s.shard);
    for i in &incoming {
        for r in &i.manifest.roots {
            if !manifest.roots.contains(r) {
                manifest.roots.push(r.clone());
            }
        }
    }
    manifest.splits = splits;
    manifest.write(dir)?;

    // The replaced splits' files, and their logs' embeddings that no split brought back.
    let now: BTreeSet<&str> =
        incoming.iter().flat_map(|i| i.manifest.logs.iter().map(|l| l.key.as_str())).collect();
    for old in &replaced {
        if let Ok(m) = SplitManifest::read(&splits_dir.join(format!("{}.json", old.name))) {
            for l in m.logs.iter().filter(|l| !now.contains(l.key.as_str())) {
                let _ = fs::remove_file(super::build::embeddings_path(dir, &l.key));
            }
        }
    }
    remove_stale_splits(dir, &manifest);
    report.replaced = replaced.len();
    report.splits = manifest.splits.len();
    report.logs = manifest.splits.iter().map(|s| s.logs).sum();
    report.steps = manifest.splits.iter().map(|s| s.steps).sum();
    Ok(report)
}

/// Copies a split's tantivy files into `to` (created afresh), checking each against the
/// split manifest's size and checksum as it is copied.
fn stage(i: &Incoming, to: &Path) -> Result<()> {
    let _ = fs::remove_dir_all(to);
    fs::create_dir_all(to).with_context(|| format!("{}: cannot create", to.display()))?;
    let from = i.dir.join(&i.manifest.generation);
    for f in &i.manifest.files {
        let (src, dst) = (from.join(&f.name), to.join(&f.name));
        let mut out = File::create(&dst).with_context(|| format!("{}: cannot create", dst.display()))?;
        let (bytes, xxh3) = checksum_copy(&src, Some(&mut out))?;
        if bytes != f.bytes || xxh3 != f.xxh3 {
            bail!(
                "{}: does not match the split manifest ({} bytes, expected {}; checksum {}): the split is \
                 damaged or incompletely copied; build the shard again",
                src.display(),
                bytes,
                f.bytes,
                if xxh3 == f.xxh3 { "matches" } else { "differs" }
            );
        }
        out.sync_all().with_context(|| format!("{}: cannot sync", dst.display()))?;
    }
    Ok(())
}

/// Removes what `splits/` holds beside the manifest's splits (replaced splits, and what a
/// killed publish left). Call with the lock held.
fn remove_stale_splits(dir: &Path, manifest: &Manifest) {
    let Ok(entries) = fs::read_dir(dir.join(SPLITS_DIR)) else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let stem = name.strip_suffix(".json").unwrap_or(&name);
        if manifest.splits.iter().any(|s| s.name == stem) {
            continue;
        }
        let _ = if e.path().is_dir() { fs::remove_dir_all(e.path()) } else { fs::remove_file(e.path()) };
    }
}

/// What `index merge` did.
#[derive(Clone, Debug, Default)]
pub struct MergeReport {
    /// Parts before (the generation and the splits); 1 when there was nothing to merge.
    pub parts: usize,
    pub generation: String,
    pub logs: u64,
    pub steps: u64,
}

/// Compacts the parts of the index at `dir` (its generation and published splits) into one
/// new generation, swapped in by the manifest's atomic rename.
pub fn merge(dir: &Path) -> Result<MergeReport> {
    let _lock = DirLock::acquire(dir)?;
    let Some(manifest) = Manifest::read(dir)? else {
        bail!("no index at {}", dir.display());
    };
    super::verify_generation(dir, &manifest)?;
    let parts = 1 + manifest.splits.len();
    let manifest = merge_locked(dir, manifest)?;
    let (index, fields) = super::open_generation(dir, &manifest)?;
    let logs = indexed_logs(&index.reader()?.searcher(), &fields)?;
    Ok(MergeReport {
        parts,
        generation: manifest.generation.clone(),
        logs: logs.len() as u64,
        steps: logs.values().map(|l| l.n_steps).sum(),
    })
}

/// [`merge`] with the lock held: the manifest afterwards (unchanged without splits).
pub(crate) fn merge_locked(dir: &Path, mut manifest: Manifest) -> Result<Manifest> {
    if manifest.splits.is_empty() {
        return Ok(manifest);
    }
    let newest = [Some(&manifest.generation), manifest.rebuilding.as_ref().map(|r| &r.generation)]
        .into_iter()
        .flatten()
        .filter_map(|g| generation_number(g))
        .max()
        .unwrap_or(0);
    let generation = generation_name(newest + 1);
    let target = dir.join(&generation);
    let _ = fs::remove_dir_all(&target);
    let mut indices = Vec::new();
    for part in super::part_dirs(dir, &manifest) {
        let (index, _) = open_tantivy(dir, &part)?;
        if !index.searchable_segments()?.is_empty() {
            indices.push(index);
        }
    }
    fs::create_dir_all(&target).with_context(|| format!("{}: cannot create", target.display()))?;
    if indices.is_empty() {
        tantivy::Index::create_in_dir(&target, schema::build().0)
            .with_context(|| format!("{}: cannot create the index", target.display()))?;
    } else {
        let out = tantivy::directory::MmapDirectory::open(&target)
            .with_context(|| format!("{}: cannot open", target.display()))?;
        tantivy::indexer::merge_indices(&indices, out)
            .with_context(|| format!("{}: merging the index's parts failed", dir.display()))?;
    }
    let old = manifest.generation.clone();
    manifest.generation = generation;
    manifest.splits.clear();
    manifest.write(dir)?;
    let _ = fs::remove_dir_all(dir.join(old));
    let _ = fs::remove_dir_all(dir.join(SPLITS_DIR));
    Ok(manifest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_and_refuse_what_is_not_one() {
        assert_eq!("3/8".parse::<Shard>(), Ok(Shard { index: 3, count: 8 }));
        assert_eq!(Shard { index: 3, count: 8 }.to_string(), "3/8");
        for bad in ["8/8", "1/0", "x/4", "1", "1/4/2", "-1/4", "0/70000"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn every_identity_is_in_exactly_one_shard() {
        for n in [1u32, 2, 3, 8] {
            let mut per = vec![0u32; n as usize];
            for k in 0..400 {
                let id = format!("{k:032x}");
                let holders: Vec<u32> = (0..n).filter(|&i| Shard { index: i, count: n }.holds(&id)).collect();
                assert_eq!(holders.len(), 1, "{id} of {n}");
                per[holders[0] as usize] += 1;
            }
            // A hash, not a bucket of one: every shard gets about its share.
            assert!(per.iter().all(|&c| c as f64 > 0.6 * 400.0 / n as f64), "{per:?}");
        }
    }

    #[test]
    fn split_names_are_recognised() {
        assert!(is_split_name("shard-00001-of-00004-0123456789abcdef"));
        for bad in ["shard-1-of-4-0123456789abcdef", "../x", "shard-00001-of-00004-0123", "gen-000001"] {
            assert!(!is_split_name(bad), "{bad}");
        }
    }
}
