//! `sdvsearch render` (a picture of one moment) and `sdvsearch export` (a span as MCAP
//! for Foxglove).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use super::search::parse_millis;
use super::Outcome;
use crate::export::{export, ExportOptions, GridSource};
use crate::index::search::LogRef;
use crate::index::Searcher;
use crate::labels::Attribute;
use crate::labels::TaggedFrame;
use crate::log::read::{read_log, ReadOptions};
use crate::log::Log;
use crate::query::{parse, Plan};
use crate::render::{moment_at, render_png, Highlight};
use crate::tagger::{Tagger, TrackTagger};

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
    /// Picture width and height in pixels (64 to 8192).
    #[arg(long, default_value_t = 1000, value_parser = parse_picture_size, value_name = "PX")]
    size: u32,
    /// A line of context under the title.
    #[arg(long)]
    caption: Option<String>,
    #[command(flatten)]
    sources: super::sources::SourceArgs,
    /// Render a log that has no HD map (without one, the picture has no roads).
    #[arg(long)]
    allow_no_map: bool,
    #[command(flatten)]
    indexed: IndexedArgs,
}

/// What `render` and `export` take from an index: its tagger's values and a query's places.
#[derive(Args, Debug)]
pub struct IndexedArgs {
    /// Draw the values of the tagger that built this index (the learned tagger's V for a
    /// learned index) instead of the track tagger's ground truth.
    #[arg(long, value_name = "DIR")]
    index: Option<PathBuf>,
    /// With --index: outline where this query holds (a vehicle or an intersection).
    #[arg(long, requires = "index", value_name = "QUERY")]
    query: Option<String>,
    /// With a learned --index: its checkpoint (default: the built-in one).
    #[arg(long, requires = "index", value_name = "DIR")]
    checkpoint: Option<PathBuf>,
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
    #[command(flatten)]
    sources: super::sources::SourceArgs,
    #[command(flatten)]
    indexed: IndexedArgs,
}

pub(crate) fn parse_attribute(s: &str) -> Result<Attribute, String> {
    Attribute::parse(s).ok_or_else(|| match Attribute::nearest_name(s) {
        Some(n) => format!("unknown attribute `{s}`; did you mean `{n}`?"),
        None => format!("unknown attribute `{s}` (see `docs/ATTRIBUTES.md`)"),
    })
}

/// A picture's width and height in pixels: from 64 (a legible thumbnail) to 8192.
pub(crate) fn parse_picture_size(s: &str) -> Result<u32, String> {
    match s.parse::<u32>() {
        Ok(px) if (64..=8192).contains(&px) => Ok(px),
        _ => Err(format!("`{s}` is not a picture size: give 64 to 8192 pixels")),
    }
}

