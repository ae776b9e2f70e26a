//! Training-time augmentation of a batch: the same frame seen as another scene would give it.
//!
//! - **Rotation** of the whole bird's-eye scene about the SDV's origin, by an angle drawn
//!   uniformly from `±rotate_deg`: every input and target plane is resampled (nearest cell),
//!   the lane-direction channels are rotated as the angles they hold, and a cell whose source
//!   lies outside the grid is empty in the inputs and unsupervised in the masks.
//! - **Mirror flip** across the SDV's heading (left and right swapped), with probability
//!   `flip`: the lane-direction sine changes sign, the left- and right-turn lane channels
//!   swap, and so do the left/right attributes (turns, lane changes). Traffic then keeps to
//!   the other side of the road, as in a left-hand-traffic country.
//! - **LiDAR occupancy dropout**: each occupied LiDAR cell is emptied with probability
//!   `lidar_dropout` (sparser returns: range, rain, a dirty window).
//!
//! The sensor-level perturbations that need the points themselves (range noise, point
//! dropout, sweep-timing jitter) happen when the frames are rasterized
//! ([`crate::raster::SensorNoise`]). Intensity jitter has nothing to act on: the rasterizer
//! reads occupancy only, never intensity.
//!
//! Every draw depends on the run's seed, the step and the batch slot alone, so a resumed run
//! sees the augmentations an uninterrupted one would.

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::labels::{Attribute, BevGrid};
use crate::model::Input;
use crate::raster::MapChannel;

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Augment {
    /// Largest rotation of the scene, degrees (0: none).
    pub rotate_deg: f64,
    /// Probability of a mirror flip (0: none).
    pub flip: f64,
    /// Probability that an occupied LiDAR cell is emptied (0: none).
    pub lidar_dropout: f64,
}

impl Default for Augment {
    fn default() -> Augment {
        Augment::NONE
    }
}

/// What one frame of a batch gets.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Draw {
    angle: f64,
    flip: bool,
    dropout_seed: u64,
}

impl Augment {
    pub const NONE: Augment = Augment { rotate_deg: 0.0, flip: 0.0, lidar_dropout: 0.0 };

    pub fn is_none(&self) -> bool {
        self.rotate_deg <= 0.0 && self.flip <= 0.0 && self.lidar_dropout <= 0.0
    }

    /// Checks the settings; an error names the one out of range.
    pub fn validate(&self) -> anyhow::Result<()> {
        if !(0.0..=180.0).contains(&self.rotate_deg) {
            anyhow::bail!("--augment-rotate {} is not between 0 and 180 degrees", self.rotate_deg);
        }
        for (name, p) in [("--augment-flip", self.flip), ("--augment-lidar-dropout", self.lidar_dropout)] {
            if !(0.0..=1.0).contains(&p) {
                anyhow::bail!("{name} {p} is not a probability between 0 and 1");
            }
        }
        Ok(())
    }

