//! Ground-truth rules on small scripted scenes whose answers are known.
//!
//! The hand-made map has, far apart from each other:
//! * a straight two-lane eastbound road (`RIGHT` lane at y = 0, `LEFT` lane at y = 3.5,
//!   3.5 m wide, x from -100 to 400), kerb at y = -1.75;
//! * a 4-way intersection centred at (1000, 0) with an eastbound approach lane and three
//!   internal lanes (straight, left turn to the north, right turn to the south);
//! * a 3-way intersection at (2000, 0) and a 5-way one at (3000, 0).

use std::collections::BTreeMap;
use std::f64::consts::PI;

use sdvsearch::geom::Point;
use sdvsearch::labels::{label_log, Attribute, LabelConfig};
use sdvsearch::log::map::{Intersection, LaneSegment, LaneType, MarkType, TurnDirection};
use sdvsearch::log::{ActorClass, ActorFrame, ActorState, HdMap, TagFrame};

const W: f64 = 3.5;
const RIGHT: u64 = 1;
const LEFT: u64 = 2;
const W_IN: u64 = 10;
const STRAIGHT: u64 = 11;
const LEFT_TURN: u64 = 12;
const RIGHT_TURN: u64 = 13;
const E_OUT: u64 = 14;
const N_OUT: u64 = 15;
const S_OUT: u64 = 16;

fn offset(line: &[Point], d: f64) -> Vec<Point> {
    (0..line.len())
        .map(|i| {
            let (a, b) = if i + 1 < line.len() { (line[i], line[i + 1]) } else { (line[i - 1], line[i]) };
            let h = (b.y - a.y).atan2(b.x - a.x);
            Point::new(line[i].x - d * h.sin(), line[i].y + d * h.cos())
        })
        .collect()
}

fn lane(id: u64, centerline: Vec<Point>, turn: TurnDirection, ix: Option<u64>) -> LaneSegment {
    LaneSegment {
        id,
        is_intersection: ix.is_some(),
        lane_type: LaneType::Vehicle,
        left_lane_boundary: offset(&centerline, W / 2.0),
        right_lane_boundary: offset(&centerline, -W / 2.0),
        centerline,
        left_lane_mark_type: MarkType::DashedWhite,
        right_lane_mark_type: MarkType::SolidWhite,
        successors: vec![],
        predecessors: vec![],
        left_neighbor_id: None,
        right_neighbor_id: None,
        width: W,
        turn_direction: turn,
        speed_limit: 13.9,
        intersection_id: ix,
    }
}

fn arc(centre: Point, r: f64, from: f64, to: f64, n: usize) -> Vec<Point> {
    (0..=n)
        .map(|i| {
            let a = from + (to - from) * i as f64 / n as f64;
            Point::new(centre.x + r * a.cos(), centre.y + r * a.sin())
        })
        .collect()
}

fn square(cx: f64, cy: f64, half: f64) -> Vec<Point> {
    vec![
        Point::new(cx - half, cy - half),
        Point::new(cx + half, cy - half),
        Point::new(cx + half, cy + half),
        Point::new(cx - half, cy + half),
    ]
}

fn intersection(id: u64, cx: f64, arms: u32, lanes: Vec<u64>) -> Intersection {
    Intersection {
        id,
        polygon: square(cx, 0.0, 10.0),
        arm_count: arms,
        has_traffic_light: false,
        lane_segment_ids: lanes,
    }
}

fn link(map: &mut HdMap, from: u64, to: u64) {
    map.lane_segments.get_mut(&from).unwrap().successors.push(to);
    map.lane_segments.get_mut(&to).unwrap().predecessors.push(from);
}

