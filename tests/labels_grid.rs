//! BEV rasterisation: density counts, painting, map tags and the row/column convention.

use std::collections::BTreeMap;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use sdvsearch::geom::{Point, Pose2};
use sdvsearch::labels::{
    rasterize_frame, rasterize_sdv_frame, sdv_pose, Attribute, BevGrid, Grid, LabelConfig, Pooling,
};
use sdvsearch::log::map::Intersection;
use sdvsearch::log::{ActorClass, ActorFrame, ActorState, ActorTags, HdMap, TagFrame};

fn actor(id: &str, class: ActorClass, x: f64, y: f64, yaw: f64, size: [f64; 3]) -> ActorState {
    ActorState { track_id: id.into(), class, x, y, z: 0.0, yaw, size, velocity: [0.0, 0.0], is_sdv: false }
}

fn tags_for(actors: &[ActorState], values: &[(&str, f32)]) -> TagFrame {
    TagFrame {
        timestamp_ns: 0,
        actors: actors
            .iter()
            .map(|a| {
                let mut tags = BTreeMap::new();
                let density = match a.class {
                    ActorClass::Vehicle => Some("vehicle_density"),
                    ActorClass::Pedestrian => Some("pedestrian_density"),
                    ActorClass::Cyclist => None,
                };
                if let Some(d) = density {
                    if !a.is_sdv {
                        tags.insert(d.to_string(), 1.0);
                    }
                }
                for (k, v) in values {
                    tags.insert(k.to_string(), *v);
                }
                ActorTags { track_id: a.track_id.clone(), tags }
            })
            .collect(),
    }
}

const ALL: &[Attribute] = Attribute::ALL;

#[test]
fn paper_grid_shape_and_convention() {
    let g = BevGrid::paper();
    assert_eq!((g.rows, g.cols, g.resolution_m), (160, 280, 0.5));
    assert_eq!((g.ahead_m(), g.behind_m, g.left_m, g.right_m()), (70.0, 70.0, 40.0, 40.0));
    assert_eq!(BevGrid::default(), g);
    let o = BevGrid::paper_output();
    assert_eq!((o.rows, o.cols), (80, 140));
    // Column grows ahead, row grows to the right; row 0 = leftmost, col 0 = farthest behind.
    assert_eq!(g.cell_at(Point::new(0.1, 0.1)), Some((79, 140)));
    assert_eq!(g.cell_at(Point::new(69.9, 39.9)), Some((0, 279)));
    assert_eq!(g.cell_at(Point::new(-69.9, -39.9)), Some((159, 0)));
    assert_eq!(g.cell_at(Point::new(70.1, 0.0)), None);
    let c = g.cell_center(0, 0);
    assert_eq!((c.x, c.y), (-69.75, 39.75));
    let asym = BevGrid::new(1.0, 60.0, 20.0, 10.0, 30.0);
    assert_eq!((asym.rows, asym.cols), (40, 80));
    assert_eq!(asym.cell_at(Point::new(59.5, -29.5)), Some((39, 79)));
}

