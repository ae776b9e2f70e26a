//! Scene-tagging quality in the paper's form (Segal et al., section 4, table 1): per
//! attribute and region, the F1 of discrete tags (pooled presence: a pooled score of at
//! least 0.5 on both sides) and the L1 error of densities (the sum-pooled count) and
//! speed (the max-pooled speed, over timesteps where the region has a vehicle).
//!
//! Ground truth is the track tagger on the log's ground-truth tracks, pooled the same way
//! ([`crate::pool::pool_log`]); the dataset-statistics row predicts the training split's
//! median for L1 and "always positive" for F1. Reads logs (IO). The choice of decision
//! thresholds is in `calibration`, the markdown tables in `markdown`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use serde::Serialize;

use crate::geom::{Point, Pose2};
use crate::labels::Region;
use crate::labels::{rule, vehicle_cell_threshold, Rule, TaggedFrame};
use crate::labels::{Attribute, AttributeKind, BevGrid};
use crate::log::read::{read_log, ReadOptions};
use crate::log::{HdMap, Log};
use crate::model::{AttributeCalibration, Calibration, Checkpoint};
use crate::pool::{pool_log, Column, FrameScores};
use crate::raster::RasterConfig;
use crate::regions::for_cells_in_polygon;
use crate::tagger::sigmoid;
use crate::tagger::{LearnedTagger, Tagger, TrackTagger};
use crate::train::dataset::training_times;

mod calibration;
mod markdown;

pub use calibration::{calibrate, VEHICLE_THRESHOLD_SCALES};
pub use markdown::{misses, paper_full, region_table, rows_table, TABLE_ATTRIBUTES};

/// A vehicle counts as in a region when the ground truth's pooled vehicle density there
/// is at least this (half a vehicle's box): where speed is scored.
pub const SPEED_PRESENCE: f32 = 0.5;

/// One model's (or baseline's) score on one attribute in one region.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Score {
    pub tp: u64,
    pub fp: u64,
    pub fn_: u64,
    pub tn: u64,
    pub l1_sum: f64,
    pub n: u64,
    /// Logs scored, and of them those where the ground truth calls the (discrete) tag
    /// positive at one timestep or more: how many logs a tag's F1 rests on.
    pub logs: u64,
    pub truth_logs: u64,
}

impl Score {
    /// F1 in percent (discrete) or mean L1 (densities, speed); `None` with no data.
    pub fn value(&self, kind: AttributeKind) -> Option<f64> {
        match kind {
            AttributeKind::Discrete => {
                let d = 2 * self.tp + self.fp + self.fn_;
                (d > 0).then(|| 100.0 * 2.0 * self.tp as f64 / d as f64)
            }
            _ => (self.n > 0).then(|| self.l1_sum / self.n as f64),
        }
    }

    /// Of a discrete tag's decisions, the percentages positive by the model and by the
    /// ground truth; `None` with no decision.
    pub fn positive_pcts(&self) -> Option<(f64, f64)> {
        let all = self.tp + self.fp + self.fn_ + self.tn;
        let pct = |k: u64| 100.0 * k as f64 / all as f64;
        (all > 0).then(|| (pct(self.tp + self.fp), pct(self.tp + self.fn_)))
    }

    fn add(&mut self, kind: AttributeKind, pred: f32, truth: f32) {
        match kind {
            AttributeKind::Discrete => match (pred >= 0.5, truth >= 0.5) {
                (true, true) => self.tp += 1,
                (true, false) => self.fp += 1,
                (false, true) => self.fn_ += 1,
                (false, false) => self.tn += 1,
            },
            _ => {
                self.l1_sum += f64::from((pred - truth).abs());
                self.n += 1;
            }
        }
    }
}

/// Scores by attribute and region.
pub type Table = BTreeMap<(Attribute, Region), Score>;

/// Adds one log's timesteps to `table`.
fn accumulate(table: &mut Table, attributes: &[Attribute], pred: &[FrameScores], truth: &[FrameScores]) {
    for &a in attributes {
        for &r in Region::ALL {
            let s = table.entry((a, r)).or_default();
            s.logs += 1;
            s.truth_logs += truth.iter().any(|t| t.get(Column::Score(a, r)) >= 0.5) as u64;
        }
    }
    for (p, t) in pred.iter().zip(truth) {
        for &a in attributes {
            for &r in Region::ALL {
                let (pv, tv) = (p.get(Column::Score(a, r)), t.get(Column::Score(a, r)));
                if a == Attribute::Speed
                    && t.get(Column::Score(Attribute::VehicleDensity, r)) < SPEED_PRESENCE
                {
                    continue;
                }
                table.entry((a, r)).or_default().add(a.kind(), pv, tv);
            }
        }
    }
}