fn test_map() -> HdMap {
    let mut map = HdMap::new("labels test");
    let straight = |y: f64| vec![Point::new(-100.0, y), Point::new(150.0, y), Point::new(400.0, y)];
    let mut r = lane(RIGHT, straight(0.0), TurnDirection::Straight, None);
    r.left_neighbor_id = Some(LEFT);
    let mut l = lane(LEFT, straight(W), TurnDirection::Straight, None);
    l.right_neighbor_id = Some(RIGHT);
    map.lane_segments.insert(RIGHT, r);
    map.lane_segments.insert(LEFT, l);

    // 4-way at (1000, 0), polygon [990, 1010] x [-10, 10]; eastbound traffic at y = -1.75.
    let y = -W / 2.0;
    let lanes = [
        lane(W_IN, vec![Point::new(890.0, y), Point::new(990.0, y)], TurnDirection::Straight, None),
        lane(STRAIGHT, vec![Point::new(990.0, y), Point::new(1010.0, y)], TurnDirection::Straight, Some(100)),
        // Left: centre (990, 10), from (990, -1.75) heading east to (1001.75, 10) heading north.
        lane(
            LEFT_TURN,
            arc(Point::new(990.0, 10.0), 10.0 - y, -PI / 2.0, 0.0, 12),
            TurnDirection::Left,
            Some(100),
        ),
        // Right: centre (990, -10), from (990, -1.75) heading east to (998.25, -10) heading south.
        lane(
            RIGHT_TURN,
            arc(Point::new(990.0, -10.0), 10.0 + y, PI / 2.0, 0.0, 12),
            TurnDirection::Right,
            Some(100),
        ),
        lane(E_OUT, vec![Point::new(1010.0, y), Point::new(1110.0, y)], TurnDirection::Straight, None),
        lane(
            N_OUT,
            vec![Point::new(1000.0 - y, 10.0), Point::new(1000.0 - y, 110.0)],
            TurnDirection::Straight,
            None,
        ),
        lane(
            S_OUT,
            vec![Point::new(1000.0 + y, -10.0), Point::new(1000.0 + y, -110.0)],
            TurnDirection::Straight,
            None,
        ),
    ];
    for l in lanes {
        map.lane_segments.insert(l.id, l);
    }
    for (a, b) in [
        (W_IN, STRAIGHT),
        (W_IN, LEFT_TURN),
        (W_IN, RIGHT_TURN),
        (STRAIGHT, E_OUT),
        (LEFT_TURN, N_OUT),
        (RIGHT_TURN, S_OUT),
    ] {
        link(&mut map, a, b);
    }
    map.intersections.insert(100, intersection(100, 1000.0, 4, vec![STRAIGHT, LEFT_TURN, RIGHT_TURN]));
    map.intersections.insert(200, intersection(200, 2000.0, 3, vec![]));
    map.intersections.insert(300, intersection(300, 3000.0, 5, vec![]));
    map.validate().expect("test map is consistent");
    map
}

/// Planar motion of one actor: position, yaw and velocity at time `t`, or `None` while
/// it is not visible.
type Motion = Box<dyn Fn(f64) -> Option<(f64, f64, f64, f64, f64)>>;

struct Actor {
    id: &'static str,
    class: ActorClass,
    is_sdv: bool,
    motion: Motion,
}

fn car(id: &'static str, motion: Motion) -> Actor {
    Actor { id, class: ActorClass::Vehicle, is_sdv: false, motion }
}

fn sdv(id: &'static str, motion: Motion) -> Actor {
    Actor { id, class: ActorClass::Vehicle, is_sdv: true, motion }
}

fn parked_at(x: f64, y: f64, yaw: f64) -> Motion {
    Box::new(move |_| Some((x, y, yaw, 0.0, 0.0)))
}

/// Along +x at height `y`, with speed given piecewise: `(from time, acceleration)` pairs
/// starting at `v0`.
fn along_x(x0: f64, y: f64, v0: f64, phases: Vec<(f64, f64)>) -> Motion {
    Box::new(move |t| {
        let (mut x, mut v, mut tt) = (x0, v0, 0.0);
        let mut acc = 0.0;
        let mut idx = 0;
        loop {
            let next = phases.get(idx).map(|p| p.0).unwrap_or(f64::INFINITY);
            let end = next.min(t);
            let dt = end - tt;
            x += v * dt + 0.5 * acc * dt * dt;
            v += acc * dt;
            tt = end;
            if t <= next {
                break;
            }
            acc = phases[idx].1;
            idx += 1;
        }
        Some((x, y, 0.0, v, 0.0))
    })
}

