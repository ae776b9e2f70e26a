//! Pooling V over regions: one score per (timestep, attribute, region), as the paper does.
//!
//! - densities: `sum` over the region, a (fractional) count of actors;
//! - map tags (`three_way`, `four_way`): `max` over the region's cells (in `full`, an
//!   upper bound of every place's value);
//! - vehicle tags (actions, interactions, speed, the causal set): they are only defined
//!   where vehicles are, so they pool over the frame's vehicles ([`crate::places`]): `max`
//!   over the vehicles that touch the region of each vehicle's value (for a blob of cells
//!   with `vehicle density >= τ`, the maximum of `V` over the blob), so that "braking IN
//!   front" means a braking vehicle in front. τ is the tagger's ([`crate::tagger::Tagger::vehicle_threshold`]):
//!   for ground truth [`crate::labels::vehicle_cell_threshold`], a quarter of the density a typical car
//!   puts on one cell it covers; a learned tagger's calibration may set it lower, since a
//!   network's density is smoother than a box's. Pure: no IO.

use crate::labels::{rule, Attribute, AttributeGrids, BevGrid, Region, Rule, TaggedFrame};
use crate::places::{Place, PlaceKind};
use crate::regions::Mask;
use rayon::prelude::*;

/// Scores of one timestep: `scores[a][r]` for attribute `attributes[a]` and region `regions[r]`.
#[derive(Clone, Debug, PartialEq)]
pub struct PooledFrame {
    pub attributes: Vec<Attribute>,
    pub regions: Vec<Region>,
    pub scores: Vec<Vec<f32>>,
}

impl PooledFrame {
    pub fn get(&self, attribute: Attribute, region: Region) -> Option<f32> {
        let a = self.attributes.iter().position(|&x| x == attribute)?;
        let r = self.regions.iter().position(|&x| x == region)?;
        Some(self.scores[a][r])
    }
}

/// Pools one frame's grids over the given region masks (same shape as the grids) and the
/// frame's places ([`crate::places::frame_places`]): densities sum over the region's
/// cells; a vehicle tag is the maximum over the vehicles that touch the region (a vehicle
/// is there where the vehicle density is at least the tagger's threshold τ); a map tag is
/// the maximum over the region's cells.
pub fn pool_frame(grids: &AttributeGrids, masks: &[(Region, Mask)], places: &[Place]) -> PooledFrame {
    // Each region's cells, once for every attribute.
    let cells: Vec<Vec<usize>> = masks
        .iter()
        .map(|(_, mask)| mask.data.iter().enumerate().filter(|(_, m)| **m).map(|(i, _)| i).collect())
        .collect();
    let over_places = |attribute: Attribute, region: Region| {
        places
            .iter()
            .filter(|p| p.in_region(region) && p.kind == PlaceKind::Vehicle)
            .map(|p| p.value(attribute))
            .fold(0.0, f32::max)
    };
    let scores = grids
        .attributes
        .iter()
        .zip(&grids.grids)
        .map(|(&attribute, values)| {
            let v = &values.data;
            masks
                .iter()
                .enumerate()
                .map(|(r, (region, _))| match rule(attribute) {
                    Rule::Sum => cells[r].iter().map(|&i| f64::from(v[i])).sum::<f64>() as f32,
                    Rule::Max => cells[r].iter().map(|&i| v[i]).fold(0.0, f32::max),
                    Rule::MaxWhereVehicle => over_places(attribute, *region),
                })
                .collect()
        })
        .collect();
    PooledFrame {
        attributes: grids.attributes.clone(),
        regions: masks.iter().map(|(r, _)| *r).collect(),
        scores,
    }
}

/// The places and pooled scores of one tagged frame.
pub fn pool_tagged_frame(
    grid: &BevGrid,
    frame: &TaggedFrame,
    map: Option<&crate::log::HdMap>,
    tau: f32,
) -> (Vec<Place>, PooledFrame) {
    let masks = crate::regions::all_region_masks(grid, frame.sdv, map);
    let places =
        crate::places::frame_places(grid, frame.sdv, &frame.grids, &masks, tau, frame.footprints.as_deref());
    let pooled = pool_frame(&frame.grids, &masks, &places);
    (places, pooled)
}

/// The map regions whose presence is recorded per frame (see [`Column::Presence`]).
pub const MAP_REGIONS: [Region; 2] = [Region::Intersection, Region::Crosswalk];

/// One per-timestep value the index stores and queries read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Column {
    /// The attribute pooled over the region ([`rule`]).
    Score(Attribute, Region),
    /// 1 when some cell of the map region (`intersection` or `crosswalk`) lies inside the
    /// scope region, else 0: "an intersection is in view in front".
    Presence(Region, Region),
}

impl Column {
    /// Number of columns: every attribute x region, then every map region x region.
    pub const COUNT: usize = Attribute::COUNT * 6 + MAP_REGIONS.len() * 6;

    /// Position in [`FrameScores::values`].
    pub fn slot(self) -> usize {
        let r = |region: Region| Region::ALL.iter().position(|&x| x == region).expect("region in ALL");
        match self {
            Column::Score(a, region) => a.index() * Region::ALL.len() + r(region),
            Column::Presence(m, scope) => {
                let m = MAP_REGIONS.iter().position(|&x| x == m).expect("Presence takes a map region");
                Attribute::COUNT * Region::ALL.len() + m * Region::ALL.len() + r(scope)
            }
        }
    }

