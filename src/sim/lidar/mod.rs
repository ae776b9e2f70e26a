//! A fast spinning-LiDAR simulator: casts one sweep of a real sensor's beam pattern into
//! a scene of buildings (static, from the HD map), oriented boxes (traffic, per sweep) and
//! the ground plane, and reports what the sensor would: points in the sensor frame in
//! firing order, with range noise, dropout and a per-material intensity.
//!
//! # Geometry and conventions
//!
//! The sensor frame is x forward, y left, z up (ROS REP 103, as the Velodyne ROS driver
//! publishes). The head spins clockwise seen from above, like every Velodyne: column `c`
//! of `N` looks at the clockwise azimuth `c * 360° / N` measured from the sensor's rear
//! (-x), i.e. at the counter-clockwise angle `pi - c * 2pi / N` from +x
//! ([`SensorModel::column_azimuth`]). Column 0 looks backwards, column `N / 4` left,
//! column `N / 2` forwards. Within a column the points come in laser-id order (the order
//! of [`SensorModel::elevations_deg`]), and a laser with a rotational offset (the VLP-32C
//! has them) points at its column's azimuth plus that offset, rounded to whole columns.
//! A ray that hits nothing within range gives no point, as with real sensors.
//!
//! # How it is fast
//!
//! When the sensor's z axis is vertical (a yaw-only `map_from_lidar`, the normal case for
//! a vehicle-mounted sensor on a flat road) every column is a vertical half-plane, so the
//! work splits into a cheap 2-D part per column and a tiny 1-D part per beam:
//!
//! 1. per sweep, every obstacle box and every building wall that faces the sensor within
//!    `max_range` (found through a grid built once in [`StaticScene::new`]) is binned by
//!    the azimuth interval it subtends;
//! 2. per column, the horizontal ray is intersected with the candidates of its bin only,
//!    giving horizontal-distance intervals `[t_in, t_out]` with a z extent, sorted by `t_in`;
//! 3. per beam, the elevation turns each interval's z extent into a distance window (the
//!    3-D slab test) and the nearest hit wins, with an early exit once the next interval
//!    starts beyond the best hit; the ground is a per-beam constant distance.
//!
//! A tilted sensor (any roll or pitch) takes an exact but slower per-ray path.
//!
//! # Sensor tables
//!
//! * [`SensorModel::vlp32c`]: Velodyne VLP-32C (Ultra Puck). Elevations and azimuth
//!   offsets per laser id are the "Laser ID / Vertical Angle / Azimuth Offset" table of
//!   the *VLP-32C User Manual* (Velodyne LiDAR, 63-9325), also in Velodyne's public
//!   `VLP-32C.xml` / ROS `VLP32C_db.yaml` calibrations. 0.2° azimuth resolution at 600 rpm
//!   (10 Hz, 1800 columns), range accuracy up to ±3 cm, 4 mm range resolution.
//! * [`SensorModel::hdl64e`]: Velodyne HDL-64E S2/S3, nominal pattern from the
//!   *HDL-64E S2/S3 User's Manual*: upper block of 32 lasers from +2° down to -8.33° in 1/3°
//!   steps, lower block of 32 lasers from -8.83° down to -24.33° in 1/2° steps; 0.1728°
//!   azimuth resolution at 600 rpm (2083 columns), accuracy < 2 cm. Real units ship with a
//!   per-unit calibration (`db.xml`) that moves each laser by fractions of a degree and
//!   adds rotational corrections; this nominal table has none.
//! * [`SensorModel::vlp16`] / [`SensorModel::test_sensor`]: Velodyne VLP-16, 16 lasers from
//!   -15° to +15° in 2° steps in the interleaved laser-id order of the *VLP-16 User Manual*
//!   (63-9243); the test sensor uses that table with only 360 columns (1°).
//!
//! Ranges are capped at 100 m by default (the VLP-32C is rated to 200 m, but returns from
//! dark surfaces at those ranges are rare and they cost time).
//!
//! One file per job: `sensor` holds the beam tables and error model, `scene` the static
//! buildings and the obstacle boxes, `caster` the per-sweep binning and ray casting, and
//! `output` what comes back (material, dropout, noise, intensity, the [`Returns`]).

mod caster;
mod output;
mod scene;
mod sensor;

pub use caster::{cast, Caster};
pub use output::{Returns, Surface};
pub use scene::{class_from_size, Obstacle, StaticScene};
pub use sensor::SensorModel;