#[test]
fn densities_sum_to_box_counts() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let sdv = Pose2 { x: 120.0, y: -40.0, yaw: 0.7 };
    let bev = BevGrid::paper();
    let mut actors = Vec::new();
    let mut inside = [0usize; 2];
    for i in 0..150 {
        let ped = i % 3 == 0;
        let size =
            if ped { [0.5, 0.6, 1.8] } else { [rng.gen_range(3.5..12.0), rng.gen_range(1.6..2.6), 1.6] };
        // Local position anywhere in (and a bit beyond) the grid, random heading.
        let lx = rng.gen_range(-75.0..75.0);
        let ly = rng.gen_range(-45.0..45.0);
        let p = sdv.apply(Point::new(lx, ly));
        let yaw = rng.gen_range(-3.2..3.2);
        let class = if ped { ActorClass::Pedestrian } else { ActorClass::Vehicle };
        let a = actor(&format!("a{i}"), class, p.x, p.y, yaw, size);
        let r = 0.5 * size[0].hypot(size[1]);
        if lx.abs() + r < 70.0 && ly.abs() + r < 40.0 {
            inside[usize::from(ped)] += 1;
        }
        actors.push(a);
    }
    let tags = tags_for(&actors, &[]);
    let grids = rasterize_frame(&bev, sdv, &actors, &tags, None, ALL);
    let veh = grids.get(Attribute::VehicleDensity).unwrap();
    let ped = grids.get(Attribute::PedestrianDensity).unwrap();
    // Boxes certainly inside count 1 each; the rest count between 0 and 1.
    let n_veh = actors.iter().filter(|a| a.class == ActorClass::Vehicle).count();
    assert!(veh.sum() >= inside[0] as f64 - 1e-3 && veh.sum() <= n_veh as f64 + 1e-3);

    // Only boxes fully inside the grid: exact counts.
    let fully: Vec<ActorState> = actors
        .iter()
        .filter(|a| {
            let l = sdv.inverse_apply(Point::new(a.x, a.y));
            l.x.abs() + 0.5 * a.size[0].hypot(a.size[1]) < 70.0
                && l.y.abs() + 0.5 * a.size[0].hypot(a.size[1]) < 40.0
        })
        .cloned()
        .collect();
    let tags = tags_for(&fully, &[]);
    let grids = rasterize_frame(&bev, sdv, &fully, &tags, None, ALL);
    let count = |c: ActorClass| fully.iter().filter(|a| a.class == c).count() as f64;
    assert!((grids.get(Attribute::VehicleDensity).unwrap().sum() - count(ActorClass::Vehicle)).abs() < 1e-3);
    assert!(
        (grids.get(Attribute::PedestrianDensity).unwrap().sum() - count(ActorClass::Pedestrian)).abs() < 1e-3
    );
    assert!(ped.data.iter().chain(&veh.data).all(|&v| v >= 0.0));
}

#[test]
fn each_box_sums_to_one_and_edge_boxes_count_fractionally() {
    let bev = BevGrid::paper();
    let sdv = Pose2 { x: 0.0, y: 0.0, yaw: 0.0 };
    for yaw in [0.0, 0.3, 1.0, 2.5, -0.77] {
        let a = vec![actor("v", ActorClass::Vehicle, 10.13, -3.71, yaw, [4.6, 1.9, 1.5])];
        let g = rasterize_frame(&bev, sdv, &a, &tags_for(&a, &[]), None, &[Attribute::VehicleDensity]);
        assert!((g.grids[0].sum() - 1.0).abs() < 1e-5, "yaw {yaw}: {}", g.grids[0].sum());
    }
    // Half of an axis-aligned box beyond the front edge, a quarter beyond a corner.
    let a = vec![actor("v", ActorClass::Vehicle, 70.0, 0.0, 0.0, [4.0, 2.0, 1.5])];
    let g = rasterize_frame(&bev, sdv, &a, &tags_for(&a, &[]), None, &[Attribute::VehicleDensity]);
    assert!((g.grids[0].sum() - 0.5).abs() < 1e-5);
    let a = vec![actor("v", ActorClass::Vehicle, -70.0, 40.0, 0.0, [4.0, 2.0, 1.5])];
    let g = rasterize_frame(&bev, sdv, &a, &tags_for(&a, &[]), None, &[Attribute::VehicleDensity]);
    assert!((g.grids[0].sum() - 0.25).abs() < 1e-5);
    // Entirely outside: nothing.
    let a = vec![actor("v", ActorClass::Vehicle, 500.0, 0.0, 0.0, [4.0, 2.0, 1.5])];
    let g = rasterize_frame(&bev, sdv, &a, &tags_for(&a, &[]), None, &[Attribute::VehicleDensity]);
    assert_eq!(g.grids[0].sum(), 0.0);
}

