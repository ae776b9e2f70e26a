//! [`TrafficConfig`]: the knobs of a traffic run, their defaults and why they have
//! them, their validation and the per-consumer seeds derived from the run seed.

use super::{Result, SumoError};
use crate::sim::net::fnv1a;

/// How a traffic run is set up. The defaults aim at busy urban traffic around the SDV:
/// see the field docs for what each knob makes happen and why it has its value.
#[derive(Clone, Debug, PartialEq)]
pub struct TrafficConfig {
    /// Seeds every random choice (trips, parking, SUMO's `--seed`).
    pub seed: u64,
    /// Simulated seconds before recording starts, for traffic to build up. 60 s fills the
    /// network to the target density (vehicles depart all over the network, not only at
    /// its fringe) and gives traffic lights time to form queues.
    pub warmup_s: f64,
    /// Recorded seconds after the warm-up.
    pub record_s: f64,
    /// Simulation and FCD step (SUMO `--step-length`); 0.1 s is the LiDAR frame rate.
    pub step_s: f64,
    /// Target moving vehicles per km of vehicle lane when recording starts. 12/km is
    /// busy city traffic well below jam density (~140/km): 10-40 vehicles within 120 m
    /// of the SDV that brake for leaders, queue at red lights and change lanes to
    /// overtake, while junctions still clear (at 16-22/km grids and Berlin's priority
    /// junctions start to lock up and the SDV spends most of the recording standing).
    pub vehicle_density_per_km: f64,
    /// Overrides the density with a fixed departure period (seconds between vehicles).
    pub vehicle_period_s: Option<f64>,
    /// Target cyclists per km of vehicle lane (they ride in traffic on generated networks).
    pub bicycle_density_per_km: f64,
    /// Target pedestrians per km of sidewalk; 30/km puts several people on every block.
    pub pedestrian_density_per_km: f64,
    /// Overrides the pedestrian density with a fixed departure period.
    pub pedestrian_period_s: Option<f64>,
    /// Share of kerb-side parking slots (6 m each) that hold a parked vehicle.
    pub parked_fraction: f64,
    /// Kerb parking is only placed within this distance of the part of the SDV's route it
    /// can reach during the run (vehicles elsewhere would only cost simulation time).
    pub parking_radius_m: f64,
    /// Share of background vehicles that stop once in their lane (double parking,
    /// deliveries) for 10-40 s, blocking the lane for the vehicles behind them. Never on
    /// the first two edges of the SDV's route, where it would trap the SDV at departure.
    pub double_parking_rate: f64,
    /// Delivery vans placed stopping in the lane ahead of the SDV during the recording,
    /// so that the SDV (and traffic around it) is blocked or changes lanes around them.
    pub sdv_blockers: u32,
    /// FCD recording radius around the SDV (SUMO `--device.fcd.radius`).
    pub fcd_radius_m: f64,
    /// Lane changes take this long instead of one step (SUMO `--lanechange.duration`).
    pub lanechange_duration_s: f64,
    /// The SDV departs this long before recording starts, so it is up to speed.
    pub sdv_depart_lead_s: f64,
    /// The SDV's maximum speed (a cautious urban robotaxi).
    pub sdv_max_speed: f64,
    /// SUMO `--time-to-teleport`: how long a vehicle may be stuck before SUMO moves it.
    pub time_to_teleport_s: f64,
    /// SDVs driving in one run (ids `sdv`, `sdv1`, `sdv2`, ...), each recorded as its own
    /// log. One run serves several logs, so SUMO's start-up, demand generation and warm-up
    /// are paid once per batch instead of once per log.
    pub sdv_count: usize,
}

impl Default for TrafficConfig {
    fn default() -> TrafficConfig {
        TrafficConfig {
            seed: 0,
            warmup_s: 60.0,
            record_s: 25.0,
            step_s: 0.1,
            vehicle_density_per_km: 12.0,
            vehicle_period_s: None,
            bicycle_density_per_km: 1.0,
            pedestrian_density_per_km: 30.0,
            pedestrian_period_s: None,
            parked_fraction: 0.45,
            parking_radius_m: 250.0,
            double_parking_rate: 0.04,
            sdv_blockers: 1,
            fcd_radius_m: 120.0,
            lanechange_duration_s: 3.0,
            sdv_depart_lead_s: 15.0,
            sdv_max_speed: 15.3,
            time_to_teleport_s: 300.0,
            sdv_count: 1,
        }
    }
}

