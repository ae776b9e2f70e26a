//! `sdvsearch eval-queries`: retrieval quality of the saved queries on a labelled split.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use super::search::{parse_millis, print_table};
use super::Outcome;
use crate::index::Searcher;
use crate::query::eval::{SpanOptions, DEFAULT_MIN_SCORE};
use crate::query::Plan;
use crate::retrieval::eval_queries;

#[derive(Args, Debug)]
pub struct EvalQueriesArgs {
    /// The labelled logs (e.g. a fleet's `test` directory); they must be in the index.
    #[arg(long, value_name = "DIR")]
    logs: PathBuf,
    /// The index directory.
    #[arg(long, env = "SDVSEARCH_INDEX", default_value = crate::index::DEFAULT_DIR)]
    index: PathBuf,
    #[command(flatten)]
    queries: super::queries::QueriesDir,
    /// Only these saved queries (by name).
    #[arg(long = "only", value_name = "NAME")]
    only: Vec<String>,
    /// A frame is a hit when the query's score is at least this (as for a search).
    #[arg(long, default_value_t = DEFAULT_MIN_SCORE)]
    min_score: f32,
    /// Merge hit spans separated by at most this long (as for a search).
    #[arg(long, default_value = "500ms", value_parser = parse_millis, value_name = "DURATION")]
    gap: u64,
    #[command(flatten)]
    truth: super::GroundTruthArgs,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(args: EvalQueriesArgs) -> Result<Outcome> {
    let (saved, bad) = args.queries.load(&args.index)?;
    let queries: Vec<(String, Plan, Plan)> = saved
        .iter()
        .filter(|q| args.only.is_empty() || args.only.contains(&q.name))
        .map(|q| (q.name.clone(), Plan::compile(&q.query), Plan::compile_pooled(&q.query)))
        .collect();
    if queries.is_empty() {
        bail!("no saved queries to evaluate in {}", args.queries.describe(&args.index));
    }
    let searcher = Searcher::open(&args.index)?;
    let opts = SpanOptions { min_score: args.min_score, max_gap_ms: args.gap };
    let report = eval_queries(&searcher, &args.logs, &queries, opts, args.truth.min_lidar_points)?;
    for (path, why) in &report.skipped {
        eprintln!("{}", super::skipped_line(path, why));
    }
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        outln!(
            "{} logs, {} timestamps under {}; index {} (tagger {}); ground truth: {}",
            report.logs,
            report.timestamps,
            report.logs_dir.display(),
            args.index.display(),
            searcher.manifest().tagger,
            crate::labels::observed::describe(args.truth.min_lidar_points)
        )?;
        let fmt = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.3}"));
        let share = |part: u64, all: u64| {
            if all == 0 {
                "-".to_string()
            } else {
                format!("{part}/{all} ({:.0} %)", 100.0 * part as f64 / all as f64)
            }
        };
        let rows: Vec<[String; 8]> = report
            .queries
            .iter()
            .map(|q| {
                [
                    q.name.clone(),
                    fmt(q.log_balanced_accuracy),
                    fmt(q.timestamp_balanced_accuracy),
                    match q.precision_at_10 {
                        Some(p) if q.ranked_hits < crate::retrieval::PRECISION_AT => {
                            format!("{p:.2} (of {})", q.ranked_hits)
                        }
                        Some(p) => format!("{p:.2}"),
                        None => "n/a".to_string(),
                    },
                    format!("{}/{}", q.logs.tp + q.logs.fn_, report.logs),
                    format!("{}/{}", q.timestamps.tp + q.timestamps.fn_, report.timestamps),
                    share(q.pooled.false_logs, q.pooled.hit_logs),
                    share(q.pooled.false_timestamps, q.pooled.hit_timestamps),
                ]
            })
            .collect();
        print_table(
            &[
                "query",
                "log BA",
                "timestamp BA",
                "P@10",
                "positive logs",
                "positive timestamps",
                "pooled: false hit logs",
                "pooled: false hit timestamps",
            ],
            &rows,
        )?;
        outln!(
            "(pooled: the same query with every operand pooled over its region before composing, on this \
             index, against the per-place ground truth)"
        )?;
    }
    Ok(if report.skipped.is_empty() && !bad { Outcome::Success } else { Outcome::PartialFailure })
}