#[test]
fn discrete_tags_painted_under_boxes_with_max() {
    let bev = BevGrid::paper();
    let sdv = Pose2 { x: 10.0, y: 5.0, yaw: std::f64::consts::FRAC_PI_2 };
    // A car 20 m ahead of the SDV (SDV faces +y in the map) and one 10 m to its left.
    let ahead = actor("ahead", ActorClass::Vehicle, 10.0, 25.0, std::f64::consts::FRAC_PI_2, [4.0, 2.0, 1.5]);
    let left = actor("left", ActorClass::Vehicle, 0.0, 5.0, 0.0, [4.0, 2.0, 1.5]);
    let actors = vec![ahead, left];
    let mut tags = tags_for(&actors, &[("stopped", 1.0), ("speed", 3.0)]);
    tags.actors[1].tags.insert("speed".into(), 7.5);
    tags.actors[1].tags.insert("stopped".into(), 0.0);
    let g = rasterize_frame(&bev, sdv, &actors, &tags, None, &[Attribute::Stopped, Attribute::Speed]);
    let stopped = g.get(Attribute::Stopped).unwrap();
    let speed = g.get(Attribute::Speed).unwrap();
    let (r, c) = bev.cell_at(Point::new(20.0, 0.0)).unwrap();
    assert_eq!(stopped.get(r, c), 1.0);
    assert_eq!(speed.get(r, c), 3.0);
    // 4 m x 2 m at 0.5 m: 8 x 4 = 32 cells (axis-aligned, on cell boundaries).
    assert_eq!(stopped.data.iter().filter(|&&v| v == 1.0).count(), 32);
    assert_eq!(stopped.max(), 1.0);
    let (r2, c2) = bev.cell_at(Point::new(0.0, 10.0)).unwrap();
    assert!(r2 < r && c2 < c);
    assert_eq!(speed.get(r2, c2), 7.5);
    assert_eq!(stopped.get(r2, c2), 0.0);
    assert_eq!(speed.max(), 7.5);
    // Overlapping boxes take the maximum.
    let a = actor("a", ActorClass::Vehicle, 30.0, 0.0, 0.0, [4.0, 2.0, 1.5]);
    let b = actor("b", ActorClass::Vehicle, 31.0, 0.0, 0.0, [4.0, 2.0, 1.5]);
    let actors = vec![a, b];
    let mut tags = tags_for(&actors, &[("speed", 2.0)]);
    tags.actors[1].tags.insert("speed".into(), 5.0);
    let origin = Pose2::default();
    let g = rasterize_frame(&bev, origin, &actors, &tags, None, &[Attribute::Speed]);
    let (r, c) = bev.cell_at(Point::new(30.6, 0.2)).unwrap();
    assert_eq!(g.grids[0].get(r, c), 5.0);
    let (r, c) = bev.cell_at(Point::new(28.2, 0.2)).unwrap();
    assert_eq!(g.grids[0].get(r, c), 2.0);
    // A pedestrian smaller than a cell still paints the cell holding its centre.
    let p = vec![actor("p", ActorClass::Pedestrian, 5.2, 5.2, 0.4, [0.3, 0.3, 1.7])];
    let t = tags_for(&p, &[("three_way", 1.0)]);
    let g = rasterize_frame(&bev, origin, &p, &t, None, &[Attribute::ThreeWay, Attribute::PedestrianDensity]);
    assert_eq!(g.grids[0].data.iter().filter(|&&v| v > 0.0).count(), 1);
    assert!((g.grids[1].sum() - 1.0).abs() < 1e-5);
}

#[test]
fn map_tags_painted_from_intersection_polygons() {
    let mut map = HdMap::new("grid test");
    let square = |cx: f64, cy: f64| {
        vec![
            Point::new(cx - 10.0, cy - 10.0),
            Point::new(cx + 10.0, cy - 10.0),
            Point::new(cx + 10.0, cy + 10.0),
            Point::new(cx - 10.0, cy + 10.0),
        ]
    };
    for (id, cx, arms) in [(1, 0.0, 4), (2, 50.0, 3), (3, -50.0, 5)] {
        map.intersections.insert(
            id,
            Intersection {
                id,
                polygon: square(cx, 0.0),
                arm_count: arms,
                has_traffic_light: true,
                lane_segment_ids: vec![],
            },
        );
    }
    let bev = BevGrid::paper();
    let sdv = Pose2 { x: 0.0, y: 0.0, yaw: 0.0 };
    let g = rasterize_frame(
        &bev,
        sdv,
        &[],
        &TagFrame::default(),
        Some(&map),
        &[Attribute::ThreeWay, Attribute::FourWay],
    );
    let three = g.get(Attribute::ThreeWay).unwrap();
    let four = g.get(Attribute::FourWay).unwrap();
    // 20 m x 20 m at 0.5 m = 1600 cells each; the 5-way paints neither.
    assert_eq!(four.sum(), 1600.0);
    assert_eq!(three.sum(), 1600.0);
    let (r, c) = bev.cell_at(Point::new(0.0, 0.0)).unwrap();
    assert_eq!((four.get(r, c), three.get(r, c)), (1.0, 0.0));
    let (r, c) = bev.cell_at(Point::new(50.0, 0.0)).unwrap();
    assert_eq!((four.get(r, c), three.get(r, c)), (0.0, 1.0));
    let (r, c) = bev.cell_at(Point::new(-50.0, 0.0)).unwrap();
    assert_eq!((four.get(r, c), three.get(r, c)), (0.0, 0.0));
    // Pooling over regions: the part ahead of the SDV.
    let ahead = four.pool_rect(0..bev.rows, 140..bev.cols, Pooling::Sum);
    assert_eq!(ahead, 800.0);
    assert_eq!(three.pool_where(Pooling::Max, |_, c| c < 140), 0.0);
}

