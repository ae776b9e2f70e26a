//! The typed copy of a SUMO network that the map needs ([`SumoNet`]: edges, lanes,
//! junctions, connections) and what a lane is for, from SUMO's permission rules.

use crate::geom::Point;
use crate::log::map::LaneType;

/// SUMO's default lane width when a lane has no `width` attribute.
pub const DEFAULT_LANE_WIDTH: f64 = 3.2;

/// The `function` attribute of a SUMO edge.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EdgeFunction {
    Normal,
    Internal,
    Crossing,
    WalkingArea,
    Connector,
}

/// One `<lane>` of a SUMO network.
#[derive(Clone, Debug, PartialEq)]
pub struct SumoLane {
    pub id: String,
    pub index: u32,
    pub speed: f64,
    pub length: f64,
    pub width: f64,
    pub allow: Option<String>,
    pub disallow: Option<String>,
    pub shape: Vec<Point>,
}

impl SumoLane {
    /// What the lane is for, from its `allow`/`disallow` permissions.
    pub fn kind(&self) -> LaneKind {
        LaneKind::from_permissions(self.allow.as_deref(), self.disallow.as_deref())
    }

    pub fn allows(&self, vclass: &str) -> bool {
        permits(self.allow.as_deref(), self.disallow.as_deref(), vclass)
    }
}

/// One `<edge>` of a SUMO network.
#[derive(Clone, Debug, PartialEq)]
pub struct SumoEdge {
    pub id: String,
    pub function: EdgeFunction,
    /// Junction ids; empty for internal edges.
    pub from: String,
    pub to: String,
    pub priority: i32,
    pub edge_type: String,
    /// Lanes ordered by index (0 = rightmost).
    pub lanes: Vec<SumoLane>,
}

/// One `<junction>` of a SUMO network.
#[derive(Clone, Debug, PartialEq)]
pub struct SumoJunction {
    pub id: String,
    pub junction_type: String,
    pub x: f64,
    pub y: f64,
    pub inc_lanes: Vec<String>,
    pub int_lanes: Vec<String>,
    pub shape: Vec<Point>,
}

/// One `<connection>` of a SUMO network.
#[derive(Clone, Debug, PartialEq)]
pub struct SumoConnection {
    pub from: String,
    pub to: String,
    pub from_lane: u32,
    pub to_lane: u32,
    pub via: Option<String>,
    pub tl: Option<String>,
    pub dir: String,
}

impl SumoConnection {
    pub fn from_lane_id(&self) -> String {
        format!("{}_{}", self.from, self.from_lane)
    }
    pub fn to_lane_id(&self) -> String {
        format!("{}_{}", self.to, self.to_lane)
    }
}

/// A parsed SUMO network: the elements in file order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SumoNet {
    /// `netOffset` of `<location>`: network coordinates = projected coordinates + offset.
    pub net_offset: [f64; 2],
    /// `convBoundary` of `<location>`: `[xmin, ymin, xmax, ymax]`.
    pub conv_boundary: Option<[f64; 4]>,
    pub edges: Vec<SumoEdge>,
    pub junctions: Vec<SumoJunction>,
    pub connections: Vec<SumoConnection>,
}

impl SumoNet {
    pub fn edge(&self, id: &str) -> Option<&SumoEdge> {
        self.edges.iter().find(|e| e.id == id)
    }

    /// Normal edges (roads, paths), skipping internal, crossing, walking-area and TAZ edges.
    pub fn normal_edges(&self) -> impl Iterator<Item = &SumoEdge> {
        self.edges.iter().filter(|e| e.function == EdgeFunction::Normal)
    }
}

/// What a lane is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LaneKind {
    /// General motor traffic.
    Vehicle,
    /// Buses (and coaches, taxis) only.
    Bus,
    Bike,
    /// Pedestrians only.
    Sidewalk,
    /// No permissions at all: a parking strip or median.
    Strip,
    /// Rail, ships and the like.
    Other,
}

impl LaneKind {
    pub fn from_permissions(allow: Option<&str>, disallow: Option<&str>) -> LaneKind {
        let p = |c: &str| permits(allow, disallow, c);
        const GENERAL: [&str; 6] = ["passenger", "private", "truck", "delivery", "motorcycle", "evehicle"];
        const OTHER_ROAD: [&str; 8] =
            ["emergency", "authority", "army", "vip", "hov", "custom1", "custom2", "moped"];
        if GENERAL.iter().any(|c| p(c)) {
            LaneKind::Vehicle
        } else if p("bus") || p("coach") || p("taxi") {
            LaneKind::Bus
        } else if p("bicycle") {
            LaneKind::Bike
        } else if OTHER_ROAD.iter().any(|c| p(c)) {
            LaneKind::Vehicle
        } else if p("pedestrian") || p("wheelchair") {
            LaneKind::Sidewalk
        } else if ALL_CLASSES.iter().all(|c| !p(c)) {
            LaneKind::Strip
        } else {
            LaneKind::Other
        }
    }

    /// The map lane type, for lanes that become lane segments.
    pub fn lane_type(self) -> Option<LaneType> {
        match self {
            LaneKind::Vehicle => Some(LaneType::Vehicle),
            LaneKind::Bus => Some(LaneType::Bus),
            LaneKind::Bike => Some(LaneType::Bike),
            _ => None,
        }
    }
}

const ALL_CLASSES: [&str; 30] = [
    "private",
    "emergency",
    "authority",
    "army",
    "vip",
    "pedestrian",
    "passenger",
    "hov",
    "taxi",
    "bus",
    "coach",
    "delivery",
    "truck",
    "trailer",
    "motorcycle",
    "moped",
    "bicycle",
    "evehicle",
    "tram",
    "rail_urban",
    "rail",
    "rail_electric",
    "rail_fast",
    "ship",
    "custom1",
    "custom2",
    "wheelchair",
    "scooter",
    "subway",
    "cable_car",
];

/// SUMO permission semantics: `allow` wins, else everything not in `disallow`.
pub fn permits(allow: Option<&str>, disallow: Option<&str>, vclass: &str) -> bool {
    if let Some(a) = allow {
        return a.split_whitespace().any(|c| c == vclass || c == "all");
    }
    if let Some(d) = disallow {
        return !d.split_whitespace().any(|c| c == vclass || c == "all");
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn permissions() {
        assert_eq!(LaneKind::from_permissions(Some("pedestrian"), None), LaneKind::Sidewalk);
        assert_eq!(LaneKind::from_permissions(None, Some("all")), LaneKind::Strip);
        assert_eq!(LaneKind::from_permissions(None, Some("pedestrian")), LaneKind::Vehicle);
        assert_eq!(LaneKind::from_permissions(None, None), LaneKind::Vehicle);
        assert_eq!(LaneKind::from_permissions(Some("bus"), None), LaneKind::Bus);
        assert_eq!(LaneKind::from_permissions(Some("bicycle"), None), LaneKind::Bike);
        assert_eq!(LaneKind::from_permissions(Some("tram rail"), None), LaneKind::Other);
    }
}
