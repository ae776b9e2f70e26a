//! The ground-truth rules: per-actor, per-frame tag values from tracks and the map.
//!
//! Processing order: frames are sorted by timestamp; each track is cut into segments at
//! gaps; per segment the speed and acceleration are smoothed with local linear fits
//! and vehicles are map-matched (Viterbi over lane candidates); then the action rules
//! run per segment, and the interaction rules per frame, across actors. The rules
//! themselves are stated in `docs/ATTRIBUTES.md`.

use std::collections::{BTreeMap, HashMap, HashSet};

use crate::geom::{wrap_angle, Point, Pose2};
use crate::log::{ActorClass, ActorFrame, ActorState, ActorTags, HdMap, TagFrame};

use super::lanes::{LaneIndex, LaneMatch, Side};
use super::{Attribute, LabelConfig};

/// Lead vehicles are assumed no longer than this when bounding the search distance.
const MAX_LEAD_HALF_LENGTH_M: f64 = 10.0;
/// The heading-change turn rule needs the vehicle to travel at least this within its window
/// (a stationary box's yaw can flip).
const TURN_MIN_TRAVEL_M: f64 = 2.0;
/// Corridors follow at most this many lane segments.
const MAX_CORRIDOR_LANES: usize = 64;

/// One contiguous piece of one track.
struct Segment {
    class: ActorClass,
    is_sdv: bool,
    /// (frame index in the input, actor index in that frame), in time order.
    refs: Vec<(usize, usize)>,
    t: Vec<f64>,
}

/// What the rules need per segment sample.
struct Track<'f> {
    seg: Segment,
    states: Vec<&'f ActorState>,
    pos: Vec<Point>,
    speed: Vec<f64>,
    accel: Vec<f64>,
    lanes: Vec<Option<LaneMatch>>,
    values: Vec<[f32; Attribute::COUNT]>,
}

impl Track<'_> {
    fn get(&self, k: usize, a: Attribute) -> bool {
        self.values[k][a.index()] > 0.5
    }

    fn set(&mut self, k: usize, a: Attribute, v: bool) {
        self.values[k][a.index()] = if v { 1.0 } else { 0.0 };
    }
}

/// Computes ground-truth tags for every actor of every frame.
///
/// The result has one [`TagFrame`] per input frame, in input order, with one
/// [`ActorTags`] per actor in the frame's actor order. Each actor carries exactly the
/// attributes that apply to its class ([`Attribute::applies_to`]), 0/1 for discrete
/// tags and m/s for `speed`; the SDV carries the vehicle tags except `vehicle_density`
/// unless [`LabelConfig::sdv_in_vehicle_density`] is set. Frames need not be sorted or
/// evenly spaced; tracks may start, stop and restart anywhere. Never panics.
pub fn label_log(frames: &[ActorFrame], map: &HdMap, cfg: &LabelConfig) -> Vec<TagFrame> {
    let index = LaneIndex::new(map);
    let segments = build_segments(frames, cfg);
    let mut tracks: Vec<Track> =
        segments.into_iter().map(|s| prepare_track(s, frames, &index, cfg)).collect();
    for track in &mut tracks {
        label_track(track, &index, cfg);
    }
    label_interactions(frames, &mut tracks, &index, cfg);

    // (frame, actor) -> (track, sample)
    let mut loc: Vec<Vec<Option<(usize, usize)>>> =
        frames.iter().map(|f| vec![None; f.actors.len()]).collect();
    for (ti, tr) in tracks.iter().enumerate() {
        for (k, &(f, a)) in tr.seg.refs.iter().enumerate() {
            loc[f][a] = Some((ti, k));
        }
    }
    frames
        .iter()
        .enumerate()
        .map(|(f, frame)| TagFrame {
            timestamp_ns: frame.time,
            actors: frame
                .actors
                .iter()
                .enumerate()
                .map(|(a, actor)| {
                    let mut tags = BTreeMap::new();
                    if let Some((ti, k)) = loc[f][a] {
                        let tr = &tracks[ti];
                        for &attr in Attribute::ALL {
                            if !attr.applies_to(tr.seg.class) {
                                continue;
                            }
                            if attr == Attribute::VehicleDensity
                                && tr.seg.is_sdv
                                && !cfg.sdv_in_vehicle_density
                            {
                                continue;
                            }
                            tags.insert(attr.name().to_string(), tr.values[k][attr.index()]);
                        }
                    }
                    ActorTags { track_id: actor.track_id.clone(), tags }
                })
                .collect(),
        })
        .collect()
}

