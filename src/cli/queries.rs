//! `sdvsearch queries`: list the saved scenario queries.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::Outcome;
use crate::saved_queries::load_dir;

#[derive(Args, Debug)]
pub struct QueriesArgs {
    /// Directory of saved queries.
    #[arg(long, default_value = "queries", env = "SDVSEARCH_QUERIES")]
    dir: PathBuf,
}

pub fn run(args: QueriesArgs) -> Result<Outcome> {
    let (queries, bad) = load_dir(&args.dir)?;
    let width = queries.iter().map(|q| q.name.len()).max().unwrap_or(0);
    for q in &queries {
        outln!("{:<width$}  {}", q.name, q.description)?;
        outln!("{:<width$}    {}", "", q.text)?;
    }
    for e in &bad {
        eprintln!("skipped: {e}");
    }
    Ok(if bad.is_empty() { Outcome::Success } else { Outcome::PartialFailure })
}
