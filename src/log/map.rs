//! The HD vector map carried by every log as an MCAP attachment.
//!
//! The layout follows the public Argoverse 2 vector-map JSON (`lane_segments`,
//! `pedestrian_crossings`, `drivable_areas`, keyed by integer id) and extends it with
//! what tagging needs and Argoverse 2 leaves out: intersections with their arm count,
//! sidewalks, traffic lights, stop lines and buildings. See `docs/LOG_FORMAT.md`.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use crate::geom::{bounds, point_in_polygon, Point};

/// The map format's name, stored in every map so a reader can reject foreign JSON.
pub const MAP_FORMAT: &str = "sdvsearch-vector-map";
/// Bumped on any change that an older reader would misread.
pub const MAP_VERSION: u32 = 1;
/// The MCAP attachment name and media type of the map.
pub const MAP_ATTACHMENT_NAME: &str = "hd_map.json";
pub const MAP_MEDIA_TYPE: &str = "application/json";

pub type Id = u64;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HdMap {
    pub format: String,
    pub version: u32,
    /// Where the map came from: a SUMO network file name, an OSM extract, a fleet map id.
    pub source: String,
    pub lane_segments: BTreeMap<Id, LaneSegment>,
    pub drivable_areas: BTreeMap<Id, DrivableArea>,
    pub pedestrian_crossings: BTreeMap<Id, PedestrianCrossing>,
    #[serde(default)]
    pub intersections: BTreeMap<Id, Intersection>,
    #[serde(default)]
    pub sidewalks: BTreeMap<Id, Sidewalk>,
    #[serde(default)]
    pub traffic_lights: BTreeMap<Id, TrafficLight>,
    #[serde(default)]
    pub stop_lines: BTreeMap<Id, StopLine>,
    #[serde(default)]
    pub buildings: BTreeMap<Id, Building>,
    /// The layers the map's source does not have: empty because unknown, not because there
    /// is none (an Argoverse 2 map has no sidewalks, speed limits or buildings). Lanes carry
    /// `speed_limit` 0 where `speed_limits` is absent.
    #[serde(default, skip_serializing_if = "BTreeSet::is_empty")]
    pub absent_layers: BTreeSet<MapLayer>,
}

/// A layer of the map that a source may lack ([`HdMap::absent_layers`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MapLayer {
    Sidewalks,
    TrafficLights,
    StopLines,
    Buildings,
    SpeedLimits,
}

impl MapLayer {
    pub const ALL: [MapLayer; 5] = [
        MapLayer::Sidewalks,
        MapLayer::TrafficLights,
        MapLayer::StopLines,
        MapLayer::Buildings,
        MapLayer::SpeedLimits,
    ];

