//! Running a [`Plan`] against the index.
//!
//! 1. The plan's [`Support`] becomes a tantivy query over the `present` terms (frame
//!    level) or set operations on logs (log level); its matches are walked one log at a
//!    time (after the first match in a log, the scorer seeks past the log's last step), so
//!    this costs about one posting-list seek per candidate log.
//! 2. For each candidate log, the plan's columns are read from the fast fields over the
//!    log's contiguous step documents and the plan is evaluated by [`crate::query::eval`].
//! 3. Spans from every log are ranked by score, then duration.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use tantivy::columnar::Column as FastColumn;
use tantivy::query::{BooleanQuery, EnableScoring, Occur, Query, TermQuery};
use tantivy::schema::{IndexRecordOption, Value};
use tantivy::{DocAddress, DocId, DocSet, SegmentReader, TantivyDocument, Term, TERMINATED};

use super::schema::{self, Fields};
use super::{open_parts, Manifest};
use crate::labels::Attribute;
use crate::pool::Column;
use crate::query::eval::{
    locate, runs_on_support_frames, score_and_hold, score_frames, score_frames_exact, spans_held,
    trace_frames, HitSpan, LogSeries, PlaceRows, PlaceSource, SpanOptions,
};
use crate::query::{Plan, Support};

/// What the index knows about one log (its log document).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IndexedLog {
    /// The canonical path when it was indexed: the identity of the log in the index.
    pub key: String,
    pub path: PathBuf,
    pub log_id: String,
    pub network: String,
    pub split: String,
    pub file_size: u64,
    pub mtime_ns: u64,
    /// Time of the first timestep, ns since the epoch.
    pub start_ns: u64,
    pub n_steps: u64,
    pub frame_ms: u64,
    pub duration_ms: u64,
    pub tagger: String,
    /// The model that tagged the log (the learned tagger's backbone hash), where the
    /// tagger has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// Whether the log has an HD map; without one, map tags and map regions are absent.
    #[serde(default = "yes")]
    pub has_map: bool,
    /// The track ids of the log's places, in order of first appearance (a place's
    /// `pl_track` is 1 + a position in this list).
    #[serde(default)]
    pub tracks: Vec<String>,
    /// The file's content identity ([`crate::log::identity::content_id`]): the same log
    /// moved or mounted elsewhere has the same one, so `index build` moves its documents
    /// instead of tagging it again. Empty for logs indexed before it was recorded.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub content_id: String,
}

/// Logs indexed before `has_map` was recorded had maps (every log then needed one).
fn yes() -> bool {
    true
}

/// A log in an opened index: its part (the current generation is 0, published splits
/// follow in manifest order), its segment and its log document.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct LogRef {
    pub split: u32,
    pub segment: u32,
    pub doc: DocId,
}

#[derive(Clone, Debug, Default)]
pub struct SearchOptions {
    pub spans: SpanOptions,
}

/// Where a hit's composition holds at its best frame.
#[derive(Clone, Debug, PartialEq)]
pub struct HitPlace {
    pub place: crate::places::Place,
    /// The composition's value at the place.
    pub score: f32,
    /// The composition (its label).
    pub what: String,
    /// The SDV's pose at the frame (map frame): the place's heading in the map frame is
    /// `sdv.yaw + place.yaw`.
    pub sdv: crate::geom::Pose2,
}

/// One hit: a span of one log.
#[derive(Clone, Debug)]
pub struct Hit {
    pub log: LogRef,
    pub span: HitSpan,
    /// The log's score: its best span's score.
    pub log_score: f32,
    /// How many spans the log has.
    pub log_spans: usize,
}

#[derive(Clone, Debug)]
pub struct SearchResult {
    /// Ranked: by score, then duration, then log and start.
    pub hits: Vec<Hit>,
    pub logs_in_index: u64,
    /// Logs the support admitted and that were evaluated.
    pub logs_evaluated: u64,
    pub frames_evaluated: u64,
    pub support: Support,
    /// The evaluated logs with the highest frame scores (at most [`NEAR_MISS_LOGS`], best
    /// first): where [`Searcher::nearest_miss`] looks. Below the minimum score a search's
    /// scores are upper bounds (the pooled columns'), not exact values.
    pub near: Vec<(LogRef, f32)>,
    /// Logs left out because they have no HD map and the query reads it
    /// ([`Plan::map_needs`]).
    pub logs_without_map: u64,
}

/// How many logs a zero-hit search keeps, and at most re-reads, for its nearest miss.
pub const NEAR_MISS_LOGS: usize = 8;

/// The best frame of a search without hits.
#[derive(Clone, Debug)]
pub struct NearMiss {
    pub log: LogRef,
    pub frame: usize,
    /// The frame's time, ms from the log's start.
    pub time_ms: u64,
    /// Its exact score (below the minimum score).
    pub score: f32,
    /// False when more logs could score higher than the ones re-read (the cap was hit).
    pub exhaustive: bool,
}

/// One operand of the "why" of a hit: its label, its score at the frame and, for a density
/// or speed, the value behind the score (the pooled count; speed in m/s at the hit's place,
/// or pooled over the scope).
#[derive(Clone, Debug, PartialEq)]
pub struct WhyOperand {
    pub label: String,
    pub score: f32,
    pub value: Option<(Attribute, f32)>,
}

/// Keeps the `NEAR_MISS_LOGS` logs with the highest maxima.
fn keep_near(near: &mut Vec<(LogRef, f32)>, log: LogRef, scores: &[f32]) {
    let top = scores.iter().copied().fold(0.0f32, f32::max);
    if top <= 0.0 {
        return;
    }
    near.push((log, top));
    near.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    near.truncate(NEAR_MISS_LOGS);
}

/// An opened index, at its last commit: its current generation and every published split
/// (its parts), searched in parallel and ranked together, so the hits are those one
/// tantivy index of the same documents gives.
pub struct Searcher {
    dir: PathBuf,
    manifest: Manifest,
    parts: Vec<Part>,
}