fn build_segments(frames: &[ActorFrame], cfg: &LabelConfig) -> Vec<Segment> {
    let mut order: Vec<usize> = (0..frames.len()).collect();
    order.sort_by_key(|&i| frames[i].time);
    let t0 = order.first().map(|&i| frames[i].time).unwrap_or(0);
    let mut segments: Vec<Segment> = Vec::new();
    let mut open: HashMap<&str, usize> = HashMap::new();
    for &f in &order {
        let t = (frames[f].time - t0) as f64 * 1e-9;
        for (a, actor) in frames[f].actors.iter().enumerate() {
            let cont = open.get(actor.track_id.as_str()).copied().filter(|&s| {
                let seg = &segments[s];
                let (last_f, _) = seg.refs[seg.refs.len() - 1];
                let last_t = seg.t[seg.t.len() - 1];
                last_f != f && t - last_t <= cfg.track_max_gap_s && seg.class == actor.class
            });
            match cont {
                Some(s) => {
                    segments[s].refs.push((f, a));
                    segments[s].t.push(t);
                }
                None => {
                    let duplicate = open
                        .get(actor.track_id.as_str())
                        .is_some_and(|&s| segments[s].refs.last().is_some_and(|r| r.0 == f));
                    segments.push(Segment {
                        class: actor.class,
                        is_sdv: actor.is_sdv,
                        refs: vec![(f, a)],
                        t: vec![t],
                    });
                    // A second box with the same id in one frame gets its own one-sample
                    // segment and does not interrupt the track.
                    if !duplicate {
                        open.insert(actor.track_id.as_str(), segments.len() - 1);
                    }
                }
            }
        }
    }
    segments
}

/// Local linear least-squares fit of `y` against `t` within `±half` of each sample:
/// returns (value at t_i, slope). Unbiased for linear signals, also at the ends.
fn local_linear(t: &[f64], y: &[f64], before: f64, after: f64) -> Vec<(f64, f64)> {
    let n = t.len();
    let (mut lo, mut hi) = (0usize, 0usize);
    (0..n)
        .map(|i| {
            while lo < i && t[i] - t[lo] > before {
                lo += 1;
            }
            if hi < i + 1 {
                hi = i + 1;
            }
            while hi < n && t[hi] - t[i] <= after {
                hi += 1;
            }
            let m = (hi - lo) as f64;
            let mt = t[lo..hi].iter().sum::<f64>() / m;
            let my = y[lo..hi].iter().sum::<f64>() / m;
            let (mut stt, mut sty) = (0.0, 0.0);
            for j in lo..hi {
                stt += (t[j] - mt).powi(2);
                sty += (t[j] - mt) * (y[j] - my);
            }
            let slope = if stt > 1e-12 { sty / stt } else { 0.0 };
            (my + slope * (t[i] - mt), slope)
        })
        .collect()
}

