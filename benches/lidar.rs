//! LiDAR ray-casting cost per sweep on a synthetic but realistic city scene: a 4 x 4 grid
//! of 80 m blocks (2 to 4 buildings each, 8 to 35 m tall, some L-shaped) with 20 m streets,
//! 60 vehicles in the lanes and 30 pedestrians on the sidewalks around the sensor, which
//! drives along a street near the grid centre.
//!
//! Run with `cargo bench --bench lidar`; criterion reports time per sweep and rays/s
//! (its throughput line), medians in `target/criterion/lidar/*/new/estimates.json`.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sdvsearch::geom::{Point, Pose3};
use sdvsearch::log::map::Building;
use sdvsearch::log::HdMap;
use sdvsearch::sim::lidar::{Caster, Obstacle, Returns, SensorModel, StaticScene};

const BLOCK: f64 = 100.0;
const STREET: f64 = 20.0;
const SENSOR_HEIGHT: f64 = 1.9;

fn city(rng: &mut ChaCha8Rng) -> HdMap {
    let mut map = HdMap::new("bench-grid-4x4");
    let mut id = 0;
    for i in 0..4 {
        for j in 0..4 {
            let (x0, y0) = (i as f64 * BLOCK + STREET / 2.0, j as f64 * BLOCK + STREET / 2.0);
            let size = BLOCK - STREET;
            // Split the block into 2 x 2 lots, some merged, with setbacks.
            for (lx, ly) in [(0.0, 0.0), (0.5, 0.0), (0.0, 0.5), (0.5, 0.5)] {
                if rng.gen_bool(0.15) {
                    continue; // a yard or parking lot
                }
                let (ax, ay) = (x0 + lx * size + 2.0, y0 + ly * size + 2.0);
                let (w, d) = (size / 2.0 - 4.0, size / 2.0 - 4.0);
                let polygon = if rng.gen_bool(0.3) {
                    // L-shaped.
                    let (cx, cy) = (ax + w * 0.6, ay + d * 0.5);
                    vec![
                        Point::new(ax, ay),
                        Point::new(ax + w, ay),
                        Point::new(ax + w, cy),
                        Point::new(cx, cy),
                        Point::new(cx, ay + d),
                        Point::new(ax, ay + d),
                    ]
                } else {
                    vec![
                        Point::new(ax, ay),
                        Point::new(ax + w, ay),
                        Point::new(ax + w, ay + d),
                        Point::new(ax, ay + d),
                    ]
                };
                id += 1;
                map.buildings.insert(id, Building { id, polygon, height: rng.gen_range(8.0..35.0) });
            }
        }
    }
    map
}

/// Vehicles in the lanes and pedestrians on the sidewalks within about 80 m of `centre`.
fn traffic(rng: &mut ChaCha8Rng, centre: [f64; 2]) -> Vec<Obstacle> {
    let mut out = Vec::new();
    while out.len() < 90 {
        let pedestrian = out.len() >= 60;
        let along_x = rng.gen_bool(0.5);
        // Street centrelines are at multiples of BLOCK.
        let street = (rng.gen_range(1..4)) as f64 * BLOCK;
        let s = rng.gen_range(-80.0..80.0);
        let (offset, size, z) = if pedestrian {
            let side = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
            (side * rng.gen_range(7.5..9.5), [0.6, 0.6, 1.75], 0.875)
        } else {
            let lane = [-5.25, -1.75, 1.75, 5.25][rng.gen_range(0..4)];
            let truck = rng.gen_bool(0.1);
            let size = if truck { [10.0, 2.5, 3.4] } else { [4.6, 1.9, 1.5] };
            (lane, size, size[2] / 2.0)
        };
        let (x, y, yaw) = if along_x {
            (centre[0] + s, street + offset, if offset > 0.0 { std::f64::consts::PI } else { 0.0 })
        } else {
            (
                street + offset,
                centre[1] + s,
                if offset > 0.0 { std::f64::consts::FRAC_PI_2 } else { -std::f64::consts::FRAC_PI_2 },
            )
        };
        // Keep clear of the sensor's own vehicle.
        if (x - centre[0]).hypot(y - centre[1]) < 6.0 {
            continue;
        }
        out.push(Obstacle { center: [x, y, z], yaw: yaw + rng.gen_range(-0.05..0.05), size });
    }
    out
}

fn bench_sensor(c: &mut Criterion, name: &str, sensor: SensorModel, tilted: bool) {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let map = city(&mut rng);
    let scene = StaticScene::new(&map);
    // Driving north along the street at x = 200, between the cross streets.
    let start = [200.0 - 1.75, 130.0];
    let obstacles = traffic(&mut rng, [start[0], start[1] + 20.0]);
    let rays = sensor.rays_per_sweep() as u64;
    let mut caster = Caster::new(sensor);
    let mut out = Returns::default();
    let mut step = 0u32;
    let pose_at = |step: u32| {
        let pose = Pose3::from_xyz_yaw(
            start[0],
            start[1] + (step % 40) as f64,
            SENSOR_HEIGHT,
            std::f64::consts::FRAC_PI_2,
        );
        if tilted {
            let pitch: f64 = 2f64.to_radians();
            let q = [0.0, (pitch / 2.0).sin(), 0.0, (pitch / 2.0).cos()];
            pose.compose(&Pose3 { translation: [0.0; 3], rotation: q })
        } else {
            pose
        }
    };
    caster.cast_into(pose_at(0), &obstacles, &scene, 0.0, &mut rng, &mut out);
    let per_obstacle = out.points_per_obstacle(obstacles.len());
    eprintln!(
        "{name}: {} buildings ({} walls), {} obstacles ({} seen), {rays} rays -> {} points",
        scene.building_count(),
        scene.wall_count(),
        obstacles.len(),
        per_obstacle.iter().filter(|n| **n > 0).count(),
        out.len()
    );
    let mut group = c.benchmark_group("lidar");
    group.throughput(Throughput::Elements(rays));
    group.bench_function(name, |b| {
        b.iter(|| {
            step = step.wrapping_add(1);
            caster.cast_into(pose_at(step), black_box(&obstacles), &scene, 0.0, &mut rng, &mut out);
            black_box(out.len())
        })
    });
    group.finish();
}

fn lidar(c: &mut Criterion) {
    bench_sensor(c, "vlp32c", SensorModel::vlp32c(), false);
    bench_sensor(c, "hdl64e", SensorModel::hdl64e(), false);
    bench_sensor(c, "vlp32c_tilted_2deg", SensorModel::vlp32c(), true);
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(60);
    targets = lidar
}
criterion_main!(benches);
