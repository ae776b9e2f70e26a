//! Map matching: which lane a vehicle is on at each sample of its track.
//!
//! Candidates come from a bucket index over the travel lanes (vehicle and bus lanes);
//! the lane sequence of a whole track segment is the cheapest path through them
//! (Viterbi), so overlapping lanes inside intersections are told apart by where the
//! vehicle goes afterwards.

use std::cell::RefCell;
use std::collections::HashMap;

use crate::geom::{point_in_polygon, project_on_polyline, wrap_angle, Point, Projection};
use crate::log::map::{Id, Intersection, LaneSegment, LaneType, TurnDirection};
use crate::log::HdMap;

use super::LabelConfig;

/// Width assumed for lanes whose map width is missing or implausible.
const DEFAULT_LANE_WIDTH_M: f64 = 3.2;
/// Side of the square buckets of the lane index.
const BUCKET_M: f64 = 25.0;
/// Successor chains up to this many hops count as "the same chain" between two samples
/// (short internal lanes can be skipped within one 0.1 s step).
const MAX_CHAIN_HOPS: usize = 3;
/// Viterbi cost of entering or leaving the map (per transition).
const ON_OFF_MAP_COST: f64 = 1.0;
/// Viterbi cost of stepping back to a predecessor (jitter at a segment boundary).
const BACKWARD_COST: f64 = 0.5;
/// Heading difference that costs as much as a full half-width of lateral offset.
const HEADING_COST_SCALE_DEG: f64 = 30.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Side {
    Left,
    Right,
}

/// A lane with the quantities the rules need precomputed.
pub(crate) struct Lane<'a> {
    pub seg: &'a LaneSegment,
    pub length: f64,
    pub half_width: f64,
}

/// A candidate or matched lane at one sample.
#[derive(Clone, Copy, Debug)]
pub(crate) struct LaneMatch {
    /// Index into [`LaneIndex::lanes`].
    pub lane: usize,
    pub proj: Projection,
}

pub(crate) struct LaneIndex<'a> {
    pub lanes: Vec<Lane<'a>>,
    by_id: HashMap<Id, usize>,
    buckets: HashMap<(i64, i64), Vec<usize>>,
    transition_cache: RefCell<HashMap<(usize, usize), f64>>,
    intersections: Vec<(&'a Intersection, Point, Point)>,
}

fn bucket_of(p: Point) -> (i64, i64) {
    ((p.x / BUCKET_M).floor() as i64, (p.y / BUCKET_M).floor() as i64)
}

impl<'a> LaneIndex<'a> {
    pub fn new(map: &'a HdMap) -> LaneIndex<'a> {
        let mut lanes = Vec::new();
        let mut by_id = HashMap::new();
        let mut buckets: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
        for seg in map.lane_segments.values() {
            if seg.lane_type == LaneType::Bike || seg.centerline.len() < 2 {
                continue;
            }
            let width =
                if seg.width.is_finite() && seg.width > 1.0 { seg.width } else { DEFAULT_LANE_WIDTH_M };
            let idx = lanes.len();
            lanes.push(Lane {
                seg,
                length: crate::geom::polyline_length(&seg.centerline),
                half_width: width / 2.0,
            });
            by_id.insert(seg.id, idx);
            let Some((lo, hi)) = crate::geom::bounds(&seg.centerline) else { continue };
            if !(lo.x.is_finite() && lo.y.is_finite() && hi.x.is_finite() && hi.y.is_finite()) {
                continue;
            }
            let m = width / 2.0 + 5.0;
            let (b0, b1) =
                (bucket_of(Point::new(lo.x - m, lo.y - m)), bucket_of(Point::new(hi.x + m, hi.y + m)));
            for bx in b0.0..=b1.0 {
                for by in b0.1..=b1.1 {
                    buckets.entry((bx, by)).or_default().push(idx);
                }
            }
        }
        let intersections = map
            .intersections
            .values()
            .filter_map(|ix| crate::geom::bounds(&ix.polygon).map(|(lo, hi)| (ix, lo, hi)))
            .collect();
        LaneIndex { lanes, by_id, buckets, transition_cache: RefCell::new(HashMap::new()), intersections }
    }

    pub fn lane_by_id(&self, id: Id) -> Option<usize> {
        self.by_id.get(&id).copied()
    }

    /// The intersection whose polygon contains `p`.
    pub fn intersection_at(&self, p: Point) -> Option<&'a Intersection> {
        self.intersections
            .iter()
            .find(|(ix, lo, hi)| {
                p.x >= lo.x && p.x <= hi.x && p.y >= lo.y && p.y <= hi.y && point_in_polygon(p, &ix.polygon)
            })
            .map(|(ix, _, _)| *ix)
    }

