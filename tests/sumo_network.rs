//! Road networks from real SUMO runs: generated grid/spider/random networks and the real
//! OpenStreetMap networks shipped with SUMO, loaded into HD maps. These tests need Eclipse
//! SUMO (`scripts/install-deps.sh`) and fail without it.

use std::path::{Path, PathBuf};

use sdvsearch::geom::{point_in_polygon, project_on_polyline, Point};
use sdvsearch::log::map::{HdMap, LaneType, MarkType, TurnDirection};
use sdvsearch::sim::net::{load_network, read_net, NetError};
use sdvsearch::sim::sumo::{prepare_network, NamedNetwork, NetworkSpec, PreparedNetwork, SumoTools};

fn tools() -> SumoTools {
    SumoTools::locate().unwrap_or_else(|e| panic!("SUMO is required for these tests: {e}"))
}

fn prepare(spec: &str, variant: u32, dir: &Path) -> (PreparedNetwork, HdMap) {
    let spec: NetworkSpec = spec.parse().unwrap();
    let net = prepare_network(&tools(), &spec, variant, 1, dir).unwrap_or_else(|e| panic!("{e}"));
    let (map, _) = load_network(&net.net_file, net.poly_file.as_deref()).unwrap_or_else(|e| panic!("{e}"));
    map.validate().unwrap();
    (net, map)
}

/// What every city network must offer the tagger.
fn check_city_map(name: &str, map: &HdMap) {
    let arms = map.intersections_by_arms();
    assert!(arms.get(&3).copied().unwrap_or(0) > 0, "{name}: no 3-way intersection: {arms:?}");
    assert!(arms.get(&4).copied().unwrap_or(0) > 0, "{name}: no 4-way intersection: {arms:?}");
    assert!(map.intersections.values().any(|i| i.has_traffic_light), "{name}: no signalised intersection");
    assert!(
        map.intersections.values().any(|i| !i.has_traffic_light),
        "{name}: every intersection signalised"
    );
    assert!(!map.traffic_lights.is_empty(), "{name}: no traffic lights");
    assert!(!map.pedestrian_crossings.is_empty(), "{name}: no crossings");
    assert!(!map.sidewalks.is_empty(), "{name}: no sidewalks");
    assert!(!map.stop_lines.is_empty(), "{name}: no stop lines");
    assert!(!map.drivable_areas.is_empty(), "{name}: no drivable areas");
    assert!(!map.buildings.is_empty(), "{name}: no buildings");
    // Internal lanes carry their manoeuvre and belong to their intersection.
    let internal: Vec<_> = map.lane_segments.values().filter(|l| l.is_intersection).collect();
    assert!(internal.iter().any(|l| l.turn_direction == TurnDirection::Left), "{name}: no left turns");
    assert!(internal.iter().any(|l| l.turn_direction == TurnDirection::Right), "{name}: no right turns");
    for l in &internal {
        let ix = &map.intersections[&l.intersection_id.expect("intersection lane without intersection")];
        assert!(ix.lane_segment_ids.contains(&l.id));
    }
    // Lanes connect: most normal lanes have successors, successors list us as predecessor.
    for l in map.lane_segments.values() {
        for s in &l.successors {
            assert!(map.lane_segments[s].predecessors.contains(&l.id), "{name}: asymmetric successor");
        }
    }
    for ix in map.intersections.values() {
        assert!(ix.arm_count >= 3 && ix.polygon.len() >= 3);
    }
    // Boundaries are half a width from the centerline, left is left.
    for l in map.lane_segments.values().filter(|l| !l.is_intersection && l.centerline.len() == 2).take(200) {
        let mid = l.left_lane_boundary[0];
        let pr = project_on_polyline(mid, &l.centerline).unwrap();
        assert!((pr.distance - l.width / 2.0).abs() < 0.05, "{name}: left boundary off by {}", pr.distance);
        assert!(pr.lateral > 0.0, "{name}: left boundary on the right");
    }
    // Generated buildings stay off the lanes.
    let lanes: Vec<Vec<Point>> = map.lane_segments.values().map(|l| l.polygon()).collect();
    for b in map.buildings.values().take(300) {
        for poly in &lanes {
            for p in poly {
                assert!(!point_in_polygon(*p, &b.polygon), "{name}: building {} covers a lane", b.id);
            }
        }
    }
}

