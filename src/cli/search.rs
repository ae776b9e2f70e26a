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
    /// The query, e.g. "braking_for AND intersection" (the language is in GRAMMAR.md),
    /// quoted as one argument.
    pub query: Vec<String>,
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
    /// Thumbnail size in pixels, for --report (64 to 8192).
    #[arg(long, default_value_t = 720, value_name = "PX", value_parser = super::render::parse_picture_size)]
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
    match args.query.as_slice() {
        [q] => Ok((q.clone(), None)),
        [] => bail!(
            "no query given: `sdvsearch \"QUERY\"` or `sdvsearch --saved NAME` (see `sdvsearch --help`)"
        ),
        words => bail!(
            "the query came as {} arguments; quote it as one: sdvsearch \"{}\"",
            words.len(),
            words.join(" ")
        ),
    }
}

/// A hint for a query error that the CLI knows more about than the parser: a single word
/// that names a saved query.
fn saved_query_hint(args: &SearchArgs, text: &str, e: &crate::query::QueryError) -> Option<String> {
    let word = text.trim();
    if e.kind != crate::query::ErrorKind::UnknownName || word.contains(char::is_whitespace) {
        return None;
    }
    let (queries, _) = args.queries.load(&args.index).ok()?;
    let q = find(&queries, word)?;
    Some(format!("`{word}` is a saved query ({}): run it with `sdvsearch --saved {}`", q.description, q.name))
}