impl Searcher {
    /// Opens the index at `dir` as of its last commit (a build running meanwhile is not
    /// seen).
    pub fn open(dir: &Path) -> Result<Searcher> {
        // A rebuild, publish or merge may swap generations between reading the manifest
        // and opening it: retry once with the new manifest.
        let mut last_err = None;
        for _ in 0..2 {
            let Some(manifest) = Manifest::read(dir)? else {
                bail!(
                    "no index at {}: build one with `sdvsearch index build --logs DIR --index {}`",
                    dir.display(),
                    dir.display()
                );
            };
            match open_parts(dir, &manifest) {
                Ok(readers) => {
                    let slots: std::collections::HashMap<String, usize> =
                        Column::all().into_iter().map(|c| (schema::present_term(c), c.slot())).collect();
                    let mut parts = Vec::with_capacity(readers.len());
                    for (i, (reader, fields)) in readers.into_iter().enumerate() {
                        let mut part = Part {
                            split: i as u32,
                            fields,
                            searcher: reader.searcher(),
                            logs: 0,
                            mapless_logs: 0,
                            present: Default::default(),
                        };
                        // A snapshot's log counts and terms are fixed: read once, not per
                        // search.
                        part.logs = part.kind_log_query().count(&part.searcher)? as u64;
                        part.mapless_logs = part.no_map_query().count(&part.searcher)? as u64;
                        part.present = vec![false; Column::COUNT];
                        for seg in part.searcher.segment_readers() {
                            let inverted = seg.inverted_index(part.fields.present)?;
                            let mut terms = inverted.terms().stream()?;
                            while terms.advance() {
                                if let Some(&slot) =
                                    std::str::from_utf8(terms.key()).ok().and_then(|t| slots.get(t))
                                {
                                    part.present[slot] = true;
                                }
                            }
                        }
                        parts.push(part);
                    }
                    return Ok(Searcher { dir: dir.to_path_buf(), manifest, parts });
                }
                Err(e) => last_err = Some(e),
            }
        }
        Err(last_err.expect("tried"))
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The parts: the current generation first, then the published splits.
    pub(crate) fn parts(&self) -> &[Part] {
        &self.parts
    }

    /// The schema's fields (the same in every part: `open_parts` checks).
    pub(crate) fn fields(&self) -> &Fields {
        &self.parts[0].fields
    }

    fn part(&self, log: LogRef) -> &Part {
        &self.parts[log.split as usize]
    }

    /// Fails when the plan reads an attribute the index's tagger does not produce.
    pub fn check(&self, plan: &Plan) -> Result<()> {
        for a in plan.attributes() {
            if !self.manifest.attributes.iter().any(|x| x == a.name()) {
                bail!(
                    "the index at {} holds scores of the `{}` tagger, which does not produce `{a}`",
                    self.dir.display(),
                    self.manifest.tagger
                );
            }
        }
        Ok(())
    }

    /// The log document of a log.
    pub fn log(&self, log: LogRef) -> Result<IndexedLog> {
        self.part(log).log(log)
    }

    /// The log indexed under `key` (its canonical path), if any.
    pub fn find_log(&self, key: &str) -> Result<Option<LogRef>> {
        for part in &self.parts {
            if let Some(log) = part.find_log(key)? {
                return Ok(Some(log));
            }
        }
        Ok(None)
    }

    /// Where the plan holds at every frame of a log in `frames` (frame, place), for
    /// pictures and exports of a hit.
    pub fn locate_frames(
        &self,
        log: LogRef,
        frames: std::ops::Range<usize>,
        plan: &Plan,
        min_score: f32,
    ) -> Result<Vec<(usize, HitPlace)>> {
        self.part(log).locate_frames(log, frames, plan, min_score)
    }

    /// Every log in the index, in (part, segment, document) order.
    pub fn log_refs(&self) -> Result<Vec<LogRef>> {
        let mut out = Vec::new();
        for part in &self.parts {
            out.extend(part.log_refs()?);
        }
        Ok(out)
    }

    /// Runs a plan over the whole index: over every part in parallel, the hits ranked
    /// together ([`Searcher::rank`] depends on the documents, not on the parts).
    ///
    /// A plan whose support is a frame-level term query and that has no `THEN` is
    /// evaluated on the support's frames only (see
    /// [`crate::query::eval::runs_on_support_frames`]); any other plan on every frame of
    /// each candidate log.
    pub fn search(&self, plan: &Plan, opts: &SearchOptions) -> Result<SearchResult> {
        use rayon::prelude::*;
        self.check(plan)?;
        if !plan.map_needs.is_empty() {
            let without: u64 = self.parts.iter().map(|p| p.mapless_logs).sum();
            let all = self.num_logs()?;
            if without > 0 && without == all {
                bail!(
                    "the query needs the HD map ({}), and none of the {all} logs in {} has one (they were tagged \
                     from LiDAR alone); search them for what LiDAR shows, e.g. `vehicle_density >= 1 IN front`",
                    plan.map_needs.join(", "),
                    self.dir.display()
                );
            }
        }
        // A part whose term dictionaries lack a term the support needs has no hit (nor an
        // empty generation beside published splits): only the others are searched, in
        // parallel. Searching a part costs a scorer per segment, and waking the thread
        // pool more than a query without candidates.
        let support = plan.support();
        let busy: Vec<&Part> = self.parts.iter().filter(|p| p.may_match(&support)).collect();
        let results = match busy.as_slice() {
            [] => Vec::new(),
            [one] => vec![one.search(plan, opts)?],
            many => many.par_iter().map(|p| p.search(plan, opts)).collect::<Result<Vec<_>>>()?,
        };
        let mut merged = SearchResult {
            hits: Vec::new(),
            logs_in_index: 0,
            logs_evaluated: 0,
            frames_evaluated: 0,
            support,
            near: Vec::new(),
            logs_without_map: 0,
        };
        merged.logs_in_index = self.num_logs()?;
        for r in results {
            merged.hits.extend(r.hits);
            merged.logs_evaluated += r.logs_evaluated;
            merged.frames_evaluated += r.frames_evaluated;
            merged.near.extend(r.near);
            merged.logs_without_map += r.logs_without_map;
        }
        merged.near.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        merged.near.truncate(NEAR_MISS_LOGS);
        self.rank(&mut merged.hits)?;
        Ok(merged)
    }

    /// The best frame of a search without hits: the logs of `result.near` are re-read and
    /// scored exactly, best bound first, until no remaining log's bound can beat the best
    /// exact score found. Bounded: at most [`NEAR_MISS_LOGS`] logs are read (a search
    /// evaluates every candidate log anyway; this is a few more), and `exhaustive` says
    /// whether the answer is the best of every evaluated log. None when no frame of any
    /// evaluated log scores above 0.
    pub fn nearest_miss(
        &self,
        result: &SearchResult,
        plan: &Plan,
        min_score: f32,
    ) -> Result<Option<NearMiss>> {
        let mut best: Option<NearMiss> = None;
        let mut reader = ColumnReader::default();
        let mut stopped_early = false;
        for &(log, bound) in &result.near {
            if best.as_ref().is_some_and(|b| b.score >= bound) {
                stopped_early = true;
                break;
            }
            let series = reader.read_plan(self.part(log), log, plan)?;
            let places = reader.places(&series, log);
            let scores = score_frames_exact(plan, &series, &places, min_score);
            let Some((frame, &score)) =
                scores.iter().enumerate().filter(|(_, &v)| v < min_score).max_by(|a, b| a.1.total_cmp(b.1))
            else {
                continue;
            };
            if score > 0.0 && best.as_ref().is_none_or(|b| score > b.score) {
                best =
                    Some(NearMiss { log, frame, time_ms: series.times_ms[frame], score, exhaustive: false });
            }
        }
        let capped = result.near.len() == NEAR_MISS_LOGS && !stopped_early;
        Ok(best.map(|b| NearMiss { exhaustive: !capped, ..b }))
    }

    /// Ranks hits by score, then duration (longer first), then a hash of the log's key and
    /// start: the order does not depend on how the index was built (segments, `--jobs`).
    fn rank(&self, hits: &mut [Hit]) -> Result<()> {
        let primary = |a: &Hit, b: &Hit| {
            b.span
                .score
                .total_cmp(&a.span.score)
                .then((b.span.end_ms - b.span.start_ms).cmp(&(a.span.end_ms - a.span.start_ms)))
        };
        hits.sort_by(|a, b| {
            primary(a, b).then(a.log.cmp(&b.log)).then(a.span.start_ms.cmp(&b.span.start_ms))
        });
        // The tie-break: a hash of each log's key (a fast field of its log document), then,
        // for two logs whose hashes collide, the keys themselves.
        let mut columns: std::collections::HashMap<(u32, u32), FastColumn<u64>> =
            std::collections::HashMap::new();
        let mut hashes: std::collections::HashMap<LogRef, u64> = std::collections::HashMap::new();
        let mut i = 0;
        while i < hits.len() {
            let mut j = i + 1;
            while j < hits.len() && primary(&hits[i], &hits[j]).is_eq() {
                j += 1;
            }
            if j - i > 1 {
                for h in &hits[i..j] {
                    if hashes.contains_key(&h.log) {
                        continue;
                    }
                    let col = match columns.entry((h.log.split, h.log.segment)) {
                        std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                        std::collections::hash_map::Entry::Vacant(e) => {
                            let seg = self.part(h.log).searcher.segment_reader(h.log.segment);
                            e.insert(seg.fast_fields().u64(schema::KEY_HASH)?)
                        }
                    };
                    hashes.insert(h.log, col.first(h.log.doc).unwrap_or(0));
                }
                let group = &mut hits[i..j];
                group.sort_by_cached_key(|h| (hashes[&h.log], h.span.start_ms));
                let collide =
                    group.windows(2).any(|w| w[0].log != w[1].log && hashes[&w[0].log] == hashes[&w[1].log]);
                if collide {
                    let mut keys = std::collections::HashMap::new();
                    for h in group.iter() {
                        if let std::collections::hash_map::Entry::Vacant(e) = keys.entry(h.log) {
                            e.insert(self.log(h.log)?.key);
                        }
                    }
                    group.sort_by(|a, b| {
                        hashes[&a.log]
                            .cmp(&hashes[&b.log])
                            .then_with(|| keys[&a.log].cmp(&keys[&b.log]))
                            .then(a.span.start_ms.cmp(&b.span.start_ms))
                    });
                }
            }
            i = j;
        }
        Ok(())
    }

    /// The plan's columns over one log.
    pub fn series(&self, log: LogRef, plan: &Plan) -> Result<LogSeries> {
        self.part(log).series(log, plan)
    }

    /// The plan's columns over one log and its score at every frame.
    pub fn scores(&self, log: LogRef, plan: &Plan, min_score: f32) -> Result<(LogSeries, Vec<f32>)> {
        self.part(log).scores(log, plan, min_score)
    }

    /// Every node's scores over one log, for `--explain`.
    pub fn trace(&self, log: LogRef, plan: &Plan, min_score: f32) -> Result<Vec<(String, usize, Vec<f32>)>> {
        self.part(log).trace(log, plan, min_score)
    }

    /// Where the plan holds at one frame of a log: the place, read back whole, and the
    /// composition's value there (None when no per-place part of the plan holds there).
    pub fn locate(&self, log: LogRef, frame: usize, plan: &Plan, min_score: f32) -> Result<Option<HitPlace>> {
        self.part(log).locate(log, frame, plan, min_score)
    }

    /// The plan's leaves (attribute tests, regions) and their scores at one frame of a log:
    /// the short "why" of a hit.
    pub fn why(&self, log: LogRef, frame: usize, plan: &Plan, min_score: f32) -> Result<Vec<(String, f32)>> {
        self.part(log).why(log, frame, plan, min_score)
    }

    /// [`Searcher::why`] with the values behind the scores of densities and speed.
    pub fn why_operands(
        &self,
        log: LogRef,
        frame: usize,
        plan: &Plan,
        min_score: f32,
    ) -> Result<Vec<WhyOperand>> {
        self.part(log).why_operands(log, frame, plan, min_score)
    }

    /// Every column of one log (in [`Column::all`] order), dequantized, with the
    /// timesteps' times: what `index retag` rewrites.
    pub fn all_columns(&self, log: LogRef) -> Result<LogSeries> {
        self.part(log).all_columns(log)
    }

    /// Every timestep of one log as the build wrote it: columns (dequantized), places and
    /// the SDV's pose; what `index retag` rewrites.
    pub fn frame_scores(&self, log: LogRef) -> Result<Vec<crate::pool::FrameScores>> {
        self.part(log).frame_scores(log)
    }

    /// Logs in the index.
    pub fn num_logs(&self) -> Result<u64> {
        let mut n = 0;
        for part in &self.parts {
            n += part.num_logs()?;
        }
        Ok(n)
    }

    /// Step documents (timesteps) in the index.
    pub fn num_steps(&self) -> u64 {
        self.parts.iter().map(Part::num_steps).sum()
    }
}

/// One tantivy index of an index directory, at its last commit: the current generation
/// or a published split. Every [`LogRef`] it hands out carries its `split`.
pub(crate) struct Part {
    split: u32,
    fields: Fields,
    searcher: tantivy::Searcher,
    /// Its log documents, and those of logs without an HD map (counted when opened).
    logs: u64,
    mapless_logs: u64,
    /// Which columns have a `present` term in some segment, by [`Column::slot`] (read
    /// when opened).
    present: Vec<bool>,
}

impl Part {
    pub(crate) fn tantivy(&self) -> &tantivy::Searcher {
        &self.searcher
    }