#[test]
fn locate_reports_version_and_programs() {
    let t = tools();
    assert!(t.version.contains("SUMO"), "{}", t.version);
    assert!(!t.version_number().is_empty());
    assert!(t.random_trips.is_file());
    assert!(t.sumo.is_file() && t.netgenerate.is_file() && t.netconvert.is_file());
}

#[test]
fn network_specs_parse() {
    assert_eq!("grid".parse::<NetworkSpec>().unwrap(), NetworkSpec::Grid);
    assert_eq!("Spider".parse::<NetworkSpec>().unwrap(), NetworkSpec::Spider);
    assert_eq!("random".parse::<NetworkSpec>().unwrap(), NetworkSpec::Random);
    assert_eq!("berlin".parse::<NetworkSpec>().unwrap(), NetworkSpec::Named(NamedNetwork::Berlin));
    assert_eq!(
        "maps/x.net.xml.gz".parse::<NetworkSpec>().unwrap(),
        NetworkSpec::File(PathBuf::from("maps/x.net.xml.gz"))
    );
    assert_eq!("a.osm".parse::<NetworkSpec>().unwrap().name(0), "a");
    assert_eq!(NetworkSpec::Grid.name(3), "grid-v3");
    assert_eq!(NetworkSpec::Named(NamedNetwork::Berlin).name(3), "berlin");
    let err = "motorway".parse::<NetworkSpec>().unwrap_err().to_string();
    assert!(err.contains("motorway") && err.contains("grid"), "{err}");
}

#[test]
fn generated_networks_have_city_features() {
    let dir = tempfile::tempdir().unwrap();
    for (spec, variants) in [("grid", [0, 1]), ("spider", [0, 2]), ("random", [0, 1])] {
        for v in variants {
            let (net, map) = prepare(spec, v, dir.path());
            assert_eq!(net.name, format!("{spec}-v{v}"));
            check_city_map(&net.name, &map);
            // Kerb lanes: solid white on the right, dashed between lanes of one direction.
            assert!(map.lane_segments.values().any(|l| l.left_lane_mark_type == MarkType::DashedWhite));
            assert!(map.lane_segments.values().any(|l| l.left_lane_mark_type == MarkType::SolidYellow));
            assert!(map.lane_segments.values().all(|l| l.lane_type == LaneType::Vehicle));
        }
    }
}

#[test]
fn variants_differ_and_are_deterministic() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let (_, m0) = prepare("grid", 4, a.path());
    let (_, m0b) = prepare("grid", 4, b.path());
    assert_eq!(m0, m0b, "the same variant must give the same map");
    let (_, m1) = prepare("grid", 5, a.path());
    assert_ne!(m0.lane_segments.len(), 0);
    assert_ne!(m0, m1, "different variants must differ");
}

#[test]
fn berlin_loads() {
    let dir = tempfile::tempdir().unwrap();
    let t = std::time::Instant::now();
    let (net, map) = prepare("berlin", 0, dir.path());
    assert_eq!(net.name, "berlin");
    check_city_map("berlin", &map);
    assert!(map.intersections.len() > 200, "{}", map.intersections.len());
    assert!(map.pedestrian_crossings.len() > 400);
    assert!(t.elapsed().as_secs_f64() < 30.0);
}

#[test]
fn other_shipped_networks_load() {
    let dir = tempfile::tempdir().unwrap();
    for n in [NamedNetwork::Ingolstadt, NamedNetwork::Braunschweig, NamedNetwork::A10kw] {
        let (net, map) = prepare(n.name(), 0, dir.path());
        assert!(map.intersections.len() > 5, "{}", net.name);
        assert!(!map.pedestrian_crossings.is_empty(), "{}", net.name);
        assert!(!map.buildings.is_empty(), "{}", net.name);
        if n == NamedNetwork::A10kw {
            let (_, index) = load_network(&net.net_file, net.poly_file.as_deref()).unwrap();
            assert!(!index.generated_buildings, "a10kw buildings come from osm.poly.xml");
        }
    }
}

#[test]
fn osm_files_are_converted() {
    let t = tools();
    let osm = t.sumo_home.join("tools/game/racing/spreewaldring.osm");
    let dir = tempfile::tempdir().unwrap();
    let spec: NetworkSpec = osm.to_string_lossy().parse().unwrap();
    let net = prepare_network(&t, &spec, 0, 0, dir.path()).unwrap();
    assert_eq!(net.name, "spreewaldring");
    let (map, _) = load_network(&net.net_file, net.poly_file.as_deref()).unwrap();
    assert!(!map.lane_segments.is_empty());
}