fn prepare_track<'f>(
    seg: Segment,
    frames: &'f [ActorFrame],
    index: &LaneIndex,
    cfg: &LabelConfig,
) -> Track<'f> {
    let states: Vec<&ActorState> = seg.refs.iter().map(|&(f, a)| &frames[f].actors[a]).collect();
    let n = states.len();
    let pos: Vec<Point> = states.iter().map(|s| Point::new(s.x, s.y)).collect();
    let mut raw: Vec<f64> =
        states.iter().map(|s| s.speed()).map(|v| if v.is_finite() { v } else { 0.0 }).collect();
    let travel: f64 = pos.windows(2).map(|w| w[0].dist(w[1])).filter(|d| d.is_finite()).sum();
    if raw.iter().all(|&v| v == 0.0) && travel > cfg.velocity_fallback_min_travel_m {
        raw = (0..n)
            .map(|i| {
                let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
                let dt = seg.t[b] - seg.t[a];
                if dt > 0.0 {
                    pos[a].dist(pos[b]) / dt
                } else {
                    0.0
                }
            })
            .collect();
    }
    // A window of width `w` around each sample: trailing (`[t - w, t]`) when the labels are
    // causal, centred otherwise.
    let window = |w: f64| if cfg.causal { (w, 0.0) } else { (w / 2.0, w / 2.0) };
    let (before, after) = window(cfg.speed_window_s);
    let speed: Vec<f64> =
        local_linear(&seg.t, &raw, before, after).into_iter().map(|(v, _)| v.max(0.0)).collect();
    let (before, after) = window(cfg.accel_window_s);
    let accel: Vec<f64> = local_linear(&seg.t, &raw, before, after).into_iter().map(|(_, a)| a).collect();
    let lanes = if seg.class == ActorClass::Vehicle {
        let yaws: Vec<f64> = states.iter().map(|s| s.yaw).collect();
        index.match_track(&pos, &yaws, cfg)
    } else {
        vec![None; n]
    };
    Track { seg, states, pos, speed, accel, lanes, values: vec![[0.0; Attribute::COUNT]; n] }
}

/// Maximal runs of consecutive samples where `pred` holds, as inclusive index pairs.
fn runs(n: usize, pred: impl Fn(usize) -> bool) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for i in 0..n {
        match (pred(i), start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                out.push((s, i - 1));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s, n - 1));
    }
    out
}

/// Indices `[lo, hi)` of the samples within `±half` of sample `i`.
fn window(t: &[f64], i: usize, half: f64) -> (usize, usize) {
    let lo = t.partition_point(|&x| x < t[i] - half);
    let hi = t.partition_point(|&x| x <= t[i] + half);
    (lo.min(i), hi.max(i + 1))
}