    /// The log document of a log.
    pub fn log(&self, log: LogRef) -> Result<IndexedLog> {
        let doc: TantivyDocument = self.searcher.doc(DocAddress::new(log.segment, log.doc))?;
        let meta = doc
            .get_first(self.fields.meta)
            .and_then(|v| v.as_str())
            .context("a log document without metadata")?;
        serde_json::from_str(meta).context("a log document with unreadable metadata")
    }

    /// The log indexed under `key` (its canonical path), if any.
    pub fn find_log(&self, key: &str) -> Result<Option<LogRef>> {
        let q = TermQuery::new(Term::from_field_text(self.fields.log_key, key), IndexRecordOption::Basic);
        let mut found = None;
        for log in self.scan(&q)? {
            found = Some(log);
        }
        Ok(found)
    }

    /// Where the plan holds at every frame of a log in `frames` (frame, place), for
    /// pictures and exports of a hit.
    pub fn locate_frames(
        &self,
        log: LogRef,
        frames: std::ops::Range<usize>,
        plan: &Plan,
        min_score: f32,
    ) -> Result<Vec<(usize, HitPlace)>> {
        let mut reader = ColumnReader::default();
        let series = reader.read_plan(self, log, plan)?;
        let places = reader.places(&series, log);
        let meta = self.log(log)?;
        let stored = StoredPlaces::open(self.searcher.segment_reader(log.segment))?;
        let mut out = Vec::new();
        for frame in frames.start.min(series.len())..frames.end.min(series.len()) {
            let Some(found) = locate(plan, &series, &places, frame, min_score) else { continue };
            if found.score < min_score {
                continue;
            }
            let doc = log.doc + 1 + frame as DocId;
            let Some(place) = stored.read(doc, &meta).into_iter().nth(found.place) else {
                bail!("index corrupt: place {} of timestep {frame} missing", found.place)
            };
            out.push((frame, HitPlace { place, score: found.score, what: found.what, sdv: stored.sdv(doc) }));
        }
        Ok(out)
    }

    /// Every log in the index, in (segment, document) order.
    pub fn log_refs(&self) -> Result<Vec<LogRef>> {
        Ok(self.logs_matching(&Support::All)?.into_iter().collect())
    }