/// The ground truth of a log at `times`, pooled: the actors with at least
/// `min_lidar_points` returns on them ([`TrackTagger::min_lidar_points`]; 0: every actor).
fn truth(
    log: &Log,
    raster: &RasterConfig,
    times: &[u64],
    min_lidar_points: usize,
) -> Result<Vec<FrameScores>> {
    Ok(pool_truth(log, raster, &truth_frames(log, raster, times, min_lidar_points)?))
}

/// The ground truth's grids of a log at `times` (see [`truth`]).
fn truth_frames(
    log: &Log,
    raster: &RasterConfig,
    times: &[u64],
    min_lidar_points: usize,
) -> Result<Vec<TaggedFrame>> {
    let tagger = TrackTagger { grid: raster.output, min_lidar_points, ..TrackTagger::default() };
    Ok(tagger.tag_at(log, times)?)
}

fn pool_truth(log: &Log, raster: &RasterConfig, frames: &[TaggedFrame]) -> Vec<FrameScores> {
    pool_log(&raster.output, frames, log.map.as_ref(), vehicle_cell_threshold(&raster.output))
}

/// The bands of distance from the SDV's origin (metres) of [`Evaluation::vehicles_by_range`].
pub const RANGE_BANDS_M: [f64; 6] = [0.0, 10.0, 20.0, 30.0, 50.0, f64::INFINITY];

/// Vehicle density summed over the frames, per band of [`RANGE_BANDS_M`] (by the distance
/// of each cell's centre).
fn vehicles_by_range(grid: &BevGrid, frames: &[TaggedFrame]) -> [f64; 5] {
    let mut out = [0f64; 5];
    let band: Vec<usize> = (0..grid.rows * grid.cols)
        .map(|i| {
            let p = grid.cell_center(i / grid.cols, i % grid.cols);
            let d = p.x.hypot(p.y);
            RANGE_BANDS_M.windows(2).position(|w| d >= w[0] && d < w[1]).unwrap_or(4)
        })
        .collect();
    for f in frames {
        if let Some(g) = f.grids.get(Attribute::VehicleDensity) {
            if g.data.len() == band.len() {
                for (v, &b) in g.data.iter().zip(&band) {
                    out[b] += f64::from(*v);
                }
            }
        }
    }
    out
}

/// The bands of the ground truth's speed (m/s) of [`Evaluation::speed_by_truth`].
pub const SPEED_BANDS_MPS: [f32; 7] = [0.0, 2.0, 5.0, 8.0, 11.0, 14.0, f32::INFINITY];

/// Speed's scored timesteps in one band of the ground truth's speed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct SpeedBand {
    pub n: u64,
    pub truth_sum: f64,
    pub model_sum: f64,
    pub l1_sum: f64,
}

/// Adds speed in region `full` where it is scored (the ground truth has at least
/// [`SPEED_PRESENCE`] vehicles there), by band of the ground truth's value: where the L1
/// comes from (a maximum over many noisy readings lands high in slow scenes; a model
/// that shrinks towards the typical speed reads fast vehicles low).
fn add_speed_by_truth(out: &mut [SpeedBand; 6], pred: &[FrameScores], truth: &[FrameScores]) {
    let full = |f: &FrameScores, a| f.get(Column::Score(a, Region::Full));
    for (p, t) in pred.iter().zip(truth) {
        if full(t, Attribute::VehicleDensity) < SPEED_PRESENCE {
            continue;
        }
        let (tv, pv) = (full(t, Attribute::Speed), full(p, Attribute::Speed));
        let b = SPEED_BANDS_MPS.windows(2).position(|w| tv >= w[0] && tv < w[1]).unwrap_or(5);
        let band = &mut out[b];
        band.n += 1;
        band.truth_sum += f64::from(tv);
        band.model_sum += f64::from(pv);
        band.l1_sum += f64::from((pv - tv).abs());
    }
}