    fn draw(&self, seed: u64, step: usize, slot: usize) -> Draw {
        let mix = seed
            ^ 0x5eed_a0a0_u64
            ^ ((step as u64) << 20)
            ^ (slot as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(mix);
        let angle = if self.rotate_deg > 0.0 {
            rng.gen_range(-self.rotate_deg..=self.rotate_deg).to_radians()
        } else {
            0.0
        };
        let flip = self.flip > 0.0 && rng.gen_bool(self.flip.min(1.0));
        Draw { angle, flip, dropout_seed: rng.gen() }
    }

    /// Augments a batch in place: `lidar` and `map` are `(C, B, H, W)` on `input`,
    /// `targets` and `masks` `(attributes, B, h, w)` on `output`.
    #[allow(clippy::too_many_arguments)]
    pub fn apply(
        &self,
        seed: u64,
        step: usize,
        input: &BevGrid,
        output: &BevGrid,
        lidar: &mut Input,
        map: &mut Input,
        attributes: &[Attribute],
        targets: &mut [f32],
        masks: &mut [f32],
    ) {
        if self.is_none() {
            return;
        }
        let b = lidar.shape.1;
        for j in 0..b {
            let d = self.draw(seed, step, j);
            if d.angle != 0.0 || d.flip {
                let src_in = source_cells(input, d.angle, d.flip);
                let src_out = source_cells(output, d.angle, d.flip);
                warp_frame(&mut lidar.values, lidar.shape, j, &src_in, |c| c);
                warp_frame(&mut map.values, map.shape, j, &src_in, |c| map_source_channel(c, d.flip));
                let pixels = output.rows * output.cols;
                let shape = (attributes.len(), b, output.rows, output.cols);
                let swap = |k: usize| {
                    if !d.flip {
                        return k;
                    }
                    let mirrored = mirror_attribute(attributes[k]);
                    attributes.iter().position(|&a| a == mirrored).unwrap_or(k)
                };
                warp_frame(targets, shape, j, &src_out, swap);
                warp_frame(masks, shape, j, &src_out, swap);
                debug_assert_eq!(targets.len(), attributes.len() * b * pixels);
                rotate_lane_directions(map, j, d.angle, d.flip);
            }
            if self.lidar_dropout > 0.0 {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(d.dropout_seed);
                let (c, _, h, w) = lidar.shape;
                for ch in 0..c {
                    let plane = &mut lidar.values[(ch * b + j) * h * w..][..h * w];
                    for v in plane.iter_mut().filter(|v| **v > 0.0) {
                        if rng.gen_bool(self.lidar_dropout) {
                            *v = 0.0;
                        }
                    }
                }
            }
        }
    }
}

/// The attribute a mirror image shows in place of `a`.
pub fn mirror_attribute(a: Attribute) -> Attribute {
    match a {
        Attribute::LeftTurn => Attribute::RightTurn,
        Attribute::RightTurn => Attribute::LeftTurn,
        Attribute::LeftLaneChange => Attribute::RightLaneChange,
        Attribute::RightLaneChange => Attribute::LeftLaneChange,
        other => other,
    }
}

/// The map channel whose values a mirrored frame's channel `c` holds.
fn map_source_channel(c: usize, flip: bool) -> usize {
    let (left, right) = (MapChannel::LeftTurnLanes.index(), MapChannel::RightTurnLanes.index());
    match c {
        _ if !flip => c,
        c if c == left => right,
        c if c == right => left,
        c => c,
    }
}

/// For every cell of `grid`, the cell of the unaugmented frame it shows (None: outside).
/// The scene is mirrored (y -> -y) first, then rotated by `angle` about the SDV's origin;
/// a cell at `p` shows the point `mirror(R(-angle) p)`.
fn source_cells(grid: &BevGrid, angle: f64, flip: bool) -> Vec<Option<u32>> {
    let (s, c) = (-angle).sin_cos();
    let mut out = Vec::with_capacity(grid.rows * grid.cols);
    for row in 0..grid.rows {
        for col in 0..grid.cols {
            let p = grid.cell_center(row, col);
            let (x, y) = (c * p.x - s * p.y, s * p.x + c * p.y);
            let y = if flip { -y } else { y };
            out.push(grid.cell_at(crate::geom::Point::new(x, y)).map(|(r, k)| (r * grid.cols + k) as u32));
        }
    }
    out
}

/// Resamples frame `j` of a `(C, B, H, W)` tensor: channel `c` of the result is channel
/// `channel_of(c)` of the original at the source cells (0 where there is none).
fn warp_frame(
    values: &mut [f32],
    shape: (usize, usize, usize, usize),
    j: usize,
    src: &[Option<u32>],
    channel_of: impl Fn(usize) -> usize,
) {
    let (c, b, h, w) = shape;
    let plane = h * w;
    let originals: Vec<Vec<f32>> =
        (0..c).map(|ch| values[(ch * b + j) * plane..][..plane].to_vec()).collect();
    for ch in 0..c {
        let from = &originals[channel_of(ch)];
        let dst = &mut values[(ch * b + j) * plane..][..plane];
        for (d, s) in dst.iter_mut().zip(src) {
            *d = s.map_or(0.0, |i| from[i as usize]);
        }
    }
}

/// The lane-direction channels hold the cosine and sine of a lane's direction relative to
/// the SDV's heading: a mirror negates the angle, a rotation adds to it.
fn rotate_lane_directions(map: &mut Input, j: usize, angle: f64, flip: bool) {
    let (_, b, h, w) = map.shape;
    let plane = h * w;
    let (cos_c, sin_c) = (MapChannel::LaneDirectionCos.index(), MapChannel::LaneDirectionSin.index());
    let (s, c) = angle.sin_cos();
    let (cos_at, sin_at) = ((cos_c * b + j) * plane, (sin_c * b + j) * plane);
    for p in 0..plane {
        let (x, mut y) = (map.values[cos_at + p], map.values[sin_at + p]);
        if flip {
            y = -y;
        }
        let (c, s) = (c as f32, s as f32);
        map.values[cos_at + p] = x * c - y * s;
        map.values[sin_at + p] = y * c + x * s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> BevGrid {
        BevGrid::new(1.0, 4.0, 4.0, 3.0, 3.0)
    }

    #[test]
    fn a_half_turn_and_two_flips_are_exact_permutations() {
        let g = grid();
        let n = g.rows * g.cols;
        let half = source_cells(&g, std::f64::consts::PI, false);
        let flip = source_cells(&g, 0.0, true);
        for cells in [&half, &flip] {
            let mut seen: Vec<u32> = cells.iter().map(|c| c.expect("inside")).collect();
            seen.sort();
            assert_eq!(seen, (0..n as u32).collect::<Vec<_>>());
        }
        // A flip swaps the rows; a half turn also reverses the columns.
        assert_eq!(flip[0], Some(((g.rows - 1) * g.cols) as u32));
        assert_eq!(half[0], Some((n - 1) as u32));
    }

    #[test]
    fn a_quarter_turn_leaves_the_corners_of_a_long_grid_unseen() {
        let g = grid();
        let q = source_cells(&g, std::f64::consts::FRAC_PI_2, false);
        assert!(q.iter().any(|c| c.is_none()));
        // The cell ahead of the SDV shows what was on its right before a left turn.
        let ahead = g.cell_at(crate::geom::Point::new(2.5, 0.5)).unwrap();
        let right = g.cell_at(crate::geom::Point::new(0.5, -2.5)).unwrap();
        assert_eq!(q[ahead.0 * g.cols + ahead.1], Some((right.0 * g.cols + right.1) as u32));
    }

    #[test]
    fn a_flip_swaps_turns_and_the_turn_lane_channels_and_negates_the_lane_sine() {
        let g = grid();
        let plane = g.rows * g.cols;
        let mc = MapChannel::ALL.len();
        let mut lidar = Input::new(vec![0.0; plane], (1, 1, g.rows, g.cols));
        let mut map = Input::new(vec![0.0; mc * plane], (mc, 1, g.rows, g.cols));
        // A lane everywhere heading 30 degrees left of the SDV; left-turn lanes everywhere.
        let (s, c) = 30f32.to_radians().sin_cos();
        map.values[MapChannel::LaneDirectionCos.index() * plane..][..plane].fill(c);
        map.values[MapChannel::LaneDirectionSin.index() * plane..][..plane].fill(s);
        map.values[MapChannel::LeftTurnLanes.index() * plane..][..plane].fill(1.0);
        let attrs = [Attribute::LeftTurn, Attribute::RightTurn, Attribute::Stopped];
        let mut targets = vec![0.0; attrs.len() * plane];
        targets[..plane].fill(1.0);
        let mut masks = vec![1.0; attrs.len() * plane];
        let aug = Augment { rotate_deg: 0.0, flip: 1.0, lidar_dropout: 0.0 };
        aug.apply(0, 0, &g, &g, &mut lidar, &mut map, &attrs, &mut targets, &mut masks);
        let at = |ch: MapChannel| map.values[ch.index() * plane + 5];
        assert!((at(MapChannel::LaneDirectionSin) + s).abs() < 1e-6);
        assert!((at(MapChannel::LaneDirectionCos) - c).abs() < 1e-6);
        assert_eq!(at(MapChannel::LeftTurnLanes), 0.0);
        assert_eq!(at(MapChannel::RightTurnLanes), 1.0);
        assert!(targets[..plane].iter().all(|&v| v == 0.0), "left turn became right turn");
        assert!(targets[plane..2 * plane].iter().all(|&v| v == 1.0));
        assert!(masks.iter().all(|&m| m == 1.0), "a flip loses no cell");
    }

    #[test]
    fn rotated_out_cells_are_unsupervised_and_lane_angles_turn_with_the_scene() {
        let g = grid();
        let plane = g.rows * g.cols;
        let mc = MapChannel::ALL.len();
        let mut lidar = Input::new(vec![1.0; plane], (1, 1, g.rows, g.cols));
        let mut map = Input::new(vec![0.0; mc * plane], (mc, 1, g.rows, g.cols));
        map.values[MapChannel::LaneDirectionCos.index() * plane..][..plane].fill(1.0);
        let attrs = [Attribute::Stopped];
        let mut targets = vec![1.0; plane];
        let mut masks = vec![1.0; plane];
        let aug = Augment { rotate_deg: 90.0, flip: 0.0, lidar_dropout: 0.0 };
        // Find a step whose draw turns the scene by more than 45 degrees.
        let step = (0..100).find(|&s| aug.draw(3, s, 0).angle.abs() > 0.8).unwrap();
        let angle = aug.draw(3, step, 0).angle;
        aug.apply(3, step, &g, &g, &mut lidar, &mut map, &attrs, &mut targets, &mut masks);
        let unseen = masks.iter().filter(|&&m| m == 0.0).count();
        assert!(unseen > 0 && unseen < plane);
        for p in 0..plane {
            assert_eq!(masks[p] == 0.0, lidar.values[p] == 0.0, "cell {p}");
            assert_eq!(masks[p] == 0.0, targets[p] == 0.0, "cell {p}");
        }
        // An inside cell's lane now points `angle` off the heading.
        let p = (0..plane).find(|&p| masks[p] > 0.0).unwrap();
        let (cos, sin) = (
            map.values[MapChannel::LaneDirectionCos.index() * plane + p],
            map.values[MapChannel::LaneDirectionSin.index() * plane + p],
        );
        assert!((f64::from(sin).atan2(f64::from(cos)) - angle).abs() < 1e-5);
    }

    #[test]
    fn dropout_only_empties_cells_and_draws_repeat() {
        let g = grid();
        let plane = g.rows * g.cols;
        let mc = MapChannel::ALL.len();
        let aug = Augment { rotate_deg: 0.0, flip: 0.0, lidar_dropout: 0.5 };
        let run = || {
            let mut lidar = Input::new(vec![1.0; 2 * plane], (2, 1, g.rows, g.cols));
            let mut map = Input::new(vec![0.0; mc * plane], (mc, 1, g.rows, g.cols));
            aug.apply(9, 4, &g, &g, &mut lidar, &mut map, &[], &mut [], &mut []);
            lidar.values
        };
        let (a, b) = (run(), run());
        assert_eq!(a, b);
        let kept = a.iter().filter(|&&v| v == 1.0).count();
        assert!(kept > plane / 2 && kept < 3 * plane / 2, "{kept} of {}", 2 * plane);
        assert!(a.iter().all(|&v| v == 0.0 || v == 1.0));
        assert!(Augment { lidar_dropout: 1.5, ..aug }.validate().is_err());
    }
}
