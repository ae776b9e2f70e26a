//! The track tagger and pooling on a scripted scene whose answer is known: the SDV stands
//! at the origin facing +x, a car ahead of it brakes at -3 m/s², a car is parked behind it,
//! and a 4-way intersection lies ahead.

use sdvsearch::geom::Point;
use sdvsearch::labels::{Attribute, Region};
use sdvsearch::log::map::Intersection;
use sdvsearch::log::{ActorClass, ActorFrame, ActorState, HdMap, Log};
use sdvsearch::pool::pool_tagged_frame;
use sdvsearch::tagger::{Tagger, TrackTagger};

fn vehicle(id: &str, x: f64, y: f64, vx: f64, is_sdv: bool) -> ActorState {
    ActorState {
        track_id: id.into(),
        class: ActorClass::Vehicle,
        x,
        y,
        z: 0.75,
        yaw: 0.0,
        size: [4.5, 1.8, 1.5],
        velocity: [vx, 0.0],
        is_sdv,
    }
}

fn scene() -> Log {
    let mut map = HdMap::new("scripted");
    let sq = |cx: f64, h: f64| {
        vec![Point::new(cx - h, -h), Point::new(cx + h, -h), Point::new(cx + h, h), Point::new(cx - h, h)]
    };
    map.intersections.insert(
        1,
        Intersection {
            id: 1,
            polygon: sq(30.0, 8.0),
            arm_count: 4,
            has_traffic_light: true,
            lane_segment_ids: vec![],
        },
    );
    let mut log = Log { map: Some(map), ..Log::default() };
    log.meta.log_id = "scripted".into();
    for i in 0..=40 {
        let t = i as f64 * 0.1;
        let (x, v) = (15.0 + 12.0 * t - 1.5 * t * t, 12.0 - 3.0 * t);
        log.actors.push(ActorFrame {
            time: 1_000_000_000 + i as u64 * 100_000_000,
            actors: vec![
                vehicle("sdv", 0.0, 0.0, 0.0, true),
                vehicle("lead", x, 0.0, v, false),
                vehicle("parked", -15.0, -4.0, 0.0, false),
            ],
        });
    }
    log
}

#[test]
fn pooled_scores_match_the_scene() {
    let log = scene();
    let tagger = TrackTagger::default();
    let frames = tagger.tag(&log).unwrap();
    assert_eq!(frames.len(), 41);
    let grid = tagger.grid();
    let at = |i: usize| {
        let f = &frames[i];
        pool_tagged_frame(&grid, f, log.map.as_ref(), tagger.vehicle_threshold()).1
    };
    let mid = at(20); // t = 2 s: braking hard at 6 m/s, 33 m ahead
    let s = |a: Attribute, r: Region| mid.get(a, r).unwrap();
    // Densities are counts; the SDV itself is not in vehicle_density.
    assert!((s(Attribute::VehicleDensity, Region::Full) - 2.0).abs() < 1e-3);
    assert!((s(Attribute::VehicleDensity, Region::Front) - 1.0).abs() < 1e-3);
    assert!((s(Attribute::VehicleDensity, Region::Behind) - 1.0).abs() < 1e-3);
    assert_eq!(s(Attribute::PedestrianDensity, Region::Full), 0.0);
    // Actions are where the vehicles are.
    assert_eq!(s(Attribute::Braking, Region::Front), 1.0);
    assert_eq!(s(Attribute::Braking, Region::Behind), 0.0);
    assert_eq!(s(Attribute::Parked, Region::Behind), 1.0);
    assert_eq!(s(Attribute::Parked, Region::Front), 0.0);
    assert!((s(Attribute::Speed, Region::Front) - 6.0).abs() < 0.3, "{}", s(Attribute::Speed, Region::Front));
    // The map: a 4-way intersection ahead, no 3-way anywhere.
    assert_eq!(s(Attribute::FourWay, Region::Front), 1.0);
    assert_eq!(s(Attribute::FourWay, Region::Behind), 0.0);
    assert_eq!(s(Attribute::ThreeWay, Region::Full), 0.0);
    assert!(
        s(Attribute::VehicleDensity, Region::Intersection) > 0.0,
        "the lead is in the intersection at t = 2 s"
    );
    // Before the braking starts to show and after the car stops braking, no braking.
    assert_eq!(at(40).get(Attribute::Braking, Region::Full), Some(0.0));
}

#[test]
fn a_log_without_tracks_is_a_clear_error() {
    let log = Log::default();
    let err = TrackTagger::default().tag(&log).unwrap_err().to_string();
    assert!(err.contains("/ground_truth/actors"), "{err}");
}

/// The ground truth of a sensor tagger: with `min_lidar_points`, only the actors with
/// returns on them go into the grids. Here the sweeps see the lead car and not the
/// parked one (hidden); the lead's tags are the same either way.
#[test]
fn the_observed_ground_truth_leaves_out_actors_without_returns() {
    use sdvsearch::geom::Pose3;
    use sdvsearch::log::{EgoPose, Sweep};
    let mut log = scene();
    for f in &log.actors {
        let lead = f.actors.iter().find(|a| a.track_id == "lead").unwrap();
        // The SDV stands at the origin facing +x with the sensor there: sensor frame = map
        // frame. Two returns on the lead's back, one on the ground beside the parked car.
        let back = (lead.x - 2.2) as f32;
        log.sweeps.push(Sweep {
            time: f.time,
            points: vec![[back, 0.2, 0.8], [back, -0.3, 1.2], [-15.0, -6.0, 0.05]],
            intensity: None,
        });
        log.ego_poses.push(EgoPose { time: f.time, map_from_ego: Pose3::default() });
    }
    let all = TrackTagger::default();
    let observed = TrackTagger { min_lidar_points: 1, ..TrackTagger::default() };
    assert_eq!((all.name(), observed.name()), ("track", "track-observed"));
    assert!(observed.needs_lidar() && !all.needs_lidar());
    let grid = all.grid();
    let pooled_in = |log: &Log, t: &TrackTagger| {
        let f = &t.tag(log).unwrap()[20];
        pool_tagged_frame(&grid, f, log.map.as_ref(), t.vehicle_threshold()).1
    };
    let (a, o) = (pooled_in(&log, &all), pooled_in(&log, &observed));
    let s = |p: &sdvsearch::pool::PooledFrame, a: Attribute, r: Region| p.get(a, r).unwrap();
    assert!((s(&a, Attribute::VehicleDensity, Region::Behind) - 1.0).abs() < 1e-3);
    assert_eq!(s(&o, Attribute::VehicleDensity, Region::Behind), 0.0, "the parked car is hidden");
    assert_eq!(s(&o, Attribute::Parked, Region::Behind), 0.0);
    assert!((s(&o, Attribute::VehicleDensity, Region::Front) - 1.0).abs() < 1e-3, "the lead is seen");
    for attr in [Attribute::Braking, Attribute::Speed, Attribute::FourWay] {
        assert_eq!(s(&o, attr, Region::Front), s(&a, attr, Region::Front), "{attr}");
    }
    // With no sweeps at all, nothing but the SDV is observed.
    log.sweeps.clear();
    let empty = pooled_in(&log, &observed);
    assert_eq!(s(&empty, Attribute::VehicleDensity, Region::Full), 0.0);
}