impl TrafficConfig {
    pub(super) fn validate(&self) -> Result<()> {
        let pos = |v: f64, name: &str| -> Result<()> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(SumoError::Config(format!("{name} must be a positive number, got {v}")))
            }
        };
        let nonneg = |v: f64, name: &str| -> Result<()> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(SumoError::Config(format!("{name} must be zero or positive, got {v}")))
            }
        };
        pos(self.record_s, "record_s")?;
        pos(self.step_s, "step_s")?;
        if self.step_s > 1.0 {
            return Err(SumoError::Config(format!("step_s must be at most 1 s, got {}", self.step_s)));
        }
        nonneg(self.warmup_s, "warmup_s")?;
        nonneg(self.vehicle_density_per_km, "vehicle_density_per_km")?;
        nonneg(self.bicycle_density_per_km, "bicycle_density_per_km")?;
        nonneg(self.pedestrian_density_per_km, "pedestrian_density_per_km")?;
        nonneg(self.parking_radius_m, "parking_radius_m")?;
        nonneg(self.lanechange_duration_s, "lanechange_duration_s")?;
        nonneg(self.sdv_depart_lead_s, "sdv_depart_lead_s")?;
        pos(self.fcd_radius_m, "fcd_radius_m")?;
        pos(self.sdv_max_speed, "sdv_max_speed")?;
        pos(self.time_to_teleport_s, "time_to_teleport_s")?;
        if self.sdv_count == 0 || self.sdv_count > 32 {
            return Err(SumoError::Config(format!(
                "sdv_count must be within [1, 32], got {}",
                self.sdv_count
            )));
        }
        for (v, name) in
            [(self.parked_fraction, "parked_fraction"), (self.double_parking_rate, "double_parking_rate")]
        {
            if !(0.0..=1.0).contains(&v) {
                return Err(SumoError::Config(format!("{name} must be within [0, 1], got {v}")));
            }
        }
        for (v, name) in
            [(self.vehicle_period_s, "vehicle_period_s"), (self.pedestrian_period_s, "pedestrian_period_s")]
        {
            if let Some(v) = v {
                pos(v, name)?;
            }
        }
        Ok(())
    }

    /// A seed for one consumer, derived from the run seed.
    pub(super) fn sub_seed(&self, tag: &str) -> u64 {
        let mut bytes = self.seed.to_le_bytes().to_vec();
        bytes.extend_from_slice(tag.as_bytes());
        fnv1a(&bytes) % 2_000_000_000
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_values_are_named() {
        TrafficConfig::default().validate().unwrap();
        let bad = |f: fn(&mut TrafficConfig), name: &str| {
            let mut c = TrafficConfig::default();
            f(&mut c);
            let err = c.validate().unwrap_err().to_string();
            assert!(err.contains(name), "{err}");
        };
        bad(|c| c.record_s = 0.0, "record_s");
        bad(|c| c.step_s = 2.0, "step_s");
        bad(|c| c.warmup_s = -1.0, "warmup_s");
        bad(|c| c.vehicle_density_per_km = f64::NAN, "vehicle_density_per_km");
        bad(|c| c.parked_fraction = 1.5, "parked_fraction");
        bad(|c| c.double_parking_rate = -0.1, "double_parking_rate");
        bad(|c| c.sdv_count = 0, "sdv_count");
        bad(|c| c.sdv_count = 33, "sdv_count");
        bad(|c| c.vehicle_period_s = Some(0.0), "vehicle_period_s");
        bad(|c| c.fcd_radius_m = f64::INFINITY, "fcd_radius_m");
    }

    #[test]
    fn sub_seeds_are_stable_and_distinct() {
        let a = TrafficConfig { seed: 7, ..TrafficConfig::default() };
        let b = TrafficConfig { seed: 8, ..TrafficConfig::default() };
        assert_eq!(a.sub_seed("parking"), a.clone().sub_seed("parking"));
        assert_ne!(a.sub_seed("parking"), a.sub_seed("vehicles"));
        assert_ne!(a.sub_seed("parking"), b.sub_seed("parking"));
        // SUMO's --seed takes an int: seeds stay below 2e9.
        for tag in ["sumo", "vehicles", "persons", "sdv0", "blockers1"] {
            assert!(a.sub_seed(tag) < 2_000_000_000);
        }
    }
}
