//! `sdvsearch render` (a picture of one moment) and `sdvsearch export` (a span as MCAP
//! for Foxglove).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use super::search::parse_millis;
use super::Outcome;
use crate::export::{export, ExportOptions};
use crate::labels::Attribute;
use crate::log::read::{read_log, ReadOptions};
use crate::log::Log;
use crate::render::{moment_at, render_png};
use crate::tagger::{TaggedFrame, Tagger, TrackTagger};

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// The log (MCAP).
    log: PathBuf,
    /// The moment, from the log's start (e.g. 12.5, 12.5s, 800ms).
    #[arg(long, value_parser = parse_millis, value_name = "TIME")]
    at: u64,
    /// Overlay this tag's values as a heat map (repeatable).
    #[arg(long = "tag", value_name = "ATTR", value_parser = parse_attribute)]
    tags: Vec<Attribute>,
    /// The PNG to write (default: LOG-STEM-at-TIME.png in the current directory).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Picture width and height in pixels.
    #[arg(long, default_value_t = 1000)]
    size: u32,
    /// A line of context under the title.
    #[arg(long)]
    caption: Option<String>,
    /// The point-cloud topic, when not `/lidar` or the only one.
    #[arg(long)]
    lidar_topic: Option<String>,
    /// Render a log that has no HD map (without one, the picture has no roads).
    #[arg(long)]
    allow_no_map: bool,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// The log (MCAP).
    log: PathBuf,
    /// Only this span, in seconds from the log's start: START-END (e.g. 3.5-9).
    #[arg(long, value_parser = parse_span, value_name = "START-END")]
    span: Option<(f64, f64)>,
    /// Only these tags as grids (repeatable; default: every attribute).
    #[arg(long = "tag", value_name = "ATTR", value_parser = parse_attribute)]
    tags: Vec<Attribute>,
    /// Annotate the span with this text (e.g. the query that found it).
    #[arg(long)]
    note: Option<String>,
    /// The MCAP file to write.
    #[arg(long)]
    out: PathBuf,
    #[arg(long)]
    lidar_topic: Option<String>,
}

pub(crate) fn parse_attribute(s: &str) -> Result<Attribute, String> {
    Attribute::parse(s).ok_or_else(|| match Attribute::nearest_name(s) {
        Some(n) => format!("unknown attribute `{s}`; did you mean `{n}`?"),
        None => format!("unknown attribute `{s}` (see `docs/ATTRIBUTES.md`)"),
    })
}

fn parse_span(s: &str) -> Result<(f64, f64), String> {
    let bad = || format!("`{s}` is not a span START-END in seconds (e.g. 3.5-9)");
    let (a, b) = s.split_once('-').ok_or_else(bad)?;
    let a: f64 = a.trim().trim_end_matches('s').parse().map_err(|_| bad())?;
    let b: f64 = b.trim().trim_end_matches('s').parse().map_err(|_| bad())?;
    if !(a.is_finite() && b.is_finite()) || a < 0.0 || b < a {
        return Err(bad());
    }
    Ok((a, b))
}

/// Which moments of a log to tag (ns since the epoch).
type TimesOf = dyn Fn(&Log) -> Vec<u64>;

/// The log, and the track tagger's tag values at the frames nearest `times` (all frames
/// when `times` is `None`). Without tracks there are no tag values, which is an error only
/// when tags were asked for.
fn load(
    path: &Path,
    read: ReadOptions,
    need_tags: bool,
    times: Option<&TimesOf>,
) -> Result<(Log, Vec<TaggedFrame>)> {
    let log = read_log(path, &read)?;
    let tagger = TrackTagger::default();
    let tagged = if log.actors.is_empty() {
        if need_tags {
            bail!(
                "{}: the log has no actor tracks (/ground_truth/actors) to compute tag values from",
                path.display()
            );
        }
        Vec::new()
    } else {
        match times {
            Some(f) => tagger.tag_at(&log, &f(&log)),
            None => tagger.tag(&log),
        }
        .with_context(|| format!("{}: cannot tag", path.display()))?
    };
    Ok((log, tagged))
}

/// The log's first frame time and its duration in seconds.
fn log_seconds(log: &Log) -> (u64, f64) {
    let (start, end) = log.time_range().unwrap_or((log.meta.start_time, log.meta.start_time));
    (start, (end - start) as f64 / 1e9)
}

pub fn run_render(args: RenderArgs) -> Result<Outcome> {
    let read = ReadOptions { lidar_topic: args.lidar_topic.clone(), ..ReadOptions::default() };
    let at = args.at;
    let when = move |log: &Log| vec![log_seconds(log).0 + at * 1_000_000];
    let (log, tagged) = load(&args.log, read, !args.tags.is_empty(), Some(&when))?;
    if log.map.is_none() && !args.allow_no_map {
        bail!(
            "{}: the log has no HD map (no `hd_map.json` attachment); pass --allow-no-map to render it without one",
            args.log.display()
        );
    }
    let (start, duration) = log_seconds(&log);
    let at_s = args.at as f64 / 1e3;
    if at_s > duration + 0.05 {
        bail!("{}: time {at_s:.2} s is outside the log (0 to {duration:.2} s)", args.log.display());
    }
    let Some(mut moment) = moment_at(&log, &tagged, start + args.at * 1_000_000, &args.tags) else {
        bail!("{}: no tagged frame to render", args.log.display());
    };
    moment.caption = args.caption.clone();
    let stem = args.log.file_stem().map_or(String::new(), |s| s.to_string_lossy().into_owned());
    if moment.log_id.is_empty() {
        moment.log_id = &stem;
    }
    let png = render_png(&moment, args.size)?;
    let out = args.out.clone().unwrap_or_else(|| {
        let stem = args.log.file_stem().map_or("log".into(), |s| s.to_string_lossy().into_owned());
        PathBuf::from(format!("{stem}-at-{at_s:.1}s.png"))
    });
    std::fs::write(&out, png).with_context(|| format!("{}: cannot write", out.display()))?;
    println!("{}: {} at {:.1} s", out.display(), log.meta.log_id, moment.time_s);
    Ok(Outcome::Success)
}

pub fn run_export(args: ExportArgs) -> Result<Outcome> {
    let read = ReadOptions { lidar_topic: args.lidar_topic.clone(), ..ReadOptions::default() };
    let (log, tagged) = load(&args.log, read, !args.tags.is_empty(), None)?;
    let opts = ExportOptions { span: args.span, tags: args.tags.clone(), note: args.note.clone() };
    let report = export(&log, &tagged, &TrackTagger::default().grid(), &args.out, &opts)
        .with_context(|| format!("{}: cannot export", args.log.display()))?;
    println!(
        "{}: {:.1}-{:.1} s of {} ({} sweeps, {} actor frames, {} tag grids, {:.1} MB)",
        args.out.display(),
        (report.start_ns - log_seconds(&log).0) as f64 / 1e9,
        (report.end_ns - log_seconds(&log).0) as f64 / 1e9,
        log.meta.log_id,
        report.sweeps,
        report.frames,
        report.grids,
        report.bytes as f64 / 1e6
    );
    Ok(Outcome::Success)
}