/// Along a polyline at constant speed, starting at arc length `s0`.
fn along_path(path: Vec<Point>, s0: f64, v: f64) -> Motion {
    Box::new(move |t| {
        let mut s = s0 + v * t;
        let last = path.len().saturating_sub(2);
        for (i, w) in path.windows(2).enumerate() {
            let len = w[0].dist(w[1]);
            if s <= len || i == last {
                let f = s / len;
                let h = (w[1].y - w[0].y).atan2(w[1].x - w[0].x);
                let p = Point::new(w[0].x + f * (w[1].x - w[0].x), w[0].y + f * (w[1].y - w[0].y));
                return Some((p.x, p.y, h, v * h.cos(), v * h.sin()));
            }
            s -= len;
        }
        None
    })
}

fn concat(map: &HdMap, lanes: &[u64]) -> Vec<Point> {
    let mut out: Vec<Point> = Vec::new();
    for id in lanes {
        for &p in &map.lane_segments[id].centerline {
            if out.last().is_none_or(|q| q.dist(p) > 1e-9) {
                out.push(p);
            }
        }
    }
    out
}

fn frames_at(actors: &[Actor], times: &[f64]) -> Vec<ActorFrame> {
    times
        .iter()
        .map(|&t| ActorFrame {
            time: 1_700_000_000_000_000_000 + (t * 1e9).round() as u64,
            actors: actors
                .iter()
                .filter_map(|a| {
                    let (x, y, yaw, vx, vy) = (a.motion)(t)?;
                    let size = match a.class {
                        ActorClass::Vehicle => [4.5, 1.9, 1.6],
                        ActorClass::Pedestrian => [0.6, 0.6, 1.8],
                        ActorClass::Cyclist => [1.8, 0.6, 1.7],
                    };
                    Some(ActorState {
                        track_id: a.id.to_string(),
                        class: a.class,
                        x,
                        y,
                        z: 0.8,
                        yaw,
                        size,
                        velocity: [vx, vy],
                        is_sdv: a.is_sdv,
                    })
                })
                .collect(),
        })
        .collect()
}

fn times(duration: f64) -> Vec<f64> {
    (0..=(duration * 10.0).round() as usize).map(|i| i as f64 * 0.1).collect()
}

/// Tag lookups by (track, time).
struct Tags {
    frames: Vec<TagFrame>,
    times: Vec<f64>,
}

impl Tags {
    fn new(actors: &[Actor], times: &[f64]) -> Tags {
        Tags::with_map(actors, times, &test_map())
    }

    fn with_map(actors: &[Actor], times: &[f64], map: &HdMap) -> Tags {
        let frames = frames_at(actors, times);
        let tags = label_log(&frames, map, &LabelConfig::default());
        assert_eq!(tags.len(), frames.len());
        for (f, t) in frames.iter().zip(&tags) {
            assert_eq!(f.time, t.timestamp_ns);
            assert_eq!(f.actors.len(), t.actors.len());
        }
        Tags { frames: tags, times: times.to_vec() }
    }

    fn all(&self, id: &str, t: f64) -> &BTreeMap<String, f32> {
        let i = self.times.iter().position(|&x| (x - t).abs() < 1e-6).expect("time sampled");
        &self.frames[i].actors.iter().find(|a| a.track_id == id).expect("actor present").tags
    }

    fn get(&self, id: &str, t: f64, a: Attribute) -> f32 {
        *self.all(id, t).get(a.name()).unwrap_or_else(|| panic!("{id} has no {a} at {t}"))
    }

    fn on(&self, id: &str, t: f64, a: Attribute) -> bool {
        self.get(id, t, a) > 0.5
    }

    /// The sampled times at which `a` holds.
    fn span(&self, id: &str, a: Attribute) -> Vec<f64> {
        self.times.iter().copied().filter(|&t| self.on(id, t, a)).collect()
    }
}