fn label_track(tr: &mut Track, index: &LaneIndex, cfg: &LabelConfig) {
    let n = tr.states.len();
    let class = tr.seg.class;
    // Map topology and densities: every class.
    for k in 0..n {
        let arms = index.intersection_at(tr.pos[k]).map(|ix| ix.arm_count);
        let map_attr = arms.and_then(Attribute::for_arm_count);
        tr.set(k, Attribute::ThreeWay, map_attr == Some(Attribute::ThreeWay));
        tr.set(k, Attribute::FourWay, map_attr == Some(Attribute::FourWay));
        tr.set(k, Attribute::VehicleDensity, class == ActorClass::Vehicle);
        tr.set(k, Attribute::PedestrianDensity, class == ActorClass::Pedestrian);
        tr.values[k][Attribute::Speed.index()] = tr.speed[k] as f32;
    }
    if class != ActorClass::Vehicle {
        return;
    }
    let t = tr.seg.t.clone();

    // Parked / stopped.
    let stationary: Vec<bool> = tr.speed.iter().map(|&v| v < cfg.stationary_max_speed).collect();
    for (a, b) in runs(n, |i| stationary[i]) {
        let long_enough = (a == 0 && b == n - 1) || t[b] - t[a] >= cfg.parked_min_stationary_s;
        let m = (b - a + 1) as f64;
        let centre = Point::new(
            tr.pos[a..=b].iter().map(|p| p.x).sum::<f64>() / m,
            tr.pos[a..=b].iter().map(|p| p.y).sum::<f64>() / m,
        );
        let in_intersection = index.intersection_at(centre).is_some()
            || tr.lanes[a..=b].iter().flatten().any(|lm| index.lanes[lm.lane].seg.is_intersection);
        let off_lanes = index.min_normalized_offset(centre) >= cfg.parked_min_lane_offset_frac;
        let parked = long_enough && off_lanes && !in_intersection;
        for k in a..=b {
            tr.set(k, Attribute::Parked, parked);
            tr.set(k, Attribute::Stopped, !parked);
        }
    }

    // Braking.
    let braking = |k: usize| tr.accel[k] < -cfg.braking_decel && tr.speed[k] > cfg.braking_min_speed;
    let braking_runs = runs(n, braking);
    for (a, b) in braking_runs {
        if cfg.causal {
            // The run counts from the sample where it has lasted the minimum duration: a
            // frame cannot know whether a run that began just now will last.
            for k in a..=b {
                if t[k] - t[a] >= cfg.braking_min_duration_s {
                    tr.set(k, Attribute::Braking, true);
                }
            }
        } else if t[b] - t[a] >= cfg.braking_min_duration_s {
            for k in a..=b {
                tr.set(k, Attribute::Braking, true);
            }
        }
    }

    // Turns: on an intersection lane, that lane's turn direction; inside an intersection
    // polygon without an intersection-lane match, the heading change across the window.
    let mut yaw_u = Vec::with_capacity(n);
    for (k, s) in tr.states.iter().enumerate() {
        let y = if k == 0 { s.yaw } else { yaw_u[k - 1] + wrap_angle(s.yaw - tr.states[k - 1].yaw) };
        yaw_u.push(y);
    }
    let mut cum = vec![0.0; n];
    for k in 1..n {
        let d = tr.pos[k].dist(tr.pos[k - 1]);
        cum[k] = cum[k - 1] + if d.is_finite() { d } else { 0.0 };
    }
    for k in 0..n {
        let ix_lane = tr.lanes[k].filter(|lm| index.lanes[lm.lane].seg.is_intersection);
        let side = if let Some(lm) = ix_lane {
            index.turn_of(lm.lane)
        } else if index.intersection_at(tr.pos[k]).is_none() {
            None
        } else {
            let (lo, hi) = window(&t, k, cfg.turn_window_s / 2.0);
            let dyaw = yaw_u[hi - 1] - yaw_u[lo];
            let moved = cum[hi - 1] - cum[lo] >= TURN_MIN_TRAVEL_M;
            if moved && dyaw.abs() > cfg.turn_min_heading_change_deg.to_radians() {
                Some(if dyaw > 0.0 { Side::Left } else { Side::Right })
            } else {
                None
            }
        };
        tr.set(k, Attribute::LeftTurn, side == Some(Side::Left));
        tr.set(k, Attribute::RightTurn, side == Some(Side::Right));
    }

    // Lane changes: switches of the matched lane to a left/right neighbour.
    let lane_ids: Vec<Option<usize>> = tr.lanes.iter().map(|m| m.map(|m| m.lane)).collect();
    let lats: Vec<f64> =
        tr.lanes.iter().map(|m| m.map(|m| m.proj.lateral.abs()).unwrap_or(f64::INFINITY)).collect();
    let signed_lats: Vec<f64> = tr.lanes.iter().map(|m| m.map(|m| m.proj.lateral).unwrap_or(0.0)).collect();
    let lane_of = |k: usize| lane_ids[k];
    let lat = |k: usize| lats[k];
    // Lateral speed between samples k and k + 1 (on one lane).
    let lat_speed = |k: usize| {
        let dt = t[k + 1] - t[k];
        if dt > 0.0 {
            (signed_lats[k + 1] - signed_lats[k]).abs() / dt
        } else {
            f64::INFINITY
        }
    };
    let mut changes: Vec<(usize, usize, Side)> = Vec::new();
    for i in 1..n {
        let (Some(a), Some(b)) = (lane_of(i - 1), lane_of(i)) else { continue };
        if a == b || tr.speed[i] < cfg.lane_change_min_speed {
            continue;
        }
        let Some(side) = index.side_of(a, b) else { continue };
        let mut s = i - 1;
        while lat(s) > cfg.lane_change_settled_offset_m
            && s > 0
            && lane_of(s - 1) == Some(a)
            && lat_speed(s - 1) >= cfg.lane_change_min_lateral_speed
            && t[i] - t[s - 1] <= cfg.lane_change_max_half_s
        {
            s -= 1;
        }
        let mut e = i;
        while lat(e) > cfg.lane_change_settled_offset_m
            && e + 1 < n
            && lane_of(e + 1) == Some(b)
            && lat_speed(e) >= cfg.lane_change_min_lateral_speed
            && t[e + 1] - t[i] <= cfg.lane_change_max_half_s
        {
            e += 1;
        }
        changes.push((s, e, side));
    }
    for (s, e, side) in changes {
        let attr = match side {
            Side::Left => Attribute::LeftLaneChange,
            Side::Right => Attribute::RightLaneChange,
        };
        for k in s..=e {
            tr.set(k, attr, true);
        }
    }

    // Keeping lane.
    for k in 0..n {
        let busy = [
            Attribute::LeftTurn,
            Attribute::RightTurn,
            Attribute::LeftLaneChange,
            Attribute::RightLaneChange,
        ]
        .into_iter()
        .any(|a| tr.get(k, a));
        let keep = !busy && tr.speed[k] >= cfg.keep_lane_min_speed && lane_of(k).is_some() && {
            let (lo, hi) = window(&t, k, cfg.keep_lane_window_s);
            (lo..hi).all(|j| lane_of(j).is_some())
                && (lo + 1..hi).all(|j| match (lane_of(j - 1), lane_of(j)) {
                    (Some(a), Some(b)) => index.same_chain(a, b),
                    _ => false,
                })
        };
        tr.set(k, Attribute::KeepingLane, keep);
    }
}

