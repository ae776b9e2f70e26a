//! The sensors: [`SensorModel`] with the beam tables of real Velodyne units (elevations,
//! azimuth offsets, columns per turn), their range, noise and dropout, and validation.

use std::f64::consts::PI;

use crate::geom::wrap_angle;
use crate::log::Nanos;

/// A spinning LiDAR's beam pattern and error model.
#[derive(Clone, Debug, PartialEq)]
pub struct SensorModel {
    pub name: String,
    /// Elevation of each laser in degrees (positive up), in laser-id (reporting) order.
    pub elevations_deg: Vec<f32>,
    /// Rotational offset of each laser in degrees, clockwise positive like the rotation,
    /// same length as `elevations_deg`; empty means all zero. Applied rounded to whole
    /// columns (exact for the VLP-32C's ±1.4° / ±4.2° at 0.2°).
    pub azimuth_offsets_deg: Vec<f32>,
    /// Columns (firings per laser) per revolution.
    pub azimuth_steps: usize,
    /// Revolutions per second (the sweep rate).
    pub rotation_hz: f64,
    /// Returns closer than this are not reported (the blind zone), metres.
    pub min_range: f64,
    /// Nothing beyond this range is reported, metres.
    pub max_range: f64,
    /// Standard deviation of the range error along the ray, metres.
    pub range_noise_std: f64,
    /// Ranges are reported in multiples of this (0: not quantised), metres.
    pub range_resolution: f64,
    /// Probability that a ray which hit something reports nothing. Car windows lose 30 %
    /// more on top; 0 turns all random loss off.
    pub dropout: f64,
}

pub(super) const VLP32C_ELEVATIONS_DEG: [f32; 32] = [
    -25.0, -1.0, -1.667, -15.639, -11.31, 0.0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148, -5.333, 1.333,
    0.667, -4.0, -4.667, 1.667, 1.0, -3.667, -3.333, 3.333, 2.333, -2.667, -3.0, 7.0, 4.667, -2.333, -2.0,
    15.0, 10.333, -1.333,
];

pub(super) const VLP32C_AZIMUTH_OFFSETS_DEG: [f32; 32] = [
    1.4, -4.2, 1.4, -1.4, 1.4, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4, -1.4, 4.2, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4,
    -4.2, 4.2, -1.4, 1.4, -1.4, 1.4, -1.4, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4,
];

pub(super) const VLP16_ELEVATIONS_DEG: [f32; 16] =
    [-15.0, 1.0, -13.0, 3.0, -11.0, 5.0, -9.0, 7.0, -7.0, 9.0, -5.0, 11.0, -3.0, 13.0, -1.0, 15.0];

impl Default for SensorModel {
    fn default() -> SensorModel {
        SensorModel::vlp32c()
    }
}

impl SensorModel {
    /// Velodyne VLP-32C at 10 Hz: 32 non-uniform lasers from -25° to +15°, 1800 columns.
    /// Table from the VLP-32C User Manual (see the module docs).
    pub fn vlp32c() -> SensorModel {
        SensorModel {
            name: "VLP-32C".to_string(),
            elevations_deg: VLP32C_ELEVATIONS_DEG.to_vec(),
            azimuth_offsets_deg: VLP32C_AZIMUTH_OFFSETS_DEG.to_vec(),
            azimuth_steps: 1800,
            rotation_hz: 10.0,
            min_range: 1.0,
            max_range: 100.0,
            range_noise_std: 0.03,
            range_resolution: 0.004,
            dropout: 0.01,
        }
    }

    /// Velodyne HDL-64E S2/S3 at 10 Hz, nominal 64-laser pattern (+2° to -24.33°),
    /// 2083 columns. Table from the HDL-64E user's manual (see the module docs).
    pub fn hdl64e() -> SensorModel {
        let upper = (0..32).map(|i| 2.0 - i as f32 / 3.0);
        let lower = (0..32).map(|i| -8.833 - i as f32 * 0.5);
        SensorModel {
            name: "HDL-64E".to_string(),
            elevations_deg: upper.chain(lower).collect(),
            azimuth_offsets_deg: Vec::new(),
            azimuth_steps: 2083,
            rotation_hz: 10.0,
            min_range: 1.0,
            max_range: 100.0,
            range_noise_std: 0.02,
            range_resolution: 0.002,
            dropout: 0.01,
        }
    }

    /// Velodyne VLP-16 (Puck) at 10 Hz: 16 lasers from -15° to +15°, 1800 columns.
    pub fn vlp16() -> SensorModel {
        SensorModel {
            name: "VLP-16".to_string(),
            elevations_deg: VLP16_ELEVATIONS_DEG.to_vec(),
            azimuth_offsets_deg: Vec::new(),
            azimuth_steps: 1800,
            rotation_hz: 10.0,
            min_range: 1.0,
            max_range: 100.0,
            range_noise_std: 0.03,
            range_resolution: 0.002,
            dropout: 0.01,
        }
    }

    /// A small sensor for fast tests: the VLP-16 pattern with 360 columns (5,760 rays).
    pub fn test_sensor() -> SensorModel {
        SensorModel { name: "test-16x360".to_string(), azimuth_steps: 360, ..SensorModel::vlp16() }
    }

    pub fn beams(&self) -> usize {
        self.elevations_deg.len()
    }

    /// Rays fired per sweep (beams x columns).
    pub fn rays_per_sweep(&self) -> usize {
        self.beams() * self.azimuth_steps
    }

    /// Sweep period in nanoseconds.
    pub fn sweep_period(&self) -> Nanos {
        (1e9 / self.rotation_hz).round() as Nanos
    }

    /// The direction column `column` looks at: counter-clockwise from the sensor's +x axis,
    /// radians in (-pi, pi].
    pub fn column_azimuth(&self, column: usize) -> f64 {
        wrap_angle(PI - column as f64 * std::f64::consts::TAU / self.azimuth_steps as f64)
    }

    /// The column shift of each laser's rotational offset.
    pub(super) fn beam_shifts(&self) -> Vec<usize> {
        let n = self.azimuth_steps as i64;
        let step_deg = 360.0 / self.azimuth_steps as f64;
        (0..self.beams())
            .map(|b| {
                let off = self.azimuth_offsets_deg.get(b).copied().unwrap_or(0.0) as f64;
                ((off / step_deg).round() as i64).rem_euclid(n) as usize
            })
            .collect()
    }

    /// Why this model cannot be simulated, if it cannot.
    pub fn validate(&self) -> Result<(), String> {
        if self.elevations_deg.is_empty() {
            return Err(format!("sensor {} has no beams", self.name));
        }
        if self.azimuth_steps == 0 {
            return Err(format!("sensor {} has no columns", self.name));
        }
        if !self.azimuth_offsets_deg.is_empty() && self.azimuth_offsets_deg.len() != self.elevations_deg.len()
        {
            return Err(format!(
                "sensor {} has {} azimuth offsets for {} beams",
                self.name,
                self.azimuth_offsets_deg.len(),
                self.elevations_deg.len()
            ));
        }
        if self.elevations_deg.iter().any(|e| !e.is_finite() || e.abs() >= 89.0) {
            return Err(format!("sensor {} has an elevation outside (-89°, 89°)", self.name));
        }
        let ok = self.min_range >= 0.0 && self.max_range > self.min_range && self.max_range.is_finite();
        if !ok
            || !(0.0..=1.0).contains(&self.dropout)
            || self.range_noise_std < 0.0
            || self.range_resolution < 0.0
        {
            return Err(format!("sensor {} has invalid ranges, noise or dropout", self.name));
        }
        Ok(())
    }
}
