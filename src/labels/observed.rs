//! Which actors the LiDAR saw: the ground truth a sensor can be held to.
//!
//! A simulator knows every actor, also those hidden behind buildings or other vehicles;
//! annotated datasets label what the sensors show (an actor with LiDAR returns on it), and
//! no tagger that reads the sensors can tag more. [`observed_actors`] counts the returns of
//! one sweep (the newest at or before the frame, the one the rasterizer puts in front)
//! inside each actor's box and marks the actors with at least `min_points` of them.
//!
//! A return counts when it lies in the box grown by [`MARGIN_M`] sideways and lengthwise,
//! and at least [`ABOVE_GROUND_M`] above the box's bottom (so that the ground around a
//! box is not mistaken for it). The box is moved back along its velocity by the time
//! between the sweep and the actor frame.

use crate::log::{ActorFrame, Log};

/// Grows each box by this much on every side, for pose and timing noise.
pub const MARGIN_M: f64 = 0.25;
/// A return must be this far above the box's bottom (box centre minus half its height).
pub const ABOVE_GROUND_M: f64 = 0.2;
/// The ground truth's default for a sensor tagger (training targets, `sdvsearch eval`,
/// `eval-queries`): one return on the actor.
pub const DEFAULT_MIN_POINTS: usize = 1;
/// The ground truth's actors in words, for reports.
pub fn describe(min_lidar_points: usize) -> String {
    match min_lidar_points {
        0 => "every actor of the tracks".into(),
        1 => "the actors with a LiDAR return on them".into(),
        n => format!("the actors with at least {n} LiDAR returns on them"),
    }
}

/// Side of the cells the returns are binned into.
const CELL_M: f64 = 2.0;
/// Returns further than this from the sensor (horizontally) are ignored: no tag grid
/// reaches that far.
const MAX_RANGE_M: f64 = 250.0;

/// One sweep's returns in the map frame, binned into square cells for box queries.
struct BinnedSweep {
    /// The cell grid's lower corner (map frame) and size.
    x0: f64,
    y0: f64,
    nx: usize,
    ny: usize,
    /// `start[c]..start[c + 1]` are cell `c`'s returns in `points`.
    start: Vec<u32>,
    points: Vec<[f64; 3]>,
}

impl BinnedSweep {
    fn new(points: impl Iterator<Item = [f64; 3]>, centre: [f64; 3]) -> BinnedSweep {
        let (x0, y0) = (centre[0] - MAX_RANGE_M, centre[1] - MAX_RANGE_M);
        let n = (2.0 * MAX_RANGE_M / CELL_M).ceil() as usize;
        let mut cells = Vec::new();
        let mut kept = Vec::new();
        for p in points {
            let (cx, cy) = (((p[0] - x0) / CELL_M).floor(), ((p[1] - y0) / CELL_M).floor());
            // Also drops NaN coordinates: every comparison with NaN is false.
            if cx >= 0.0 && cy >= 0.0 && cx < n as f64 && cy < n as f64 {
                cells.push(cy as usize * n + cx as usize);
                kept.push(p);
            }
        }
        // A counting sort of the returns by cell.
        let mut start = vec![0u32; n * n + 1];
        for &c in &cells {
            start[c + 1] += 1;
        }
        for c in 0..n * n {
            start[c + 1] += start[c];
        }
        let mut next = start.clone();
        let mut points = vec![[0.0; 3]; kept.len()];
        for (&c, p) in cells.iter().zip(kept) {
            points[next[c] as usize] = p;
            next[c] += 1;
        }
        BinnedSweep { x0, y0, nx: n, ny: n, start, points }
    }

