//! `sdvsearch queries`: list the saved scenario queries and where each set came from; the
//! `--queries` option every command that reads saved queries shares.

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Args;

use super::Outcome;
use crate::saved_queries::{effective, load_sets, QuerySet, SavedQuery};

/// Where saved queries are read from (`sdvsearch queries`, `--saved`, `eval-queries`).
#[derive(Args, Debug, Clone)]
pub struct QueriesDir {
    /// Directory of saved queries: only this set is read. Default: INDEX/queries/, the user
    /// config directory's sdvsearch/queries, ./queries and the built-in set, the first
    /// with a name winning.
    #[arg(long = "queries", alias = "dir", env = "SDVSEARCH_QUERIES", value_name = "DIR")]
    pub queries: Option<PathBuf>,
}

impl QueriesDir {
    /// The sets, in lookup order, for the index at `index`.
    pub fn sets(&self, index: &Path) -> Result<Vec<QuerySet>> {
        let given = self.queries.as_deref().filter(|p| !p.as_os_str().is_empty());
        Ok(load_sets(given, Some(index))?)
    }

    /// The queries in effect (each name from the first set that has it), with every bad
    /// file of every set reported on stderr; returns whether there were bad files.
    pub fn load(&self, index: &Path) -> Result<(Vec<SavedQuery>, bool)> {
        let sets = self.sets(index)?;
        let mut bad = false;
        for set in &sets {
            for e in &set.bad {
                eprintln!("skipped: {e}");
                bad = true;
            }
        }
        Ok((effective(&sets), bad))
    }

    /// Where the queries were looked for, for messages.
    pub fn describe(&self, index: &Path) -> String {
        match self.queries.as_deref().filter(|p| !p.as_os_str().is_empty()) {
            Some(dir) => dir.display().to_string(),
            None => format!(
                "{}, {}./queries or the built-in set",
                index.join("queries").display(),
                crate::saved_queries::user_dir().map(|d| format!("{}, ", d.display())).unwrap_or_default()
            ),
        }
    }
}

#[derive(Args, Debug)]
pub struct QueriesArgs {
    #[command(flatten)]
    dir: QueriesDir,
    /// The index directory (its queries/ subdirectory is a set of saved queries).
    #[arg(long, env = "SDVSEARCH_INDEX", default_value = crate::index::DEFAULT_DIR)]
    index: PathBuf,
}

pub fn run(args: QueriesArgs) -> Result<Outcome> {
    let sets = args.dir.sets(&args.index)?;
    let width = sets.iter().flat_map(|s| &s.queries).map(|q| q.name.len()).max().unwrap_or(0);
    let mut seen: Vec<&str> = Vec::new();
    let mut bad = false;
    for set in &sets {
        outln!("{}:", set.describe())?;
        if set.queries.is_empty() {
            outln!("  (no queries)")?;
        }
        for q in &set.queries {
            let hidden = if seen.contains(&q.name.as_str()) { "  (hidden by the set above)" } else { "" };
            outln!("  {:<width$}  {}{hidden}", q.name, q.description)?;
            outln!("  {:<width$}    {}", "", q.text)?;
            seen.push(&q.name);
        }
        for e in &set.bad {
            eprintln!("skipped: {e}");
            bad = true;
        }
    }
    Ok(if bad { Outcome::PartialFailure } else { Outcome::Success })
}