    /// Runs a plan over the whole index.
    ///
    /// A plan whose support is a frame-level term query and that has no `THEN` is
    /// evaluated on the support's frames only (see
    /// [`crate::query::eval::runs_on_support_frames`]); any other plan on every frame of
    /// each candidate log.
    fn search(&self, plan: &Plan, opts: &SearchOptions) -> Result<SearchResult> {
        let without_map = self.logs_without_map(plan)?;
        let support = plan.support();
        // Every candidate log is scored in one chunk of the part (whole logs, in parallel):
        // `add` scores one and keeps its hits.
        let add = |found: &mut Found, log: LogRef, series: &LogSeries, places: &dyn PlaceSource| {
            if without_map.contains(&log) {
                return;
            }
            let (scores, held) = score_and_hold(plan, series, places, opts.spans.min_score);
            // The logs that came closest, at no extra cost: their scores are at hand.
            keep_near(&mut found.near, log, &scores);
            let spans = spans_held(&scores, held.as_deref(), series, opts.spans);
            let log_score = spans.iter().map(|s| s.score).fold(0.0, f32::max);
            let n = spans.len();
            found.hits.extend(spans.into_iter().map(|span| Hit { log, span, log_score, log_spans: n }));
            found.frames += series.len() as u64;
        };
        let sparse = plan.sparse_frames().filter(|s| s.is_frame_level() && *s != Support::All);
        let found: Vec<Found> = if runs_on_support_frames(plan)
            && support.is_frame_level()
            && support != Support::All
        {
            let weight = self.weight(&*self.frame_query(&support))?;
            let chunks = self.chunks(&*weight)?;
            let readers = self.readers(chunks.iter().map(|c| c.segment), plan)?;
            run_chunks(&chunks, |chunk| {
                let mut found = Found::default();
                let base = &readers[&chunk.segment];
                found.logs = self.scan_frames(&*weight, chunk, base, plan, None, |log, series, places| {
                    add(&mut found, log, series, places)
                })?;
                Ok(found)
            })?
        } else if let Some(frames) = sparse {
            // Temporal operators on operands that are 0 outside their terms: the frames
            // of the terms alone say which logs have a hit (Plan::sparse_frames); only
            // those logs are read whole, for their exact spans.
            //
            // A log-level support (`a THEN b`: logs with both) narrows the logs first,
            // by leapfrogging its parts' postings: a part without a match leaves no
            // log to scan, whatever the index's size.
            let only = match &support {
                Support::LogsAnd(_) => Some(self.logs_matching(&support)?),
                _ => None,
            };
            if only.as_ref().is_some_and(BTreeSet::is_empty) {
                // No log with every part: nothing to scan.
                Vec::new()
            } else {
                let weight = self.weight(&*self.frame_query(&frames))?;
                let chunks = self.chunks(&*weight)?;
                let readers = self.readers(chunks.iter().map(|c| c.segment), plan)?;
                run_chunks(&chunks, |chunk| {
                    let mut found = Found::default();
                    let mut with_hits = Vec::new();
                    let mut sparse_frames = 0u64;
                    let base = &readers[&chunk.segment];
                    self.scan_frames(&*weight, chunk, base, plan, only.as_ref(), |log, series, places| {
                        if without_map.contains(&log) {
                            return;
                        }
                        sparse_frames += series.len() as u64;
                        let scores = score_frames(plan, series, places, opts.spans.min_score);
                        if scores.iter().any(|&v| v >= opts.spans.min_score) {
                            with_hits.push(log);
                        } else {
                            keep_near(&mut found.near, log, &scores);
                        }
                    })?;
                    let mut reader = base.clone();
                    for &log in &with_hits {
                        let series = reader.read_plan(self, log, plan)?;
                        let places = reader.places(&series, log);
                        add(&mut found, log, &series, &places);
                    }
                    found.frames += sparse_frames;
                    found.logs = with_hits.len() as u64;
                    Ok(found)
                })?
            }
        } else {
            let mut candidates: Vec<LogRef> = self.logs_matching(&support)?.into_iter().collect();
            candidates.retain(|l| !without_map.contains(l));
            let per_chunk =
                candidates.len().div_ceil(chunk_count(candidates.len() * TYPICAL_LOG_DOCS)).max(1);
            let chunks: Vec<&[LogRef]> = candidates.chunks(per_chunk).collect();
            let readers = self.readers(candidates.iter().map(|l| l.segment), plan)?;
            run_chunks(&chunks, |logs| {
                let mut found = Found { logs: logs.len() as u64, ..Found::default() };
                let mut reader = ColumnReader::default();
                for &log in *logs {
                    if reader.segment != Some((self.split, log.segment)) {
                        reader = readers[&log.segment].clone();
                    }
                    let series = reader.read_plan(self, log, plan)?;
                    let places = reader.places(&series, log);
                    add(&mut found, log, &series, &places);
                }
                Ok(found)
            })?
        };
        let mut result = SearchResult {
            hits: Vec::new(),
            logs_in_index: self.num_logs()?,
            logs_evaluated: 0,
            frames_evaluated: 0,
            support,
            near: Vec::new(),
            logs_without_map: without_map.len() as u64,
        };
        for f in found {
            result.hits.extend(f.hits);
            result.logs_evaluated += f.logs;
            result.frames_evaluated += f.frames;
            for (log, top) in f.near {
                keep_near(&mut result.near, log, &[top]);
            }
        }
        Ok(result)
    }

    fn weight(&self, query: &dyn Query) -> Result<Box<dyn tantivy::query::Weight>> {
        Ok(query.weight(EnableScoring::disabled_from_searcher(&self.searcher))?)
    }

    /// The part's documents cut into chunks of whole logs to search in parallel: for each
    /// segment with a match of `weight` (a segment without one opens nothing, so a query
    /// without candidates costs the same whatever the index's size), ranges of documents
    /// that start at log documents.
    fn chunks(&self, weight: &dyn tantivy::query::Weight) -> Result<Vec<Chunk>> {
        let mut out = Vec::new();
        for (ord, seg) in self.searcher.segment_readers().iter().enumerate() {
            if weight.scorer(seg, 1.0)?.doc() == TERMINATED {
                continue;
            }
            let max_doc = seg.max_doc();
            let n = chunk_count(max_doc as usize) as u64;
            let row = seg.fast_fields().u64(schema::ROW)?;
            let mut starts: Vec<DocId> = (0..n)
                .map(|k| {
                    let b = (u64::from(max_doc) * k / n) as DocId;
                    // The log document of the log holding document `b`.
                    b.saturating_sub(row.values.get_val(b) as DocId)
                })
                .collect();
            starts.dedup();
            for (i, &start) in starts.iter().enumerate() {
                let end = starts.get(i + 1).copied().unwrap_or(max_doc);
                out.push(Chunk { segment: ord as u32, docs: start..end });
            }
        }
        Ok(out)
    }

    /// The plan's columns and place columns, opened once for each of `segments`.
    fn readers(
        &self,
        segments: impl IntoIterator<Item = u32>,
        plan: &Plan,
    ) -> Result<std::collections::HashMap<u32, ColumnReader>> {
        let mut out = std::collections::HashMap::new();
        for ord in segments {
            if let std::collections::hash_map::Entry::Vacant(e) = out.entry(ord) {
                let seg = self.searcher.segment_reader(ord);
                let mut reader = ColumnReader::default();
                reader.open(seg, (self.split, ord), &plan.columns)?;
                reader.open_places(seg, &plan.place_attributes)?;
                e.insert(reader);
            }
        }
        Ok(out)
    }