/// Where a timestep's intersections lie against the edge of the grid
/// ([`Evaluation::map_tags_by_edge`]). The map tags count an intersection's arms, and the
/// network sees the map on its grid only: an intersection that the grid's edge cuts, or
/// that lies close to it, shows some of its arms.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum EdgeBand {
    /// No intersection has a cell on the grid.
    NoIntersection,
    /// Every intersection with a cell on the grid lies [`NEAR_EDGE_M`] or more inside it.
    Inside,
    /// Every one lies inside the grid, and one of them closer than [`NEAR_EDGE_M`] to its
    /// edge.
    NearEdge,
    /// One of them reaches past the grid's edge.
    Cut,
}

/// How close to the grid's edge an intersection counts as [`EdgeBand::NearEdge`]: about
/// the length of an arm's approach that shows which road it is.
pub const NEAR_EDGE_M: f64 = 10.0;

impl EdgeBand {
    pub const ALL: [EdgeBand; 4] =
        [EdgeBand::NoIntersection, EdgeBand::Inside, EdgeBand::NearEdge, EdgeBand::Cut];

    pub fn index(self) -> usize {
        self as usize
    }
}

/// The band of an SDV at `sdv` (map frame): by the intersection polygon with a cell centre
/// on `grid` whose vertex comes closest to (or furthest past) the grid's edge.
pub fn edge_band(grid: &BevGrid, sdv: Pose2, map: Option<&HdMap>) -> EdgeBand {
    let Some(map) = map else { return EdgeBand::NoIntersection };
    let to_local = sdv.inverse_transform();
    let (ahead, right) = (grid.ahead_m(), grid.right_m());
    // Signed distance of an SDV-frame point inside the grid's edge (negative outside).
    let inside = |p: Point| (p.x + grid.behind_m).min(ahead - p.x).min(grid.left_m - p.y).min(p.y + right);
    let mut nearest: Option<f64> = None;
    for ix in map.intersections.values() {
        let mut on_grid = false;
        for_cells_in_polygon(grid, sdv, &ix.polygon, |_, _| on_grid = true);
        if !on_grid {
            continue;
        }
        let d = ix.polygon.iter().map(|&p| inside(to_local(p))).fold(f64::INFINITY, f64::min);
        nearest = Some(nearest.map_or(d, |n: f64| n.min(d)));
    }
    match nearest {
        None => EdgeBand::NoIntersection,
        Some(d) if d < 0.0 => EdgeBand::Cut,
        Some(d) if d < NEAR_EDGE_M => EdgeBand::NearEdge,
        Some(_) => EdgeBand::Inside,
    }
}

/// The map tags, in the order of [`Evaluation::map_tags_by_edge`]'s scores.
pub const MAP_TAGS: [Attribute; 2] = [Attribute::ThreeWay, Attribute::FourWay];

/// Adds one log's timesteps to the map tags' scores in `full`, by the band of each.
fn add_map_tags_by_edge(
    out: &mut [[Score; 2]; 4],
    bands: &[EdgeBand],
    pred: &[FrameScores],
    truth: &[FrameScores],
) {
    for ((p, t), b) in pred.iter().zip(truth).zip(bands) {
        for (k, a) in MAP_TAGS.into_iter().enumerate() {
            let col = Column::Score(a, Region::Full);
            out[b.index()][k].add(AttributeKind::Discrete, p.get(col), t.get(col));
        }
    }
}

/// A log ready to score.
struct Scored {
    log: Log,
    /// The timesteps scored (every `stride`-th frame with a full sweep history).
    times: Vec<u64>,
    /// The ground truth's grids there.
    truth: Vec<TaggedFrame>,
}

/// A log and its ground truth at the scored timesteps, or why it cannot be scored.
fn scored_frames(
    path: &std::path::Path,
    read: &ReadOptions,
    raster: &RasterConfig,
    stride: usize,
    min_lidar_points: usize,
) -> std::result::Result<Scored, String> {
    let log = read_log(path, read).map_err(|e| e.to_string())?;
    let times = training_times(&log, raster, stride);
    match truth_frames(&log, raster, &times, min_lidar_points) {
        Ok(truth) if !truth.is_empty() => Ok(Scored { log, times, truth }),
        Ok(_) => Err("no frame with a full sweep history".into()),
        Err(e) => Err(format!("{e:#}")),
    }
}

