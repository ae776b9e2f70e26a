//! `sdvsearch index stats`: what an index holds and what it costs on disk.

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;

use anyhow::Result;
use serde::Serialize;

use super::build::indexed_logs;
use super::search::Searcher;

#[derive(Clone, Debug, Default, Serialize)]
pub struct IndexStats {
    pub generation: String,
    pub schema_version: u32,
    pub tagger: String,
    pub roots: Vec<String>,
    pub logs: u64,
    pub timesteps: u64,
    pub hours: f64,
    pub segments: usize,
    /// Published splits (`index publish`), beside the current generation.
    pub published_splits: usize,
    /// Logs per split (`train`, `val`, `test`, or empty).
    pub splits: BTreeMap<String, u64>,
    /// Logs per model that tagged them (the learned tagger's backbone hash; `-` for a
    /// tagger without one).
    pub models: BTreeMap<String, u64>,
    /// Logs without an HD map: their map tags and map regions are absent.
    pub logs_without_map: u64,
    pub networks: usize,
    /// Bytes of the generation directory and the published splits on disk.
    pub disk_bytes: u64,
    /// Fast-field bytes of the attribute x region score columns (and presence columns).
    pub score_bytes: u64,
    /// Fast-field bytes of the places (`pl_*`: geometry, track, per-place values) and the
    /// SDV's pose (`sdv_*`), what per-place composition reads.
    pub place_bytes: u64,
    /// Places stored (every timestep's).
    pub places: u64,
    /// Other fast fields (row, t_ms, n_steps).
    pub other_fast_bytes: u64,
    /// Term dictionaries and postings (log keys, `present` terms).
    pub terms_bytes: u64,
    /// Stored log documents.
    pub store_bytes: u64,
    /// Bytes of each fast field by name, and of `terms` (dictionaries), `postings` and
    /// `store`: where the index's size is.
    pub field_bytes: BTreeMap<String, u64>,
    pub score_bytes_per_timestep: f64,
    pub place_bytes_per_timestep: f64,
    pub places_per_timestep: f64,
    pub disk_bytes_per_timestep: f64,
}

fn dir_size(p: &Path) -> u64 {
    let Ok(entries) = fs::read_dir(p) else { return 0 };
    entries
        .flatten()
        .map(|e| match e.metadata() {
            Ok(m) if m.is_dir() => dir_size(&e.path()),
            Ok(m) => m.len(),
            Err(_) => 0,
        })
        .sum()
}

/// The index's figures, after [`super::verify`]ing its files.
pub fn index_stats(dir: &Path) -> Result<IndexStats> {
    super::verify(dir)?;
    let s = Searcher::open(dir)?;
    let m = s.manifest().clone();
    let mut logs = BTreeMap::new();
    for part in s.parts() {
        logs.extend(indexed_logs(part.tantivy(), s.fields())?);
    }
    let mut st = IndexStats {
        generation: m.generation.clone(),
        schema_version: m.schema_version,
        tagger: m.tagger.clone(),
        roots: m.roots.iter().map(|r| r.display().to_string()).collect(),
        logs: logs.len() as u64,
        timesteps: logs.values().map(|l| l.n_steps).sum(),
        hours: logs.values().map(|l| l.duration_ms as f64).sum::<f64>() / 3.6e6,
        segments: s.parts().iter().map(|p| p.tantivy().segment_readers().len()).sum(),
        published_splits: m.splits.len(),
        networks: logs.values().map(|l| &l.network).collect::<std::collections::BTreeSet<_>>().len(),
        disk_bytes: dir_size(&dir.join(&m.generation)) + dir_size(&dir.join(super::SPLITS_DIR)),
        ..Default::default()
    };
    for l in logs.values() {
        *st.splits.entry(l.split.clone()).or_default() += 1;
        *st.models.entry(l.model.clone().unwrap_or_else(|| "-".into())).or_default() += 1;
        st.logs_without_map += u64::from(!l.has_map);
    }
    for part in s.parts() {
        let searcher = part.tantivy();
        let usage = searcher.space_usage()?;
        for seg in usage.segments() {
            for f in seg.fast_fields().fields() {
                let bytes = f.total().get_bytes();
                let name = f.field_name();
                *st.field_bytes.entry(name.to_string()).or_default() += bytes;
                if name.starts_with("s_") || name.starts_with("p_") {
                    st.score_bytes += bytes;
                } else if name.starts_with("pl_") || name.starts_with("sdv_") {
                    st.place_bytes += bytes;
                } else {
                    st.other_fast_bytes += bytes;
                }
            }
            let (terms, postings) = (seg.termdict().total().get_bytes(), seg.postings().total().get_bytes());
            st.terms_bytes += terms + postings;
            let store = seg.store().total().get_bytes();
            st.store_bytes += store;
            for (what, bytes) in [("terms", terms), ("postings", postings), ("store", store)] {
                *st.field_bytes.entry(what.to_string()).or_default() += bytes;
            }
        }
        for seg in searcher.segment_readers() {
            let geom = seg.fast_fields().u64(super::schema::PLACE_WHERE)?;
            let alive = seg.alive_bitset();
            st.places += (0..seg.max_doc())
                .filter(|&d| alive.is_none_or(|a| a.is_alive(d)))
                .map(|d| u64::from(geom.index.value_row_ids(d).len() as u32))
                .sum::<u64>();
        }
    }
    let steps = st.timesteps.max(1) as f64;
    st.score_bytes_per_timestep = st.score_bytes as f64 / steps;
    st.place_bytes_per_timestep = st.place_bytes as f64 / steps;
    st.places_per_timestep = st.places as f64 / steps;
    st.disk_bytes_per_timestep = st.disk_bytes as f64 / steps;
    Ok(st)
}