/// Fails when `out` is one of `inputs` (the same file by another name included): a
/// command never writes over what it reads.
pub(crate) fn refuse_overwriting(out: &Path, inputs: &[&Path]) -> Result<()> {
    use std::os::unix::fs::MetadataExt;
    let Ok(out_meta) = std::fs::metadata(out) else { return Ok(()) };
    for input in inputs {
        if let Ok(m) = std::fs::metadata(input) {
            if m.dev() == out_meta.dev() && m.ino() == out_meta.ino() {
                bail!(
                    "{}: is the input {}; give --out another path (sdvsearch never writes over its input)",
                    out.display(),
                    input.display()
                );
            }
        }
    }
    Ok(())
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

/// The index, its plan for `query` and the log's place in it, for `--index`/`--query`.
struct Indexed {
    searcher: Searcher,
    plan: Option<Plan>,
    log: Option<LogRef>,
}

fn open_index(index: &Path, query: Option<&str>, log_path: &Path) -> Result<Indexed> {
    let searcher = Searcher::open(index)?;
    let plan = match query {
        Some(q) => Some(Plan::compile(&parse(q).map_err(|e| anyhow::anyhow!("{}", e.render(q).trim_end()))?)),
        None => None,
    };
    let key = std::fs::canonicalize(log_path)
        .with_context(|| format!("{}: cannot resolve", log_path.display()))?
        .to_string_lossy()
        .into_owned();
    let log = searcher.find_log(&key)?;
    if plan.is_some() && log.is_none() {
        bail!(
            "{}: the log is not in the index at {} (index it with `sdvsearch index build`)",
            log_path.display(),
            index.display()
        );
    }
    Ok(Indexed { searcher, plan, log })
}

/// The tag values of the index's tagger at `times`.
fn index_frames(
    ix: &Indexed,
    checkpoint: Option<&Path>,
    log: &Log,
    times: &[u64],
) -> Result<Vec<TaggedFrame>> {
    let m = ix.searcher.manifest();
    crate::report::index_tagger_at(&m.tagger, m.model.as_deref(), checkpoint, log, times)
}

/// The log's first frame time and its duration in seconds.
fn log_seconds(log: &Log) -> (u64, f64) {
    let (start, end) = log.time_range().unwrap_or((log.meta.start_time, log.meta.start_time));
    (start, (end - start) as f64 / 1e9)
}

pub fn run_render(args: RenderArgs) -> Result<Outcome> {
    let out = args.out.clone().unwrap_or_else(|| {
        let stem = args.log.file_stem().map_or("log".into(), |s| s.to_string_lossy().into_owned());
        PathBuf::from(format!("{stem}-at-{:.1}s.png", args.at as f64 / 1e3))
    });
    refuse_overwriting(&out, &[&args.log])?;
    let read = args.sources.read_options();
    let at = args.at;
    let when = move |log: &Log| vec![log_seconds(log).0 + at * 1_000_000];
    let indexed = match &args.indexed.index {
        Some(dir) => Some(open_index(dir, args.indexed.query.as_deref(), &args.log)?),
        None => None,
    };
    let (log, mut tagged) = load(&args.log, read, !args.tags.is_empty() && indexed.is_none(), Some(&when))?;
    if let Some(ix) = &indexed {
        tagged = index_frames(ix, args.indexed.checkpoint.as_deref(), &log, &when(&log))
            .with_context(|| format!("{}: cannot tag", args.log.display()))?;
    }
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
    if let Some(ix) = &indexed {
        if let (Some(plan), Some(logref)) = (&ix.plan, ix.log) {
            let series = ix.searcher.series(logref, plan)?;
            let want = args.at;
            let frame = (0..series.len()).min_by_key(|&i| series.times_ms[i].abs_diff(want));
            if let Some(f) = frame {
                let found = ix.searcher.locate_frames(
                    logref,
                    f..f + 1,
                    plan,
                    crate::query::eval::DEFAULT_MIN_SCORE,
                )?;
                match found.first() {
                    Some((_, p)) => moment.highlight = Some(Highlight::of_place(&p.place, p.score)),
                    None => eprintln!(
                        "note: `{}` does not hold at one place at {:.1} s",
                        plan.query,
                        series.times_ms[f] as f64 / 1e3
                    ),
                }
            }
        }
        if moment.caption.is_none() {
            moment.caption = Some(format!(
                "{}{} tagger's values",
                ix.plan.as_ref().map(|p| format!("{} | ", p.query)).unwrap_or_default(),
                ix.searcher.manifest().tagger
            ));
        }
    }
    let stem = args.log.file_stem().map_or(String::new(), |s| s.to_string_lossy().into_owned());
    if moment.log_id.is_empty() {
        moment.log_id = &stem;
    }
    let png = render_png(&moment, args.size)?;
    std::fs::write(&out, png).with_context(|| format!("{}: cannot write", out.display()))?;
    outln!("{}: {} at {:.1} s", out.display(), log.meta.log_id, moment.time_s)?;
    Ok(Outcome::Success)
}

pub fn run_export(args: ExportArgs) -> Result<Outcome> {
    refuse_overwriting(&args.out, &[&args.log])?;
    let read = args.sources.read_options();
    let indexed = match &args.indexed.index {
        Some(dir) => Some(open_index(dir, args.indexed.query.as_deref(), &args.log)?),
        None => None,
    };
    let log = read_log(&args.log, &read)?;
    let track = TrackTagger::default();
    let mut source = None;
    if indexed.is_none() {
        if log.actors.is_empty() {
            if !args.tags.is_empty() {
                bail!(
                    "{}: the log has no actor tracks (/ground_truth/actors) to compute tag values from",
                    args.log.display()
                );
            }
        } else {
            let (log, path) = (&log, &args.log);
            source = Some(GridSource {
                times: log.actors.iter().map(|f| f.time).collect(),
                tag: Box::new(move |times| {
                    track.tag_at(log, times).with_context(|| format!("{}: cannot tag", path.display()))
                }),
            });
        }
    }
    let mut places = Vec::new();
    if let Some(ix) = &indexed {
        let (start, _) = log_seconds(&log);
        let (a, b) = args.span.map_or((0, u64::MAX), |(a, b)| ((a * 1e3) as u64, (b * 1e3).ceil() as u64));
        let times: Vec<u64> = log
            .actors
            .iter()
            .map(|f| f.time)
            .chain(log.sweeps.iter().map(|s| s.time))
            .filter(|&t| (a..=b).contains(&((t - start) / 1_000_000)))
            .collect();
        let (log, path, checkpoint) = (&log, &args.log, args.indexed.checkpoint.as_deref());
        source = Some(GridSource {
            times,
            tag: Box::new(move |times| {
                index_frames(ix, checkpoint, log, times)
                    .with_context(|| format!("{}: cannot tag", path.display()))
            }),
        });
        if let (Some(plan), Some(logref)) = (&ix.plan, ix.log) {
            let meta = ix.searcher.log(logref)?;
            let series = ix.searcher.series(logref, plan)?;
            let frames = (0..series.len()).filter(|&i| (a..=b).contains(&series.times_ms[i]));
            let (lo, hi) = frames.fold((usize::MAX, 0), |(lo, hi), i| (lo.min(i), hi.max(i + 1)));
            for (f, p) in ix.searcher.locate_frames(
                logref,
                lo.min(hi)..hi,
                plan,
                crate::query::eval::DEFAULT_MIN_SCORE,
            )? {
                let id = p.place.track_id.clone().unwrap_or_else(|| format!("{}-{f}", p.place.kind.name()));
                places.push((
                    meta.start_ns + series.times_ms[f] * 1_000_000,
                    crate::log::write::HighlightBox {
                        id,
                        x: p.place.map_x_m,
                        y: p.place.map_y_m,
                        yaw: p.sdv.yaw + p.place.yaw,
                        length_m: p.place.length_m,
                        width_m: p.place.width_m,
                        metadata: vec![
                            ("query".into(), plan.query.clone()),
                            ("holds".into(), p.what.clone()),
                            ("score".into(), format!("{:.3}", p.score)),
                            ("kind".into(), p.place.kind.name().into()),
                        ],
                    },
                ));
            }
        }
    }
    let opts = ExportOptions { span: args.span, tags: args.tags.clone(), note: args.note.clone(), places };
    let report = export(&log, source, &TrackTagger::default().grid(), &args.out, &opts)
        .with_context(|| format!("{}: cannot export", args.log.display()))?;
    outln!(
        "{}: {:.1}-{:.1} s of {} ({} sweeps, {} actor frames, {} tag grids, {} hit places, {:.1} MB)",
        args.out.display(),
        (report.start_ns - log_seconds(&log).0) as f64 / 1e9,
        (report.end_ns - log_seconds(&log).0) as f64 / 1e9,
        log.meta.log_id,
        report.sweeps,
        report.frames,
        report.grids,
        report.places,
        report.bytes as f64 / 1e6
    )?;
    Ok(Outcome::Success)
}