#[test]
fn braking_only_while_decelerating() {
    // 15 m/s, -3 m/s² from t = 3 s to t = 6 s (down to 6 m/s), then constant.
    let actors = vec![car("b", along_x(0.0, 0.0, 15.0, vec![(3.0, -3.0), (6.0, 0.0)]))];
    let ts = times(10.0);
    let tags = Tags::new(&actors, &ts);
    // Causal: from about 0.6 s after the deceleration starts (the trailing fit's slope
    // passes -1.5 m/s², then the run lasts its 0.2 s) to about 0.3 s after it stops.
    for &t in &ts {
        let braking = tags.on("b", t, Attribute::Braking);
        if (3.7..=6.0).contains(&t) {
            assert!(braking, "braking at {t}");
        }
        if !(3.0..=6.6).contains(&t) {
            assert!(!braking, "not braking at {t}");
        }
        assert!(!tags.on("b", t, Attribute::BrakingFor), "no lead to brake for at {t}");
        assert!(!tags.on("b", t, Attribute::Stopped));
        assert!(!tags.on("b", t, Attribute::Parked));
        assert!(tags.on("b", t, Attribute::KeepingLane), "keeping lane at {t}");
    }
    assert!((tags.get("b", 1.0, Attribute::Speed) - 15.0).abs() < 0.05);
    assert!((tags.get("b", 4.5, Attribute::Speed) - 10.5).abs() < 0.1);
    assert!((tags.get("b", 9.0, Attribute::Speed) - 6.0).abs() < 0.05);
}

#[test]
fn braking_uses_timestamps_not_frame_counts() {
    // Irregular sampling (dropped frames, jitter) around a -3 m/s² span.
    let ts: Vec<f64> = times(10.0)
        .into_iter()
        .enumerate()
        .filter(|(i, _)| i % 7 != 3)
        .map(|(i, t)| if i % 2 == 0 { t } else { t + 0.03 })
        .collect();
    let actors = vec![car("b", along_x(0.0, 0.0, 15.0, vec![(3.0, -3.0), (6.0, 0.0)]))];
    let tags = Tags::new(&actors, &ts);
    for &t in &ts {
        let braking = tags.on("b", t, Attribute::Braking);
        if (3.8..=5.9).contains(&t) {
            assert!(braking, "braking at {t}");
        }
        if !(3.0..=6.7).contains(&t) {
            assert!(!braking, "not braking at {t}");
        }
    }
}

#[test]
fn braking_and_speed_are_causal() {
    // The same braking car, its track cut at several times: a frame's braking and speed
    // never change when what comes after it is left out, and braking never starts before
    // the deceleration does.
    let actors = vec![car("b", along_x(0.0, 0.0, 15.0, vec![(3.0, -3.0), (6.0, 0.0)]))];
    let full = Tags::new(&actors, &times(10.0));
    for cut in [2.9, 3.2, 3.6, 5.0, 6.1] {
        let ts: Vec<f64> = times(10.0).into_iter().filter(|&t| t <= cut + 1e-9).collect();
        let part = Tags::new(&actors, &ts);
        for &t in &ts {
            for a in [Attribute::Braking, Attribute::Speed, Attribute::Stopped] {
                assert_eq!(
                    part.get("b", t, a),
                    full.get("b", t, a),
                    "{a} at {t} with the track cut at {cut}"
                );
            }
        }
    }
    let braking = full.span("b", Attribute::Braking);
    assert!(braking.first().is_some_and(|&t| t > 3.0), "braking from {braking:?}");
    assert!(braking.contains(&3.6) && braking.contains(&5.9), "braking at {braking:?}");
}

#[test]
fn parked_at_kerb_stopped_in_lane() {
    let actors = vec![
        // At the kerb for the whole log.
        car("kerb", parked_at(100.0, -3.2, 0.0)),
        // Waiting in the right lane for the whole log.
        car("lane", parked_at(150.0, 0.0, 0.0)),
        // At the kerb for 4 s, then driving off along the kerb: stopped, not parked.
        car("pickup", along_x(250.0, -3.2, 0.0, vec![(4.0, 2.0), (6.0, 0.0)])),
        // At the kerb, stationary for 12 s (>= 10 s) then leaving: parked while stationary.
        car("long", along_x(300.0, -3.2, 0.0, vec![(12.0, 2.0)])),
    ];
    let ts = times(15.0);
    let tags = Tags::new(&actors, &ts);
    for &t in &ts {
        assert!(tags.on("kerb", t, Attribute::Parked), "kerb parked at {t}");
        assert!(!tags.on("kerb", t, Attribute::Stopped));
        assert!(!tags.on("lane", t, Attribute::Parked), "lane not parked at {t}");
        assert!(tags.on("lane", t, Attribute::Stopped), "lane stopped at {t}");
        assert!(!tags.on("kerb", t, Attribute::KeepingLane));
        assert!(!tags.on("lane", t, Attribute::KeepingLane));
        assert_eq!(tags.get("kerb", t, Attribute::Speed), 0.0);
        // Nothing stopped ahead of either within the corridor.
        assert!(!tags.on("lane", t, Attribute::BlockedBy));
    }
    for t in [0.0, 2.0, 3.5] {
        assert!(tags.on("pickup", t, Attribute::Stopped), "pickup stopped at {t}");
        assert!(!tags.on("pickup", t, Attribute::Parked));
    }
    assert!(!tags.on("pickup", 8.0, Attribute::Stopped));
    for t in [0.0, 6.0, 11.5] {
        assert!(tags.on("long", t, Attribute::Parked), "long parked at {t}");
    }
    assert!(!tags.on("long", 14.0, Attribute::Parked));
}

