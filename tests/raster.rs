//! The learned tagger's inputs and targets on a real simulated log (the first of the shared
//! fleet, `util::fleet`): the LiDAR tensor sees the actors, the map tensor the roads, the
//! targets line up with masks.

use sdvsearch::geom::Point;
use sdvsearch::labels::Attribute;
use sdvsearch::log::read::{read_log, ReadOptions};
use sdvsearch::raster::{rasterize_lidar, rasterize_map, targets, MapChannel, RasterConfig};
use sdvsearch::tagger::{Tagger, TrackTagger};

#[test]
fn a_simulated_log_rasterizes_at_the_paper_preset() {
    let path = sdvsearch::inspect::find_logs(crate::util::fleet()).unwrap().remove(0);
    let log = read_log(&path, &ReadOptions::default()).unwrap();
    let cfg = RasterConfig::paper();
    let frame = log.actors.len() - 1;
    let t = log.actors[frame].time;

    let lidar = rasterize_lidar(&log, t, &cfg);
    assert_eq!(lidar.shape(), &[30, 160, 280]);
    // Ten sweeps (every other one of the 10 Hz log, 2 s back) are all there.
    for k in 0..cfg.sweeps {
        let occupied: f32 =
            (0..cfg.z_bins).map(|z| lidar.index_axis(ndarray::Axis(0), k * cfg.z_bins + z).sum()).sum();
        assert!(occupied > 100.0, "sweep {k}: {occupied} occupied cells");
    }
    // The newest sweep hits the vehicles: at least half of those within 30 m (the rest
    // hidden behind others) have an occupied cell above the ground bin on their footprint.
    let sdv = sdvsearch::labels::sdv_pose(&log.actors[frame]).unwrap();
    let near: Vec<Point> = log.actors[frame]
        .actors
        .iter()
        .filter(|a| !a.is_sdv && a.class == sdvsearch::log::ActorClass::Vehicle)
        .map(|a| sdv.inverse_apply(Point::new(a.x, a.y)))
        .filter(|p| p.x.hypot(p.y) < 30.0)
        .collect();
    let seen = near
        .iter()
        .filter(|p| {
            (-5..=5).any(|dx| {
                (-2..=2).any(|dy| {
                    let q = Point::new(p.x + 0.5 * f64::from(dx), p.y + 0.5 * f64::from(dy));
                    cfg.input
                        .cell_at(q)
                        .is_some_and(|(r, c)| lidar[[1, r, c]] > 0.0 || lidar[[2, r, c]] > 0.0)
                })
            })
        })
        .count();
    assert!(near.is_empty() || seen * 2 >= near.len(), "{seen} of {} nearby vehicles seen", near.len());

    // The same occupancy as moving every point with `Pose3::apply` and binning it with
    // `BevGrid::cell_at` (the kernel uses a matrix and hoisted divisions: a point exactly
    // on a cell or bin border may land on the other side, nothing more).
    let mut reference = ndarray::Array3::<f32>::zeros((30, 160, 280));
    let now = log.ego_pose_at(t).unwrap().inverse();
    let newest = log.sweeps.partition_point(|s| s.time <= t);
    for k in 0..cfg.sweeps {
        // The sweep `sweep_spacing_ns` before the one before, by time (the simulator's
        // sweeps are exactly on the 10 Hz clock).
        let at = log.sweeps[newest - 1].time - k as u64 * cfg.sweep_spacing_ns;
        let sweep = log.sweeps.iter().find(|s| s.time == at).expect("a sweep on the clock");
        let m = now.compose(&log.ego_pose_at(sweep.time).unwrap().compose(&log.ego_from_lidar));
        for p in &sweep.points {
            let q = m.apply([f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]);
            let z = ((q[2] - cfg.z_min) / cfg.z_step).floor();
            if (0.0..cfg.z_bins as f64).contains(&z) {
                if let Some((r, c)) = cfg.input.cell_at(Point::new(q[0], q[1])) {
                    reference[[k * cfg.z_bins + z as usize, r, c]] = 1.0;
                }
            }
        }
    }
    let differ = lidar.iter().zip(reference.iter()).filter(|(a, b)| a != b).count();
    assert!(
        differ * 10_000 <= reference.sum() as usize,
        "{differ} of {} occupied cells differ",
        reference.sum()
    );

    let map = rasterize_map(log.map.as_ref().unwrap(), sdv, &cfg.input);
    assert_eq!(map.shape(), &[15, 160, 280]);
    // Culling far elements changes nothing: drivable area and intersections are exactly
    // the cells whose centres a polygon holds.
    let hd = log.map.as_ref().unwrap();
    for r in 0..160 {
        for c in 0..280 {
            let centre = sdv.apply(cfg.input.cell_center(r, c));
            let inside = |p: &Vec<Point>| sdvsearch::geom::point_in_polygon(centre, p);
            let drivable = hd.drivable_areas.values().any(|d| inside(&d.area_boundary));
            let junction = hd.intersections.values().any(|i| inside(&i.polygon));
            assert_eq!(map[[MapChannel::DrivableArea.index(), r, c]] == 1.0, drivable, "drivable at {r},{c}");
            assert_eq!(
                map[[MapChannel::Intersections.index(), r, c]] == 1.0,
                junction,
                "junction at {r},{c}"
            );
        }
    }
    let area = |c: MapChannel| map.index_axis(ndarray::Axis(0), c.index()).sum() / (160.0 * 280.0);
    assert!(area(MapChannel::DrivableArea) > 0.05 && area(MapChannel::Lanes) > 0.05);
    assert!(area(MapChannel::Lanes) <= area(MapChannel::DrivableArea) + 0.05);
    // The SDV stands on a lane.
    let (r, c) = cfg.input.cell_at(Point::new(0.0, 0.0)).unwrap();
    assert_eq!(map[[MapChannel::Lanes.index(), r, c]], 1.0);

    let tagger = TrackTagger { grid: cfg.output, ..Default::default() };
    let tagged = tagger.tag(&log).unwrap();
    let (y, mask) = targets(&tagged[frame], log.map.as_ref(), &cfg);
    assert_eq!(y.shape(), &[19, 80, 140]);
    let k = |a: Attribute| Attribute::ALL.iter().position(|&x| x == a).unwrap();
    // Densities are supervised everywhere and sum to the number of vehicles in view.
    assert_eq!(mask.index_axis(ndarray::Axis(0), k(Attribute::VehicleDensity)).sum(), 80.0 * 140.0);
    // Vehicle tags are supervised only where vehicles are, and positive only there.
    let stopped = k(Attribute::Stopped);
    for ((_, r, c), v) in
        y.index_axis(ndarray::Axis(0), stopped).indexed_iter().map(|((r, c), v)| ((stopped, r, c), v))
    {
        if *v > 0.0 {
            assert_eq!(mask[[stopped, r, c]], 1.0, "a positive outside the mask at {r},{c}");
        }
    }
    assert!(mask.index_axis(ndarray::Axis(0), stopped).sum() < 80.0 * 140.0 / 4.0);
}