    /// The layer's name in the map JSON and in `inspect`.
    pub fn name(self) -> &'static str {
        match self {
            MapLayer::Sidewalks => "sidewalks",
            MapLayer::TrafficLights => "traffic_lights",
            MapLayer::StopLines => "stop_lines",
            MapLayer::Buildings => "buildings",
            MapLayer::SpeedLimits => "speed_limits",
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum LaneType {
    Vehicle,
    Bike,
    Bus,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TurnDirection {
    Straight,
    Left,
    Right,
    Uturn,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum MarkType {
    DashedWhite,
    SolidWhite,
    SolidYellow,
    None,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LaneSegment {
    pub id: Id,
    pub is_intersection: bool,
    pub lane_type: LaneType,
    pub centerline: Vec<Point>,
    pub left_lane_boundary: Vec<Point>,
    pub right_lane_boundary: Vec<Point>,
    pub left_lane_mark_type: MarkType,
    pub right_lane_mark_type: MarkType,
    pub successors: Vec<Id>,
    pub predecessors: Vec<Id>,
    pub left_neighbor_id: Option<Id>,
    pub right_neighbor_id: Option<Id>,
    /// Lane width in metres (extension).
    pub width: f64,
    /// The manoeuvre the lane makes; `straight` for lanes between intersections (extension).
    pub turn_direction: TurnDirection,
    /// Speed limit in m/s (extension).
    pub speed_limit: f64,
    /// The intersection this lane crosses, if any (extension).
    #[serde(default)]
    pub intersection_id: Option<Id>,
}

impl LaneSegment {
    /// The lane's area: left boundary forward, right boundary back.
    pub fn polygon(&self) -> Vec<Point> {
        let mut poly = self.left_lane_boundary.clone();
        poly.extend(self.right_lane_boundary.iter().rev());
        poly
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DrivableArea {
    pub id: Id,
    pub area_boundary: Vec<Point>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PedestrianCrossing {
    pub id: Id,
    /// The two long edges of the crossing, as in Argoverse 2.
    pub edge1: [Point; 2],
    pub edge2: [Point; 2],
    /// The crossing's outline (extension; edge1 then edge2 reversed).
    pub polygon: Vec<Point>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intersection {
    pub id: Id,
    pub polygon: Vec<Point>,
    /// Number of distinct roads meeting here: 3 for a T or Y junction, 4 for a crossroads.
    pub arm_count: u32,
    pub has_traffic_light: bool,
    pub lane_segment_ids: Vec<Id>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sidewalk {
    pub id: Id,
    pub polygon: Vec<Point>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrafficLight {
    pub id: Id,
    pub position: Point,
    /// The lane segments whose entry this light controls.
    pub lane_segment_ids: Vec<Id>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StopLine {
    pub id: Id,
    pub line: [Point; 2],
    pub lane_segment_id: Id,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Building {
    pub id: Id,
    pub polygon: Vec<Point>,
    /// Height above ground in metres.
    pub height: f64,
}

/// Why a map attachment could not be used.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error("map is not valid JSON at line {line}, column {column}: {message}")]
    Json { line: usize, column: usize, message: String },
    #[error("map format is {found:?}, expected {MAP_FORMAT:?}")]
    Format { found: String },
    #[error("map version {found} is newer than this build supports ({MAP_VERSION})")]
    Version { found: u32 },
    #[error("map is inconsistent: {0}")]
    Invalid(String),
}

impl HdMap {
    pub fn new(source: impl Into<String>) -> HdMap {
        HdMap {
            format: MAP_FORMAT.to_string(),
            version: MAP_VERSION,
            source: source.into(),
            ..HdMap::default()
        }
    }

    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("map serialization cannot fail")
    }

    /// Parses and validates a map; never panics on bad input.
    pub fn from_json(bytes: &[u8]) -> Result<HdMap, MapError> {
        let map: HdMap = serde_json::from_slice(bytes).map_err(|e| MapError::Json {
            line: e.line(),
            column: e.column(),
            message: e.to_string(),
        })?;
        if map.format != MAP_FORMAT {
            return Err(MapError::Format { found: map.format });
        }
        if map.version > MAP_VERSION {
            return Err(MapError::Version { found: map.version });
        }
        map.validate()?;
        Ok(map)
    }

    /// Checks the references between elements (successors, neighbours, intersections).
    pub fn validate(&self) -> Result<(), MapError> {
        for (key, lane) in &self.lane_segments {
            if *key != lane.id {
                return Err(MapError::Invalid(format!("lane segment keyed {key} has id {}", lane.id)));
            }
            if lane.centerline.len() < 2 {
                return Err(MapError::Invalid(format!(
                    "lane segment {key} has fewer than 2 centerline points"
                )));
            }
            let refs = lane
                .successors
                .iter()
                .chain(&lane.predecessors)
                .chain(&lane.left_neighbor_id)
                .chain(&lane.right_neighbor_id);
            for r in refs {
                if !self.lane_segments.contains_key(r) {
                    return Err(MapError::Invalid(format!(
                        "lane segment {key} refers to missing lane segment {r}"
                    )));
                }
            }
            if let Some(i) = lane.intersection_id {
                if !self.intersections.contains_key(&i) {
                    return Err(MapError::Invalid(format!(
                        "lane segment {key} refers to missing intersection {i}"
                    )));
                }
            }
        }
        for (key, ix) in &self.intersections {
            if ix.polygon.len() < 3 {
                return Err(MapError::Invalid(format!("intersection {key} has fewer than 3 polygon points")));
            }
        }
        for layer in &self.absent_layers {
            let present = match layer {
                MapLayer::Sidewalks => !self.sidewalks.is_empty(),
                MapLayer::TrafficLights => !self.traffic_lights.is_empty(),
                MapLayer::StopLines => !self.stop_lines.is_empty(),
                MapLayer::Buildings => !self.buildings.is_empty(),
                MapLayer::SpeedLimits => self.lane_segments.values().any(|l| l.speed_limit != 0.0),
            };
            if present {
                return Err(MapError::Invalid(format!(
                    "layer {} is marked absent but has elements",
                    layer.name()
                )));
            }
        }
        Ok(())
    }

    /// Whether the map's source lacks `layer` (see [`HdMap::absent_layers`]).
    pub fn is_absent(&self, layer: MapLayer) -> bool {
        self.absent_layers.contains(&layer)
    }

    /// The intersection whose polygon contains `p`, if any.
    pub fn intersection_at(&self, p: Point) -> Option<&Intersection> {
        self.intersections.values().find(|ix| point_in_polygon(p, &ix.polygon))
    }

    /// Number of intersections by arm count (index = arms, capped at 8).
    pub fn intersections_by_arms(&self) -> BTreeMap<u32, usize> {
        let mut out = BTreeMap::new();
        for ix in self.intersections.values() {
            *out.entry(ix.arm_count).or_insert(0) += 1;
        }
        out
    }

    /// Bounding box of all lane geometry.
    pub fn extent(&self) -> Option<(Point, Point)> {
        let pts: Vec<Point> =
            self.lane_segments.values().flat_map(|l| l.centerline.iter().copied()).collect();
        bounds(&pts)
    }
}
