//! `sdvsearch "QUERY"` and `sdvsearch --saved NAME`: search the index and print hits.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::Args;
use serde_json::json;

use super::Outcome;
use crate::index::search::LogRef;
use crate::index::{SearchOptions, Searcher};
use crate::query::eval::{SpanOptions, DEFAULT_MAX_GAP_MS, DEFAULT_MIN_SCORE};
use crate::query::{parse, Plan};
use crate::saved_queries::{find, load_file};

#[derive(Args, Debug)]
pub struct SearchArgs {
    /// The query, e.g. "braking_for AND intersection" (the language is in GRAMMAR.md).
    pub query: Option<String>,
    /// Run a saved query by name or unique name prefix (see --queries), or from a file
    /// (a path ending in .toml).
    #[arg(long, short = 's', conflicts_with = "query", value_name = "NAME")]
    pub saved: Option<String>,
    /// The index directory.
    #[arg(long, env = "SDVSEARCH_INDEX", default_value = crate::index::DEFAULT_DIR)]
    pub index: PathBuf,
    #[command(flatten)]
    pub queries: super::queries::QueriesDir,
    /// Print at most this many hits.
    #[arg(long, short = 'n', default_value_t = 20)]
    pub limit: usize,
    /// One JSON object per hit, one per line.
    #[arg(long)]
    pub json: bool,
    /// Print the plan, the candidate logs and every operand's score at the best hit.
    #[arg(long)]
    pub explain: bool,
    /// A frame is a hit when the query's score is at least this.
    #[arg(long, default_value_t = DEFAULT_MIN_SCORE, value_parser = parse_score)]
    pub min_score: f32,
    /// Merge hit spans separated by at most this long (e.g. 500ms, 1s).
    #[arg(long, default_value = "500ms", value_parser = parse_millis, value_name = "DURATION")]
    pub gap: u64,
    /// Also write an HTML report of the first --limit hits (thumbnails, timelines,
    /// commands) into this directory.
    #[arg(long, value_name = "DIR")]
    pub report: Option<PathBuf>,
    /// Thumbnail size in pixels, for --report.
    #[arg(long, default_value_t = 720, value_name = "PX")]
    pub thumb_size: u32,
}

fn parse_score(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if (0.0..=1.0).contains(&v) && v > 0.0 => Ok(v),
        _ => Err(format!("`{s}` is not a score in (0, 1]")),
    }
}

/// `500ms`, `1.5s`, `2` (seconds) -> milliseconds.
pub(crate) fn parse_millis(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let (num, scale) = if let Some(x) = t.strip_suffix("ms") {
        (x, 1.0)
    } else if let Some(x) = t.strip_suffix('s') {
        (x, 1000.0)
    } else {
        (t, 1000.0)
    };
    match num.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 && v * scale <= 86_400_000.0 => Ok((v * scale).round() as u64),
        _ => Err(format!("`{s}` is not a duration (e.g. 500ms, 1.5s)")),
    }
}

const _: () = assert!(DEFAULT_MAX_GAP_MS == 500, "keep the --gap default in step");

/// The query text and, for saved queries, its name.
fn query_text(args: &SearchArgs) -> Result<(String, Option<String>)> {
    if let Some(name) = &args.saved {
        if name.ends_with(".toml") {
            let q = load_file(std::path::Path::new(name))?;
            return Ok((q.text, Some(q.name)));
        }
        let (queries, _) = args.queries.load(&args.index)?;
        let Some(q) = find(&queries, name) else {
            let names: Vec<&str> = queries.iter().map(|q| q.name.as_str()).collect();
            bail!(
                "no saved query `{name}` in {} (or the prefix matches several); saved queries: {}",
                args.queries.describe(&args.index),
                names.join(", ")
            );
        };
        return Ok((q.text.clone(), Some(q.name.clone())));
    }
    match &args.query {
        Some(q) => Ok((q.clone(), None)),
        None => bail!(
            "no query given: `sdvsearch \"QUERY\"` or `sdvsearch --saved NAME` (see `sdvsearch --help`)"
        ),
    }
}