    fn nearby(&self, p: Point) -> &[usize] {
        if !(p.x.is_finite() && p.y.is_finite()) {
            return &[];
        }
        self.buckets.get(&bucket_of(p)).map(Vec::as_slice).unwrap_or(&[])
    }

    /// Lanes that `p` with heading `yaw` may be on, with their emission cost.
    pub fn candidates(&self, p: Point, yaw: f64, cfg: &LabelConfig) -> Vec<(LaneMatch, f64)> {
        let max_dh = cfg.match_max_heading_diff_deg.to_radians();
        let mut out = Vec::new();
        for &i in self.nearby(p) {
            let lane = &self.lanes[i];
            let Some(proj) = project_on_polyline(p, &lane.seg.centerline) else { continue };
            if proj.distance > lane.half_width + cfg.match_max_extra_offset_m {
                continue;
            }
            let dh = wrap_angle(yaw - proj.heading).abs();
            if dh > max_dh {
                continue;
            }
            let cost = (proj.distance / lane.half_width).powi(2)
                + (dh / HEADING_COST_SCALE_DEG.to_radians()).powi(2);
            if !cost.is_finite() {
                continue;
            }
            out.push((LaneMatch { lane: i, proj }, cost));
        }
        out
    }

    /// The smallest distance from `p` to a travel-lane centerline, in half lane widths
    /// (heading-agnostic); infinity when no lane is near.
    pub fn min_normalized_offset(&self, p: Point) -> f64 {
        self.nearby(p)
            .iter()
            .filter_map(|&i| {
                let lane = &self.lanes[i];
                project_on_polyline(p, &lane.seg.centerline).map(|pr| pr.distance / lane.half_width)
            })
            .fold(f64::INFINITY, f64::min)
    }

