//! Pooling V over regions: one score per (timestep, attribute, region), as the paper does.
//!
//! - densities: `sum` over the region, a (fractional) count of actors;
//! - map tags (`three_way`, `four_way`): `max` over the region;
//! - vehicle tags (actions, interactions, speed, the causal set): they are only defined
//!   where vehicles are, so they pool through the paper's compositional tag: `max` over the
//!   region of `1[vehicle density >= τ] · V`, so that "braking IN front" means a braking
//!   vehicle in front. τ is [`vehicle_cell_threshold`]: a quarter of the density a typical
//!   car puts on one cell it covers. Pure: no IO.

use crate::labels::{Attribute, AttributeGrids, AttributeGroup, AttributeKind, BevGrid, Pooling};
use crate::query::Region;
use crate::regions::Mask;
use rayon::prelude::*;

/// Footprint of a typical car (4.5 m x 1.8 m), for the vehicle-presence threshold.
pub const TYPICAL_CAR_AREA_M2: f64 = 8.0;

/// τ: vehicle density on a cell above which a vehicle counts as present there. A box's
/// density is spread so that it sums to 1, so a car puts about cell_area / 8 m² on each
/// cell it covers; τ is a quarter of that.
pub fn vehicle_cell_threshold(grid: &BevGrid) -> f32 {
    (0.25 * grid.resolution_m * grid.resolution_m / TYPICAL_CAR_AREA_M2) as f32
}

/// How an attribute is pooled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rule {
    Sum,
    Max,
    /// `max` of V where a vehicle is present.
    MaxWhereVehicle,
}

pub fn rule(attribute: Attribute) -> Rule {
    match (attribute.kind(), attribute.group(), attribute.pooling()) {
        (AttributeKind::Density, _, _) | (_, _, Pooling::Sum) => Rule::Sum,
        (_, AttributeGroup::Map, _) => Rule::Max,
        _ => Rule::MaxWhereVehicle,
    }
}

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

/// Pools one frame's grids over the given region masks (same shape as the grids).
pub fn pool_frame(grid: &BevGrid, grids: &AttributeGrids, masks: &[(Region, Mask)]) -> PooledFrame {
    let tau = vehicle_cell_threshold(grid);
    let vehicles = grids.get(Attribute::VehicleDensity);
    let scores = grids
        .attributes
        .iter()
        .zip(&grids.grids)
        .map(|(&attribute, values)| {
            masks
                .iter()
                .map(|(_, mask)| {
                    let cells = mask.data.iter().zip(&values.data).enumerate().filter(|(_, (m, _))| **m);
                    match rule(attribute) {
                        Rule::Sum => cells.map(|(_, (_, v))| f64::from(*v)).sum::<f64>() as f32,
                        Rule::Max => cells.map(|(_, (_, v))| *v).fold(0.0, f32::max),
                        Rule::MaxWhereVehicle => match vehicles {
                            Some(veh) => cells
                                .filter(|(i, _)| veh.data[*i] >= tau)
                                .map(|(_, (_, v))| *v)
                                .fold(0.0, f32::max),
                            None => cells.map(|(_, (_, v))| *v).fold(0.0, f32::max),
                        },
                    }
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
/// the index stores.
pub fn pool_log(
    grid: &BevGrid,
    frames: &[crate::tagger::TaggedFrame],
    map: Option<&crate::log::HdMap>,
) -> Vec<FrameScores> {
    frames
        .par_iter()
        .map(|frame| {
            let masks = crate::regions::all_region_masks(grid, frame.sdv, map);
            let pooled = pool_frame(grid, &frame.grids, &masks);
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
            FrameScores { time: frame.time, values }
        })
        .collect()
}
