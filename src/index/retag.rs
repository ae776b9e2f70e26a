//! `index retag`: scores new or retrained attributes from the stored embeddings of an
//! index built with `--keep-embeddings`, without reading a log or running the network.
//!
//! For each indexed log: its stored embeddings ([`crate::tagger::stored`]) give the
//! attribute's pooled scores per timestep and region; the log's other columns are read
//! back from the index; the log's documents are replaced in one batch (as `index build`
//! does), so a killed retag leaves every log either retagged or as it was. The checkpoint's
//! backbone must be the one the index (and each file) was built with. Vehicle tags are read
//! where the build flagged vehicles (its tagger's vehicle threshold, in each file's header),
//! so the new columns agree with the index's other vehicle tags; a checkpoint continued from
//! the one that built the index has the same threshold, and then retagging equals tagging.

use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use tantivy::IndexWriter;

use super::build::{embeddings_path, log_operations};
use super::{DirLock, Manifest, Searcher};
use crate::labels::Attribute;
use crate::labels::Region;
use crate::pool::Column;
use crate::tagger::stored::LogEmbeddings;

#[derive(Clone, Debug, Default)]
pub struct RetagReport {
    pub logs: u64,
    pub steps: u64,
    /// Logs left as they were, with why.
    pub failed: Vec<(PathBuf, String)>,
    /// Retagged logs whose embeddings flag vehicles at another vehicle threshold than the
    /// checkpoint's (it was recalibrated since the build), with the file's threshold: their
    /// new columns follow the index, not a full tagging with the checkpoint.
    pub other_vehicle_threshold: Vec<(PathBuf, f32)>,
    /// Seconds reading and decoding stored embeddings, scoring, and writing the index.
    pub read_s: f64,
    pub score_s: f64,
    pub write_s: f64,
    pub elapsed_s: f64,
}

/// An attribute to rescore: its row of A and its calibration offset, from a checkpoint.
#[derive(Clone, Debug)]
pub struct RetagAttribute {
    pub attribute: Attribute,
    pub row: Vec<f32>,
    pub logit_offset: f32,
}

