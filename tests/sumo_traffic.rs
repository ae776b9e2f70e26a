//! Traffic runs with real SUMO and the FCD reader. Needs Eclipse SUMO
//! (`scripts/install-deps.sh`); fails without it.

use std::collections::BTreeMap;
use std::path::Path;

use sdvsearch::geom::{point_in_polygon, project_on_polyline, wrap_angle, Point};
use sdvsearch::log::map::LaneType;
use sdvsearch::log::ActorClass;
use sdvsearch::sim::fcd::{read_fcd, read_fcd_from, ActorType, FcdError, FcdOptions, PEDESTRIAN_SIZE};
use sdvsearch::sim::net::load_network;
use sdvsearch::sim::sumo::{
    prepare_network, run_traffic, NetworkSpec, SumoError, SumoTools, TrafficConfig, BLOCKER_PREFIX,
    PARKED_PREFIX,
};

fn tools() -> SumoTools {
    SumoTools::locate().unwrap_or_else(|e| panic!("SUMO is required for these tests: {e}"))
}

fn short_config(seed: u64) -> TrafficConfig {
    TrafficConfig { seed, warmup_s: 60.0, record_s: 10.0, ..TrafficConfig::default() }
}

#[test]
fn grid_run_records_the_sdv_and_its_surroundings() {
    let t = tools();
    let dir = tempfile::tempdir().unwrap();
    let net = prepare_network(&t, &NetworkSpec::Grid, 2, 1, &dir.path().join("net")).unwrap();
    let cfg = short_config(11);
    let started = std::time::Instant::now();
    let run = run_traffic(&t, &net, &cfg, &dir.path().join("a")).unwrap_or_else(|e| panic!("{e}"));
    eprintln!("grid-v2 run took {:.1}s", started.elapsed().as_secs_f64());
    assert_eq!(run.sdv_id, "sdv");
    assert_eq!(run.sumo_version, t.version);
    assert_eq!((run.begin_s, run.end_s), (60.0, 70.0));
    let frames = run.frames().unwrap();
    assert_eq!(frames.len(), 101);
    for (i, f) in frames.iter().enumerate() {
        assert!((f.time_s - (60.0 + 0.1 * i as f64)).abs() < 1e-6);
        assert_eq!(f.actors.iter().filter(|a| a.is_sdv).count(), 1, "SDV missing at {}", f.time_s);
    }
    let all: Vec<_> = frames.iter().flat_map(|f| &f.actors).collect();
    let moving =
        all.iter().filter(|a| a.class == ActorClass::Vehicle && !a.is_sdv && a.speed() > 1.0).count();
    let peds = all.iter().filter(|a| a.class == ActorClass::Pedestrian).count();
    let parked: Vec<_> = all.iter().filter(|a| a.track_id.starts_with(PARKED_PREFIX)).collect();
    assert!(moving > 0, "no other moving vehicles");
    assert!(peds > 0, "no pedestrians");
    assert!(!parked.is_empty(), "no parked vehicles near the SDV");
    assert!(run.parked_vehicles > 0 && run.blockers <= cfg.sdv_blockers as usize);
    assert!(all.iter().all(|a| !a.track_id.starts_with(BLOCKER_PREFIX) || a.class == ActorClass::Vehicle));

    // Everything is within the recording radius of the SDV.
    for f in &frames {
        let sdv = f.actors.iter().find(|a| a.is_sdv).unwrap();
        for a in &f.actors {
            let d = (a.x - sdv.x).hypot(a.y - sdv.y);
            assert!(d < cfg.fcd_radius_m + 15.0, "{} is {d:.0} m from the SDV", a.track_id);
        }
    }

    // Map and FCD share one frame: the SDV drives on lane centrelines, parked vehicles sit
    // off the traffic lanes and off the sidewalks, pedestrians on sidewalks or crossings.
    let (map, _) = load_network(&net.net_file, None).unwrap();
    let lanes: Vec<_> = map.lane_segments.values().filter(|l| l.lane_type == LaneType::Vehicle).collect();
    for f in frames.iter().step_by(10) {
        let sdv = f.actors.iter().find(|a| a.is_sdv).unwrap();
        let p = Point::new(sdv.x, sdv.y);
        let best = lanes
            .iter()
            .filter_map(|l| project_on_polyline(p, &l.centerline).map(|pr| (pr, l.width)))
            .min_by(|a, b| a.0.distance.total_cmp(&b.0.distance))
            .unwrap();
        assert!(
            best.0.distance < best.1,
            "SDV {:.1} m off the nearest lane at {}",
            best.0.distance,
            f.time_s
        );
    }
    let normal_lane_polys: Vec<Vec<Point>> =
        lanes.iter().filter(|l| !l.is_intersection).map(|l| l.polygon()).collect();
    for a in parked.iter().take(50) {
        let p = Point::new(a.x, a.y);
        assert!(a.speed() == 0.0);
        assert!(
            !normal_lane_polys.iter().any(|poly| point_in_polygon(p, poly)),
            "{} parked in a lane",
            a.track_id
        );
        assert!(
            !map.sidewalks.values().any(|s| point_in_polygon(p, &s.polygon)),
            "{} parked on a sidewalk",
            a.track_id
        );
        assert!(
            map.drivable_areas.values().any(|d| point_in_polygon(p, &d.area_boundary)),
            "{} parked outside the drivable area",
            a.track_id
        );
    }
    let walkable: Vec<&Vec<Point>> = map
        .sidewalks
        .values()
        .map(|s| &s.polygon)
        .chain(map.pedestrian_crossings.values().map(|c| &c.polygon))
        .collect();
    let ped_states: Vec<_> = all.iter().filter(|a| a.class == ActorClass::Pedestrian).take(200).collect();
    let on_walkable = ped_states
        .iter()
        .filter(|a| walkable.iter().any(|poly| point_in_polygon(Point::new(a.x, a.y), poly)))
        .count();
    assert!(
        on_walkable * 10 >= ped_states.len() * 9,
        "{on_walkable} of {} pedestrians on walkable area",
        ped_states.len()
    );

    // Headings and velocities agree with the motion of the SDV.
    for w in frames.windows(2) {
        let a = w[0].actors.iter().find(|a| a.is_sdv).unwrap();
        let b = w[1].actors.iter().find(|a| a.is_sdv).unwrap();
        let (dx, dy) = (b.x - a.x, b.y - a.y);
        if dx.hypot(dy) > 0.5 && (b.yaw - a.yaw).abs() < 0.01 {
            assert!(wrap_angle(dy.atan2(dx) - a.yaw).abs() < 0.1, "heading disagrees with motion");
        }
        assert!((a.velocity[1].atan2(a.velocity[0]) - a.yaw).abs() < 1e-6 || a.speed() < 1e-9);
    }
    let sdv = frames[0].actors.iter().find(|a| a.is_sdv).unwrap();
    assert_eq!(sdv.size, run.vehicle_types["sdv_car"].size);
    assert!((sdv.z - sdv.size[2] / 2.0).abs() < 1e-9);

    // The same seed gives the same frames.
    let again = run_traffic(&t, &net, &cfg, &dir.path().join("b")).unwrap();
    assert_eq!(again.frames().unwrap(), frames, "same seed, different traffic");
}