/// The evaluation of several models on one set of logs.
#[derive(Debug, Default, Serialize)]
pub struct Evaluation {
    pub logs: usize,
    pub frames: usize,
    pub networks: Vec<String>,
    pub skipped: Vec<(PathBuf, String)>,
    /// By model label.
    #[serde(skip)]
    pub models: BTreeMap<String, Table>,
    /// Always-positive (F1) and training-median (L1) baseline.
    #[serde(skip)]
    pub statistics: Table,
    /// Vehicles and pedestrians on the tag grid, summed over the scored timesteps: in the
    /// ground truth (`[vehicles, pedestrians]`) and among every actor of the tracks.
    pub actors_in_truth: [f64; 2],
    pub actors_in_tracks: [f64; 2],
    /// Vehicles per band of distance from the SDV ([`RANGE_BANDS_M`]), summed over the
    /// scored timesteps: in the ground truth, and by model label.
    pub truth_vehicles_by_range: [f64; 5],
    pub vehicles_by_range: BTreeMap<String, [f64; 5]>,
    /// Speed in `full` by band of the ground truth's speed ([`SPEED_BANDS_MPS`]), by model
    /// label (models with the attribute).
    pub speed_by_truth: BTreeMap<String, [SpeedBand; 6]>,
    /// Scored timesteps per [`EdgeBand`] (in [`EdgeBand::ALL`] order)...
    pub frames_by_edge: [u64; 4],
    /// ...and the map tags' scores in `full` ([`MAP_TAGS`]) per band, by model label
    /// (models with both tags).
    #[serde(skip)]
    pub map_tags_by_edge: BTreeMap<String, [[Score; 2]; 4]>,
}

/// Evaluates every model on `logs` at every `stride`-th frame with a full sweep history.
/// `medians` are the dataset-statistics predictions ([`training_medians`]).
pub fn evaluate(
    logs: &[PathBuf],
    read: &ReadOptions,
    models: &[(String, &LearnedTagger)],
    medians: &BTreeMap<(Attribute, Region), f32>,
    stride: usize,
    min_lidar_points: usize,
    on_log: &dyn Fn(&std::path::Path),
) -> Result<Evaluation> {
    let raster = models.first().context("no model to evaluate")?.1.checkpoint.net.raster.clone();
    let mut ev = Evaluation::default();
    let mut networks = std::collections::BTreeSet::new();
    for path in logs {
        on_log(path);
        let Scored { log, times, truth: truth_grids } =
            match scored_frames(path, read, &raster, stride, min_lidar_points) {
                Ok(x) => x,
                Err(why) => {
                    ev.skipped.push((path.clone(), why));
                    continue;
                }
            };
        add_bands(&mut ev.truth_vehicles_by_range, &vehicles_by_range(&raster.output, &truth_grids));
        let gt = pool_truth(&log, &raster, &truth_grids);
        let bands: Vec<EdgeBand> =
            truth_grids.iter().map(|f| edge_band(&raster.output, f.sdv, log.map.as_ref())).collect();
        bands.iter().for_each(|b| ev.frames_by_edge[b.index()] += 1);
        for (label, tagger) in models {
            let frames =
                tagger.tag_at(&log, &times).with_context(|| format!("{}: model {label}", path.display()))?;
            add_bands(
                ev.vehicles_by_range.entry(label.clone()).or_default(),
                &vehicles_by_range(&raster.output, &frames),
            );
            let pred = pool_log(&raster.output, &frames, log.map.as_ref(), tagger.vehicle_threshold());
            if tagger.checkpoint.net.attributes().contains(&Attribute::Speed) {
                add_speed_by_truth(ev.speed_by_truth.entry(label.clone()).or_default(), &pred, &gt);
            }
            if MAP_TAGS.iter().all(|a| tagger.checkpoint.net.attributes().contains(a)) {
                add_map_tags_by_edge(
                    ev.map_tags_by_edge.entry(label.clone()).or_default(),
                    &bands,
                    &pred,
                    &gt,
                );
            }
            accumulate(
                ev.models.entry(label.clone()).or_default(),
                tagger.checkpoint.net.attributes(),
                &pred,
                &gt,
            );
        }
        // Dataset statistics: the training median everywhere, always positive.
        let stats: Vec<FrameScores> = gt
            .iter()
            .map(|f| {
                let mut values = f.values.clone();
                for &a in Attribute::ALL {
                    for &r in Region::ALL {
                        values[Column::Score(a, r).slot()] = match a.kind() {
                            AttributeKind::Discrete => 1.0,
                            _ => medians.get(&(a, r)).copied().unwrap_or(0.0),
                        };
                    }
                }
                FrameScores { time: f.time, values, places: Vec::new(), sdv: Default::default() }
            })
            .collect();
        accumulate(&mut ev.statistics, Attribute::ALL, &stats, &gt);
        let every = if min_lidar_points == 0 {
            None
        } else {
            Some(truth(&log, &raster, &times, 0).with_context(|| path.display().to_string())?)
        };
        for (k, a) in [Attribute::VehicleDensity, Attribute::PedestrianDensity].into_iter().enumerate() {
            let total = |frames: &[FrameScores]| -> f64 {
                frames.iter().map(|f| f64::from(f.get(Column::Score(a, Region::Full)))).sum()
            };
            let in_truth = total(&gt);
            ev.actors_in_truth[k] += in_truth;
            ev.actors_in_tracks[k] += every.as_deref().map_or(in_truth, total);
        }
        ev.logs += 1;
        ev.frames += gt.len();
        networks.insert(log.meta.network.clone());
    }
    ev.networks = networks.into_iter().collect();
    Ok(ev)
}

