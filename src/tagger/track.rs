//! The track tagger: V from actor tracks and the map, by the ground-truth rules.

use super::{TagError, Tagger};
use crate::labels::TaggedFrame;
use crate::labels::{label_log, observed_frame, rasterize_frame, sdv_pose, Attribute, BevGrid, LabelConfig};
use std::collections::HashMap;

use crate::geom::{Point, Pose2};
use crate::labels::grid::actor_footprint;
use crate::labels::Footprint;
use crate::log::{ActorState, ActorTags, Log, TagFrame};

/// Tags from `/ground_truth/actors` (or any tracks in that form). The log's own
/// `/ground_truth/tags` are used when they cover every actor frame; otherwise the tags are
/// computed from the tracks with [`label_log`] (always from every actor, so that an
/// actor's interactions with hidden ones are kept).
pub struct TrackTagger {
    pub grid: BevGrid,
    pub labels: LabelConfig,
    /// 0: every actor of the tracks goes into the grids. `n > 0`: only the actors with at
    /// least `n` LiDAR returns on them in the frame's newest sweep
    /// ([`crate::labels::observed`]): what a sensor can be held to. A simulator's tracks
    /// list every vehicle, also those hidden behind buildings and queues of others; the
    /// learned tagger is trained and evaluated on the observed ones.
    pub min_lidar_points: usize,
}

impl Default for TrackTagger {
    fn default() -> TrackTagger {
        TrackTagger { grid: BevGrid::paper_output(), labels: LabelConfig::default(), min_lidar_points: 0 }
    }
}

impl Tagger for TrackTagger {
    fn name(&self) -> &str {
        if self.min_lidar_points == 0 {
            "track"
        } else {
            "track-observed"
        }
    }

    fn attributes(&self) -> &[Attribute] {
        Attribute::ALL
    }

    fn needs_lidar(&self) -> bool {
        self.min_lidar_points > 0
    }

    fn grid(&self) -> BevGrid {
        self.grid
    }

    fn tag(&self, log: &Log) -> Result<Vec<TaggedFrame>, TagError> {
        self.tag_where(log, |_| true)
    }

    fn tag_batches(
        &self,
        log: &Log,
        _keep_embeddings: bool,
        sink: &mut dyn FnMut(Vec<TaggedFrame>),
    ) -> Result<Option<Vec<u8>>, TagError> {
        let mut batch = Vec::with_capacity(super::FRAMES_PER_BATCH);
        self.tag_each(log, |_| true, &mut |frame| {
            batch.push(frame);
            if batch.len() == super::FRAMES_PER_BATCH {
                sink(std::mem::take(&mut batch));
            }
        })?;
        if !batch.is_empty() {
            sink(batch);
        }
        Ok(None)
    }
}

impl TrackTagger {
    /// Tags only the actor frames nearest each of `times` (ns), for jobs that look at a few
    /// moments (pictures, reports). The tags are the same as [`Tagger::tag`]'s.
    pub fn tag_at(&self, log: &Log, times: &[crate::log::Nanos]) -> Result<Vec<TaggedFrame>, TagError> {
        let mut keep = vec![false; log.actors.len()];
        for &t in times {
            if let Some((i, _)) = log.actors.iter().enumerate().min_by_key(|(_, f)| f.time.abs_diff(t)) {
                keep[i] = true;
            }
        }
        self.tag_where(log, |i| keep[i])
    }

    fn tag_where(&self, log: &Log, keep: impl Fn(usize) -> bool) -> Result<Vec<TaggedFrame>, TagError> {
        let mut out = Vec::new();
        self.tag_each(log, keep, &mut |frame| out.push(frame))?;
        Ok(out)
    }

    /// Tags the actor frames `keep` selects, handing each to `emit` in time order.
    fn tag_each(
        &self,
        log: &Log,
        keep: impl Fn(usize) -> bool,
        emit: &mut dyn FnMut(TaggedFrame),
    ) -> Result<(), TagError> {
        if log.actors.is_empty() {
            return Err(TagError::Unusable {
                log_id: log.meta.log_id.clone(),
                what: "the track tagger needs /ground_truth/actors and the log has none".to_string(),
            });
        }
        let own_tags = log.tags.len() == log.actors.len()
            && log.tags.iter().zip(&log.actors).all(|(t, f)| t.timestamp_ns == f.time);
        let computed;
        let tags = if own_tags {
            &log.tags
        } else {
            computed = label_log(
                &log.actors,
                log.map.as_ref().unwrap_or(&crate::log::HdMap::new("none")),
                &self.labels,
            );
            &computed
        };
        for (i, (frame, tag)) in log.actors.iter().zip(tags).enumerate() {
            if !keep(i) {
                continue;
            }
            // The SDV's pose: its own track if it is listed, else the log's ego pose.
            let sdv = sdv_pose(frame).or_else(|| log.ego_pose_at(frame.time).map(|p| p.to_pose2()));
            let Some(sdv) = sdv else {
                return Err(TagError::Unusable {
                    log_id: log.meta.log_id.clone(),
                    what: format!("no SDV pose at {} ns (no is_sdv actor and no /tf)", frame.time),
                });
            };
            let observed;
            let actors = if self.min_lidar_points > 0 {
                observed = observed_frame(log, frame, self.min_lidar_points);
                &observed.actors
            } else {
                &frame.actors
            };
            let grids = rasterize_frame(&self.grid, sdv, actors, tag, log.map.as_ref(), Attribute::ALL);
            let footprints = Some(footprints(&self.grid, sdv, actors, tag));
            emit(TaggedFrame { time: frame.time, sdv, grids, footprints });
        }
        Ok(())
    }
}

/// The vehicles of one frame as places: each actor with a vehicle density tag, its box's
/// painted cells and its tags (as [`rasterize_frame`] paints them).
fn footprints(grid: &BevGrid, sdv: Pose2, actors: &[ActorState], tags: &TagFrame) -> Vec<Footprint> {
    let by_id: HashMap<&str, &ActorTags> = tags.actors.iter().map(|t| (t.track_id.as_str(), t)).collect();
    actors
        .iter()
        .filter_map(|actor| {
            let t = by_id.get(actor.track_id.as_str())?;
            if t.tags.get(Attribute::VehicleDensity.name()).is_none_or(|&d| d <= 0.0) {
                return None;
            }
            let values = Attribute::ALL
                .iter()
                .map(|a| t.tags.get(a.name()).copied().filter(|v| v.is_finite()).unwrap_or(0.0))
                .collect();
            Some(Footprint {
                track_id: actor.track_id.clone(),
                cells: actor_footprint(grid, sdv, actor),
                centre: sdv.inverse_apply(Point::new(actor.x, actor.y)),
                length_m: actor.size[0],
                width_m: actor.size[1],
                yaw: crate::geom::wrap_angle(actor.yaw - sdv.yaw),
                values,
            })
        })
        .collect()
}