#[test]
fn index_maps_sumo_ids() {
    let dir = tempfile::tempdir().unwrap();
    let spec = NetworkSpec::Grid;
    let net = prepare_network(&tools(), &spec, 0, 1, dir.path()).unwrap();
    let raw = read_net(&net.net_file).unwrap();
    let (map, index) = load_network(&net.net_file, None).unwrap();
    for (lane, id) in &index.lanes {
        assert!(map.lane_segments.contains_key(id), "{lane}");
    }
    for (junction, id) in &index.intersections {
        let j = raw.junctions.iter().find(|j| &j.id == junction).unwrap();
        assert!(j.junction_type != "internal");
        assert!(map.intersections.contains_key(id));
    }
    // Every signal-controlled connection start is a lane with a traffic light at its end.
    let controlled: std::collections::BTreeSet<String> = raw
        .connections
        .iter()
        .filter(|c| c.tl.is_some() && !c.from.starts_with(':'))
        .map(|c| c.from_lane_id())
        .collect();
    assert_eq!(controlled.len(), map.traffic_lights.len());
}

fn write(dir: &Path, name: &str, content: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, content).unwrap();
    p
}

#[test]
fn corrupt_networks_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let net = prepare_network(&tools(), &NetworkSpec::Grid, 1, 1, dir.path()).unwrap();
    let bytes = std::fs::read(&net.net_file).unwrap();
    // Truncated in the middle.
    let cut = write(dir.path(), "cut.net.xml", &bytes[..bytes.len() / 2]);
    let err = load_network(&cut, None).unwrap_err();
    assert!(err.to_string().contains("cut.net.xml"), "{err}");
    // Garbage.
    let bad =
        write(dir.path(), "bad.net.xml", b"<net><edge id='a'><lane id='a_0' shape='1,2 x'/></edge></net>");
    let err = load_network(&bad, None).unwrap_err();
    assert!(matches!(err, NetError::Invalid { .. }), "{err}");
    assert!(err.to_string().contains("bad.net.xml") && err.to_string().contains("shape"), "{err}");
    let junk = write(dir.path(), "junk.net.xml", b"\x00\x01 not xml <<<");
    assert!(load_network(&junk, None).is_err());
    let mismatched = write(dir.path(), "mm.net.xml", b"<net><edge id='a'></lane></net>");
    let err = load_network(&mismatched, None).unwrap_err();
    assert!(matches!(err, NetError::Xml { .. }), "{err}");
    // Missing file, missing gzip file.
    let err = load_network(&dir.path().join("nope.net.xml"), None).unwrap_err();
    assert!(err.to_string().contains("nope.net.xml"), "{err}");
    assert!(load_network(&dir.path().join("nope.net.xml.gz"), None).is_err());
    let fake_gz = write(dir.path(), "fake.net.xml.gz", b"not gzip");
    assert!(load_network(&fake_gz, None).is_err());
    // A bad polygon file names itself.
    let poly = write(dir.path(), "b.poly.xml", b"<additional><poly id='x' type='building' shape='0,0 1");
    let err = load_network(&net.net_file, Some(&poly)).unwrap_err();
    assert!(err.to_string().contains("b.poly.xml"), "{err}");
}

#[test]
fn poly_buildings_are_shifted_into_the_network_frame() {
    let dir = tempfile::tempdir().unwrap();
    let net = prepare_network(&tools(), &NetworkSpec::Grid, 0, 1, dir.path()).unwrap();
    let raw = read_net(&net.net_file).unwrap();
    let [ox, oy] = raw.net_offset;
    // The same square written in a frame whose offset is 100 m further east.
    let poly = format!(
        r#"<additional><location netOffset="{:.2},{:.2}"/>
        <poly id="b1" type="building.yes" shape="110,0 120,0 120,10 110,10 110,0"><param key="height" value="12.5"/></poly>
        <poly id="t1" type="natural.tree" shape="0,0 1,0 1,1"/></additional>"#,
        ox + 100.0,
        oy
    );
    let p = write(dir.path(), "x.poly.xml", poly.as_bytes());
    let (map, index) = load_network(&net.net_file, Some(&p)).unwrap();
    assert!(!index.generated_buildings);
    assert_eq!(map.buildings.len(), 1);
    let b = map.buildings.values().next().unwrap();
    assert_eq!(b.height, 12.5);
    assert_eq!(b.polygon.len(), 4);
    assert!((b.polygon[0].x - 10.0).abs() < 1e-9 && b.polygon[0].y.abs() < 1e-9);
}