/// The lanes ahead of a follower: (lane index, path distance from the follower's centre
/// to the lane's start).
fn corridor(tr: &Track, k: usize, index: &LaneIndex, lookahead: f64) -> Option<Vec<(usize, f64)>> {
    let m = tr.lanes[k]?;
    // Where the follower actually goes next decides between branches.
    let mut known_next: HashMap<usize, usize> = HashMap::new();
    let mut cur = m.lane;
    for lm in tr.lanes[k + 1..].iter() {
        let Some(lm) = lm else { break };
        if lm.lane == cur {
            continue;
        }
        if index.forward_hops(cur, lm.lane) != Some(1) {
            break;
        }
        known_next.insert(cur, lm.lane);
        cur = lm.lane;
    }
    let mut out = vec![(m.lane, -m.proj.arc_length)];
    let mut seen: HashSet<usize> = HashSet::from([m.lane]);
    let mut i = 0;
    while i < out.len() && out.len() < MAX_CORRIDOR_LANES {
        let (lane, start) = out[i];
        i += 1;
        let end = start + index.lanes[lane].length;
        if end >= lookahead {
            continue;
        }
        let next = match known_next.get(&lane) {
            Some(&n) => vec![n],
            None => index.successor_lanes(lane),
        };
        for nx in next {
            if seen.insert(nx) {
                out.push((nx, end));
            }
        }
    }
    Some(out)
}

/// The nearest vehicle ahead in a follower's path.
struct Lead {
    /// Bumper-to-bumper gap along the path.
    gap: f64,
    /// The lead's speed along the path direction.
    along_speed: f64,
    /// The lead's track and sample.
    track: usize,
    sample: usize,
}

