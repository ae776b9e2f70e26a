//! Saved scenario queries (IO: reads query directories): one TOML file per query with
//! `name`, `description` and `query`. Loading checks every query, so a typo in a saved
//! query is found when the set is loaded, with the file named.
//!
//! The sets are looked up as README's "Saved queries" describes: a directory given with
//! `--queries` (or `$SDVSEARCH_QUERIES`) is the only set read; otherwise every set found is
//! read, in this order, and a name in an earlier set hides the same name in later ones:
//! `INDEX/queries/`, the user's `$XDG_CONFIG_HOME/sdvsearch/queries` (or
//! `~/.config/sdvsearch/queries`), `./queries`, and the queries built into the binary (the
//! repository's `queries/*.toml`, so they work anywhere).

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::query::{parse, Query};

#[derive(Clone, Debug)]
pub struct SavedQuery {
    pub name: String,
    pub description: String,
    pub text: String,
    pub query: Query,
    /// The file it was read from (for a built-in query, its path in the repository).
    pub path: PathBuf,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    name: String,
    description: String,
    query: String,
}

#[derive(Debug, thiserror::Error)]
pub enum SavedError {
    #[error("{path}: cannot read: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a regular file (skipped)")]
    NotAFile { path: PathBuf },
    #[error("{path}: not a saved query: {message}")]
    Format { path: PathBuf, message: String },
    #[error("{path}: the query does not parse: {message}")]
    Query { path: PathBuf, message: String },
    #[error("{path}: name `{name}` differs from the file name (expected `{stem}`)")]
    Name { path: PathBuf, name: String, stem: String },
}

/// The queries built into the binary: the repository's `queries/*.toml` (a test checks that
/// this list is the directory's).
pub const BUILT_IN: &[(&str, &str)] = &[
    ("braking-for-at-intersection", include_str!("../queries/braking-for-at-intersection.toml")),
    ("braking-for-lead", include_str!("../queries/braking-for-lead.toml")),
    ("busy-crosswalk", include_str!("../queries/busy-crosswalk.toml")),
    ("cut-in", include_str!("../queries/cut-in.toml")),
    ("dense-traffic-around", include_str!("../queries/dense-traffic-around.toml")),
    ("fast-vehicle-near-crosswalk", include_str!("../queries/fast-vehicle-near-crosswalk.toml")),
    ("gridlock-4way-front", include_str!("../queries/gridlock-4way-front.toml")),
    ("lane-change-front", include_str!("../queries/lane-change-front.toml")),
    ("parked-blocking-lane", include_str!("../queries/parked-blocking-lane.toml")),
    ("pedestrian-crosswalk-front", include_str!("../queries/pedestrian-crosswalk-front.toml")),
    ("right-turn-3way", include_str!("../queries/right-turn-3way.toml")),
    ("sdv-blocked", include_str!("../queries/sdv-blocked.toml")),
    ("sdv-brakes-for-lead", include_str!("../queries/sdv-brakes-for-lead.toml")),
    ("stopped-in-traffic-front", include_str!("../queries/stopped-in-traffic-front.toml")),
    ("unprotected-left-turn", include_str!("../queries/unprotected-left-turn.toml")),
];

/// Loads one saved query file. Only a regular file is opened (a FIFO or a device named
/// `x.toml` would block or never end).
pub fn load_file(path: &Path) -> Result<SavedQuery, SavedError> {
    let meta =
        std::fs::metadata(path).map_err(|source| SavedError::Io { path: path.to_path_buf(), source })?;
    if !meta.file_type().is_file() {
        return Err(SavedError::NotAFile { path: path.to_path_buf() });
    }
    let text = std::fs::read_to_string(path)
        .map_err(|source| SavedError::Io { path: path.to_path_buf(), source })?;
    from_text(&text, path)
}

/// A saved query from the text of its file at `path`.
fn from_text(text: &str, path: &Path) -> Result<SavedQuery, SavedError> {
    let file: File = toml::from_str(text)
        .map_err(|e| SavedError::Format { path: path.to_path_buf(), message: e.message().to_string() })?;
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    if file.name != stem {
        return Err(SavedError::Name { path: path.to_path_buf(), name: file.name, stem });
    }
    let query = parse(&file.query).map_err(|e| SavedError::Query {
        path: path.to_path_buf(),
        message: match &e.help {
            Some(help) => format!("{}; {help}", e.message),
            None => e.message.clone(),
        },
    })?;
    Ok(SavedQuery {
        name: file.name,
        description: file.description,
        text: file.query,
        query,
        path: path.to_path_buf(),
    })
}