#[test]
fn left_and_right_turns_through_the_four_way() {
    let map = test_map();
    let left = concat(&map, &[W_IN, LEFT_TURN, N_OUT]);
    let right = concat(&map, &[W_IN, RIGHT_TURN, S_OUT]);
    let straight = concat(&map, &[W_IN, STRAIGHT, E_OUT]);
    // All start 50 m before the intersection at 8 m/s and run 14 s (112 m).
    let actors = vec![
        car("l", along_path(left, 50.0, 8.0)),
        car("r", along_path(right, 50.0, 8.0)),
        car("s", along_path(straight, 50.0, 8.0)),
    ];
    let ts = times(14.0);
    let tags = Tags::with_map(&actors, &ts, &map);
    // In the intersection from ~6.25 s to ~8.5 s (left arc 18.5 m, right 13 m).
    for t in [7.0, 7.5] {
        assert!(tags.on("l", t, Attribute::LeftTurn), "left turn at {t}");
        assert!(!tags.on("l", t, Attribute::RightTurn));
        assert!(tags.on("r", t, Attribute::RightTurn), "right turn at {t}");
        assert!(!tags.on("r", t, Attribute::LeftTurn));
        assert!(!tags.on("l", t, Attribute::KeepingLane));
        for id in ["l", "r", "s"] {
            assert!(tags.on(id, t, Attribute::FourWay), "{id} in the 4-way at {t}");
            assert!(!tags.on(id, t, Attribute::ThreeWay));
        }
    }
    for id in ["l", "r", "s"] {
        for t in [1.0, 4.0, 12.0, 13.5] {
            assert!(!tags.on(id, t, Attribute::LeftTurn), "{id} no left turn at {t}");
            assert!(!tags.on(id, t, Attribute::RightTurn), "{id} no right turn at {t}");
            assert!(tags.on(id, t, Attribute::KeepingLane), "{id} keeping lane at {t}");
            assert!(!tags.on(id, t, Attribute::FourWay));
        }
    }
    assert!(tags.span("s", Attribute::LeftTurn).is_empty());
    assert!(tags.span("s", Attribute::RightTurn).is_empty());
    assert!(tags.on("s", 7.0, Attribute::KeepingLane), "straight through is keeping lane");
    for id in ["l", "r", "s"] {
        assert!(tags.span(id, Attribute::LeftLaneChange).is_empty());
        assert!(tags.span(id, Attribute::RightLaneChange).is_empty());
    }
}

#[test]
fn turn_by_heading_change_without_turn_lanes() {
    // The same left turn on a map whose internal lanes are missing: the heading rule
    // (> 45° within 6 s inside the intersection polygon) must find it.
    let full = test_map();
    let path = concat(&full, &[W_IN, LEFT_TURN, N_OUT]);
    let mut map = full.clone();
    for id in [STRAIGHT, LEFT_TURN, RIGHT_TURN] {
        map.lane_segments.remove(&id);
    }
    for l in map.lane_segments.values_mut() {
        l.successors.clear();
        l.predecessors.clear();
    }
    let actors = vec![car("l", along_path(path, 50.0, 8.0))];
    let ts = times(14.0);
    let tags = Tags::with_map(&actors, &ts, &map);
    assert!(tags.on("l", 7.2, Attribute::LeftTurn));
    assert!(tags.span("l", Attribute::RightTurn).is_empty());
    assert!(!tags.on("l", 2.0, Attribute::LeftTurn));
}

