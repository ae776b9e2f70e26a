//! What a tagger makes of one timestep ([`TaggedFrame`]: V, a grid per attribute, and the
//! tracked vehicles behind it, [`Footprint`]), the type every layer from rasterization up
//! passes around. Pure.

use super::AttributeGrids;
use crate::geom::{Point, Pose2};
use crate::log::Nanos;

/// V at one timestep: a grid per attribute, in the SDV's frame at `sdv`.
#[derive(Clone, Debug)]
pub struct TaggedFrame {
    pub time: Nanos,
    /// The SDV's pose in the map frame.
    pub sdv: Pose2,
    pub grids: AttributeGrids,
    /// The tracked vehicles behind the grids, for a tagger with tracks: the places of
    /// [`crate::places`]. None: the places are blobs of the vehicle density.
    pub footprints: Option<Vec<Footprint>>,
}

/// One tracked vehicle as a tagger with tracks sees it: where its tags are painted, and
/// the tags themselves.
#[derive(Clone, Debug, PartialEq)]
pub struct Footprint {
    pub track_id: String,
    /// Cells (row-major indices into the grid) where its tags are painted.
    pub cells: Vec<u32>,
    /// Its box centre in the SDV frame, metres.
    pub centre: Point,
    /// Its box: length along its heading, width.
    pub length_m: f64,
    pub width_m: f64,
    /// Its heading relative to the SDV's, radians.
    pub yaw: f64,
    /// Its tags, by [`super::Attribute::index`] (0 where it has none).
    pub values: Vec<f32>,
}