/// Loads every `*.toml` in `dir`, sorted by name. Bad files (and entries that are not
/// regular files) are returned beside the good ones so a listing can show both.
pub fn load_dir(dir: &Path) -> Result<(Vec<SavedQuery>, Vec<SavedError>), SavedError> {
    let entries =
        std::fs::read_dir(dir).map_err(|source| SavedError::Io { path: dir.to_path_buf(), source })?;
    let mut paths: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    paths.sort();
    let (mut good, mut bad) = (Vec::new(), Vec::new());
    for p in paths {
        match load_file(&p) {
            Ok(q) => good.push(q),
            Err(e) => bad.push(e),
        }
    }
    Ok((good, bad))
}

/// The built-in queries.
pub fn built_in() -> Vec<SavedQuery> {
    BUILT_IN
        .iter()
        .map(|(name, text)| {
            from_text(text, &Path::new("queries").join(format!("{name}.toml")))
                .unwrap_or_else(|e| panic!("a built-in saved query is broken (a test checks them): {e}"))
        })
        .collect()
}

/// Where a set of saved queries came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SetSource {
    /// `--queries DIR` or `$SDVSEARCH_QUERIES`.
    Given,
    /// `INDEX/queries/`.
    Index,
    /// `$XDG_CONFIG_HOME/sdvsearch/queries` or `~/.config/sdvsearch/queries`.
    User,
    /// `./queries`.
    WorkingDir,
    /// Compiled into the binary.
    BuiltIn,
}

impl fmt::Display for SetSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            SetSource::Given => "--queries / $SDVSEARCH_QUERIES",
            SetSource::Index => "the index's directory",
            SetSource::User => "the user config directory",
            SetSource::WorkingDir => "the working directory",
            SetSource::BuiltIn => "built into sdvsearch",
        })
    }
}

/// One set of saved queries: where it came from, its good and its bad files.
#[derive(Debug)]
pub struct QuerySet {
    pub source: SetSource,
    /// None for the built-in set.
    pub dir: Option<PathBuf>,
    pub queries: Vec<SavedQuery>,
    pub bad: Vec<SavedError>,
}

impl QuerySet {
    /// `DIR (source)`, or `built into sdvsearch`.
    pub fn describe(&self) -> String {
        match &self.dir {
            Some(d) => format!("{} ({})", d.display(), self.source),
            None => self.source.to_string(),
        }
    }
}

/// The user's saved-query directory: `$XDG_CONFIG_HOME/sdvsearch/queries` when that
/// variable holds an absolute path, else `$HOME/.config/sdvsearch/queries`.
pub fn user_dir() -> Option<PathBuf> {
    let config =
        std::env::var_os("XDG_CONFIG_HOME").map(PathBuf::from).filter(|p| p.is_absolute()).or_else(|| {
            std::env::var_os("HOME").filter(|h| !h.is_empty()).map(|h| PathBuf::from(h).join(".config"))
        })?;
    Some(config.join("sdvsearch").join("queries"))
}

/// The saved query sets, in lookup order (see the module docs): only `given` when there
/// is one (an error when it cannot be read); else those of `INDEX/queries/`, the user
/// config directory and `./queries` that exist, then the built-in set.
pub fn load_sets(given: Option<&Path>, index: Option<&Path>) -> Result<Vec<QuerySet>, SavedError> {
    if let Some(dir) = given {
        let (queries, bad) = load_dir(dir)?;
        return Ok(vec![QuerySet { source: SetSource::Given, dir: Some(dir.to_path_buf()), queries, bad }]);
    }
    let mut sets = Vec::new();
    let candidates = [
        (SetSource::Index, index.map(|i| i.join("queries"))),
        (SetSource::User, user_dir()),
        (SetSource::WorkingDir, Some(PathBuf::from("queries"))),
    ];
    for (source, dir) in candidates {
        let Some(dir) = dir.filter(|d| d.is_dir()) else { continue };
        let (queries, bad) = match load_dir(&dir) {
            Ok(found) => found,
            Err(e) => (Vec::new(), vec![e]),
        };
        sets.push(QuerySet { source, dir: Some(dir), queries, bad });
    }
    sets.push(QuerySet { source: SetSource::BuiltIn, dir: None, queries: built_in(), bad: Vec::new() });
    Ok(sets)
}

/// The queries in effect: each name from the first set that has it, sorted by name.
pub fn effective(sets: &[QuerySet]) -> Vec<SavedQuery> {
    let mut out: Vec<SavedQuery> = Vec::new();
    for set in sets {
        for q in &set.queries {
            if !out.iter().any(|o| o.name == q.name) {
                out.push(q.clone());
            }
        }
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    out
}

/// Finds a saved query by name, or by a unique prefix of its name.
pub fn find<'a>(queries: &'a [SavedQuery], name: &str) -> Option<&'a SavedQuery> {
    if let Some(q) = queries.iter().find(|q| q.name == name) {
        return Some(q);
    }
    let mut matches = queries.iter().filter(|q| q.name.starts_with(name));
    match (matches.next(), matches.next()) {
        (Some(q), None) => Some(q),
        _ => None,
    }
}