#[test]
fn different_seeds_give_different_traffic() {
    let t = tools();
    let dir = tempfile::tempdir().unwrap();
    let net = prepare_network(&t, &NetworkSpec::Spider, 0, 1, &dir.path().join("net")).unwrap();
    let mut cfg = short_config(1);
    cfg.record_s = 2.0;
    let a = run_traffic(&t, &net, &cfg, &dir.path().join("a")).unwrap().frames().unwrap();
    cfg.seed = 2;
    let b = run_traffic(&t, &net, &cfg, &dir.path().join("b")).unwrap().frames().unwrap();
    assert_eq!(a.len(), 21);
    assert_ne!(a, b);
}

#[test]
fn berlin_run() {
    let t = tools();
    let dir = tempfile::tempdir().unwrap();
    let started = std::time::Instant::now();
    let net = prepare_network(&t, &"berlin".parse().unwrap(), 0, 1, dir.path()).unwrap();
    let mut cfg = short_config(5);
    cfg.record_s = 5.0;
    let run = run_traffic(&t, &net, &cfg, dir.path()).unwrap_or_else(|e| panic!("{e}"));
    let frames = run.frames().unwrap();
    eprintln!("berlin prepare+run took {:.1}s", started.elapsed().as_secs_f64());
    assert_eq!(frames.len(), 51);
    assert!(frames.iter().all(|f| f.actors.iter().any(|a| a.is_sdv)));
    assert!(frames.iter().flat_map(|f| &f.actors).any(|a| !a.is_sdv && a.class == ActorClass::Vehicle));
}