fn find_lead(
    tracks: &[Track],
    members: &[(usize, usize)],
    follower: (usize, usize),
    index: &LaneIndex,
    cfg: &LabelConfig,
) -> Option<Lead> {
    let (ft, fk) = follower;
    let f = &tracks[ft];
    let fs = f.states[fk];
    let v = f.speed[fk];
    let reach = cfg.blocked_max_gap_m.max(cfg.braking_for_min_gap_m + cfg.braking_for_headway_s * v);
    let lookahead = fs.size[0] / 2.0 + reach + MAX_LEAD_HALF_LENGTH_M;
    let lanes = corridor(f, fk, index, lookahead);
    let pose = Pose2 { x: fs.x, y: fs.y, yaw: fs.yaw };
    let mut best: Option<(f64, Lead)> = None;
    for &(lt, lk) in members {
        if lt == ft {
            continue;
        }
        let l = &tracks[lt];
        let ls = l.states[lk];
        let p = l.pos[lk];
        let dist = p.dist(f.pos[fk]);
        if dist.is_nan() || dist > lookahead + MAX_LEAD_HALF_LENGTH_M {
            continue;
        }
        let (d, heading) = match &lanes {
            Some(lanes) => {
                let mut hit: Option<(f64, f64, f64)> = None; // (lateral distance, path distance, heading)
                for &(lane, start) in lanes {
                    let Some(pr) = crate::geom::project_on_polyline(p, &index.lanes[lane].seg.centerline)
                    else {
                        continue;
                    };
                    if pr.distance <= cfg.corridor_half_width_m
                        && hit.is_none_or(|h| {
                            pr.distance < h.0 - 1e-9
                                || (pr.distance <= h.0 + 1e-9 && start + pr.arc_length < h.1)
                        })
                    {
                        hit = Some((pr.distance, start + pr.arc_length, pr.heading));
                    }
                }
                match hit {
                    Some((_, d, h)) => (d, h),
                    None => continue,
                }
            }
            None => {
                let q = pose.inverse_apply(p);
                if q.y.abs() > cfg.corridor_half_width_m {
                    continue;
                }
                (q.x, fs.yaw)
            }
        };
        if d <= 0.0 {
            continue;
        }
        let gap = d - fs.size[0] / 2.0 - ls.size[0] / 2.0;
        let along_speed = l.speed[lk] * (ls.yaw - heading).cos();
        if best.as_ref().is_none_or(|b| d < b.0) {
            best = Some((d, Lead { gap, along_speed, track: lt, sample: lk }));
        }
    }
    best.map(|b| b.1)
}

fn label_interactions(frames: &[ActorFrame], tracks: &mut [Track], index: &LaneIndex, cfg: &LabelConfig) {
    // Vehicle samples present in each frame.
    let mut members: Vec<Vec<(usize, usize)>> = vec![Vec::new(); frames.len()];
    for (ti, tr) in tracks.iter().enumerate() {
        if tr.seg.class != ActorClass::Vehicle {
            continue;
        }
        for (k, &(f, _)) in tr.seg.refs.iter().enumerate() {
            members[f].push((ti, k));
        }
    }
    // (track, sample, attribute) to set once every follower is done.
    let mut marks: Vec<(usize, usize, Attribute)> = Vec::new();
    for frame_members in &members {
        for &(ft, fk) in frame_members {
            let f = &tracks[ft];
            let slow = f.speed[fk] < cfg.blocked_max_speed && !f.get(fk, Attribute::Parked);
            let braking = f.get(fk, Attribute::Braking);
            if !slow && !braking {
                continue;
            }
            let Some(lead) = find_lead(tracks, frame_members, (ft, fk), index, cfg) else { continue };
            let lead_speed = tracks[lead.track].speed[lead.sample];
            if slow && lead_speed < cfg.blocked_lead_max_speed && lead.gap <= cfg.blocked_max_gap_m {
                marks.push((ft, fk, Attribute::BlockedBy));
                marks.push((lead.track, lead.sample, Attribute::CausesBlocked));
                if f.seg.is_sdv {
                    marks.push((lead.track, lead.sample, Attribute::CausesSdvBlocked));
                }
            }
            let v = f.speed[fk];
            if braking
                && lead.gap <= cfg.braking_for_min_gap_m + cfg.braking_for_headway_s * v
                && lead.along_speed <= v + cfg.braking_for_closing_tolerance
            {
                marks.push((ft, fk, Attribute::BrakingFor));
                marks.push((lead.track, lead.sample, Attribute::CausesBraking));
                if f.seg.is_sdv {
                    marks.push((lead.track, lead.sample, Attribute::CausesSdvBraking));
                }
            }
        }
    }
    for (t, k, a) in marks {
        tracks[t].set(k, a, true);
    }
}