    /// The logs without an HD map, where the plan reads the map (else none): they have
    /// no map tags or map regions to search.
    fn logs_without_map(&self, plan: &Plan) -> Result<BTreeSet<LogRef>> {
        if plan.map_needs.is_empty() || self.mapless_logs == 0 {
            return Ok(BTreeSet::new());
        }
        self.scan(&self.no_map_query())
    }

    /// The log documents of logs without an HD map (the term is on log documents only).
    fn no_map_query(&self) -> TermQuery {
        TermQuery::new(
            Term::from_field_text(self.fields.present, schema::NO_MAP_TERM),
            IndexRecordOption::Basic,
        )
    }

    /// Walks every frame matching `query`, and hands each log's matching frames (as a
    /// series of those frames only) to `each`. Returns the number of logs.
    fn scan_frames(
        &self,
        weight: &dyn tantivy::query::Weight,
        chunk: &Chunk,
        base: &ColumnReader,
        plan: &Plan,
        only: Option<&BTreeSet<LogRef>>,
        mut each: impl FnMut(LogRef, &LogSeries, &dyn PlaceSource),
    ) -> Result<u64> {
        let mut logs = 0u64;
        let mut reader = base.clone();
        let mut docs: Vec<DocId> = Vec::new();
        let ord = chunk.segment;
        let seg = self.searcher.segment_reader(ord);
        let end = chunk.docs.end;
        // The chunk's matches: TERMINATED past its end.
        let within = |doc: DocId| if doc >= end { TERMINATED } else { doc };
        {
            let mut scorer = weight.scorer(seg, 1.0)?;
            if scorer.doc() < chunk.docs.start {
                scorer.seek(chunk.docs.start);
            }
            let mut doc = within(scorer.doc());
            if doc == TERMINATED {
                return Ok(0);
            }
            // Opened by `base` already: these only check that.
            reader.open(seg, (self.split, ord), &plan.columns)?;
            reader.open_places(seg, &plan.place_attributes)?;
            let row = seg.fast_fields().u64(schema::ROW)?;
            let alive = seg.alive_bitset();
            let mut head: Option<DocId> = None;
            loop {
                let this_head = if doc == TERMINATED {
                    None
                } else {
                    let r = row.values.get_val(doc) as DocId;
                    Some(
                        doc.checked_sub(r)
                            .context("index corrupt: a step document before its log document")?,
                    )
                };
                if this_head != head {
                    if let Some(h) = head {
                        if alive.is_none_or(|a| a.is_alive(h)) {
                            let series = reader.read_frames(h, &docs, &row, plan);
                            let places = reader.frame_places(&docs);
                            each(LogRef { split: self.split, segment: ord, doc: h }, &series, &places);
                            logs += 1;
                        }
                    }
                    docs.clear();
                    head = this_head;
                    // Outside `only`: on to its next log in this segment, or done with it.
                    if let (Some(only), Some(h)) = (only, this_head) {
                        if !only.contains(&LogRef { split: self.split, segment: ord, doc: h }) {
                            head = None;
                            let next =
                                only.range(LogRef { split: self.split, segment: ord, doc: h + 1 }..).next();
                            match next.filter(|l| l.split == self.split && l.segment == ord && l.doc < end) {
                                Some(next) => {
                                    doc = within(scorer.seek(next.doc));
                                    continue;
                                }
                                None => break,
                            }
                        }
                    }
                }
                if doc == TERMINATED {
                    break;
                }
                docs.push(doc);
                doc = within(scorer.advance());
            }
        }
        Ok(logs)
    }

    /// The plan's columns over one log.
    pub fn series(&self, log: LogRef, plan: &Plan) -> Result<LogSeries> {
        ColumnReader::default().read(self, log, &plan.columns)
    }

    /// The plan's columns over one log and its score at every frame.
    pub fn scores(&self, log: LogRef, plan: &Plan, min_score: f32) -> Result<(LogSeries, Vec<f32>)> {
        let mut reader = ColumnReader::default();
        let series = reader.read_plan(self, log, plan)?;
        let places = reader.places(&series, log);
        let scores = score_frames(plan, &series, &places, min_score);
        Ok((series, scores))
    }

    /// Every node's scores over one log, for `--explain`.
    pub fn trace(&self, log: LogRef, plan: &Plan, min_score: f32) -> Result<Vec<(String, usize, Vec<f32>)>> {
        let mut reader = ColumnReader::default();
        let series = reader.read_plan(self, log, plan)?;
        let places = reader.places(&series, log);
        Ok(trace_frames(plan, &series, &places, min_score))
    }

    /// Where the plan holds at one frame of a log: the place, read back whole, and the
    /// composition's value there (None when no per-place part of the plan holds there).
    pub fn locate(&self, log: LogRef, frame: usize, plan: &Plan, min_score: f32) -> Result<Option<HitPlace>> {
        Ok(self.locate_frames(log, frame..frame + 1, plan, min_score)?.pop().map(|(_, p)| p))
    }

    /// The plan's leaves (attribute tests, regions) and their scores at one frame of a log:
    /// the short "why" of a hit.
    pub fn why(&self, log: LogRef, frame: usize, plan: &Plan, min_score: f32) -> Result<Vec<(String, f32)>> {
        Ok(self.why_operands(log, frame, plan, min_score)?.into_iter().map(|o| (o.label, o.score)).collect())
    }

    /// [`Searcher::why`] with the values behind the scores of densities and speed.
    pub fn why_operands(
        &self,
        log: LogRef,
        frame: usize,
        plan: &Plan,
        min_score: f32,
    ) -> Result<Vec<WhyOperand>> {
        use crate::labels::AttributeKind;
        use crate::query::plan::{Node, PlaceExpr};
        /// The leaves, and for each the value behind its score: `Column` for a frame
        /// test's pooled column (the minimum over its scopes), `Place` for the speed tested
        /// at a place.
        enum Behind {
            None,
            Columns(Attribute, Vec<usize>),
            Place(Attribute),
        }
        fn speed_in(e: &PlaceExpr) -> Option<Attribute> {
            match e {
                PlaceExpr::Test { attr, .. } if attr.kind() == AttributeKind::Continuous => Some(*attr),
                PlaceExpr::Not(x) => speed_in(x),
                PlaceExpr::And(x, y) | PlaceExpr::Or(x, y) => speed_in(x).or_else(|| speed_in(y)),
                _ => None,
            }
        }
        fn leaves(node: &Node, out: &mut Vec<(String, Behind)>) {
            let children = node.children();
            match node {
                Node::Test { attr, columns, .. } if attr.kind() != AttributeKind::Discrete => {
                    out.push((node.describe(), Behind::Columns(*attr, columns.clone())))
                }
                Node::Places(p) => {
                    out.push((node.describe(), speed_in(&p.expr).map_or(Behind::None, Behind::Place)))
                }
                _ if children.is_empty() => out.push((node.describe(), Behind::None)),
                _ => {}
            }
            for c in children {
                leaves(c, out);
            }
        }
        let mut labels = Vec::new();
        leaves(&plan.root, &mut labels);
        let mut reader = ColumnReader::default();
        let series = reader.read_plan(self, log, plan)?;
        let places = reader.places(&series, log);
        let trace = trace_frames(plan, &series, &places, min_score);
        let needs_place = labels.iter().any(|(_, b)| matches!(b, Behind::Place(_)));
        let place = if needs_place { self.locate(log, frame, plan, min_score)? } else { None };
        let mut out: Vec<WhyOperand> = Vec::new();
        for (label, _, values) in trace {
            let Some((_, behind)) = labels.iter().find(|(l, _)| *l == label) else { continue };
            if out.iter().any(|o| o.label == label) {
                continue;
            }
            let value = match behind {
                Behind::None => None,
                Behind::Columns(a, cols) => {
                    Some((*a, cols.iter().map(|&c| series.values[c][frame]).fold(f32::INFINITY, f32::min)))
                }
                Behind::Place(a) => place.as_ref().map(|p| (*a, p.place.values[a.index()])),
            };
            out.push(WhyOperand { label, score: *values.get(frame).context("frame out of range")?, value });
        }
        Ok(out)
    }