#[test]
fn bad_configs_are_rejected() {
    let t = tools();
    let dir = tempfile::tempdir().unwrap();
    let net = prepare_network(&t, &NetworkSpec::Grid, 0, 1, dir.path()).unwrap();
    for cfg in [
        TrafficConfig { record_s: 0.0, ..TrafficConfig::default() },
        TrafficConfig { step_s: f64::NAN, ..TrafficConfig::default() },
        TrafficConfig { parked_fraction: 1.5, ..TrafficConfig::default() },
    ] {
        let err = run_traffic(&t, &net, &cfg, dir.path()).unwrap_err();
        assert!(matches!(err, SumoError::Config(_)), "{err}");
    }
    let mut missing = net.clone();
    missing.net_file = dir.path().join("missing.net.xml");
    let err = run_traffic(&t, &missing, &TrafficConfig::default(), dir.path()).unwrap_err();
    assert!(err.to_string().contains("missing.net.xml"), "{err}");
}

fn types() -> BTreeMap<String, ActorType> {
    let mut t = BTreeMap::new();
    t.insert("car".to_string(), ActorType { size: [4.0, 2.0, 1.5], class: ActorClass::Vehicle });
    t.insert("bike".to_string(), ActorType { size: [1.8, 0.6, 1.7], class: ActorClass::Cyclist });
    t
}

const SNIPPET: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<!-- generated on 2026-01-01 by Eclipse SUMO sumo Version 1.28.0 -->
<fcd-export xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance">
    <timestep time="9.90">
        <vehicle id="early" x="0.00" y="0.00" angle="0.00" type="car" speed="0.00" pos="1.00" lane="a_0" slope="0.00"/>
    </timestep>
    <timestep time="10.00">
        <vehicle id="sdv" x="100.00" y="50.00" angle="45.00" type="car" speed="10.00" pos="5.00" lane="a_1" slope="0.00"/>
        <vehicle id="west" x="10.00" y="20.00" z="3.00" angle="270.00" type="car" speed="5.00" pos="5.00" lane="b_0" slope="0.00"/>
        <vehicle id="south" x="0.00" y="0.00" angle="180.00" type="unknown_type" speed="1.00" pos="5.00" lane="b_0" slope="0.00"/>
        <vehicle id="cyc" x="5.00" y="5.00" angle="0.00" type="bike" speed="4.00" pos="5.00" lane="b_0" slope="0.00"/>
        <person id="p0" x="3.00" y="4.00" angle="90.00" type="DEFAULT_PEDTYPE" speed="1.30" pos="2.00" edge=":J_c0" slope="0.00"/>
    </timestep>
    <timestep time="10.10"/>
    <timestep time="10.20">
        <vehicle id="late" x="0.00" y="0.00" angle="0.00" type="car" speed="0.00" pos="1.00" lane="a_0" slope="0.00"/>
    </timestep>
</fcd-export>
"#;

