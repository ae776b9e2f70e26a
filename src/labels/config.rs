//! Every threshold and time window of the ground-truth rules, in one place.

use serde::{Deserialize, Serialize};

/// Thresholds and windows of [`crate::labels::label_log`]. Speeds in m/s,
/// accelerations in m/s², times in seconds, distances in metres, angles in degrees.
/// Windows written "±w" are centred on the labelled frame and use both past and future
/// samples of the track (ground truth may look ahead); near a track's ends they are
/// truncated to the samples that exist. `docs/ATTRIBUTES.md` states each rule in full.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LabelConfig {
    // --- tracks ---
    /// A track whose consecutive samples are further apart than this is split into
    /// independent segments (the actor left and came back); windows never cross a gap.
    pub track_max_gap_s: f64,

    // --- speed and acceleration ---
    /// Causal kinematics: the speed and acceleration fits use the samples of the trailing
    /// window `[t - width, t]` only, and a braking run is tagged from the sample where it
    /// has lasted `braking_min_duration_s` on; what a tagger that sees past sweeps only can
    /// know. Off: centred windows (`t ± width / 2`) and whole runs (the labels before
    /// causal ones: speed 0.5 s, acceleration 1.0 s, braking at least 0.3 s).
    pub causal: bool,
    /// Full width of the centred window of the local linear fit that smooths speed.
    pub speed_window_s: f64,
    /// Full width of the centred window of the local linear fit whose slope is the
    /// longitudinal acceleration (d speed / dt).
    pub accel_window_s: f64,
    /// When every reported velocity of a track is zero but its box moves more than this
    /// in total, speed is taken from position differences instead.
    pub velocity_fallback_min_travel_m: f64,

    // --- parked / stopped ---
    /// Smoothed speed below which a vehicle is stationary (`stopped` unless `parked`).
    pub stationary_max_speed: f64,
    /// A stationary run at least this long qualifies for `parked` even when the track is
    /// seen moving at other times (a run covering the whole track always qualifies).
    pub parked_min_stationary_s: f64,
    /// `parked` needs the box centre at least this fraction of the half lane width away
    /// from the centerline of every vehicle or bus lane that contains it (0.5: in the
    /// outer half of the lane, towards a boundary, or off the lanes entirely).
    pub parked_min_lane_offset_frac: f64,

    // --- braking ---
    /// `braking` when the acceleration is below minus this...
    pub braking_decel: f64,
    /// ...while the smoothed speed is above this.
    pub braking_min_speed: f64,
    /// Braking runs shorter than this are dropped (de-flickering).
    pub braking_min_duration_s: f64,

    // --- lane matching ---
    /// A lane is a matching candidate when the centre is within half its width plus this
    /// of its centerline...
    pub match_max_extra_offset_m: f64,
    /// ...and the box heading is within this of the lane direction.
    pub match_max_heading_diff_deg: f64,
    /// Viterbi cost of leaving all lanes (per sample) relative to a perfectly centred match
    /// (0); a match costs (distance / half width)² + (heading diff / 30°)².
    pub match_offroad_cost: f64,
    /// Viterbi cost of switching to a left or right neighbour lane.
    pub match_lane_change_cost: f64,
    /// Viterbi cost of switching to an unconnected lane.
    pub match_jump_cost: f64,

    // --- keeping lane ---
    /// `keeping_lane` needs at least this smoothed speed...
    pub keep_lane_min_speed: f64,
    /// ...and lane matches that stay on one successor chain within ±this.
    pub keep_lane_window_s: f64,

    // --- turns ---
    /// Full width of the centred window for the heading-change rule...
    pub turn_window_s: f64,
    /// ...which tags a turn when the heading changes by more than this within the window
    /// while the vehicle is inside an intersection polygon and not matched to an
    /// intersection lane (on one, the lane's `turn_direction` decides).
    pub turn_min_heading_change_deg: f64,

    // --- lane changes ---
    /// A lane change spans from when the centre last sat within this of the old lane's
    /// centerline to when it first sits within this of the new one's...
    pub lane_change_settled_offset_m: f64,
    /// ...or, before that, when its lateral motion stops (slower than this, m/s, between
    /// two samples; a vehicle may settle off-centre)...
    pub lane_change_min_lateral_speed: f64,
    /// ...and at most this long before and after the moment it crosses into the new lane.
    pub lane_change_max_half_s: f64,
    /// Lane switches slower than this are ignored (a stopped car's jitter).
    pub lane_change_min_speed: f64,

    // --- interactions ---
    /// A lead vehicle is in a follower's path when its centre is within this of the
    /// follower's lane chain centerline (or of its heading ray when off the map).
    pub corridor_half_width_m: f64,
    /// `blocked_by`: the follower's smoothed speed is below this...
    pub blocked_max_speed: f64,
    /// ...the nearest lead in its path is slower than this...
    pub blocked_lead_max_speed: f64,
    /// ...and the bumper-to-bumper gap to it is at most this.
    pub blocked_max_gap_m: f64,
    /// `braking_for`: the follower is `braking` and the gap to the nearest lead in its path
    /// is at most `braking_for_min_gap_m + braking_for_headway_s * speed`...
    pub braking_for_headway_s: f64,
    pub braking_for_min_gap_m: f64,
    /// ...and the lead does not pull away faster than this (lead speed along the path
    /// <= follower speed + this).
    pub braking_for_closing_tolerance: f64,

    // --- densities ---
    /// Whether the SDV counts in `vehicle_density`. Off by default: the SDV sits at the
    /// grid's centre in every frame and is not an observed actor.
    pub sdv_in_vehicle_density: bool,
}

impl Default for LabelConfig {
    fn default() -> LabelConfig {
        LabelConfig {
            track_max_gap_s: 1.0,
            causal: true,
            speed_window_s: 0.5,
            accel_window_s: 0.6,
            velocity_fallback_min_travel_m: 1.0,
            stationary_max_speed: 0.5,
            parked_min_stationary_s: 10.0,
            parked_min_lane_offset_frac: 0.5,
            braking_decel: 1.5,
            braking_min_speed: 1.0,
            braking_min_duration_s: 0.2,
            match_max_extra_offset_m: 1.0,
            match_max_heading_diff_deg: 60.0,
            match_offroad_cost: 4.0,
            match_lane_change_cost: 2.0,
            match_jump_cost: 12.0,
            keep_lane_min_speed: 1.0,
            keep_lane_window_s: 1.0,
            turn_window_s: 6.0,
            turn_min_heading_change_deg: 45.0,
            lane_change_settled_offset_m: 0.3,
            lane_change_min_lateral_speed: 0.15,
            lane_change_max_half_s: 3.0,
            lane_change_min_speed: 1.0,
            corridor_half_width_m: 1.5,
            blocked_max_speed: 1.0,
            blocked_lead_max_speed: 1.0,
            blocked_max_gap_m: 10.0,
            braking_for_headway_s: 3.0,
            braking_for_min_gap_m: 5.0,
            braking_for_closing_tolerance: 0.5,
            sdv_in_vehicle_density: false,
        }
    }
}
