//! Saved scenario queries (IO: reads `queries/`): one TOML file per query with `name`,
//! `description` and `query`. Loading checks every query, so a typo in a saved query is
//! found when the set is loaded, with the file named.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::query::{parse, Query};

#[derive(Clone, Debug)]
pub struct SavedQuery {
    pub name: String,
    pub description: String,
    pub text: String,
    pub query: Query,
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
    #[error("{path}: not a saved query: {message}")]
    Format { path: PathBuf, message: String },
    #[error("{path}: the query does not parse: {message}")]
    Query { path: PathBuf, message: String },
    #[error("{path}: name `{name}` differs from the file name (expected `{stem}`)")]
    Name { path: PathBuf, name: String, stem: String },
}

/// Loads one saved query file.
pub fn load_file(path: &Path) -> Result<SavedQuery, SavedError> {
    let text = std::fs::read_to_string(path)
        .map_err(|source| SavedError::Io { path: path.to_path_buf(), source })?;
    let file: File = toml::from_str(&text)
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

/// Loads every `*.toml` in `dir`, sorted by name. Bad files are returned beside the good
/// ones so a listing can show both.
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