#[test]
fn fcd_front_bumper_and_angles_are_converted() {
    let t = types();
    let opts = FcdOptions { begin_s: 10.0, end_s: 10.1, sdv_id: "sdv", types: &t };
    let frames = read_fcd_from(SNIPPET.as_bytes(), Path::new("snippet.xml"), &opts).unwrap();
    assert_eq!(frames.len(), 2, "only steps inside [10.0, 10.1]");
    assert_eq!(frames[0].time_s, 10.0);
    assert!(frames[1].actors.is_empty());
    let a = &frames[0].actors;
    let by_id = |id: &str| a.iter().find(|s| s.track_id == id).unwrap();
    let h = std::f64::consts::FRAC_1_SQRT_2;
    // 45 degrees = north-east; the centre is 2 m behind the front bumper.
    let sdv = by_id("sdv");
    assert!(sdv.is_sdv);
    assert!((sdv.yaw - std::f64::consts::FRAC_PI_4).abs() < 1e-9);
    assert!((sdv.x - (100.0 - 2.0 * h)).abs() < 1e-9 && (sdv.y - (50.0 - 2.0 * h)).abs() < 1e-9);
    assert!((sdv.velocity[0] - 10.0 * h).abs() < 1e-9 && (sdv.velocity[1] - 10.0 * h).abs() < 1e-9);
    assert_eq!(sdv.size, [4.0, 2.0, 1.5]);
    assert!((sdv.z - 0.75).abs() < 1e-9);
    // 270 degrees = west: yaw pi, centre 2 m east of the bumper; z from the FCD.
    let west = by_id("west");
    assert!(!west.is_sdv);
    assert!((west.yaw.abs() - std::f64::consts::PI).abs() < 1e-9);
    assert!((west.x - 12.0).abs() < 1e-9 && (west.y - 20.0).abs() < 1e-9);
    assert!((west.velocity[0] + 5.0).abs() < 1e-9 && west.velocity[1].abs() < 1e-9);
    assert!((west.z - 3.75).abs() < 1e-9);
    // Unknown types fall back to SUMO's default car (5 m long).
    let south = by_id("south");
    assert!((south.yaw + std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    assert!((south.y - 2.5).abs() < 1e-9 && south.x.abs() < 1e-9);
    assert_eq!(by_id("cyc").class, ActorClass::Cyclist);
    let p = by_id("p0");
    assert_eq!(p.class, ActorClass::Pedestrian);
    assert_eq!(p.size, PEDESTRIAN_SIZE);
    assert_eq!((p.x, p.y), (3.0, 4.0));
    assert!(p.yaw.abs() < 1e-9);
}

#[test]
fn corrupt_fcd_is_an_error() {
    let t = types();
    let opts = FcdOptions { begin_s: 0.0, end_s: 100.0, sdv_id: "sdv", types: &t };
    let dir = tempfile::tempdir().unwrap();
    // Truncated mid-file.
    let cut = dir.path().join("cut.xml");
    std::fs::write(&cut, &SNIPPET.as_bytes()[..SNIPPET.len() * 2 / 3]).unwrap();
    let err = read_fcd(&cut, &opts).unwrap_err();
    assert!(matches!(err, FcdError::Truncated { .. } | FcdError::Xml { .. }), "{err}");
    assert!(err.to_string().contains("cut.xml") && err.to_string().contains("byte"), "{err}");
    // Broken markup.
    let broken = SNIPPET.replace(r#"<vehicle id="west""#, r#"<vehicle id="west" x=="#);
    let err = read_fcd_from(broken.as_bytes(), Path::new("broken.xml"), &opts).unwrap_err();
    assert!(err.to_string().contains("broken.xml") && err.to_string().contains("byte"), "{err}");
    // Bad numbers.
    let nan = SNIPPET.replace(r#"x="10.00""#, r#"x="ten""#);
    let err = read_fcd_from(nan.as_bytes(), Path::new("nan.xml"), &opts).unwrap_err();
    assert!(matches!(err, FcdError::Invalid { .. }) && err.to_string().contains("west"), "{err}");
    // Not FCD at all, or missing.
    assert!(read_fcd_from(&b"<routes/>"[..], Path::new("r.xml"), &opts).is_err());
    let err = read_fcd(&dir.path().join("none.xml"), &opts).unwrap_err();
    assert!(matches!(err, FcdError::Io { .. }) && err.to_string().contains("none.xml"), "{err}");
}

/// SUMO's own race track (`spreewaldring.osm`): most of its lanes are for `vip` only, so
/// the traffic for its few public roads must not be sized by the whole track, or the SDV
/// waits behind a full first edge through the whole recording.
#[test]
fn a_network_of_mostly_restricted_lanes_records_its_sdv() {
    let t = tools();
    let osm = t.sumo_home.join("tools/game/racing/spreewaldring.osm");
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = sdvsearch::sim::fleet::FleetConfig::new(osm.to_str().unwrap(), 1, &dir.path().join("out"));
    cfg.seconds = 3.0;
    cfg.sensor = sdvsearch::sim::lidar::SensorModel::test_sensor();
    cfg.jobs = 1;
    let outcomes = sdvsearch::sim::fleet::simulate_fleet(&cfg, &|_| {}).unwrap();
    assert_eq!(outcomes.len(), 1);
    let figures = outcomes[0].result.as_ref().unwrap_or_else(|e| panic!("{e:#}"));
    assert_eq!(figures.frames, 31);
}

/// Progress is per log: each log of a SUMO run is reported as soon as it is written, not
/// when the whole run's logs are (one thread, so the logs are written one after another).
#[test]
fn each_log_of_a_run_is_reported_when_written() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let mut cfg = sdvsearch::sim::fleet::FleetConfig::new("grid", 3, &out);
    cfg.seconds = 2.0;
    cfg.networks = Some(1);
    cfg.sdvs_per_run = 3;
    cfg.jobs = 1;
    cfg.sensor = sdvsearch::sim::lidar::SensorModel::test_sensor();
    let seen = std::sync::Mutex::new(Vec::new());
    let outcomes = sdvsearch::sim::fleet::simulate_fleet(&cfg, &|o| {
        assert!(o.result.is_ok(), "{:?}", o.result);
        let written = sdvsearch::inspect::find_logs(&out).unwrap().len();
        seen.lock().unwrap().push(written);
    })
    .unwrap();
    assert_eq!(outcomes.len(), 3);
    assert_eq!(*seen.lock().unwrap(), vec![1, 2, 3], "logs written when each was reported");
}