    /// Every column of one log (in [`Column::all`] order), dequantized, with the
    /// timesteps' times: what `index retag` rewrites.
    pub fn all_columns(&self, log: LogRef) -> Result<LogSeries> {
        ColumnReader::default().read(self, log, &Column::all())
    }

    /// Every timestep of one log as the build wrote it: columns (dequantized), places and
    /// the SDV's pose; what `index retag` rewrites.
    pub fn frame_scores(&self, log: LogRef) -> Result<Vec<crate::pool::FrameScores>> {
        let meta = self.log(log)?;
        let series = self.all_columns(log)?;
        let stored = StoredPlaces::open(self.searcher.segment_reader(log.segment))?;
        Ok((0..series.len())
            .map(|k| {
                let doc = log.doc + 1 + k as DocId;
                crate::pool::FrameScores {
                    time: meta.start_ns + series.times_ms[k] * 1_000_000,
                    values: series.values.iter().map(|col| col[k]).collect(),
                    places: stored.read(doc, &meta),
                    sdv: stored.sdv(doc),
                }
            })
            .collect())
    }

    pub fn num_logs(&self) -> Result<u64> {
        Ok(self.logs)
    }

    /// Whether some frame of this part may be in the support: false when a term the
    /// support needs is in none of its segments' term dictionaries (then the part has no
    /// hit). Each part of an `And` is checked alone, so true does not mean a frame matches.
    fn may_match(&self, s: &Support) -> bool {
        match s {
            Support::All => self.logs > 0,
            Support::Term(c) => self.present.get(c.slot()).copied().unwrap_or(false),
            Support::And(v) | Support::LogsAnd(v) => v.iter().all(|p| self.may_match(p)),
            Support::Or(v) | Support::LogsOr(v) => v.iter().any(|p| self.may_match(p)),
        }
    }

    /// Step documents (timesteps) in the index.
    pub fn num_steps(&self) -> u64 {
        self.searcher.num_docs().saturating_sub(self.num_logs().unwrap_or(0))
    }

    fn kind_log_query(&self) -> TermQuery {
        TermQuery::new(Term::from_field_text(self.fields.kind, schema::KIND_LOG), IndexRecordOption::Basic)
    }

    /// The frame-level part of a support as a tantivy query.
    fn frame_query(&self, s: &Support) -> Box<dyn Query> {
        match s {
            Support::All => Box::new(self.kind_log_query()),
            Support::Term(c) => Box::new(TermQuery::new(
                Term::from_field_text(self.fields.present, &schema::present_term(*c)),
                IndexRecordOption::Basic,
            )),
            Support::And(parts) => Box::new(BooleanQuery::new(
                parts.iter().map(|p| (Occur::Must, self.frame_query(p))).collect(),
            )),
            Support::Or(parts) => Box::new(BooleanQuery::new(
                parts.iter().map(|p| (Occur::Should, self.frame_query(p))).collect(),
            )),
            Support::LogsAnd(_) | Support::LogsOr(_) => {
                unreachable!("frame_query takes frame-level supports")
            }
        }
    }

    /// The logs with a frame in the support.
    fn logs_matching(&self, s: &Support) -> Result<BTreeSet<LogRef>> {
        match s {
            Support::LogsAnd(parts) if parts.iter().all(Support::is_frame_level) => self.scan_all(parts),
            Support::LogsAnd(parts) => {
                let mut sets = parts.iter().map(|p| self.logs_matching(p));
                let mut acc = sets.next().expect("LogsAnd has parts")?;
                for set in sets {
                    let set = set?;
                    acc.retain(|l| set.contains(l));
                }
                Ok(acc)
            }
            Support::LogsOr(parts) => {
                let mut acc = BTreeSet::new();
                for p in parts {
                    acc.extend(self.logs_matching(p)?);
                }
                Ok(acc)
            }
            frame => self.scan(&*self.frame_query(frame)),
        }
    }

    /// The logs with a frame matching each of `parts` (frame-level supports; not
    /// necessarily the same frame), by leapfrogging over the parts' matches a log at a time:
    /// every part's matches are sought from the furthest log any part has reached, so the
    /// work follows the part with the fewest logs, not the index (a part without a match
    /// ends the search at once), where building each part's logs and intersecting them
    /// visited every log of every part.
    fn scan_all(&self, parts: &[Support]) -> Result<BTreeSet<LogRef>> {
        let queries: Vec<Box<dyn Query>> = parts.iter().map(|p| self.frame_query(p)).collect();
        let weights = queries
            .iter()
            .map(|q| q.weight(EnableScoring::disabled_from_searcher(&self.searcher)))
            .collect::<tantivy::Result<Vec<_>>>()?;
        let mut out = BTreeSet::new();
        for (ord, seg) in self.searcher.segment_readers().iter().enumerate() {
            let mut scorers =
                weights.iter().map(|w| w.scorer(seg, 1.0)).collect::<tantivy::Result<Vec<_>>>()?;
            // A part without a match in the segment decides it before any column is opened.
            if scorers.iter().any(|sc| sc.doc() == TERMINATED) {
                continue;
            }
            let row = seg.fast_fields().u64(schema::ROW)?;
            let n_steps = seg.fast_fields().u64(schema::N_STEPS)?;
            let alive = seg.alive_bitset();
            let head_of = |doc: DocId| -> Result<DocId> {
                doc.checked_sub(row.values.get_val(doc) as DocId)
                    .context("index corrupt: a step document before its log document")
            };
            // Every log before `target` is decided.
            let mut target: DocId = 0;
            'segment: loop {
                // The furthest log any part's next match is in...
                let mut head = 0;
                for sc in scorers.iter_mut() {
                    if sc.doc() < target {
                        sc.seek(target);
                    }
                    if sc.doc() == TERMINATED {
                        break 'segment;
                    }
                    head = head.max(head_of(sc.doc())?);
                }
                // ...is in the answer when every part has a match inside it.
                let end = head.saturating_add(n_steps.values.get_val(head) as DocId);
                let mut every = true;
                for sc in scorers.iter_mut() {
                    if sc.doc() < head {
                        sc.seek(head);
                    }
                    if sc.doc() == TERMINATED {
                        break 'segment;
                    }
                    every &= sc.doc() <= end;
                }
                if every && alive.is_none_or(|a| a.is_alive(head)) {
                    out.insert(LogRef { split: self.split, segment: ord as u32, doc: head });
                }
                target = end.saturating_add(1);
            }
        }
        Ok(out)
    }