#[test]
fn end_to_end_from_label_log() {
    // Labels from label_log, rasterised around the SDV.
    let mk = |id: &str, x: f64, sdv: bool| ActorState {
        track_id: id.into(),
        class: ActorClass::Vehicle,
        x,
        y: 0.0,
        z: 0.0,
        yaw: 0.0,
        size: [4.5, 1.9, 1.5],
        velocity: [0.0, 0.0],
        is_sdv: sdv,
    };
    let frames: Vec<ActorFrame> = (0..20)
        .map(|i| ActorFrame {
            time: i * 100_000_000,
            actors: vec![mk("ego", 0.0, true), mk("a", 20.0, false), mk("b", -30.0, false)],
        })
        .collect();
    let tags = sdvsearch::labels::label_log(&frames, &HdMap::new("none"), &LabelConfig::default());
    let bev = BevGrid::paper();
    let g = rasterize_sdv_frame(&bev, &frames[10], &tags[10], None, ALL).unwrap();
    assert_eq!(g.grids.len(), Attribute::COUNT);
    // The SDV does not count.
    assert!((g.get(Attribute::VehicleDensity).unwrap().sum() - 2.0).abs() < 1e-5);
    assert_eq!(sdv_pose(&frames[0]), Some(Pose2 { x: 0.0, y: 0.0, yaw: 0.0 }));
    assert!(rasterize_sdv_frame(&bev, &ActorFrame::default(), &TagFrame::default(), None, ALL).is_none());
}

#[test]
fn eighty_actors_rasterise_quickly() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let actors: Vec<ActorState> = (0..80)
        .map(|i| {
            let class = if i % 4 == 0 { ActorClass::Pedestrian } else { ActorClass::Vehicle };
            let size = if i % 4 == 0 { [0.6, 0.6, 1.8] } else { [4.5, 1.9, 1.5] };
            actor(
                &format!("a{i}"),
                class,
                rng.gen_range(-70.0..70.0),
                rng.gen_range(-40.0..40.0),
                rng.gen_range(-3.0..3.0),
                size,
            )
        })
        .collect();
    let values: Vec<(&str, f32)> =
        Attribute::ALL.iter().filter(|a| !a.is_density()).map(|a| (a.name(), 1.0)).collect();
    let tags = tags_for(&actors, &values);
    let bev = BevGrid::paper();
    let start = Instant::now();
    let n = 5;
    let mut total = 0.0;
    for _ in 0..n {
        let g = rasterize_frame(&bev, Pose2::default(), &actors, &tags, None, ALL);
        total += g.grids[0].sum();
    }
    let per_frame = start.elapsed() / n;
    println!("rasterize_frame: {per_frame:?} per frame (19 grids, 80 actors, 160x280)");
    assert!(total > 0.0);
    // Generous bound: unoptimised test builds are far slower than release.
    assert!(per_frame.as_millis() < 500);
}

#[test]
fn grid_helpers() {
    let mut g = Grid::zeros(2, 3);
    g.set(1, 2, 4.0);
    g.set(0, 0, 1.5);
    assert_eq!(g.get(1, 2), 4.0);
    assert_eq!(g.data[5], 4.0);
    assert_eq!(g.sum(), 5.5);
    assert_eq!(g.max(), 4.0);
    assert_eq!(g.pool_rect(0..1, 0..10, Pooling::Sum), 1.5);
    assert_eq!(g.pool_rect(0..5, 1..3, Pooling::Max), 4.0);
}