pub fn run(args: SearchArgs) -> Result<Outcome> {
    let (text, saved) = query_text(&args)?;
    let query = match parse(&text) {
        Ok(q) => q,
        Err(e) => {
            // The rendered error underlines the query; print it whole.
            eprintln!("{}", e.render(&text));
            return Ok(Outcome::Failed);
        }
    };
    let plan = Plan::compile(&query);
    let searcher = Searcher::open(&args.index)?;
    let opts = SearchOptions { spans: SpanOptions { min_score: args.min_score, max_gap_ms: args.gap } };
    let t0 = Instant::now();
    let result = searcher.search(&plan, &opts)?;
    let elapsed = t0.elapsed();

    let shown: Vec<_> = result.hits.iter().take(args.limit).collect();
    let mut logs_with_hits: Vec<LogRef> = result.hits.iter().map(|h| h.log).collect();
    logs_with_hits.sort();
    logs_with_hits.dedup();

    if args.explain {
        outln!("query:    {text}")?;
        if let Some(name) = &saved {
            outln!("saved:    {name}")?;
        }
        outln!("canonical: {}", plan.query)?;
        for note in &query.notes {
            outln!("{}", note.render(&text))?;
        }
        outln!("plan:")?;
        print_plan(&plan.root, 1)?;
        outln!("candidates: {} (logs whose frames can score above 0)", result.support)?;
        outln!(
            "evaluated {} of {} logs, {} frames, in {:.2} ms",
            result.logs_evaluated,
            result.logs_in_index,
            result.frames_evaluated,
            elapsed.as_secs_f64() * 1e3
        )?;
        if let Some(best) = result.hits.first() {
            let log = searcher.log(best.log)?;
            let frame = best.span.best;
            outln!(
                "best hit: {} at {:.1} s (frame {frame}), span {:.1}-{:.1} s, score {:.3}",
                log.log_id,
                searcher.series(best.log, &plan)?.times_ms[frame] as f64 / 1e3,
                best.span.start_ms as f64 / 1e3,
                best.span.end_ms as f64 / 1e3,
                best.span.score
            )?;
            for (label, depth, values) in searcher.trace(best.log, &plan, args.min_score)? {
                outln!("  {:indent$}{:.3}  {label}", "", values[frame], indent = depth * 2)?;
            }
            match searcher.locate(best.log, frame, &plan, args.min_score)? {
                Some(p) => outln!("where:    {}\n          {}", place_text(&p), place_detail(&p.place))?,
                None => outln!("where:    no single place (the query holds for the frame as a whole)")?,
            }
        }
        outln!()?;
    }

    if args.json {
        for (rank, hit) in shown.iter().enumerate() {
            let log = searcher.log(hit.log)?;
            let why = searcher.why(hit.log, hit.span.best, &plan, args.min_score)?;
            let place = searcher.locate(hit.log, hit.span.best, &plan, args.min_score)?;
            let obj = json!({
                "rank": rank + 1,
                "log_id": log.log_id,
                "path": log.path,
                "network": log.network,
                "split": log.split,
                "start_s": hit.span.start_ms as f64 / 1e3,
                "end_s": hit.span.end_ms as f64 / 1e3,
                "best_s": searcher.series(hit.log, &plan)?.times_ms[hit.span.best] as f64 / 1e3,
                "score": hit.span.score,
                "log_score": hit.log_score,
                "log_spans": hit.log_spans,
                "query": plan.query,
                "why": why.iter().map(|(l, v)| json!({"operand": l, "score": v})).collect::<Vec<_>>(),
                "place": place.as_ref().map(place_json),
            });
            outln!("{obj}")?;
        }
    } else {
        outln!(
            "{} hit{} in {} log{} ({} logs indexed, {} evaluated) in {:.1} ms: {}",
            result.hits.len(),
            if result.hits.len() == 1 { "" } else { "s" },
            logs_with_hits.len(),
            if logs_with_hits.len() == 1 { "" } else { "s" },
            result.logs_in_index,
            result.logs_evaluated,
            elapsed.as_secs_f64() * 1e3,
            plan.query
        )?;
        if !shown.is_empty() {
            let rows: Vec<[String; 7]> = shown
                .iter()
                .enumerate()
                .map(|(rank, hit)| {
                    let log = searcher.log(hit.log)?;
                    let why = searcher.why(hit.log, hit.span.best, &plan, args.min_score)?;
                    let why: Vec<String> = why.iter().map(|(l, v)| format!("{l}: {v:.2}")).collect();
                    let place = searcher.locate(hit.log, hit.span.best, &plan, args.min_score)?;
                    Ok([
                        format!("{}", rank + 1),
                        log.log_id,
                        log.split,
                        format!("{:.1}-{:.1}", hit.span.start_ms as f64 / 1e3, hit.span.end_ms as f64 / 1e3),
                        format!("{:.2}", hit.span.score),
                        place.as_ref().map_or_else(|| "-".to_string(), place_text),
                        why.join(", "),
                    ])
                })
                .collect::<Result<_>>()?;
            print_table(
                &[
                    "#",
                    "log",
                    "split",
                    "span (s)",
                    "score",
                    "where (SDV frame, best frame)",
                    "why (at the best frame)",
                ],
                &rows,
            )?;
            if result.hits.len() > shown.len() {
                outln!("... {} more (--limit)", result.hits.len() - shown.len())?;
            }
        }
    }
    if let Some(dir) = &args.report {
        let failed = write_report(&searcher, &plan, &text, dir, &shown, result.hits.len(), &args)?;
        if failed {
            return Ok(Outcome::PartialFailure);
        }
    }
    Ok(if result.hits.is_empty() { Outcome::NoHits } else { Outcome::Success })
}