    /// Walks a query's matches, one log at a time.
    fn scan(&self, query: &dyn Query) -> Result<BTreeSet<LogRef>> {
        let weight = query.weight(EnableScoring::disabled_from_searcher(&self.searcher))?;
        let mut out = BTreeSet::new();
        for (ord, seg) in self.searcher.segment_readers().iter().enumerate() {
            let row = seg.fast_fields().u64(schema::ROW)?;
            let n_steps = seg.fast_fields().u64(schema::N_STEPS)?;
            let alive = seg.alive_bitset();
            let max_doc = seg.max_doc();
            let mut scorer = weight.scorer(seg, 1.0)?;
            let mut doc = scorer.doc();
            while doc != TERMINATED {
                let r = row.values.get_val(doc) as DocId;
                let head =
                    doc.checked_sub(r).context("index corrupt: a step document before its log document")?;
                if alive.is_none_or(|a| a.is_alive(head)) {
                    out.insert(LogRef { split: self.split, segment: ord as u32, doc: head });
                }
                let next =
                    head.saturating_add(n_steps.values.get_val(head) as DocId).saturating_add(1).max(doc + 1);
                if next >= max_doc {
                    break;
                }
                doc = scorer.seek(next);
            }
        }
        Ok(out)
    }
}

/// A range of one segment's documents holding whole logs (it starts at a log document):
/// the unit a part's search runs in parallel.
struct Chunk {
    segment: u32,
    docs: std::ops::Range<DocId>,
}

/// Documents per chunk, at least: below it, waking the thread pool costs more than a
/// chunk's search saves. `SDVSEARCH_SEARCH_CHUNK` sets another (the tests cut small
/// indexes into chunks of a log or two with 1).
const CHUNK_DOCS: usize = 25_000;

/// Documents of a typical log (25 s at 10 Hz): how a list of candidate logs is cut into
/// chunks, before their sizes are known.
const TYPICAL_LOG_DOCS: usize = 250;

fn chunk_docs() -> usize {
    static DOCS: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *DOCS.get_or_init(|| {
        std::env::var("SDVSEARCH_SEARCH_CHUNK").ok().and_then(|v| v.parse().ok()).unwrap_or(CHUNK_DOCS).max(1)
    })
}

/// Chunks for `docs` documents: enough for every thread to take several (the work per log
/// varies), none smaller than [`chunk_docs`].
fn chunk_count(docs: usize) -> usize {
    (docs / chunk_docs()).clamp(1, 4 * rayon::current_num_threads())
}

/// `f` on every chunk, in parallel when there are several.
fn run_chunks<C: Sync, T: Send>(chunks: &[C], f: impl Fn(&C) -> Result<T> + Sync) -> Result<Vec<T>> {
    use rayon::prelude::*;
    match chunks {
        [] => Ok(Vec::new()),
        [one] => Ok(vec![f(one)?]),
        many => many.par_iter().map(&f).collect(),
    }
}

/// What one chunk of a part's search found.
#[derive(Default)]
struct Found {
    hits: Vec<Hit>,
    near: Vec<(LogRef, f32)>,
    frames: u64,
    logs: u64,
}

/// Fast-field columns of the segment last read from, kept across logs of one search. A
/// search opens one per segment it reads ([`Part::readers`]: a column's open reads its
/// codec's block table, which grows with the segment) and each chunk clones it (the columns
/// are shared).
#[derive(Clone, Default)]
struct ColumnReader {
    /// (split, segment) of the columns held.
    segment: Option<(u32, u32)>,
    t_ms: Option<FastColumn<u64>>,
    n_steps: Option<FastColumn<u64>>,
    columns: Vec<FastColumn<u64>>,
    buf: Vec<u64>,
    /// The place columns of the attributes last asked for, and `pl_where`.
    place_attributes: Vec<Attribute>,
    place_columns: Vec<FastColumn<u64>>,
    place_where: Option<FastColumn<u64>>,
}

/// The places of a series' frames, read from the index's place columns on demand.
pub struct IndexPlaces<'a> {
    docs: Vec<DocId>,
    /// `pl_where`: each place's regions and kind.
    where_: Option<&'a FastColumn<u64>>,
    columns: &'a [FastColumn<u64>],
    attributes: &'a [Attribute],
    buf: std::cell::RefCell<Vec<u64>>,
}

impl PlaceSource for IndexPlaces<'_> {
    fn places(&self, i: usize, attributes: &[Attribute], out: &mut PlaceRows) {
        out.clear();
        let (Some(where_), Some(&doc)) = (self.where_, self.docs.get(i)) else { return };
        // Every place field has one value per place, so their values of a document share
        // one row range (checked against each column's length when opened).
        let rows = where_.index.value_row_ids(doc);
        let n = (rows.end - rows.start) as usize;
        if n == 0 {
            return;
        }
        let mut buf = self.buf.borrow_mut();
        buf.resize(n, 0);
        where_.values.get_range(u64::from(rows.start), &mut buf);
        for &w in buf.iter() {
            let (regions, kind) = schema::unpack_where(w);
            out.kinds.push(kind);
            out.regions.push(regions);
        }
        out.values.resize(n * attributes.len(), 0.0);
        let same = attributes == self.attributes;
        for (k, a) in attributes.iter().enumerate() {
            let j = if same {
                k
            } else {
                match self.attributes.iter().position(|x| x == a) {
                    Some(j) => j,
                    None => continue,
                }
            };
            let col = &self.columns[j];
            if col.values.num_vals() < rows.end {
                // A column short of places (a corrupt segment): its values read as 0.
                continue;
            }
            col.values.get_range(u64::from(rows.start), &mut buf);
            let c = Column::Score(*a, crate::labels::Region::Full);
            for (p, &q) in buf.iter().enumerate() {
                out.values[p * attributes.len() + k] = schema::dequantize(c, q);
            }
        }
    }
}

impl ColumnReader {
    fn open(&mut self, seg: &SegmentReader, ord: (u32, u32), columns: &[Column]) -> Result<()> {
        if self.segment == Some(ord) {
            return Ok(());
        }
        let ff = seg.fast_fields();
        self.t_ms = Some(ff.u64(schema::T_MS)?);
        self.n_steps = Some(ff.u64(schema::N_STEPS)?);
        self.columns =
            columns.iter().map(|&c| ff.u64(&schema::field_name(c))).collect::<tantivy::Result<_>>()?;
        self.place_where = Some(ff.u64(schema::PLACE_WHERE)?);
        self.place_columns.clear();
        self.place_attributes.clear();
        self.segment = Some(ord);
        Ok(())
    }

    /// Opens the place columns of `attributes` (in the segment opened last).
    fn open_places(&mut self, seg: &SegmentReader, attributes: &[Attribute]) -> Result<()> {
        if self.place_attributes == attributes {
            return Ok(());
        }
        let ff = seg.fast_fields();
        self.place_columns = attributes
            .iter()
            .map(|&a| ff.u64(&schema::place_field_name(a)))
            .collect::<tantivy::Result<_>>()?;
        self.place_attributes = attributes.to_vec();
        Ok(())
    }