    /// The returns in cells overlapping the axis-aligned rectangle `[x_lo, x_hi] x [y_lo, y_hi]`.
    fn near(&self, x_lo: f64, x_hi: f64, y_lo: f64, y_hi: f64) -> impl Iterator<Item = &[f64; 3]> {
        let cell = |v: f64, o: f64, n: usize| ((v - o) / CELL_M).floor().clamp(0.0, n as f64 - 1.0) as usize;
        let outside = x_hi < self.x0
            || y_hi < self.y0
            || x_lo >= self.x0 + self.nx as f64 * CELL_M
            || y_lo >= self.y0 + self.ny as f64 * CELL_M
            || !(x_lo.is_finite() && x_hi.is_finite() && y_lo.is_finite() && y_hi.is_finite());
        let (cx0, cx1) = (cell(x_lo, self.x0, self.nx), cell(x_hi, self.x0, self.nx));
        let (cy0, cy1) = (cell(y_lo, self.y0, self.ny), cell(y_hi, self.y0, self.ny));
        let rows = if outside { 0..0 } else { cy0..cy1 + 1 };
        rows.flat_map(move |cy| {
            let a = self.start[cy * self.nx + cx0] as usize;
            let b = self.start[cy * self.nx + cx1 + 1] as usize;
            self.points[a..b].iter()
        })
    }
}

/// Per actor of `frame`, whether at least `min_points` returns of the newest sweep at or
/// before the frame lie on it (the SDV itself always counts as observed). With no such
/// sweep, or no ego pose for it, no other actor is observed.
pub fn observed_actors(log: &Log, frame: &ActorFrame, min_points: usize) -> Vec<bool> {
    let mut out: Vec<bool> = frame.actors.iter().map(|a| a.is_sdv || min_points == 0).collect();
    if min_points == 0 {
        return out;
    }
    let newest = log.sweeps.partition_point(|s| s.time <= frame.time);
    let Some(sweep) = newest.checked_sub(1).map(|i| &log.sweeps[i]) else { return out };
    let Some(ego) = log.ego_pose_at(sweep.time) else { return out };
    let sensor = ego.compose(&log.ego_from_lidar);
    let m = sensor.matrix();
    let to_map = |p: &[f32; 3]| {
        let (x, y, z) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        [
            m[0][0] * x + m[0][1] * y + m[0][2] * z + m[0][3],
            m[1][0] * x + m[1][1] * y + m[1][2] * z + m[1][3],
            m[2][0] * x + m[2][1] * y + m[2][2] * z + m[2][3],
        ]
    };
    let binned = BinnedSweep::new(sweep.points.iter().map(to_map), sensor.translation);
    // Seconds from the sweep to the frame (positive when the sweep is older).
    let dt = (frame.time as f64 - sweep.time as f64) * 1e-9;
    for (seen, a) in out.iter_mut().zip(&frame.actors) {
        if *seen {
            continue;
        }
        let (cx, cy) = (a.x - a.velocity[0] * dt, a.y - a.velocity[1] * dt);
        let (hl, hw) = (a.size[0].max(0.0) / 2.0 + MARGIN_M, a.size[1].max(0.0) / 2.0 + MARGIN_M);
        let (bottom, top) = (a.z - a.size[2].max(0.0) / 2.0, a.z + a.size[2].max(0.0) / 2.0 + MARGIN_M);
        let (s, c) = a.yaw.sin_cos();
        let reach = hl.hypot(hw);
        let mut count = 0;
        for p in binned.near(cx - reach, cx + reach, cy - reach, cy + reach) {
            let (dx, dy) = (p[0] - cx, p[1] - cy);
            let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
            if u.abs() <= hl && v.abs() <= hw && p[2] >= bottom + ABOVE_GROUND_M && p[2] <= top {
                count += 1;
                if count >= min_points {
                    *seen = true;
                    break;
                }
            }
        }
    }
    out
}