/// Rescores `attributes` in every log of the index at `dir`, whose scores must come from
/// the backbone `backbone_id`; `vehicle_threshold` is the checkpoint's
/// ([`crate::tagger::Tagger::vehicle_threshold`]), compared with each file's.
pub fn retag(
    dir: &Path,
    backbone_id: &str,
    attributes: &[RetagAttribute],
    vehicle_threshold: f32,
    commit_every: usize,
) -> Result<RetagReport> {
    let started = Instant::now();
    let _lock = DirLock::acquire(dir)?;
    let mut manifest = Manifest::read(dir)?
        .with_context(|| format!("{}: no index here (run `sdvsearch index build`)", dir.display()))?;
    if manifest.map_tags == Some(crate::tagger::MapTags::Rule) {
        if let Some(a) =
            attributes.iter().map(|r| r.attribute).find(|a| a.group() == crate::labels::AttributeGroup::Map)
        {
            bail!(
                "{}: the index reads `{a}` off the map (--map-tags rule), not from embeddings; to score it \
                 with the network, run `sdvsearch index rebuild --index {} --map-tags learned`",
                dir.display(),
                dir.display()
            );
        }
    }
    if manifest.model.as_deref() != Some(backbone_id) {
        bail!(
            "{}: the index was built by the `{}` tagger{}; the checkpoint's backbone is {backbone_id}. Retagging \
             needs the embeddings of the same backbone: rebuild with `sdvsearch index rebuild --index {} \
             --checkpoint CKPT --keep-embeddings`",
            dir.display(),
            manifest.tagger,
            manifest.model.as_ref().map(|m| format!(" with backbone {m}")).unwrap_or_default(),
            dir.display()
        );
    }
    super::verify_generation(dir, &manifest)?;
    // Retagging rewrites logs in place; published splits are immutable, so they are
    // merged into one generation first.
    manifest = super::split::merge_locked(dir, manifest)?;
    let searcher = Searcher::open(dir)?;
    let (index, fields) = super::open_generation(dir, &manifest)?;
    let mut writer: IndexWriter = index
        .writer_with_num_threads(1, 64 << 20)
        .with_context(|| format!("{}: cannot open for writing", dir.display()))?;
    let mut report = RetagReport::default();
    let mut since_commit = 0;
    for log in searcher.log_refs()? {
        let meta = searcher.log(log)?;
        let t0 = Instant::now();
        let path = embeddings_path(dir, &meta.key);
        let stored = fs::read(&path)
            .map_err(|e| {
                let why = if e.kind() == std::io::ErrorKind::NotFound {
                    "no stored embeddings for this log: `index build --keep-embeddings` keeps them only for \
                     the logs it tags (new or changed ones); `index rebuild --keep-embeddings` keeps every \
                     log's"
                        .to_string()
                } else {
                    e.to_string()
                };
                anyhow::anyhow!("{}: {why}", path.display())
            })
            .and_then(|b| {
                LogEmbeddings::from_bytes(&b).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
            });
        let stored = match stored {
            Ok(s) if s.backbone_id != backbone_id => {
                report.failed.push((
                    meta.path.clone(),
                    format!("{}: from backbone {}", path.display(), s.backbone_id),
                ));
                continue;
            }
            Ok(s) if s.frames.len() as u64 != meta.n_steps => {
                report.failed.push((
                    meta.path.clone(),
                    format!(
                        "{}: {} frames, the index has {} timesteps",
                        path.display(),
                        s.frames.len(),
                        meta.n_steps
                    ),
                ));
                continue;
            }
            Ok(s) => {
                if (s.vehicle_threshold - vehicle_threshold).abs() > 1e-6 * vehicle_threshold.abs().max(1e-6)
                {
                    report.other_vehicle_threshold.push((meta.path.clone(), s.vehicle_threshold));
                }
                s
            }
            Err(e) => {
                report.failed.push((meta.path.clone(), format!("{e:#}")));
                continue;
            }
        };
        let mut frames = searcher.frame_scores(log)?;
        let times_ms: Vec<u64> = frames.iter().map(|f| (f.time - meta.start_ns) / 1_000_000).collect();
        report.read_s += t0.elapsed().as_secs_f64();
        let t0 = Instant::now();
        let mut failed = None;
        for RetagAttribute { attribute, row, logit_offset } in attributes {
            let scored = stored
                .score_attribute(*attribute, row, *logit_offset)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            for (k, (frame, scored)) in frames.iter_mut().zip(&scored).enumerate() {
                let (pooled, place_values) = (&scored.pooled, &scored.places);
                for (r, &region) in Region::ALL.iter().enumerate() {
                    frame.values[Column::Score(*attribute, region).slot()] = pooled[r];
                }
                if place_values.len() != frame.places.len() {
                    failed = Some(format!(
                        "{}: timestep {k} has {} places in the stored embeddings and {} in the index",
                        path.display(),
                        place_values.len(),
                        frame.places.len()
                    ));
                    break;
                }
                for (p, &v) in frame.places.iter_mut().zip(place_values) {
                    p.values[attribute.index()] = v;
                }
            }
        }
        if let Some(why) = failed {
            report.failed.push((meta.path.clone(), why));
            continue;
        }
        let n = frames.len();
        let scores = frames;
        report.score_s += t0.elapsed().as_secs_f64();
        let t0 = Instant::now();
        writer.run(log_operations(&fields, &meta, &times_ms, &scores)?)?;
        since_commit += 1;
        if since_commit >= commit_every.max(1) {
            writer.commit().with_context(|| format!("{}: commit failed", dir.display()))?;
            since_commit = 0;
        }
        report.write_s += t0.elapsed().as_secs_f64();
        report.logs += 1;
        report.steps += n as u64;
    }
    let t0 = Instant::now();
    writer.commit().with_context(|| format!("{}: commit failed", dir.display()))?;
    writer.wait_merging_threads()?;
    report.write_s += t0.elapsed().as_secs_f64();
    for RetagAttribute { attribute: a, .. } in attributes {
        if !manifest.attributes.iter().any(|x| x == a.name()) {
            manifest.attributes.push(a.name().to_string());
        }
    }
    manifest.write(dir)?;
    report.elapsed_s = started.elapsed().as_secs_f64();
    Ok(report)
}