    fn successors(&self, a: usize) -> impl Iterator<Item = usize> + '_ {
        self.lanes[a].seg.successors.iter().filter_map(|id| self.lane_by_id(*id))
    }

    fn predecessors(&self, a: usize) -> impl Iterator<Item = usize> + '_ {
        self.lanes[a].seg.predecessors.iter().filter_map(|id| self.lane_by_id(*id))
    }

    /// The successor lanes of `a` that are travel lanes.
    pub fn successor_lanes(&self, a: usize) -> Vec<usize> {
        self.successors(a).collect()
    }

    /// Hops from `a` forward to `b` along successors (0 when equal), up to `MAX_CHAIN_HOPS`.
    pub fn forward_hops(&self, a: usize, b: usize) -> Option<usize> {
        let mut frontier = vec![a];
        for hops in 0..=MAX_CHAIN_HOPS {
            if frontier.contains(&b) {
                return Some(hops);
            }
            let next: Vec<usize> = frontier.iter().flat_map(|&x| self.successors(x)).collect();
            if next.is_empty() {
                break;
            }
            frontier = next;
        }
        None
    }

    /// Whether `b` continues `a`'s chain in either direction (same lane, successor or
    /// predecessor chain).
    pub fn same_chain(&self, a: usize, b: usize) -> bool {
        self.forward_hops(a, b).is_some() || self.forward_hops(b, a).is_some()
    }

    fn neighbor(&self, a: usize, side: Side) -> Option<usize> {
        let seg = self.lanes[a].seg;
        let id = match side {
            Side::Left => seg.left_neighbor_id,
            Side::Right => seg.right_neighbor_id,
        }?;
        self.lane_by_id(id)
    }

    /// Whether `b` is the lane on `a`'s left or right: its direct neighbour, the neighbour
    /// of a successor or predecessor of `a`, or a lane continuing `a`'s neighbour.
    pub fn side_of(&self, a: usize, b: usize) -> Option<Side> {
        for side in [Side::Left, Side::Right] {
            if self.neighbor(a, side) == Some(b) {
                return Some(side);
            }
            let near = self.successors(a).chain(self.predecessors(a));
            if near.into_iter().any(|x| self.neighbor(x, side) == Some(b)) {
                return Some(side);
            }
            if let Some(n) = self.neighbor(a, side) {
                if self.successors(b).chain(self.predecessors(b)).any(|x| x == n) {
                    return Some(side);
                }
            }
        }
        None
    }

    fn transition_cost(&self, a: Option<usize>, b: Option<usize>, cfg: &LabelConfig) -> f64 {
        let (a, b) = match (a, b) {
            (None, None) => return 0.0,
            (Some(a), Some(b)) => (a, b),
            _ => return ON_OFF_MAP_COST,
        };
        if a == b {
            return 0.0;
        }
        if let Some(&c) = self.transition_cache.borrow().get(&(a, b)) {
            return c;
        }
        let c = if let Some(h) = self.forward_hops(a, b) {
            0.1 * h.saturating_sub(1) as f64
        } else if self.forward_hops(b, a).is_some() {
            BACKWARD_COST
        } else if self.side_of(a, b).is_some() {
            cfg.match_lane_change_cost
        } else {
            cfg.match_jump_cost
        };
        self.transition_cache.borrow_mut().insert((a, b), c);
        c
    }

    /// The most likely lane of each sample (`None`: off the travel lanes).
    pub fn match_track(&self, points: &[Point], yaws: &[f64], cfg: &LabelConfig) -> Vec<Option<LaneMatch>> {
        let n = points.len();
        if n == 0 || self.lanes.is_empty() {
            return vec![None; n];
        }
        // States per sample: candidates, then the off-map state last.
        let mut states: Vec<Vec<(Option<LaneMatch>, f64)>> = Vec::with_capacity(n);
        for i in 0..n {
            let mut s: Vec<(Option<LaneMatch>, f64)> =
                self.candidates(points[i], yaws[i], cfg).into_iter().map(|(m, c)| (Some(m), c)).collect();
            s.push((None, cfg.match_offroad_cost));
            states.push(s);
        }
        let mut cost: Vec<f64> = states[0].iter().map(|s| s.1).collect();
        let mut back: Vec<Vec<usize>> = vec![Vec::new(); n];
        for i in 1..n {
            let mut next = Vec::with_capacity(states[i].len());
            let mut bp = Vec::with_capacity(states[i].len());
            for (m, emit) in &states[i] {
                let mut best = (f64::INFINITY, 0);
                for (k, (pm, _)) in states[i - 1].iter().enumerate() {
                    let c = cost[k] + self.transition_cost(pm.map(|x| x.lane), m.map(|x| x.lane), cfg);
                    if c < best.0 {
                        best = (c, k);
                    }
                }
                next.push(best.0 + emit);
                bp.push(best.1);
            }
            cost = next;
            back[i] = bp;
        }
        let mut k = cost.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1)).map(|(k, _)| k).unwrap_or(0);
        let mut out = vec![None; n];
        for i in (0..n).rev() {
            out[i] = states[i][k].0;
            if i > 0 {
                k = back[i][k];
            }
        }
        out
    }

    /// The manoeuvre of a lane, when it is an intersection lane that turns.
    pub fn turn_of(&self, lane: usize) -> Option<Side> {
        let seg = self.lanes[lane].seg;
        if !seg.is_intersection {
            return None;
        }
        match seg.turn_direction {
            TurnDirection::Left => Some(Side::Left),
            TurnDirection::Right => Some(Side::Right),
            TurnDirection::Uturn => {
                // The side the lane curls to; counter-clockwise (left) when undecidable.
                let c = &seg.centerline;
                let total: f64 = c
                    .windows(3)
                    .map(|w| {
                        let (a, b) = (w[1] - w[0], w[2] - w[1]);
                        wrap_angle(b.y.atan2(b.x) - a.y.atan2(a.x))
                    })
                    .sum();
                Some(if total < 0.0 { Side::Right } else { Side::Left })
            }
            TurnDirection::Straight => None,
        }
    }
}