/// Lateral move of 3.5 m between t = 2 s and t = 6 s (cosine profile) at 15 m/s.
fn lane_change(x0: f64, y0: f64, dy: f64) -> Motion {
    Box::new(move |t| {
        let v = 15.0;
        let f = ((t - 2.0) / 4.0).clamp(0.0, 1.0);
        let y = y0 + dy * (1.0 - (PI * f).cos()) / 2.0;
        let vy = if (0.0..1.0).contains(&f) { dy * PI / 8.0 * (PI * f).sin() } else { 0.0 };
        Some((x0 + v * t, y, vy.atan2(v), v, vy))
    })
}

#[test]
fn left_and_right_lane_changes() {
    let actors = vec![car("to_left", lane_change(-80.0, 0.0, W)), car("to_right", lane_change(-60.0, W, -W))];
    let ts = times(10.0);
    let tags = Tags::new(&actors, &ts);
    for t in [3.0, 4.0, 5.0] {
        assert!(tags.on("to_left", t, Attribute::LeftLaneChange), "left change at {t}");
        assert!(tags.on("to_right", t, Attribute::RightLaneChange), "right change at {t}");
        assert!(!tags.on("to_left", t, Attribute::KeepingLane));
        assert!(!tags.on("to_right", t, Attribute::KeepingLane));
    }
    for t in [0.0, 1.5, 6.5, 9.0] {
        for id in ["to_left", "to_right"] {
            assert!(!tags.on(id, t, Attribute::LeftLaneChange), "{id} no left change at {t}");
            assert!(!tags.on(id, t, Attribute::RightLaneChange), "{id} no right change at {t}");
            assert!(tags.on(id, t, Attribute::KeepingLane), "{id} keeping lane at {t}");
        }
    }
    assert!(tags.span("to_left", Attribute::RightLaneChange).is_empty());
    assert!(tags.span("to_right", Attribute::LeftLaneChange).is_empty());
    // One contiguous span each, no turns.
    let span = tags.span("to_left", Attribute::LeftLaneChange);
    assert!(span.windows(2).all(|w| (w[1] - w[0]) < 0.15), "contiguous: {span:?}");
    assert!(tags.span("to_left", Attribute::LeftTurn).is_empty());
}

#[test]
fn queue_blocked_by_stopped_lead() {
    // Lead stopped in the lane; two followers queued behind with 3 m gaps; a fourth car
    // stopped 20 m behind the last one is too far to be blocked.
    let actors = vec![
        car("lead", parked_at(100.0, 0.0, 0.0)),
        car("f1", parked_at(100.0 - 7.5, 0.0, 0.0)),
        car("f2", parked_at(100.0 - 15.0, 0.0, 0.0)),
        car("far", parked_at(100.0 - 15.0 - 24.5, 0.0, 0.0)),
        // Stopped in the other lane next to f1: not in its corridor.
        car("side", parked_at(100.0 - 3.0, W, 0.0)),
    ];
    let ts = times(5.0);
    let tags = Tags::new(&actors, &ts);
    for &t in &ts {
        assert!(tags.on("f1", t, Attribute::BlockedBy));
        assert!(tags.on("f2", t, Attribute::BlockedBy));
        assert!(!tags.on("lead", t, Attribute::BlockedBy));
        assert!(!tags.on("far", t, Attribute::BlockedBy));
        assert!(!tags.on("side", t, Attribute::BlockedBy));
        assert!(tags.on("lead", t, Attribute::CausesBlocked));
        assert!(tags.on("f1", t, Attribute::CausesBlocked));
        assert!(!tags.on("f2", t, Attribute::CausesBlocked));
        assert!(!tags.on("side", t, Attribute::CausesBlocked));
        for id in ["lead", "f1", "f2", "far", "side"] {
            assert!(!tags.on(id, t, Attribute::CausesSdvBlocked));
            assert!(tags.on(id, t, Attribute::Stopped));
        }
    }
}