    /// The places of a whole log's series (read by [`ColumnReader::read`]).
    fn places(&self, series: &LogSeries, log: LogRef) -> IndexPlaces<'_> {
        let first = log.doc + 1;
        IndexPlaces {
            docs: (0..series.len() as DocId).map(|i| first + i).collect(),
            where_: self.place_where.as_ref(),
            columns: &self.place_columns,
            attributes: &self.place_attributes,
            buf: Default::default(),
        }
    }

    /// The places of some step documents.
    fn frame_places(&self, docs: &[DocId]) -> IndexPlaces<'_> {
        IndexPlaces {
            docs: docs.to_vec(),
            where_: self.place_where.as_ref(),
            columns: &self.place_columns,
            attributes: &self.place_attributes,
            buf: Default::default(),
        }
    }

    /// Reads the plan's columns over one log and opens its place columns: the series and
    /// what [`ColumnReader::places`] reads places from.
    fn read_plan(&mut self, s: &Part, log: LogRef, plan: &Plan) -> Result<LogSeries> {
        let series = self.read(s, log, &plan.columns)?;
        self.open_places(s.searcher.segment_reader(log.segment), &plan.place_attributes)?;
        Ok(series)
    }

    fn read(&mut self, s: &Part, log: LogRef, columns: &[Column]) -> Result<LogSeries> {
        let seg = s.searcher.segment_reader(log.segment);
        self.open(seg, (log.split, log.segment), columns)?;
        let n = self.n_steps.as_ref().expect("opened").values.get_val(log.doc) as usize;
        let start = u64::from(log.doc) + 1;
        if start as usize + n > seg.max_doc() as usize {
            bail!(
                "index corrupt: log document {} of segment {} claims {n} steps past the segment's end",
                log.doc,
                log.segment
            );
        }
        self.buf.resize(n, 0);
        let t_ms = self.t_ms.as_ref().expect("opened");
        let mut times = vec![0; n];
        t_ms.values.get_range(start, &mut times);
        let frame_ms = t_ms.values.get_val(log.doc);
        let mut values = Vec::with_capacity(columns.len());
        for (col, &c) in self.columns.iter().zip(columns) {
            col.values.get_range(start, &mut self.buf);
            values.push(self.buf.iter().map(|&q| schema::dequantize(c, q)).collect());
        }
        Ok(LogSeries::whole(times, frame_ms, values))
    }

    /// Some step documents of the log whose log document is `head` (in document order).
    fn read_frames(&mut self, head: DocId, docs: &[DocId], row: &FastColumn<u64>, plan: &Plan) -> LogSeries {
        let t_ms = self.t_ms.as_ref().expect("opened");
        let n = self.n_steps.as_ref().expect("opened").values.get_val(head);
        let frame_ms = t_ms.values.get_val(head);
        let mut series = LogSeries {
            times_ms: Vec::with_capacity(docs.len()),
            ends_ms: Vec::with_capacity(docs.len()),
            frames: Vec::with_capacity(docs.len()),
            values: Vec::with_capacity(plan.columns.len()),
        };
        for &d in docs {
            let r = row.values.get_val(d);
            let t = t_ms.values.get_val(d);
            series.times_ms.push(t);
            series.ends_ms.push(if r < n { t_ms.values.get_val(d + 1) } else { t + frame_ms });
            series.frames.push((r as u32).saturating_sub(1));
        }
        self.buf.resize(docs.len(), 0);
        for (col, &c) in self.columns.iter().zip(&plan.columns) {
            col.values.get_vals(docs, &mut self.buf);
            series.values.push(self.buf.iter().map(|&q| schema::dequantize(c, q)).collect());
        }
        series
    }
}

/// Every place field and the SDV's pose of one segment, opened once, to read places back
/// whole (hits' places, `index retag`).
struct StoredPlaces {
    geom: FastColumn<u64>,
    where_: FastColumn<u64>,
    track: FastColumn<u64>,
    /// The per-place attributes' columns.
    values: Vec<(Attribute, FastColumn<u64>)>,
    sdv_x: FastColumn<i64>,
    sdv_y: FastColumn<i64>,
    sdv_yaw: FastColumn<u64>,
}

impl StoredPlaces {
    fn open(seg: &SegmentReader) -> Result<StoredPlaces> {
        let ff = seg.fast_fields();
        let values = Attribute::ALL
            .iter()
            .filter(|&&a| crate::places::is_spatial(a))
            .map(|&a| Ok((a, ff.u64(&schema::place_field_name(a))?)))
            .collect::<tantivy::Result<_>>()?;
        Ok(StoredPlaces {
            geom: ff.u64(schema::PLACE_GEOM)?,
            where_: ff.u64(schema::PLACE_WHERE)?,
            track: ff.u64(schema::PLACE_TRACK)?,
            values,
            sdv_x: ff.i64(schema::SDV_X_CM)?,
            sdv_y: ff.i64(schema::SDV_Y_CM)?,
            sdv_yaw: ff.u64(schema::SDV_YAW_MDEG)?,
        })
    }

    /// The SDV's pose on a step document.
    fn sdv(&self, doc: DocId) -> crate::geom::Pose2 {
        let x = self.sdv_x.first(doc).unwrap_or(0) as f64 / 100.0;
        let y = self.sdv_y.first(doc).unwrap_or(0) as f64 / 100.0;
        let yaw = (self.sdv_yaw.first(doc).unwrap_or(0) as f64 / 1000.0).to_radians();
        crate::geom::Pose2 { x, y, yaw }
    }

    /// Every place of one step document, whole (every per-place attribute), placed in the
    /// map frame through the step's SDV pose.
    fn read(&self, doc: DocId, meta: &IndexedLog) -> Vec<crate::places::Place> {
        let sdv = self.sdv(doc);
        let geoms: Vec<u64> = self.geom.values_for_doc(doc).collect();
        let wheres: Vec<u64> = self.where_.values_for_doc(doc).collect();
        let tracks: Vec<u64> = self.track.values_for_doc(doc).collect();
        let mut values = vec![vec![0f32; Attribute::COUNT]; geoms.len()];
        for (a, col) in &self.values {
            let c = Column::Score(*a, crate::labels::Region::Full);
            for (p, q) in col.values_for_doc(doc).enumerate().take(geoms.len()) {
                values[p][a.index()] = schema::dequantize(c, q);
            }
        }
        geoms
            .iter()
            .zip(values)
            .enumerate()
            .map(|(p, (&g, values))| {
                let g = schema::unpack_geom(g, wheres.get(p).copied().unwrap_or(0));
                let map = sdv.apply(crate::geom::Point::new(g.x_m, g.y_m));
                let track_id = tracks
                    .get(p)
                    .and_then(|&t| t.checked_sub(1))
                    .and_then(|t| meta.tracks.get(t as usize))
                    .cloned();
                crate::places::Place {
                    kind: g.kind,
                    track_id,
                    regions: g.regions,
                    values,
                    x_m: g.x_m,
                    y_m: g.y_m,
                    map_x_m: map.x,
                    map_y_m: map.y,
                    length_m: g.length_m,
                    width_m: g.width_m,
                    yaw: g.yaw,
                }
            })
            .collect()
    }
}