pub fn run(args: SearchArgs) -> Result<Outcome> {
    let (text, saved) = query_text(&args)?;
    let query = match parse(&text) {
        Ok(q) => q,
        Err(mut e) => {
            if saved.is_none() {
                if let Some(hint) = saved_query_hint(&args, &text, &e) {
                    e.help = Some(hint);
                }
            }
            // The rendered error underlines the query; print it whole.
            eprint!("{}", e.render(&text));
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

    if result.logs_without_map > 0 {
        eprintln!(
            "note: {} of {} logs have no HD map and were not searched: the query reads {}",
            result.logs_without_map,
            result.logs_in_index,
            plan.map_needs.join(", ")
        );
    }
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
            let why = searcher.why_operands(best.log, frame, &plan, args.min_score)?;
            outln!("why:      {}", why_text(&why))?;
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
            let why = searcher.why_operands(hit.log, hit.span.best, &plan, args.min_score)?;
            let place = searcher.locate(hit.log, hit.span.best, &plan, args.min_score)?;
            let best_ms = searcher.series(hit.log, &plan)?.times_ms[hit.span.best];
            // Times from the log's start in whole ms, and absolute (ns since the epoch, and
            // RFC 3339 in UTC) to find the moment in Foxglove or another tool.
            let at = |ms: u64| log.start_ns + ms * 1_000_000;
            let obj = json!({
                "rank": rank + 1,
                "log_id": log.log_id,
                "path": log.path,
                "network": log.network,
                "split": log.split,
                "start_ms": hit.span.start_ms,
                "end_ms": hit.span.end_ms,
                "best_ms": best_ms,
                "start_ns": at(hit.span.start_ms),
                "end_ns": at(hit.span.end_ms),
                "best_ns": at(best_ms),
                "best_time": rfc3339(at(best_ms)),
                "score": hit.span.score,
                "log_score": hit.log_score,
                "log_spans": hit.log_spans,
                "query": plan.query,
                "why": why.iter().map(why_json).collect::<Vec<_>>(),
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
                    let why = searcher.why_operands(hit.log, hit.span.best, &plan, args.min_score)?;
                    let place = searcher.locate(hit.log, hit.span.best, &plan, args.min_score)?;
                    Ok([
                        format!("{}", rank + 1),
                        log.log_id,
                        log.split,
                        format!("{:.1}-{:.1}", hit.span.start_ms as f64 / 1e3, hit.span.end_ms as f64 / 1e3),
                        format!("{:.2}", hit.span.score),
                        place.as_ref().map_or_else(|| "-".to_string(), place_text),
                        why_text(&why),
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
    if result.hits.is_empty() {
        explain_no_hits(&searcher, &result, &query, &plan, args.min_score)?;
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
        crate::labels::Region::ALL.iter().filter(|&&r| p.in_region(r)).map(|r| r.name()).collect();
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
        crate::labels::Region::ALL.iter().filter(|&&r| p.place.in_region(r)).map(|r| r.name()).collect();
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

/// One operand of the "why": `label: score`, and the value behind it for a density (the
/// count) or speed (m/s): `vehicle_density > 20: 1.00 (23.0)`.
fn why_text(why: &[crate::index::search::WhyOperand]) -> String {
    let parts: Vec<String> = why
        .iter()
        .map(|o| match o.value {
            Some((a, v)) if a.kind() == crate::labels::AttributeKind::Continuous => {
                format!("{}: {:.2} ({v:.1} m/s)", o.label, o.score)
            }
            Some((_, v)) => format!("{}: {:.2} ({v:.1})", o.label, o.score),
            None => format!("{}: {:.2}", o.label, o.score),
        })
        .collect();
    parts.join(", ")
}

fn why_json(o: &crate::index::search::WhyOperand) -> serde_json::Value {
    match o.value {
        Some((a, v)) => json!({"operand": o.label, "score": o.score, "value": v, "attribute": a.name()}),
        None => json!({"operand": o.label, "score": o.score}),
    }
}

/// A search without hits: how close the nearest miss came, and what to try (stderr).
fn explain_no_hits(
    searcher: &Searcher,
    result: &crate::index::SearchResult,
    query: &crate::query::Query,
    plan: &Plan,
    min_score: f32,
) -> Result<()> {
    use crate::labels::Region;
    use crate::query::{CmpOp, ExprKind};
    let mut tries: Vec<String> = Vec::new();
    match searcher.nearest_miss(result, plan, min_score)? {
        Some(m) => {
            let log = searcher.log(m.log)?;
            eprintln!(
                "no hits: the nearest miss scores {:.3} (a hit needs {min_score:.2}), in {} at {:.1} s ({}){}",
                m.score,
                log.log_id,
                m.time_ms as f64 / 1e3,
                log.path.display(),
                if m.exhaustive {
                    String::new()
                } else {
                    format!(" (the best of the {} logs that came closest)", result.near.len())
                }
            );
            // Two decimals, rounded down, so that the miss is in.
            tries.push(format!("--min-score {:.2}", (m.score * 100.0).floor().max(1.0) / 100.0));
        }
        None => eprintln!(
            "no hits: no frame of the {} logs evaluated (of {}) scores above 0",
            result.logs_evaluated, result.logs_in_index
        ),
    }
    // What else narrows the query: scopes, and thresholds above the calibrated 0.5.
    fn walk(e: &crate::query::Expr, regions: &mut Vec<Region>, strict: &mut Vec<String>) {
        match &e.kind {
            ExprKind::Attr { attr, cmp: Some(c) } => {
                let discrete = attr.kind() == crate::labels::AttributeKind::Discrete;
                if discrete && !c.implicit && matches!(c.op, CmpOp::Gt | CmpOp::Ge) && c.value > 0.5 {
                    strict.push(format!("{attr} {} {}", c.op.symbol(), c.value));
                }
            }
            ExprKind::Attr { .. } | ExprKind::RegionPresent(_) => {}
            ExprKind::In(x, r) => {
                if r.region != Region::Full && !regions.contains(&r.region) {
                    regions.push(r.region);
                }
                walk(x, regions, strict);
            }
            ExprKind::Not(x) | ExprKind::For(x, _) => walk(x, regions, strict),
            ExprKind::And(x, y)
            | ExprKind::Or(x, y)
            | ExprKind::While(x, y)
            | ExprKind::During(x, y)
            | ExprKind::Seq { lhs: x, rhs: y, .. } => {
                walk(x, regions, strict);
                walk(y, regions, strict);
            }
        }
    }
    let (mut regions, mut strict) = (Vec::new(), Vec::new());
    walk(&query.expr, &mut regions, &mut strict);
    if !regions.is_empty() {
        let r: Vec<String> = regions.iter().map(|r| format!("`IN {r}`")).collect();
        tries.push(format!("a wider region than {}", r.join(", ")));
    }
    for s in &strict {
        tries.push(format!("the calibrated decision threshold instead of `{s}` (the bare name tests > 0.5)"));
    }
    if !tries.is_empty() {
        eprintln!("  try: {}", tries.join("; "));
    }
    Ok(())
}

/// RFC 3339 in UTC, to the millisecond, of ns since the epoch: `2024-05-01T12:00:00.250Z`.
fn rfc3339(ns: u64) -> String {
    let secs = (ns / 1_000_000_000) as i64;
    let ms = (ns / 1_000_000) % 1000;
    let (days, sod) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Days since 1970-01-01 to a civil date, in 400-year eras of 146097 days starting on
    // 0000-03-01 (so the leap day ends a year).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{ms:03}Z", sod / 3600, sod % 3600 / 60, sod % 60)
}

#[cfg(test)]
mod tests {
    use super::rfc3339;

    #[test]
    fn rfc3339_matches_known_dates() {
        // Checked against `date -u -d @SECONDS`.
        let cases = [
            (0, "1970-01-01T00:00:00.000Z"),
            (1_700_000_000_123_000_000, "2023-11-14T22:13:20.123Z"),
            (951_782_400_000_000_000, "2000-02-29T00:00:00.000Z"),
            (4_107_542_399_999_000_000, "2100-02-28T23:59:59.999Z"),
        ];
        for (ns, want) in cases {
            assert_eq!(rfc3339(ns), want, "{ns}");
        }
    }
}
