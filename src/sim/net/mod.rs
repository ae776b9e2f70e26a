//! SUMO road networks (`.net.xml`, optionally gzipped) as the project's HD vector map.
//!
//! [`read_net`] parses the network file into [`SumoNet`], a faithful, typed copy of the
//! parts of the file the map needs; [`load_network`] turns that into an [`HdMap`]:
//!
//! * every vehicle, bus and bike lane (normal and internal `:` lanes) becomes a lane segment,
//!   with boundaries offset by half the lane width, neighbours from the lane order (in SUMO
//!   index 0 is the rightmost lane), successors through the internal `via` lanes of
//!   `<connection>`s and the turn direction of the connection;
//! * junctions where three or more roads meet become intersections;
//! * `function="crossing"` edges become pedestrian crossings, pedestrian-only lanes and
//!   walking areas become sidewalks;
//! * one drivable area per normal edge (its non-pedestrian lanes) plus the junction shapes;
//! * one traffic light per signal-controlled incoming lane and a stop line at the end of
//!   every lane that enters an intersection;
//! * buildings from a SUMO polygon file, or, when there is none, generated footprints set
//!   back from the roads.
//!
//! Coordinates: SUMO writes network geometry, FCD output and polygon files in the same
//! network frame (projected coordinates plus the `netOffset` of `<location>`), so network
//! coordinates are used unchanged; polygons from a file with a different `netOffset` are
//! shifted into the network's frame.
//!
//! One file per job: `model` is the typed copy of the network, `xml` the plumbing shared
//! by the SUMO readers (attributes, shapes, opening plain or gzipped files), `parse`
//! reads network and polygon files, `map` builds the [`HdMap`], `buildings` generates
//! footprints, `geometry` holds the polyline and polygon helpers.

use std::path::PathBuf;

#[cfg(doc)]
use crate::log::map::HdMap;
use crate::log::map::MapError;

mod buildings;
mod geometry;
mod map;
mod model;
mod parse;
mod xml;

pub(crate) use geometry::point_at;
pub use map::{build_map, load_network, NetIndex};
pub use model::{
    permits, EdgeFunction, LaneKind, SumoConnection, SumoEdge, SumoJunction, SumoLane, SumoNet,
    DEFAULT_LANE_WIDTH,
};
pub use parse::{read_net, read_poly_buildings, PolyBuilding};
pub(crate) use xml::{open_xml, Attrs};

/// Why a network or polygon file could not be turned into a map.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("cannot read SUMO network file {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cannot decompress {path}: {message}")]
    Gzip { path: PathBuf, message: String },
    #[error("SUMO file {path} is not well-formed XML at byte {position}: {message}")]
    Xml { path: PathBuf, position: u64, message: String },
    #[error("SUMO file {path} is invalid near byte {position}: {message}")]
    Invalid { path: PathBuf, position: u64, message: String },
    #[error("SUMO network file {path} yields an inconsistent map: {source}")]
    Map { path: PathBuf, source: MapError },
}

/// FNV-1a: a stable hash for deterministic per-element randomness.
pub(crate) fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}
