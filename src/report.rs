//! Query reports (`sdvsearch "QUERY" --report DIR`): a static HTML page listing the ranked
//! hits, each with a thumbnail rendered at the span's best moment (the query's attributes
//! as heat maps), the span on a timeline of the log's score, and the commands that
//! reproduce it. Thumbnails are rendered one log at a time (bounded memory), in parallel
//! over logs. IO: reads logs, writes `DIR/index.html` and `DIR/thumbs/*.png`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use quick_xml::escape::escape;
use rayon::prelude::*;

use crate::index::search::IndexedLog;
use crate::index::{Hit, Searcher};
use crate::labels::Attribute;
use crate::labels::TaggedFrame;
use crate::log::read::{read_log, ReadOptions};
use crate::query::eval::HitSpan;
use crate::query::Plan;
use crate::render::{moment_at, render_png, Highlight, HEAT_COLOURS};
use crate::tagger::{LearnedTagger, Tagger, TrackTagger};

/// The tag values of the tagger that built an index (`tagger`, with backbone `model` for
/// the learned one) at the frames of `log` nearest `times`, for pictures that show what
/// the index holds: the learned tagger's V (from `checkpoint`, or the built-in one, whose
/// backbone must be the index's), the track tagger's for a track index.
pub fn index_tagger_at(
    tagger: &str,
    model: Option<&str>,
    checkpoint: Option<&Path>,
    log: &crate::log::Log,
    times: &[u64],
) -> Result<Vec<TaggedFrame>> {
    let frames = match tagger {
        "learned" => {
            let ckpt = crate::model::Checkpoint::load_or_default(checkpoint)?;
            if let Some(m) = model {
                if ckpt.meta.backbone_id != m {
                    anyhow::bail!(
                        "the index was tagged by the learned tagger with backbone {m}, the checkpoint{} has \
                         backbone {}: pass the index's checkpoint (--checkpoint) to draw its values",
                        checkpoint.map(|p| format!(" {}", p.display())).unwrap_or_else(|| " built in".into()),
                        ckpt.meta.backbone_id
                    );
                }
            }
            let tagger = LearnedTagger::new(ckpt);
            let tau = tagger.vehicle_threshold();
            let mut frames = tagger.tag_at(log, times)?;
            // Vehicle tags hold only where the tagger sees a vehicle (GRAMMAR.md, "Places"):
            // draw them there, as the index reads them.
            for f in &mut frames {
                let Some(density) = f.grids.get(crate::labels::Attribute::VehicleDensity).cloned() else {
                    continue;
                };
                for (a, g) in f.grids.attributes.iter().zip(f.grids.grids.iter_mut()) {
                    if crate::labels::rule(*a) == crate::labels::Rule::MaxWhereVehicle {
                        for (v, d) in g.data.iter_mut().zip(&density.data) {
                            if *d < tau {
                                *v = 0.0;
                            }
                        }
                    }
                }
            }
            frames
        }
        other => {
            let min_lidar_points =
                if other == "track-observed" { crate::labels::observed::DEFAULT_MIN_POINTS } else { 0 };
            TrackTagger { min_lidar_points, ..TrackTagger::default() }.tag_at(log, times)?
        }
    };
    Ok(frames)
}

/// One hit as the report shows it.
#[derive(Clone, Debug)]
pub struct ReportHit {
    pub rank: usize,
    pub log: IndexedLog,
    pub span: HitSpan,
    /// Time of the best frame, seconds from the log's start.
    pub best_s: f64,
    /// The query's score at every frame of the log, with frame times (s).
    pub timeline: Vec<(f64, f32)>,
    /// The leaves' scores at the best frame.
    pub why: Vec<(String, f32)>,
    /// Where the query holds at the best frame.
    pub place: Option<crate::index::search::HitPlace>,
}

#[derive(Clone, Debug)]
pub struct ReportInput {
    pub query: String,
    pub canonical: String,
    pub index: PathBuf,
    pub total_hits: usize,
    pub hits: Vec<ReportHit>,
    /// Attributes shown as heat maps (the query's, at most six).
    pub heat: Vec<Attribute>,
    pub thumb_size: u32,
    /// The search's minimum score (drawn on the timelines).
    pub min_score: f32,
    /// The tagger that built the index and its backbone (the heat maps are its values).
    pub tagger: String,
    pub model: Option<String>,
}