#[test]
fn sdv_blocked_by_lead() {
    let actors = vec![car("lead", parked_at(100.0, 0.0, 0.0)), sdv("ego", parked_at(92.5, 0.0, 0.0))];
    let ts = times(3.0);
    let tags = Tags::new(&actors, &ts);
    for &t in &ts {
        assert!(tags.on("ego", t, Attribute::BlockedBy));
        assert!(tags.on("lead", t, Attribute::CausesBlocked));
        assert!(tags.on("lead", t, Attribute::CausesSdvBlocked));
        // The SDV has its own tags but does not count in the vehicle density.
        assert!(tags.all("ego", t).get("vehicle_density").is_none());
        assert_eq!(tags.get("lead", t, Attribute::VehicleDensity), 1.0);
    }
}

#[test]
fn braking_for_slower_lead() {
    // Lead at 5 m/s starting 50 m ahead; follower at 15 m/s brakes at -3 m/s² from 1 s to 4 s.
    let run = |follower_is_sdv: bool| {
        let motion = along_x(0.0, 0.0, 15.0, vec![(1.0, -3.0), (4.0, 0.0)]);
        let follower = if follower_is_sdv { sdv("f", motion) } else { car("f", motion) };
        let actors = vec![car("lead", along_x(50.0, 0.0, 5.0, vec![])), follower];
        Tags::new(&actors, &times(6.0))
    };
    let tags = run(false);
    for t in [1.8, 2.5, 3.5] {
        assert!(tags.on("f", t, Attribute::Braking), "braking at {t}");
        assert!(tags.on("f", t, Attribute::BrakingFor), "braking for at {t}");
        assert!(tags.on("lead", t, Attribute::CausesBraking));
        assert!(!tags.on("lead", t, Attribute::CausesSdvBraking));
        assert!(!tags.on("lead", t, Attribute::BrakingFor));
    }
    for t in [0.3, 5.5] {
        assert!(!tags.on("f", t, Attribute::BrakingFor), "not braking for at {t}");
        assert!(!tags.on("lead", t, Attribute::CausesBraking));
    }
    let tags = run(true);
    for t in [1.8, 2.5, 3.5] {
        assert!(tags.on("lead", t, Attribute::CausesSdvBraking), "causes sdv braking at {t}");
    }
}

#[test]
fn braking_without_close_lead_is_not_braking_for() {
    // Same follower, but the lead is 200 m ahead, or in the other lane, or pulling away fast.
    let actors = vec![
        car("f", along_x(0.0, 0.0, 15.0, vec![(1.0, -3.0), (4.0, 0.0)])),
        car("far", along_x(200.0, 0.0, 5.0, vec![])),
        car("beside", along_x(20.0, W, 5.0, vec![])),
    ];
    let tags = Tags::new(&actors, &times(6.0));
    assert!(tags.on("f", 2.5, Attribute::Braking));
    assert!(tags.span("f", Attribute::BrakingFor).is_empty());
    let actors = vec![
        car("f", along_x(0.0, 0.0, 15.0, vec![(1.0, -3.0), (4.0, 0.0)])),
        car("fast", along_x(25.0, 0.0, 25.0, vec![])),
    ];
    let tags = Tags::new(&actors, &times(6.0));
    assert!(tags.span("f", Attribute::BrakingFor).is_empty());
}