/// `--report DIR`: thumbnails for the shown hits and the page. Returns whether some
/// thumbnail failed (each is reported).
fn write_report(
    searcher: &Searcher,
    plan: &Plan,
    text: &str,
    dir: &std::path::Path,
    shown: &[&crate::index::Hit],
    total: usize,
    args: &SearchArgs,
) -> Result<bool> {
    use crate::report::{report_hits, ReportInput};
    let hits = report_hits(searcher, plan, shown, args.min_score)?;
    let input = ReportInput {
        query: text.to_string(),
        canonical: plan.query.clone(),
        index: args.index.clone(),
        total_hits: total,
        hits,
        heat: plan.attributes().into_iter().take(6).collect(),
        thumb_size: args.thumb_size,
        min_score: args.min_score,
        tagger: searcher.manifest().tagger.clone(),
        model: searcher.manifest().model.clone(),
    };
    let bar = indicatif::ProgressBar::new(shown.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} rendering [{bar:30}] {pos}/{len} thumbnails  {elapsed_precise}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    let out = crate::report::write_report(dir, &input, &|| bar.inc(1));
    bar.finish_and_clear();
    let out = out?;
    for (rank, why) in &out.failed {
        eprintln!("no thumbnail for hit {rank}: {}", why.replace('\n', " "));
    }
    eprintln!("report: {} ({} thumbnails)", out.page.display(), out.thumbnails);
    Ok(!out.failed.is_empty())
}

fn print_plan(node: &crate::query::plan::Node, depth: usize) -> std::io::Result<()> {
    outln!("{:indent$}{}", "", node.describe(), indent = depth * 2)?;
    for c in node.children() {
        print_plan(c, depth + 1)?;
    }
    Ok(())
}

/// Prints rows under a header, columns padded to their widest cell.
pub(crate) fn print_table<const N: usize>(header: &[&str; N], rows: &[[String; N]]) -> std::io::Result<()> {
    let mut width = header.map(|h| h.chars().count());
    for row in rows {
        for (w, cell) in width.iter_mut().zip(row) {
            *w = (*w).max(cell.chars().count());
        }
    }
    let line = |cells: Vec<&str>| {
        let mut s = String::new();
        for (i, (cell, w)) in cells.iter().zip(&width).enumerate() {
            if i + 1 == N {
                s.push_str(cell);
            } else {
                s.push_str(&format!("{cell:<w$}  "));
            }
        }
        outln!("{}", s.trim_end())
    };
    line(header.to_vec())?;
    for row in rows {
        line(row.iter().map(String::as_str).collect())?;
    }
    Ok(())
}

/// Where a hit holds, in one short cell: `vehicle veh12 +23.1 m ahead, 1.5 m right`.
fn place_text(p: &crate::index::search::HitPlace) -> String {
    let who = match (&p.place.track_id, p.place.kind) {
        (Some(t), _) => format!("vehicle {t}"),
        (None, kind) => kind.name().to_string(),
    };
    let along = if p.place.x_m >= 0.0 { "ahead" } else { "behind" };
    let side = if p.place.y_m >= 0.0 { "left" } else { "right" };
    format!("{who} {:.1} m {along}, {:.1} m {side} ({:.2})", p.place.x_m.abs(), p.place.y_m.abs(), p.score)
}

/// The place in both frames, its extent and its regions.
fn place_detail(p: &crate::places::Place) -> String {
    let regions: Vec<&str> =
        crate::query::Region::ALL.iter().filter(|&&r| p.in_region(r)).map(|r| r.name()).collect();
    format!(
        "SDV frame ({:.1}, {:.1}) m, map frame ({:.1}, {:.1}) m, {:.1} x {:.1} m, in {}",
        p.x_m,
        p.y_m,
        p.map_x_m,
        p.map_y_m,
        p.length_m,
        p.width_m,
        regions.join(", ")
    )
}

fn place_json(p: &crate::index::search::HitPlace) -> serde_json::Value {
    let regions: Vec<&str> =
        crate::query::Region::ALL.iter().filter(|&&r| p.place.in_region(r)).map(|r| r.name()).collect();
    json!({
        "kind": p.place.kind.name(),
        "track_id": p.place.track_id,
        "composition": p.what,
        "score": p.score,
        "sdv_frame": {"x_m": p.place.x_m, "y_m": p.place.y_m},
        "map_frame": {"x_m": p.place.map_x_m, "y_m": p.place.map_y_m},
        "extent": {"length_m": p.place.length_m, "width_m": p.place.width_m, "yaw_rad": p.place.yaw},
        "regions": regions,
    })
}