fn add_bands(acc: &mut [f64; 5], x: &[f64; 5]) {
    acc.iter_mut().zip(x).for_each(|(a, b)| *a += b);
}

/// Logs a job could not use, with why.
pub type Skipped = Vec<(PathBuf, String)>;

/// The training split's median pooled value per attribute and region (densities and
/// speed; speed over timesteps with a vehicle in the region), from ground truth only.
pub fn training_medians(
    logs: &[PathBuf],
    raster: &RasterConfig,
    stride: usize,
    min_lidar_points: usize,
) -> Result<BTreeMap<(Attribute, Region), f32>> {
    let mut values: BTreeMap<(Attribute, Region), Vec<f32>> = BTreeMap::new();
    // The observed actors need the sweeps; every actor does not.
    let read = TrackTagger { min_lidar_points, ..TrackTagger::default() }.read_options();
    for path in logs {
        let log = read_log(path, &read)?;
        // Without sweeps, `training_times` has no history to check: take the actor frames.
        let times: Vec<u64> = log.actors.iter().map(|f| f.time).step_by(stride.max(1)).collect();
        for f in truth(&log, raster, &times, min_lidar_points)? {
            for &a in Attribute::ALL {
                if a.kind() == AttributeKind::Discrete {
                    continue;
                }
                for &r in Region::ALL {
                    if a == Attribute::Speed
                        && f.get(Column::Score(Attribute::VehicleDensity, r)) < SPEED_PRESENCE
                    {
                        continue;
                    }
                    values.entry((a, r)).or_default().push(f.get(Column::Score(a, r)));
                }
            }
        }
    }
    Ok(values
        .into_iter()
        .map(|(k, mut v)| {
            v.sort_by(f32::total_cmp);
            (k, v[v.len() / 2])
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::calibration::{best_threshold, vehicle_threshold_choice};
    use super::*;

    /// Density at 5, 15 and 60 m ahead and 25 m to the left lands in its band.
    #[test]
    fn vehicles_are_counted_in_their_distance_band() {
        use crate::geom::Point;
        use crate::labels::AttributeGrids;
        let g = BevGrid::paper_output();
        let mut grid = g.zeros();
        for (x, y, v) in [(5.2, 0.3, 1.0), (15.0, 0.0, 0.5), (60.0, 0.0, 2.0), (0.0, 25.0, 0.25)] {
            let (r, c) = g.cell_at(Point::new(x, y)).unwrap();
            grid.data[r * g.cols + c] += v;
        }
        let frame = TaggedFrame {
            time: 0,
            sdv: Default::default(),
            grids: AttributeGrids { attributes: vec![Attribute::VehicleDensity], grids: vec![grid] },
            footprints: None,
        };
        let bands = vehicles_by_range(&g, &[frame.clone(), frame]);
        assert_eq!(bands, [2.0, 1.0, 0.5, 0.0, 4.0]);
    }

    /// An intersection well inside the grid, near its edge, across it, and off it.
    #[test]
    fn timesteps_are_banded_by_the_intersection_nearest_the_grid_edge() {
        use crate::geom::Point;
        use crate::log::map::Intersection;
        let g = BevGrid::paper_output();
        let square = |id: u64, cx: f64, cy: f64| Intersection {
            id,
            polygon: [(-10.0, -10.0), (10.0, -10.0), (10.0, 10.0), (-10.0, 10.0)]
                .iter()
                .map(|&(x, y)| Point::new(cx + x, cy + y))
                .collect(),
            arm_count: 4,
            has_traffic_light: false,
            lane_segment_ids: vec![],
        };
        let band = |squares: &[(f64, f64)], sdv: Pose2| {
            let mut map = HdMap::new("test");
            for (i, &(x, y)) in squares.iter().enumerate() {
                map.intersections.insert(i as u64, square(i as u64, x, y));
            }
            edge_band(&g, sdv, Some(&map))
        };
        let origin = Pose2 { x: 0.0, y: 0.0, yaw: 0.0 };
        // The grid reaches 70 m ahead and behind, 40 m to either side.
        assert_eq!(band(&[(30.0, 0.0)], origin), EdgeBand::Inside);
        assert_eq!(band(&[(55.0, 0.0)], origin), EdgeBand::NearEdge);
        assert_eq!(band(&[(0.0, -35.0)], origin), EdgeBand::Cut);
        assert_eq!(band(&[(30.0, 0.0), (-70.0, 0.0)], origin), EdgeBand::Cut);
        assert_eq!(band(&[(500.0, 0.0)], origin), EdgeBand::NoIntersection);
        assert_eq!(edge_band(&g, origin, None), EdgeBand::NoIntersection);
        // In the SDV's frame: 55 m to the north is 55 m ahead of an SDV heading north, and
        // past the left edge (40 m) of one heading east.
        let north = Pose2 { yaw: std::f64::consts::FRAC_PI_2, ..origin };
        assert_eq!(band(&[(0.0, 55.0)], north), EdgeBand::NearEdge);
        assert_eq!(band(&[(0.0, 55.0)], origin), EdgeBand::NoIntersection);
    }

    #[test]
    fn speed_is_split_by_the_true_speed_where_it_is_scored() {
        let frame = |vehicles: f32, speed: f32| {
            let mut values = vec![0f32; Column::COUNT];
            values[Column::Score(Attribute::VehicleDensity, Region::Full).slot()] = vehicles;
            values[Column::Score(Attribute::Speed, Region::Full).slot()] = speed;
            FrameScores { time: 0, values, places: Vec::new(), sdv: Default::default() }
        };
        // (truth vehicles, truth speed, model speed): a slow scene called fast, a fast one
        // called slow, a band edge, and a timestep without half a vehicle (not scored).
        let steps = [(3.0, 1.0, 4.0), (2.0, 1.5, 1.0), (1.0, 15.0, 12.0), (1.0, 5.0, 5.5), (0.2, 9.0, 0.0)];
        let truth: Vec<_> = steps.iter().map(|&(v, t, _)| frame(v, t)).collect();
        let pred: Vec<_> = steps.iter().map(|&(_, _, p)| frame(0.0, p)).collect();
        let mut bands = [SpeedBand::default(); 6];
        add_speed_by_truth(&mut bands, &pred, &truth);
        assert_eq!(bands.iter().map(|b| b.n).collect::<Vec<_>>(), [2, 0, 1, 0, 0, 1]);
        assert_eq!((bands[0].truth_sum, bands[0].model_sum, bands[0].l1_sum), (2.5, 5.0, 3.5));
        assert_eq!((bands[2].truth_sum, bands[2].l1_sum), (5.0, 0.5));
        assert_eq!((bands[5].model_sum, bands[5].l1_sum), (12.0, 3.0));
    }

    #[test]
    fn the_vehicle_threshold_is_chosen_by_the_original_vehicle_tags() {
        let cal = |f1: f64| AttributeCalibration { f1_after: f1, ..Default::default() };
        let at = |tags: &[(Attribute, f64)]| tags.iter().map(|&(a, f1)| (a, cal(f1))).collect();
        use Attribute::*;
        // The map tag and the causal (continual) tag would pick the first; the original
        // vehicle tags pick the second.
        let t = [
            at(&[(Stopped, 50.0), (Braking, 40.0), (FourWay, 99.0), (CausesBlocked, 90.0)]),
            at(&[(Stopped, 52.0), (Braking, 41.0), (FourWay, 10.0), (CausesBlocked, 10.0)]),
            at(&[(Stopped, 53.0), (Braking, 30.0), (FourWay, 99.0), (CausesBlocked, 90.0)]),
        ];
        assert_eq!(vehicle_threshold_choice(&t), 1);
        // Ties go to the higher threshold (the earlier entry).
        let tie = [at(&[(Stopped, 50.0)]), at(&[(Stopped, 50.0)])];
        assert_eq!(vehicle_threshold_choice(&tie), 0);
        // A checkpoint with only new attributes: they decide.
        let new = [at(&[(CausesBlocked, 20.0)]), at(&[(CausesBlocked, 30.0)])];
        assert_eq!(vehicle_threshold_choice(&new), 1);
    }

    #[test]
    fn scores_are_f1_for_tags_and_mean_l1_otherwise() {
        let mut s = Score::default();
        for (p, t) in [(0.9, 1.0), (0.9, 0.0), (0.1, 1.0), (0.8, 1.0), (0.1, 0.0)] {
            s.add(AttributeKind::Discrete, p, t);
        }
        // tp 2, fp 1, fn 1: F1 = 4 / 6.
        assert!((s.value(AttributeKind::Discrete).unwrap() - 66.666).abs() < 0.01);
        let mut l = Score::default();
        l.add(AttributeKind::Density, 3.0, 1.0);
        l.add(AttributeKind::Density, 1.0, 1.5);
        assert!((l.value(AttributeKind::Density).unwrap() - 1.25).abs() < 1e-9);
        assert_eq!(Score::default().value(AttributeKind::Discrete), None);
    }

    #[test]
    fn tables_count_the_logs_a_tag_is_on_in() {
        let frame = |time, parked: f32| {
            let mut values = vec![0.0; Column::COUNT];
            values[Column::Score(Attribute::Parked, Region::Full).slot()] = parked;
            FrameScores { time, values, places: Vec::new(), sdv: Default::default() }
        };
        let mut table = Table::new();
        // Three logs: the tag is on at one timestep of the first, at none of the others.
        let logs =
            [vec![frame(0, 0.0), frame(1, 1.0)], vec![frame(0, 0.0)], vec![frame(0, 0.2), frame(1, 0.4)]];
        for truth in &logs {
            let pred: Vec<FrameScores> = truth.iter().map(|f| frame(f.time, 1.0)).collect();
            accumulate(&mut table, &[Attribute::Parked], &pred, truth);
        }
        let s = table[&(Attribute::Parked, Region::Full)];
        assert_eq!((s.logs, s.truth_logs), (3, 1));
        assert_eq!((s.tp, s.fp, s.fn_, s.tn), (1, 4, 0, 0));
        assert_eq!(table[&(Attribute::Parked, Region::Front)].truth_logs, 0);
    }

    #[test]
    fn calibration_picks_the_threshold_with_the_best_f1() {
        // An underconfident tagger: positives score 0.2-0.3, negatives below 0.1.
        let d = [(0.3, true), (0.2, true), (0.25, true), (0.05, false), (0.08, false), (0.01, false)];
        let c = best_threshold(&d).unwrap();
        assert_eq!(c.f1_before, 0.0);
        assert_eq!(c.f1_after, 100.0);
        assert!(c.threshold > 0.08 && c.threshold <= 0.2, "{c:?}");
        assert!((sigmoid(c.logit_offset) - c.threshold).abs() < 1e-6);
        assert_eq!((c.positive_pct, c.truth_pct), (50.0, 50.0));
        assert!(!c.no_skill());
        // A tagger with no skill: its best threshold calls everything positive, which is
        // exactly the F1 of "always positive".
        let d = [(0.6, false), (0.7, true), (0.65, false), (0.6, true), (0.7, false), (0.62, false)];
        let c = best_threshold(&d).unwrap();
        assert_eq!(c.positive_pct, 100.0);
        assert!((c.truth_pct - 100.0 / 3.0).abs() < 1e-9);
        assert!((c.f1_after - c.f1_always_positive()).abs() < 1e-9, "{c:?}");
        assert!(c.no_skill());
        // Already right at 0.5: the offset stays 0 (ties go to 0.5).
        let d = [(0.9, true), (0.1, false)];
        assert_eq!(best_threshold(&d).unwrap().logit_offset, 0.0);
        assert!(best_threshold(&[(0.9, false)]).is_none());
    }
}