/// What was written.
#[derive(Clone, Debug, Default)]
pub struct ReportOutput {
    pub page: PathBuf,
    pub thumbnails: usize,
    /// Hits whose thumbnail could not be made, with the reason.
    pub failed: Vec<(usize, String)>,
}

/// The report's view of search hits: each hit's log, its best moment, the log's score
/// timeline and the "why" at the best frame.
pub fn report_hits(
    searcher: &Searcher,
    plan: &Plan,
    hits: &[&Hit],
    min_score: f32,
) -> Result<Vec<ReportHit>> {
    let mut out = Vec::with_capacity(hits.len());
    for (rank, hit) in hits.iter().enumerate() {
        let (series, scores) = searcher.scores(hit.log, plan, min_score)?;
        out.push(ReportHit {
            rank: rank + 1,
            log: searcher.log(hit.log)?,
            span: hit.span,
            best_s: series.times_ms[hit.span.best] as f64 / 1e3,
            timeline: series.times_ms.iter().zip(&scores).map(|(&t, &v)| (t as f64 / 1e3, v)).collect(),
            why: searcher.why(hit.log, hit.span.best, plan, min_score)?,
            place: searcher.locate(hit.log, hit.span.best, plan, min_score)?,
        });
    }
    Ok(out)
}

/// Renders thumbnails and writes the page. `on_thumb` is called after each thumbnail.
pub fn write_report(dir: &Path, input: &ReportInput, on_thumb: &(dyn Fn() + Sync)) -> Result<ReportOutput> {
    let thumbs = dir.join("thumbs");
    fs::create_dir_all(&thumbs).with_context(|| format!("{}: cannot create", thumbs.display()))?;
    // Group the hits by log, so each log is read once.
    let mut by_log: BTreeMap<&Path, Vec<&ReportHit>> = BTreeMap::new();
    for h in &input.hits {
        by_log.entry(h.log.path.as_path()).or_default().push(h);
    }
    let results: Vec<Vec<(usize, Result<()>)>> = by_log
        .into_par_iter()
        .map(|(path, hits)| {
            let made = (|| -> Result<(crate::log::Log, Vec<TaggedFrame>)> {
                // Decode only the sweeps near the moments to draw (and the learned tagger's
                // history of sweeps before them).
                let before = if input.tagger == "learned" { 2_500_000_000 } else { 200_000_000 };
                let windows = hits
                    .iter()
                    .map(|h| {
                        let at = h.log.start_ns + (h.best_s * 1e9).round() as u64;
                        (at.saturating_sub(before), at + 200_000_000)
                    })
                    .collect();
                let log =
                    read_log(path, &ReadOptions { lidar_windows: Some(windows), ..ReadOptions::default() })?;
                let times: Vec<u64> =
                    hits.iter().map(|h| h.log.start_ns + (h.best_s * 1e9).round() as u64).collect();
                let tagged = index_tagger_at(&input.tagger, input.model.as_deref(), None, &log, &times)?;
                Ok((log, tagged))
            })();
            match made {
                Err(e) => hits.iter().map(|h| (h.rank, Err(anyhow::anyhow!("{e:#}")))).collect(),
                Ok((log, tagged)) => hits
                    .iter()
                    .map(|h| {
                        let r = (|| -> Result<()> {
                            let at = h.log.start_ns + (h.best_s * 1e9).round() as u64;
                            let mut m =
                                moment_at(&log, &tagged, at, &input.heat).context("no frame to render")?;
                            m.caption = Some(format!(
                                "{} | span {:.1}-{:.1} s | score {:.2} | {} tagger",
                                input.canonical,
                                h.span.start_ms as f64 / 1e3,
                                h.span.end_ms as f64 / 1e3,
                                h.span.score,
                                input.tagger
                            ));
                            m.highlight = h.place.as_ref().map(|p| Highlight::of_place(&p.place, p.score));
                            let png = render_png(&m, input.thumb_size)?;
                            fs::write(thumbs.join(thumb_name(h.rank)), png)?;
                            Ok(())
                        })();
                        on_thumb();
                        (h.rank, r)
                    })
                    .collect(),
            }
        })
        .collect();
    let mut out = ReportOutput { page: dir.join("index.html"), ..Default::default() };
    let mut ok = std::collections::BTreeSet::new();
    for (rank, r) in results.into_iter().flatten() {
        match r {
            Ok(()) => {
                out.thumbnails += 1;
                ok.insert(rank);
            }
            Err(e) => out.failed.push((rank, format!("{e:#}"))),
        }
    }
    out.failed.sort();
    let html = page(input, &ok);
    fs::write(&out.page, html).with_context(|| format!("{}: cannot write", out.page.display()))?;
    Ok(out)
}