#[test]
fn map_topology_by_location() {
    let ped = |id, x: f64| Actor {
        id,
        class: ActorClass::Pedestrian,
        is_sdv: false,
        motion: parked_at(x, 3.0, 0.0),
    };
    let actors = vec![
        ped("p4", 1000.0),
        ped("p3", 2000.0),
        ped("p5", 3000.0),
        ped("road", 50.0),
        car("c3", parked_at(2004.0, -2.0, 0.0)),
        car("c4", parked_at(996.0, 5.0, 1.0)),
        car("c5", parked_at(3000.0, 0.0, 0.0)),
        Actor { id: "bike", class: ActorClass::Cyclist, is_sdv: false, motion: parked_at(1005.0, 0.0, 0.0) },
    ];
    let tags = Tags::new(&actors, &times(1.0));
    let expect = [
        ("p4", false, true),
        ("p3", true, false),
        ("p5", false, false),
        ("road", false, false),
        ("c3", true, false),
        ("c4", false, true),
        ("c5", false, false),
        ("bike", false, true),
    ];
    for (id, three, four) in expect {
        assert_eq!(tags.on(id, 0.5, Attribute::ThreeWay), three, "{id} three_way");
        assert_eq!(tags.on(id, 0.5, Attribute::FourWay), four, "{id} four_way");
    }
    // Pedestrians get the pedestrian density and the map tags only.
    let p: Vec<&str> = tags.all("p4", 0.5).keys().map(String::as_str).collect();
    assert_eq!(p, vec!["four_way", "pedestrian_density", "three_way"]);
    assert_eq!(tags.get("p4", 0.5, Attribute::PedestrianDensity), 1.0);
    // Cyclists: speed and the map tags.
    let b: Vec<&str> = tags.all("bike", 0.5).keys().map(String::as_str).collect();
    assert_eq!(b, vec!["four_way", "speed", "three_way"]);
    // Vehicles carry every vehicle attribute.
    let c = tags.all("c3", 0.5);
    for &a in Attribute::ALL {
        assert_eq!(c.contains_key(a.name()), a.applies_to(ActorClass::Vehicle), "{a}");
    }
    // Inside an intersection a stationary vehicle is stopped, never parked.
    assert!(tags.on("c4", 0.5, Attribute::Stopped));
    assert!(!tags.on("c4", 0.5, Attribute::Parked));
}

#[test]
fn robust_to_empty_short_and_odd_input() {
    let map = test_map();
    let cfg = LabelConfig::default();
    assert!(label_log(&[], &map, &cfg).is_empty());
    let empty = vec![ActorFrame { time: 5, actors: vec![] }; 3];
    let tags = label_log(&empty, &map, &cfg);
    assert_eq!(tags.len(), 3);
    assert!(tags.iter().all(|t| t.actors.is_empty()));

    let state = |id: &str, x: f64, y: f64| ActorState {
        track_id: id.to_string(),
        class: ActorClass::Vehicle,
        x,
        y,
        z: 0.0,
        yaw: 0.0,
        size: [4.0, 2.0, 1.5],
        velocity: [3.0, 0.0],
        is_sdv: false,
    };
    let mut frames = frames_at(&[car("a", along_x(0.0, 0.0, 10.0, vec![]))], &times(2.0));
    // One-frame track, an actor far outside the map, a zero-size box, a duplicate id,
    // a NaN position, and a track that vanishes and comes back 1.5 s later.
    frames[3].actors.push(state("single", 10.0, 0.0));
    frames[4].actors.push(state("outside", 1e7, -1e7));
    let mut zero = state("zero", 5.0, 0.0);
    zero.size = [0.0; 3];
    frames[5].actors.push(zero);
    frames[6].actors.push(state("a", 1.0, 0.0));
    frames[7].actors.push(state("nan", f64::NAN, 0.0));
    let mut bad = state("bad_velocity", 20.0, 0.0);
    bad.velocity = [f64::NAN, f64::INFINITY];
    bad.yaw = f64::NAN;
    frames[8].actors.push(bad);
    frames[0].actors.push(state("gap", 50.0, 0.0));
    frames[15].actors.push(state("gap", 65.0, 0.0));
    // Out of order.
    frames.swap(2, 9);
    let tags = label_log(&frames, &map, &cfg);
    assert_eq!(tags.len(), frames.len());
    for (f, t) in frames.iter().zip(&tags) {
        assert_eq!(f.time, t.timestamp_ns);
        assert_eq!(f.actors.len(), t.actors.len());
        for (a, at) in f.actors.iter().zip(&t.actors) {
            assert_eq!(a.track_id, at.track_id);
            assert!(!at.tags.is_empty());
        }
    }
    // Tag values stay finite (they are written to JSON).
    assert!(tags.iter().flat_map(|t| &t.actors).flat_map(|a| a.tags.values()).all(|v| v.is_finite()));
    // Every frame of the regular track is still labelled consistently.
    for t in &tags {
        let a = &t.actors[0];
        assert_eq!(a.track_id, "a");
        assert_eq!(a.tags["speed"], 10.0);
        assert_eq!(a.tags["braking"], 0.0);
    }
    // Without any map everything still works.
    let tags = label_log(&frames, &HdMap::new("empty"), &cfg);
    assert_eq!(tags.len(), frames.len());
}
