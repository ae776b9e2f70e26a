//! `sdvsearch export`: a span of a log as an MCAP file that opens in Foxglove with no
//! plug-in: the log's own topics for the span, every tag's values V as a `foxglove.Grid`
//! per timestep (`/tags/<attribute>`, in the SDV frame `ego`), and the hit span as
//! `foxglove.Log` annotations on `/sdvsearch/hits`. Writes through [`crate::log::write`],
//! the only MCAP writer.

use std::path::Path;

use anyhow::{bail, Result};

use crate::labels::TaggedFrame;
use crate::labels::{Attribute, BevGrid};
use crate::log::write::{GridLayer, LogWriter, WriteOptions};
use crate::log::{Log, Nanos};

/// The topic of an attribute's grid.
pub fn tag_topic(attr: Attribute) -> String {
    format!("/tags/{}", attr.name())
}

/// The topic of the hit annotations.
pub const HITS_TOPIC: &str = "/sdvsearch/hits";
/// The topic of the hit's places (`foxglove.SceneUpdate`, map frame).
pub const HIT_PLACES_TOPIC: &str = "/sdvsearch/hit_place";

#[derive(Clone, Debug, Default)]
pub struct ExportOptions {
    /// Seconds from the log's start, inclusive; `None` exports the whole log.
    pub span: Option<(f64, f64)>,
    /// Attributes to export as grids (default: all the tagger produced).
    pub tags: Vec<Attribute>,
    /// A line to annotate the span with (the query and its score).
    pub note: Option<String>,
    /// Where the hit holds at each of its frames (time, box), drawn on
    /// [`HIT_PLACES_TOPIC`].
    pub places: Vec<(Nanos, crate::log::write::HighlightBox)>,
}

/// Where an export's tag grids come from: the times to draw (sorted) and the tagger that
/// draws a batch of them, called as the export reaches them, so that a long log's grids
/// are never all in memory.
pub struct GridSource<'a> {
    pub times: Vec<Nanos>,
    pub tag: TagTimes<'a>,
}

/// Tags a log at some of its times.
pub type TagTimes<'a> = Box<dyn FnMut(&[Nanos]) -> Result<Vec<TaggedFrame>> + 'a>;

/// Times tagged per call of [`GridSource::tag`].
const GRID_BATCH: usize = 128;

/// What an export wrote.
#[derive(Clone, Debug, Default)]
pub struct ExportReport {
    pub start_ns: Nanos,
    pub end_ns: Nanos,
    pub sweeps: usize,
    pub frames: usize,
    pub grids: usize,
    /// Frames with the hit's place drawn.
    pub places: usize,
    pub bytes: u64,
}

/// Writes the span of `log` (with the grids of `grids` on `grid`) to `out`.
pub fn export(
    log: &Log,
    grids: Option<GridSource<'_>>,
    grid: &BevGrid,
    out: &Path,
    opts: &ExportOptions,
) -> Result<ExportReport> {
    let Some((first, last)) = log.time_range() else {
        bail!("the log has no frames to export");
    };
    let duration_s = (last - first) as f64 / 1e9;
    let (a, b) = match opts.span {
        None => (first, last),
        Some((s, e)) => {
            if !(s.is_finite() && e.is_finite()) || s < 0.0 || e < s || s > duration_s + 1e-9 {
                bail!("span {s}-{e} s is outside the log (0-{duration_s:.1} s)");
            }
            (first + (s * 1e9).round() as u64, first + (e.min(duration_s) * 1e9).round() as u64)
        }
    };
    let inside = |t: Nanos| t >= a && t <= b;
    let mut meta = log.meta.clone();
    meta.start_time = a;
    meta.duration = b - a;
    let mut w =
        LogWriter::create(out, &meta, log.map.as_ref(), log.ego_from_lidar, &WriteOptions::default())?;
    let mut report = ExportReport { start_ns: a, end_ns: b, ..Default::default() };
    // Messages in time order: poses, sweeps, actors, tags, then the grids of each time.
    let mut events: Vec<(Nanos, u8, usize)> = Vec::new();
    events.extend(
        log.ego_poses.iter().enumerate().filter(|(_, p)| inside(p.time)).map(|(i, p)| (p.time, 0, i)),
    );
    events.extend(log.sweeps.iter().enumerate().filter(|(_, s)| inside(s.time)).map(|(i, s)| (s.time, 1, i)));
    events.extend(log.actors.iter().enumerate().filter(|(_, f)| inside(f.time)).map(|(i, f)| (f.time, 2, i)));
    events.extend(
        log.tags
            .iter()
            .enumerate()
            .filter(|(_, f)| inside(f.timestamp_ns))
            .map(|(i, f)| (f.timestamp_ns, 3, i)),
    );
    let (mut times, mut tag) = match grids {
        Some(g) => (g.times, Some(g.tag)),
        None => (Vec::new(), None),
    };
    times.sort_unstable();
    times.dedup();
    events.extend(times.iter().enumerate().filter(|(_, &t)| inside(t)).map(|(i, &t)| (t, 4, i)));
    // The batch of tagged frames the next grid events draw from, and where it starts in
    // `times`.
    let (mut batch, mut batch_start): (Vec<TaggedFrame>, usize) = (Vec::new(), 0);
    events.extend(opts.places.iter().enumerate().filter(|(_, p)| inside(p.0)).map(|(i, p)| (p.0, 5, i)));
    events.sort_unstable();
    if let Some(note) = &opts.note {
        w.write_note(HITS_TOPIC, a, &format!("hit starts: {note}"))?;
    }
    for (_, kind, i) in events {
        match kind {
            0 => w.write_pose(&log.ego_poses[i])?,
            1 => {
                w.write_sweep(&log.sweeps[i])?;
                report.sweeps += 1;
            }
            2 => {
                w.write_actors(&log.actors[i])?;
                report.frames += 1;
            }
            3 => w.write_tags(&log.tags[i])?,
            5 => {
                let (t, b) = &opts.places[i];
                w.write_highlight(HIT_PLACES_TOPIC, *t, std::slice::from_ref(b))?;
                report.places += 1;
            }
            _ => {
                if batch.is_empty() || i >= batch_start + GRID_BATCH {
                    let tag = tag.as_mut().expect("grid events come with a tagger");
                    batch_start = i;
                    batch = tag(&times[i..(i + GRID_BATCH).min(times.len())])?;
                }
                let want = times[i];
                let Some(frame) = batch.iter().min_by_key(|f| f.time.abs_diff(want)) else {
                    continue;
                };
                for (attr, values) in frame.grids.attributes.iter().zip(&frame.grids.grids) {
                    if !opts.tags.is_empty() && !opts.tags.contains(attr) {
                        continue;
                    }
                    // Foxglove's rows run along +y from the corner; ours start at the left
                    // (+y) edge, so flip them.
                    let mut data = Vec::with_capacity(values.data.len());
                    for r in (0..grid.rows).rev() {
                        data.extend_from_slice(&values.data[r * grid.cols..(r + 1) * grid.cols]);
                    }
                    let layer = GridLayer {
                        origin: [-grid.behind_m, grid.left_m - grid.rows as f64 * grid.resolution_m],
                        cell_m: grid.resolution_m,
                        columns: grid.cols as u32,
                        field: attr.name(),
                        values: &data,
                    };
                    w.write_grid(&tag_topic(*attr), frame.time, &layer)?;
                    report.grids += 1;
                }
            }
        }
    }
    if let Some(note) = &opts.note {
        w.write_note(HITS_TOPIC, b, &format!("hit ends: {note}"))?;
    }
    report.bytes = w.finish()?;
    Ok(report)
}