fn thumb_name(rank: usize) -> String {
    format!("hit-{rank:04}.png")
}

/// Single-quotes a shell argument.
fn sh(s: &str) -> String {
    if s.chars().all(|c| c.is_ascii_alphanumeric() || "/._-=".contains(c)) {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', "'\\''"))
    }
}

/// An inline SVG of the log's score over time with the span shaded.
fn timeline(h: &ReportHit, min_score: f32) -> String {
    let (w, ht) = (420.0, 48.0);
    let end = h.timeline.last().map_or(1.0, |p| p.0).max(h.span.end_ms as f64 / 1e3).max(0.1);
    let x = |t: f64| 4.0 + (w - 8.0) * t / end;
    let y = |v: f32| ht - 6.0 - (ht - 12.0) * f64::from(v.clamp(0.0, 1.0));
    let mut svg =
        format!(r#"<svg class="timeline" width="{w}" height="{ht}" viewBox="0 0 {w} {ht}" role="img">"#);
    let _ = write!(
        svg,
        r##"<rect x="{:.1}" y="2" width="{:.1}" height="{}" fill="#ffd54f" opacity="0.6"/>"##,
        x(h.span.start_ms as f64 / 1e3),
        (x(h.span.end_ms as f64 / 1e3) - x(h.span.start_ms as f64 / 1e3)).max(1.0),
        ht - 4.0
    );
    let _ = write!(
        svg,
        r##"<line x1="4" x2="{:.1}" y1="{:.1}" y2="{:.1}" stroke="#999" stroke-dasharray="3 3"/>"##,
        w - 4.0,
        y(min_score),
        y(min_score)
    );
    let points: Vec<String> = h.timeline.iter().map(|(t, v)| format!("{:.1},{:.1}", x(*t), y(*v))).collect();
    let _ = write!(
        svg,
        r##"<polyline fill="none" stroke="#1565c0" stroke-width="1.5" points="{}"/>"##,
        points.join(" ")
    );
    let _ = write!(
        svg,
        r##"<circle cx="{:.1}" cy="{:.1}" r="3" fill="#c62828"/>"##,
        x(h.best_s),
        y(h.span.score.max(min_score))
    );
    let _ = write!(svg, r##"<text x="4" y="{}" font-size="10" fill="#555">0 s</text>"##, ht - 1.0);
    let _ = write!(
        svg,
        r##"<text x="{:.1}" y="{}" font-size="10" fill="#555" text-anchor="end">{end:.0} s</text>"##,
        w - 4.0,
        ht - 1.0
    );
    svg.push_str("</svg>");
    svg
}

fn page(input: &ReportInput, ok: &std::collections::BTreeSet<usize>) -> String {
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>sdvsearch: {q}</title>
<style>
body {{ font-family: DejaVu Sans, Helvetica, Arial, sans-serif; margin: 24px; color: #222; background: #fafafa; }}
h1 {{ font-size: 20px; }} code, pre {{ background: #eee; padding: 2px 4px; border-radius: 3px; }}
pre {{ white-space: pre-wrap; font-size: 12px; padding: 6px; }}
.hit {{ display: flex; gap: 16px; background: white; border: 1px solid #ddd; border-radius: 6px; padding: 12px; margin: 12px 0; }}
.hit img {{ width: 360px; height: 360px; border: 1px solid #ccc; }}
.missing {{ width: 360px; height: 360px; display: flex; align-items: center; justify-content: center; background: #eee; color: #900; }}
table {{ border-collapse: collapse; }} td {{ padding: 2px 8px 2px 0; vertical-align: top; }}
.legend span {{ display: inline-block; width: 12px; height: 12px; margin: 0 4px 0 10px; vertical-align: middle; }}
</style>
<script>
window.sdvErrors = [];
window.addEventListener('error', function (e) {{ window.sdvErrors.push(String(e.message || e)); }}, true);
window.addEventListener('load', function () {{
  var imgs = Array.prototype.slice.call(document.images);
  var loaded = imgs.filter(function (i) {{ return i.complete && i.naturalWidth > 0; }}).length;
  document.body.setAttribute('data-images', String(imgs.length));
  document.body.setAttribute('data-images-loaded', String(loaded));
  document.body.setAttribute('data-errors', String(window.sdvErrors.length));
  document.body.setAttribute('data-ready', 'yes');
}});
</script>
</head><body>
<h1>sdvsearch: <code>{q}</code></h1>
<p>Canonical form <code>{c}</code>; {n} hit{plural} in the index <code>{idx}</code>, the first {shown} shown, best first.</p>
<pre>sdvsearch {qs} --index {idxs}</pre>
<p class="legend">Heat maps:"#,
        q = escape(&input.query),
        c = escape(&input.canonical),
        n = input.total_hits,
        plural = if input.total_hits == 1 { "" } else { "s" },
        idx = escape(input.index.display().to_string()),
        shown = input.hits.len(),
        qs = escape(sh(&input.query)),
        idxs = escape(sh(&input.index.display().to_string())),
    );
    for (k, a) in input.heat.iter().enumerate() {
        let c = HEAT_COLOURS[k % HEAT_COLOURS.len()];
        let _ = write!(
            s,
            r#"<span style="background: rgb({},{},{})"></span>{}"#,
            c[0],
            c[1],
            c[2],
            escape(a.name())
        );
    }
    s.push_str("</p>\n");
    let min_score = input.min_score;
    for h in &input.hits {
        let path = h.log.path.display().to_string();
        let tags: String = input.heat.iter().map(|a| format!(" --tag {}", a.name())).collect();
        let index = sh(&input.index.display().to_string());
        let query = sh(&input.canonical);
        let render_cmd = format!(
            "sdvsearch render {} --at {:.1}{tags} --index {index} --query {query} --out hit-{}.png",
            sh(&path),
            h.best_s,
            h.rank
        );
        let export_cmd = format!(
            "sdvsearch export {} --span {:.1}-{:.1}{tags} --index {index} --query {query} --note {query} --out hit-{}.mcap",
            sh(&path),
            h.span.start_ms as f64 / 1e3,
            h.span.end_ms as f64 / 1e3,
            h.rank
        );
        let place = match &h.place {
            Some(p) => format!(
                "{}{} at ({:.1}, {:.1}) m in the SDV frame, ({:.1}, {:.1}) m in the map frame, {:.1} x {:.1} m, score {:.2}",
                p.place.kind.name(),
                p.place.track_id.as_deref().map(|t| format!(" {}", escape(t))).unwrap_or_default(),
                p.place.x_m,
                p.place.y_m,
                p.place.map_x_m,
                p.place.map_y_m,
                p.place.length_m,
                p.place.width_m,
                p.score
            ),
            None => "the frame as a whole (no single place)".to_string(),
        };
        let image = if ok.contains(&h.rank) {
            format!(r#"<img src="thumbs/{}" alt="hit {} at {:.1} s">"#, thumb_name(h.rank), h.rank, h.best_s)
        } else {
            r#"<div class="missing">no picture (see the command's output)</div>"#.to_string()
        };
        let why: Vec<String> =
            h.why.iter().map(|(l, v)| format!("<code>{}</code> {v:.2}", escape(l))).collect();
        let _ = write!(
            s,
            r#"<div class="hit" id="hit-{rank}">{image}<div>
<h2>#{rank} {id} <small>{split}</small></h2>
<table>
<tr><td>span</td><td>{a:.1}-{b:.1} s (best moment {best:.1} s)</td></tr>
<tr><td>score</td><td>{score:.3} (log score {ls:.3})</td></tr>
<tr><td>why</td><td>{why}</td></tr>
<tr><td>where</td><td>{place}</td></tr>
<tr><td>network</td><td>{net}</td></tr>
<tr><td>file</td><td><code>{path}</code></td></tr>
</table>
{timeline}
<pre>{render}
{export}</pre>
</div></div>
"#,
            rank = h.rank,
            id = escape(&h.log.log_id),
            split = escape(&h.log.split),
            a = h.span.start_ms as f64 / 1e3,
            b = h.span.end_ms as f64 / 1e3,
            best = h.best_s,
            score = h.span.score,
            ls = h.timeline.iter().map(|p| p.1).fold(0.0, f32::max),
            why = why.join(", "),
            net = escape(&h.log.network),
            path = escape(&path),
            timeline = timeline(h, min_score),
            render = escape(&render_cmd),
            export = escape(&export_cmd),
        );
    }
    s.push_str("</body></html>\n");
    s
}