    /// Every column, in slot order.
    pub fn all() -> Vec<Column> {
        let mut out = Vec::with_capacity(Column::COUNT);
        for &a in Attribute::ALL {
            for &r in Region::ALL {
                out.push(Column::Score(a, r));
            }
        }
        for m in MAP_REGIONS {
            for &r in Region::ALL {
                out.push(Column::Presence(m, r));
            }
        }
        debug_assert!(out.iter().enumerate().all(|(i, c)| c.slot() == i));
        out
    }
}

/// Every column's value at one timestep.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameScores {
    pub time: crate::log::Nanos,
    /// Indexed by [`Column::slot`]; attributes the tagger does not produce are 0.
    pub values: Vec<f32>,
    /// The frame's places ([`crate::places`]), where compositions are evaluated.
    pub places: Vec<crate::places::Place>,
    /// The SDV's pose in the map frame.
    pub sdv: crate::geom::Pose2,
}

impl FrameScores {
    pub fn get(&self, column: Column) -> f32 {
        self.values[column.slot()]
    }
}

/// Whether two masks of the same grid share a cell.
fn overlaps(a: &Mask, b: &Mask) -> bool {
    a.data.iter().zip(&b.data).any(|(x, y)| *x && *y)
}

/// Pools every tagged frame of a log over the standard regions: the per-timestep columns
/// the index stores, and each frame's places. `tau` is the tagger's vehicle threshold
/// ([`crate::tagger::Tagger::vehicle_threshold`]).
pub fn pool_log(
    grid: &BevGrid,
    frames: &[TaggedFrame],
    map: Option<&crate::log::HdMap>,
    tau: f32,
) -> Vec<FrameScores> {
    frames
        .par_iter()
        .map(|frame| {
            let masks = crate::regions::all_region_masks(grid, frame.sdv, map);
            let places = crate::places::frame_places(
                grid,
                frame.sdv,
                &frame.grids,
                &masks,
                tau,
                frame.footprints.as_deref(),
            );
            let pooled = pool_frame(&frame.grids, &masks, &places);
            let mut values = vec![0.0; Column::COUNT];
            for (a, &attribute) in pooled.attributes.iter().enumerate() {
                for (r, &region) in pooled.regions.iter().enumerate() {
                    values[Column::Score(attribute, region).slot()] = pooled.scores[a][r];
                }
            }
            for m in MAP_REGIONS {
                let map_mask = &masks.iter().find(|(r, _)| *r == m).expect("all regions").1;
                for (scope, mask) in &masks {
                    values[Column::Presence(m, *scope).slot()] =
                        f32::from(u8::from(overlaps(map_mask, mask)));
                }
            }
            FrameScores { time: frame.time, values, places, sdv: frame.sdv }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::Grid;

    /// One row of four cells: vehicle density, and `stopped` on the same cells.
    fn frame(density: [f32; 4], stopped: [f32; 4]) -> AttributeGrids {
        AttributeGrids {
            attributes: vec![Attribute::VehicleDensity, Attribute::Stopped, Attribute::FourWay],
            grids: vec![
                Grid { rows: 1, cols: 4, data: density.to_vec() },
                Grid { rows: 1, cols: 4, data: stopped.to_vec() },
                Grid { rows: 1, cols: 4, data: stopped.to_vec() },
            ],
        }
    }

    #[test]
    fn vehicle_tags_are_read_where_the_density_reaches_the_threshold() {
        let grid = BevGrid::new(1.0, 2.0, 2.0, 1.0, 0.0); // 1 row x 4 cols
        assert_eq!((grid.rows, grid.cols), (1, 4));
        let all = Mask { rows: 1, cols: 4, data: vec![true; 4] };
        let left = Mask { rows: 1, cols: 4, data: vec![true, true, false, false] };
        let masks = [(Region::Full, all), (Region::Front, left)];
        // A faint vehicle on cell 1 (0.02) says stopped 0.9; a clear one on cell 2 says 0.3.
        let grids = frame([0.0, 0.02, 0.2, 0.0], [0.1, 0.9, 0.3, 0.95]);
        let at = |tau: f32, a: Attribute, r: Region| {
            let places = crate::places::frame_places(&grid, Default::default(), &grids, &masks, tau, None);
            pool_frame(&grids, &masks, &places).get(a, r).unwrap()
        };
        assert_eq!(at(0.05, Attribute::Stopped, Region::Full), 0.3);
        assert_eq!(at(0.05, Attribute::Stopped, Region::Front), 0.0);
        assert_eq!(at(0.01, Attribute::Stopped, Region::Full), 0.9);
        // At the lower threshold cells 1 and 2 are one vehicle, which touches `front`.
        assert_eq!(at(0.01, Attribute::Stopped, Region::Front), 0.9);
        // Densities sum and map tags take the maximum whatever the threshold.
        for tau in [0.01, 0.05] {
            assert!((at(tau, Attribute::VehicleDensity, Region::Full) - 0.22).abs() < 1e-6);
            assert_eq!(at(tau, Attribute::FourWay, Region::Full), 0.95);
        }
    }
}