/// The frame with only the actors [`observed_actors`] marks.
pub fn observed_frame(log: &Log, frame: &ActorFrame, min_points: usize) -> ActorFrame {
    if min_points == 0 {
        return frame.clone();
    }
    let seen = observed_actors(log, frame, min_points);
    ActorFrame {
        time: frame.time,
        actors: frame.actors.iter().zip(seen).filter(|(_, s)| *s).map(|(a, _)| a.clone()).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Pose3;
    use crate::log::{ActorClass, ActorState, EgoPose, LogMeta, Sweep};

    fn actor(id: &str, x: f64, y: f64, yaw: f64) -> ActorState {
        ActorState {
            track_id: id.into(),
            class: ActorClass::Vehicle,
            x,
            y,
            z: 0.75,
            yaw,
            size: [4.5, 1.8, 1.5],
            velocity: [0.0, 0.0],
            is_sdv: false,
        }
    }

    fn log_with(points: Vec<[f32; 3]>, ego: Pose3) -> Log {
        Log {
            meta: LogMeta::default(),
            map: None,
            sweeps: vec![Sweep { time: 100, points, intensity: None }],
            ego_poses: vec![EgoPose { time: 100, map_from_ego: ego }],
            ego_from_lidar: Pose3::from_xyz_yaw(0.0, 0.0, 0.0, 0.0),
            pose_note: None,
            actors: Vec::new(),
            tags: Vec::new(),
        }
    }

    #[test]
    fn an_actor_counts_as_observed_with_returns_on_its_box_above_the_ground() {
        // The SDV at (10, 5) heading +y: sensor points are in its frame, so a point 20 m
        // ahead of it is at map (10, 25).
        let ego = Pose3::from_xyz_yaw(10.0, 5.0, 0.0, std::f64::consts::FRAC_PI_2);
        let points = vec![
            [20.0, 0.0, 1.0],  // on actor `a` (map (10, 25)), 1 m up
            [20.5, 0.3, 0.9],  // also on `a`
            [-30.0, 0.0, 0.1], // at `b` (map (10, -25)) but ground: below 0.2 m over its bottom
            [0.0, -40.0, 1.0], // on `c` (map (50, 5)), a box rotated by 90 degrees
        ];
        let log = log_with(points, ego);
        let frame = ActorFrame {
            time: 100,
            actors: vec![
                actor("a", 10.0, 25.0, 0.0),
                actor("b", 10.0, -25.0, 0.0),
                actor("c", 50.0, 5.0, std::f64::consts::FRAC_PI_2),
                actor("d", 80.0, 80.0, 0.0),
                ActorState { is_sdv: true, ..actor("sdv", 10.0, 5.0, 0.0) },
            ],
        };
        assert_eq!(observed_actors(&log, &frame, 1), vec![true, false, true, false, true]);
        assert_eq!(observed_actors(&log, &frame, 2), vec![true, false, false, false, true]);
        assert_eq!(observed_actors(&log, &frame, 0), vec![true; 5]);
        let kept = observed_frame(&log, &frame, 1);
        let ids: Vec<&str> = kept.actors.iter().map(|a| a.track_id.as_str()).collect();
        assert_eq!(ids, ["a", "c", "sdv"]);
    }

    #[test]
    fn a_moving_actor_is_looked_for_where_it_was_at_the_sweep() {
        let log = log_with(vec![[20.0, 0.0, 1.0]], Pose3::from_xyz_yaw(0.0, 0.0, 0.0, 0.0));
        // At the frame (0.5 s after the sweep) the actor is 10 m further on at 20 m/s.
        let moving = ActorState { velocity: [20.0, 0.0], ..actor("m", 30.0, 0.0, 0.0) };
        let frame = ActorFrame { time: 100 + 500_000_000, actors: vec![moving.clone()] };
        assert_eq!(observed_actors(&log, &frame, 1), vec![true]);
        let parked = ActorState { velocity: [0.0, 0.0], ..moving };
        let frame = ActorFrame { time: 100 + 500_000_000, actors: vec![parked] };
        assert_eq!(observed_actors(&log, &frame, 1), vec![false]);
    }

    #[test]
    fn without_a_sweep_before_the_frame_only_the_sdv_is_observed() {
        let log = log_with(vec![[20.0, 0.0, 1.0]], Pose3::from_xyz_yaw(0.0, 0.0, 0.0, 0.0));
        let sdv = ActorState { is_sdv: true, ..actor("sdv", 0.0, 0.0, 0.0) };
        let frame = ActorFrame { time: 50, actors: vec![actor("a", 20.0, 0.0, 0.0), sdv] };
        assert_eq!(observed_actors(&log, &frame, 1), vec![false, true]);
    }
}
