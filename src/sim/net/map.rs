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

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::File;
use std::io::{BufRead, BufReader, Cursor};
use std::path::{Path, PathBuf};

use quick_xml::events::{BytesStart, Event};
use quick_xml::Reader;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geom::{bounds, point_in_polygon, polyline_length, Point};
use crate::log::map::{
    Building, DrivableArea, HdMap, Id, Intersection, LaneSegment, LaneType, MapError, MarkType,
    PedestrianCrossing, Sidewalk, StopLine, TrafficLight, TurnDirection,
};

/// SUMO's default lane width when a lane has no `width` attribute.
pub const DEFAULT_LANE_WIDTH: f64 = 3.2;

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

// ---------------------------------------------------------------------------------------
// Raw network model
// ---------------------------------------------------------------------------------------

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

// ---------------------------------------------------------------------------------------
// XML plumbing shared by the SUMO readers
// ---------------------------------------------------------------------------------------

/// The attributes of one element, decoded.
pub(crate) struct Attrs(pub(crate) Vec<(String, String)>);

impl Attrs {
    pub(crate) fn parse(e: &BytesStart) -> Result<Attrs, String> {
        let mut out = Vec::new();
        for a in e.attributes() {
            let a = a.map_err(|err| format!("bad attribute in <{}>: {err}", tag_name(e)))?;
            let key = String::from_utf8_lossy(a.key.as_ref()).into_owned();
            let value = a
                .unescape_value()
                .map_err(|err| format!("bad value of attribute {key:?} in <{}>: {err}", tag_name(e)))?
                .into_owned();
            out.push((key, value));
        }
        Ok(Attrs(out))
    }

    pub(crate) fn get(&self, key: &str) -> Option<&str> {
        self.0.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
    }

    pub(crate) fn req(&self, key: &str, elem: &str) -> Result<&str, String> {
        self.get(key).ok_or_else(|| format!("<{elem}> lacks the {key:?} attribute"))
    }

    pub(crate) fn f64_or(&self, key: &str, default: f64, elem: &str) -> Result<f64, String> {
        match self.get(key) {
            None => Ok(default),
            Some(v) => parse_f64(v).ok_or_else(|| format!("<{elem}> has non-numeric {key}={v:?}")),
        }
    }

    pub(crate) fn f64_req(&self, key: &str, elem: &str) -> Result<f64, String> {
        let v = self.req(key, elem)?;
        parse_f64(v).ok_or_else(|| format!("<{elem}> has non-numeric {key}={v:?}"))
    }
}

pub(crate) fn tag_name(e: &BytesStart) -> String {
    String::from_utf8_lossy(e.name().as_ref()).into_owned()
}

pub(crate) fn parse_f64(s: &str) -> Option<f64> {
    let v: f64 = s.trim().parse().ok()?;
    v.is_finite().then_some(v)
}

/// Parses a SUMO shape `"x,y x,y"` (or `x,y,z`).
pub(crate) fn parse_shape(s: &str) -> Option<Vec<Point>> {
    let mut out = Vec::new();
    for tok in s.split_whitespace() {
        let mut it = tok.split(',');
        let x = parse_f64(it.next()?)?;
        let y = parse_f64(it.next()?)?;
        let z = match it.next() {
            Some(z) => parse_f64(z)?,
            None => 0.0,
        };
        if it.next().is_some() {
            return None;
        }
        out.push(Point { x, y, z });
    }
    Some(out)
}

fn parse_pair(s: &str) -> Option<[f64; 2]> {
    let mut it = s.split(',');
    let a = parse_f64(it.next()?)?;
    let b = parse_f64(it.next()?)?;
    it.next().is_none().then_some([a, b])
}

/// Opens a (possibly gzipped) XML file for streaming. Gzip is decoded with the system's
/// `gzip -dc`, as the crate has no inflate implementation.
pub(crate) fn open_xml(path: &Path) -> Result<Box<dyn BufRead>, NetError> {
    let is_gz = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("gz"));
    if !is_gz {
        let f = File::open(path).map_err(|source| NetError::Io { path: path.to_path_buf(), source })?;
        return Ok(Box::new(BufReader::with_capacity(1 << 16, f)));
    }
    if !path.exists() {
        return Err(NetError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        });
    }
    let out = std::process::Command::new("gzip")
        .arg("-dc")
        .arg(path)
        .output()
        .map_err(|e| NetError::Gzip { path: path.to_path_buf(), message: format!("cannot run gzip: {e}") })?;
    if !out.status.success() {
        return Err(NetError::Gzip {
            path: path.to_path_buf(),
            message: format!("gzip -dc failed: {}", String::from_utf8_lossy(&out.stderr).trim()),
        });
    }
    Ok(Box::new(Cursor::new(out.stdout)))
}

fn xml_err(path: &Path, reader: &Reader<Box<dyn BufRead>>, e: quick_xml::Error) -> NetError {
    NetError::Xml { path: path.to_path_buf(), position: reader.error_position(), message: e.to_string() }
}

fn invalid(path: &Path, position: u64, message: impl Into<String>) -> NetError {
    NetError::Invalid { path: path.to_path_buf(), position, message: message.into() }
}

// ---------------------------------------------------------------------------------------
// Reading the network file
// ---------------------------------------------------------------------------------------

/// Parses a SUMO `.net.xml` (or `.net.xml.gz`). Fails on malformed or truncated files.
pub fn read_net(path: &Path) -> Result<SumoNet, NetError> {
    let mut reader = Reader::from_reader(open_xml(path)?);
    let mut buf = Vec::new();
    let mut net = SumoNet::default();
    let mut saw_net = false;
    let mut closed_net = false;
    let mut depth: usize = 0;
    let mut current_edge: Option<SumoEdge> = None;
    loop {
        buf.clear();
        let pos = reader.buffer_position();
        let ev = reader.read_event_into(&mut buf).map_err(|e| xml_err(path, &reader, e))?;
        let (e, is_empty) = match &ev {
            Event::Start(e) => (e, false),
            Event::Empty(e) => (e, true),
            Event::End(e) => {
                depth = depth.saturating_sub(1);
                match e.name().as_ref() {
                    b"edge" => {
                        if let Some(edge) = current_edge.take() {
                            net.edges.push(finish_edge(edge));
                        }
                    }
                    b"net" => closed_net = true,
                    _ => {}
                }
                continue;
            }
            Event::Eof => break,
            _ => {
                continue;
            }
        };
        if !is_empty {
            depth += 1;
        }
        let name = e.name();
        let attrs = || Attrs::parse(e).map_err(|m| invalid(path, pos, m));
        match name.as_ref() {
            b"net" => saw_net = true,
            b"location" => {
                let a = attrs()?;
                if let Some(off) = a.get("netOffset") {
                    net.net_offset = parse_pair(off)
                        .ok_or_else(|| invalid(path, pos, format!("bad netOffset {off:?}")))?;
                }
                if let Some(b) = a.get("convBoundary") {
                    let v: Option<Vec<f64>> = b.split(',').map(parse_f64).collect();
                    match v {
                        Some(v) if v.len() == 4 => net.conv_boundary = Some([v[0], v[1], v[2], v[3]]),
                        _ => return Err(invalid(path, pos, format!("bad convBoundary {b:?}"))),
                    }
                }
            }
            b"edge" => {
                let a = attrs()?;
                let id = a.req("id", "edge").map_err(|m| invalid(path, pos, m))?.to_string();
                let function = match a.get("function").unwrap_or("normal") {
                    "normal" | "" => EdgeFunction::Normal,
                    "internal" => EdgeFunction::Internal,
                    "crossing" => EdgeFunction::Crossing,
                    "walkingarea" => EdgeFunction::WalkingArea,
                    "connector" => EdgeFunction::Connector,
                    other => {
                        return Err(invalid(path, pos, format!("edge {id:?} has unknown function {other:?}")))
                    }
                };
                let priority = a.get("priority").and_then(|p| p.trim().parse().ok()).unwrap_or(-1);
                let edge = SumoEdge {
                    id,
                    function,
                    from: a.get("from").unwrap_or("").to_string(),
                    to: a.get("to").unwrap_or("").to_string(),
                    priority,
                    edge_type: a.get("type").unwrap_or("").to_string(),
                    lanes: Vec::new(),
                };
                if is_empty {
                    net.edges.push(edge);
                } else {
                    current_edge = Some(edge);
                }
            }
            b"lane" => {
                let a = attrs()?;
                let edge =
                    current_edge.as_mut().ok_or_else(|| invalid(path, pos, "<lane> outside of an <edge>"))?;
                let lane =
                    parse_lane(&a).map_err(|m| invalid(path, pos, format!("edge {:?}: {m}", edge.id)))?;
                edge.lanes.push(lane);
            }
            b"junction" => {
                let a = attrs()?;
                let j = parse_junction(&a).map_err(|m| invalid(path, pos, m))?;
                net.junctions.push(j);
            }
            b"connection" => {
                let a = attrs()?;
                let c = parse_connection(&a).map_err(|m| invalid(path, pos, m))?;
                net.connections.push(c);
            }
            _ => {}
        }
    }
    if !saw_net {
        return Err(invalid(path, reader.buffer_position(), "no <net> element: not a SUMO network file"));
    }
    if !closed_net || depth != 0 {
        return Err(invalid(
            path,
            reader.buffer_position(),
            "file ends before </net>: truncated network file",
        ));
    }
    Ok(net)
}

fn finish_edge(mut edge: SumoEdge) -> SumoEdge {
    edge.lanes.sort_by_key(|l| l.index);
    edge
}

fn parse_lane(a: &Attrs) -> Result<SumoLane, String> {
    let id = a.req("id", "lane")?.to_string();
    let index = match a.get("index") {
        Some(i) => i.trim().parse().map_err(|_| format!("lane {id:?} has bad index {i:?}"))?,
        None => {
            id.rsplit('_').next().and_then(|i| i.parse().ok()).ok_or(format!("lane {id:?} lacks index"))?
        }
    };
    let shape_s = a.req("shape", "lane").map_err(|m| format!("lane {id:?}: {m}"))?;
    let shape = parse_shape(shape_s).ok_or_else(|| format!("lane {id:?} has a malformed shape"))?;
    if shape.is_empty() {
        return Err(format!("lane {id:?} has an empty shape"));
    }
    let width = a.f64_or("width", DEFAULT_LANE_WIDTH, "lane")?;
    Ok(SumoLane {
        index,
        speed: a.f64_or("speed", 13.89, "lane")?,
        length: a.f64_or("length", polyline_length(&shape), "lane")?,
        width: if width > 0.0 { width } else { DEFAULT_LANE_WIDTH },
        allow: a.get("allow").map(str::to_string),
        disallow: a.get("disallow").map(str::to_string),
        shape,
        id,
    })
}

fn split_ids(s: Option<&str>) -> Vec<String> {
    s.map(|s| s.split_whitespace().map(str::to_string).collect()).unwrap_or_default()
}

fn parse_junction(a: &Attrs) -> Result<SumoJunction, String> {
    let id = a.req("id", "junction")?.to_string();
    let shape = match a.get("shape") {
        Some(s) => parse_shape(s).ok_or_else(|| format!("junction {id:?} has a malformed shape"))?,
        None => Vec::new(),
    };
    Ok(SumoJunction {
        junction_type: a.get("type").unwrap_or("unknown").to_string(),
        x: a.f64_or("x", 0.0, "junction")?,
        y: a.f64_or("y", 0.0, "junction")?,
        inc_lanes: split_ids(a.get("incLanes")),
        int_lanes: split_ids(a.get("intLanes")),
        shape,
        id,
    })
}

fn parse_connection(a: &Attrs) -> Result<SumoConnection, String> {
    let from = a.req("from", "connection")?.to_string();
    let to = a.req("to", "connection")?.to_string();
    let lane = |k: &str| -> Result<u32, String> {
        let v = a.req(k, "connection")?;
        v.trim().parse().map_err(|_| format!("connection {from:?}->{to:?} has bad {k}={v:?}"))
    };
    Ok(SumoConnection {
        from_lane: lane("fromLane")?,
        to_lane: lane("toLane")?,
        via: a.get("via").map(str::to_string),
        tl: a.get("tl").filter(|t| !t.is_empty()).map(str::to_string),
        dir: a.get("dir").unwrap_or("s").to_string(),
        from,
        to,
    })
}

// ---------------------------------------------------------------------------------------
// Reading polygon files
// ---------------------------------------------------------------------------------------

/// A building outline from a SUMO polygon file, in network coordinates.
#[derive(Clone, Debug, PartialEq)]
pub struct PolyBuilding {
    pub id: String,
    pub polygon: Vec<Point>,
    pub height: f64,
}

/// Reads the `building*` polygons of a SUMO `.poly.xml`, shifted into the frame of a
/// network whose `netOffset` is `net_offset`. Polygons given in lon/lat (`geo="1"`) are
/// skipped, as projecting them needs the projection library SUMO was built with.
pub fn read_poly_buildings(path: &Path, net_offset: [f64; 2]) -> Result<Vec<PolyBuilding>, NetError> {
    let mut reader = Reader::from_reader(open_xml(path)?);
    let mut buf = Vec::new();
    let mut offset = net_offset;
    let mut out = Vec::new();
    let mut current: Option<PolyBuilding> = None;
    let mut levels: Option<f64> = None;
    let mut depth: usize = 0;
    let mut saw_root = false;
    loop {
        buf.clear();
        let pos = reader.buffer_position();
        let ev = reader.read_event_into(&mut buf).map_err(|e| xml_err(path, &reader, e))?;
        let (e, is_empty) = match &ev {
            Event::Start(e) => (e, false),
            Event::Empty(e) => (e, true),
            Event::End(e) => {
                depth = depth.saturating_sub(1);
                if e.name().as_ref() == b"poly" {
                    if let Some(mut b) = current.take() {
                        if let Some(l) = levels.take() {
                            if b.height <= 0.0 {
                                b.height = l * 3.0 + 1.0;
                            }
                        }
                        out.push(b);
                    }
                }
                continue;
            }
            Event::Eof => break,
            _ => {
                continue;
            }
        };
        if !is_empty {
            depth += 1;
        }
        let attrs = || Attrs::parse(e).map_err(|m| invalid(path, pos, m));
        match e.name().as_ref() {
            b"additional" | b"shapes" => saw_root = true,
            b"location" => {
                if let Some(off) = attrs()?.get("netOffset") {
                    offset = parse_pair(off)
                        .ok_or_else(|| invalid(path, pos, format!("bad netOffset {off:?}")))?;
                }
            }
            b"poly" => {
                let a = attrs()?;
                let id = a.req("id", "poly").map_err(|m| invalid(path, pos, m))?.to_string();
                let ty = a.get("type").unwrap_or("");
                let geo = matches!(a.get("geo"), Some("1" | "true" | "True"));
                if !ty.starts_with("building") || geo {
                    continue;
                }
                let shape = a.req("shape", "poly").map_err(|m| invalid(path, pos, m))?;
                let mut poly = parse_shape(shape)
                    .ok_or_else(|| invalid(path, pos, format!("poly {id:?} has a malformed shape")))?;
                // Shift from the polygon file's frame into the network's.
                let (dx, dy) = (net_offset[0] - offset[0], net_offset[1] - offset[1]);
                for p in &mut poly {
                    p.x += dx;
                    p.y += dy;
                    p.z = 0.0;
                }
                if poly.len() > 1 && poly[0].dist(poly[poly.len() - 1]) < 1e-6 {
                    poly.pop();
                }
                if poly.len() < 3 {
                    continue;
                }
                let b = PolyBuilding { id, polygon: poly, height: 0.0 };
                if is_empty {
                    out.push(b);
                } else {
                    current = Some(b);
                    levels = None;
                }
            }
            b"param" => {
                if let Some(b) = current.as_mut() {
                    let a = attrs()?;
                    let key = a.get("key").unwrap_or("");
                    let value = a.get("value").unwrap_or("");
                    let num = leading_number(value);
                    match (key, num) {
                        ("height", Some(h)) if h > 0.0 => b.height = h,
                        ("building:levels", Some(l)) if l > 0.0 => levels = Some(l),
                        _ => {}
                    }
                }
            }
            _ => {}
        }
    }
    if !saw_root || depth != 0 {
        return Err(invalid(path, reader.buffer_position(), "truncated or not a SUMO polygon file"));
    }
    for b in &mut out {
        if b.height <= 0.0 {
            // No height given: a plausible 2 to 5 storeys, stable per building id.
            b.height = 6.0 + (fnv1a(b.id.as_bytes()) % 10) as f64 * 1.5;
        }
    }
    Ok(out)
}

fn leading_number(s: &str) -> Option<f64> {
    let end = s.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(s.len());
    parse_f64(&s[..end])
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

// ---------------------------------------------------------------------------------------
// Geometry helpers
// ---------------------------------------------------------------------------------------

/// Offsets a polyline sideways by `d` (positive = left of the direction of travel), with
/// mitred joins limited to three times the offset.
pub(crate) fn offset_polyline(line: &[Point], d: f64) -> Vec<Point> {
    let n = line.len();
    if n < 2 || d == 0.0 {
        return line.to_vec();
    }
    // Unit left normal of each segment; None for zero-length segments.
    let normals: Vec<Option<(f64, f64)>> = line
        .windows(2)
        .map(|w| {
            let (dx, dy) = (w[1].x - w[0].x, w[1].y - w[0].y);
            let len = dx.hypot(dy);
            (len > 1e-9).then(|| (-dy / len, dx / len))
        })
        .collect();
    let prev_normal = |i: usize| (0..i).rev().find_map(|k| normals[k]);
    let next_normal = |i: usize| (i..normals.len()).find_map(|k| normals[k]);
    let mut out = Vec::with_capacity(n);
    for (i, p) in line.iter().enumerate() {
        let a = prev_normal(i);
        let b = next_normal(i);
        let (nx, ny, scale) = match (a, b) {
            (Some(a), Some(b)) => {
                let (sx, sy) = (a.0 + b.0, a.1 + b.1);
                let len = sx.hypot(sy);
                if len < 1e-9 {
                    (b.0, b.1, 1.0)
                } else {
                    let (mx, my) = (sx / len, sy / len);
                    let cos = mx * b.0 + my * b.1;
                    (mx, my, (1.0 / cos.max(1e-9)).min(3.0))
                }
            }
            (Some(a), None) => (a.0, a.1, 1.0),
            (None, Some(b)) => (b.0, b.1, 1.0),
            (None, None) => (0.0, 0.0, 0.0),
        };
        out.push(Point { x: p.x + nx * d * scale, y: p.y + ny * d * scale, z: p.z });
    }
    out
}

fn dedup_points(line: &[Point]) -> Vec<Point> {
    let mut out: Vec<Point> = Vec::with_capacity(line.len());
    for p in line {
        if out.last().is_none_or(|q| q.dist(*p) > 1e-6) {
            out.push(*p);
        }
    }
    if out.len() == 1 && line.len() >= 2 {
        // A zero-length lane: keep two identical points so the lane stays a polyline.
        out.push(out[0]);
    }
    out
}

fn strip_closing_point(mut poly: Vec<Point>) -> Vec<Point> {
    while poly.len() > 1 && poly[0].dist(poly[poly.len() - 1]) < 1e-6 {
        poly.pop();
    }
    poly
}

fn segments_intersect(a: Point, b: Point, c: Point, d: Point) -> bool {
    let orient = |p: Point, q: Point, r: Point| (q.x - p.x) * (r.y - p.y) - (q.y - p.y) * (r.x - p.x);
    let (d1, d2) = (orient(c, d, a), orient(c, d, b));
    let (d3, d4) = (orient(a, b, c), orient(a, b, d));
    ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0)) && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
}

/// Whether two simple polygons overlap (share interior points or cross).
pub(crate) fn polygons_overlap(a: &[Point], b: &[Point]) -> bool {
    if a.len() < 2 || b.len() < 2 {
        return false;
    }
    for i in 0..a.len() {
        let (p, q) = (a[i], a[(i + 1) % a.len()]);
        for j in 0..b.len() {
            if segments_intersect(p, q, b[j], b[(j + 1) % b.len()]) {
                return true;
            }
        }
    }
    (a.len() >= 3 && point_in_polygon(b[0], a)) || (b.len() >= 3 && point_in_polygon(a[0], b))
}

/// Axis-aligned box as `[xmin, ymin, xmax, ymax]`.
type Aabb = [f64; 4];

fn aabb(points: &[Point]) -> Option<Aabb> {
    bounds(points).map(|(lo, hi)| [lo.x, lo.y, hi.x, hi.y])
}

/// A uniform-grid index over polygons, for overlap queries.
struct PolygonGrid {
    cell: f64,
    polys: Vec<(Aabb, Vec<Point>)>,
    cells: HashMap<(i64, i64), Vec<usize>>,
}

impl PolygonGrid {
    fn new(cell: f64) -> PolygonGrid {
        PolygonGrid { cell, polys: Vec::new(), cells: HashMap::new() }
    }

    fn cell_range(&self, b: &Aabb) -> (i64, i64, i64, i64) {
        let f = |v: f64| (v / self.cell).floor() as i64;
        (f(b[0]), f(b[1]), f(b[2]), f(b[3]))
    }

    fn insert(&mut self, poly: Vec<Point>) {
        let Some(b) = aabb(&poly) else { return };
        let idx = self.polys.len();
        let (x0, y0, x1, y1) = self.cell_range(&b);
        // Very large polygons are rare; cap the cells they cover.
        if (x1 - x0 + 1) * (y1 - y0 + 1) > 10_000 {
            return;
        }
        for cx in x0..=x1 {
            for cy in y0..=y1 {
                self.cells.entry((cx, cy)).or_default().push(idx);
            }
        }
        self.polys.push((b, poly));
    }

    fn overlaps(&self, poly: &[Point]) -> bool {
        let Some(b) = aabb(poly) else { return false };
        let (x0, y0, x1, y1) = self.cell_range(&b);
        let mut seen = BTreeSet::new();
        for cx in x0..=x1 {
            for cy in y0..=y1 {
                let Some(list) = self.cells.get(&(cx, cy)) else { continue };
                for &i in list {
                    if !seen.insert(i) {
                        continue;
                    }
                    let (ob, op) = &self.polys[i];
                    if ob[0] > b[2] || ob[2] < b[0] || ob[1] > b[3] || ob[3] < b[1] {
                        continue;
                    }
                    if polygons_overlap(poly, op) {
                        return true;
                    }
                }
            }
        }
        false
    }
}

// ---------------------------------------------------------------------------------------
// Network -> HD map
// ---------------------------------------------------------------------------------------

/// Ids of the map elements made from each SUMO element, for debugging and tests.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NetIndex {
    /// SUMO lane id -> lane segment id.
    pub lanes: BTreeMap<String, Id>,
    /// SUMO junction id -> intersection id (junctions where three or more roads meet).
    pub intersections: BTreeMap<String, Id>,
    /// SUMO crossing edge id -> pedestrian crossing id.
    pub crossings: BTreeMap<String, Id>,
    /// SUMO sidewalk lane id or walking-area edge id -> sidewalk id.
    pub sidewalks: BTreeMap<String, Id>,
    /// SUMO normal edge id -> drivable area id of the edge's roadway.
    pub edge_areas: BTreeMap<String, Id>,
    /// SUMO junction id -> drivable area id of the junction.
    pub junction_areas: BTreeMap<String, Id>,
    /// The network's `netOffset` (network = projected + offset).
    pub net_offset: [f64; 2],
    /// Whether the buildings were generated rather than read from a polygon file.
    pub generated_buildings: bool,
}

/// Loads a SUMO network (and optionally its polygon file) as an HD map in network
/// coordinates, which are also the coordinates of SUMO's FCD output.
pub fn load_network(net_file: &Path, poly_file: Option<&Path>) -> Result<(HdMap, NetIndex), NetError> {
    let net = read_net(net_file)?;
    let poly = match poly_file {
        Some(p) => read_poly_buildings(p, net.net_offset)?,
        None => Vec::new(),
    };
    let source = net_file.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let (map, index) = build_map(&net, &poly, source);
    map.validate().map_err(|source| NetError::Map { path: net_file.to_path_buf(), source })?;
    Ok((map, index))
}

/// The junction an internal edge `:J_3` belongs to.
fn internal_edge_junction(edge_id: &str) -> Option<&str> {
    edge_id.strip_prefix(':')?.rsplit_once('_').map(|(j, _)| j)
}

fn turn_direction(dir: &str) -> TurnDirection {
    match dir {
        "l" | "L" => TurnDirection::Left,
        "r" | "R" => TurnDirection::Right,
        "t" | "T" => TurnDirection::Uturn,
        _ => TurnDirection::Straight,
    }
}

/// Builds the map from a parsed network and building outlines (generating footprints
/// when `buildings` is empty). Does not validate.
pub fn build_map(net: &SumoNet, buildings: &[PolyBuilding], source: String) -> (HdMap, NetIndex) {
    let mut map = HdMap::new(source);
    let mut index = NetIndex { net_offset: net.net_offset, ..NetIndex::default() };
    let mut next_id: Id = 1;
    let mut new_id = || {
        let id = next_id;
        next_id += 1;
        id
    };

    let road_edge = |e: &SumoEdge| {
        e.function == EdgeFunction::Normal
            && e.lanes.iter().any(|l| matches!(l.kind(), LaneKind::Vehicle | LaneKind::Bus))
    };

    // --- Intersections: junctions where three or more roads meet.
    let mut neighbours: HashMap<&str, BTreeSet<&str>> = HashMap::new();
    for e in net.edges.iter().filter(|e| road_edge(e)) {
        if e.from != e.to && !e.from.is_empty() && !e.to.is_empty() {
            neighbours.entry(e.to.as_str()).or_default().insert(e.from.as_str());
            neighbours.entry(e.from.as_str()).or_default().insert(e.to.as_str());
        }
    }
    let junction_of_lane: HashMap<&str, &str> = net
        .junctions
        .iter()
        .flat_map(|j| j.int_lanes.iter().map(move |l| (l.as_str(), j.id.as_str())))
        .collect();
    for j in &net.junctions {
        if matches!(j.junction_type.as_str(), "internal" | "dead_end") {
            continue;
        }
        let arms = neighbours.get(j.id.as_str()).map_or(0, |s| s.len());
        if arms < 3 {
            continue;
        }
        let mut polygon = strip_closing_point(j.shape.clone());
        if polygon.len() < 3 {
            let r = 5.0;
            polygon = vec![
                Point::new(j.x - r, j.y - r),
                Point::new(j.x + r, j.y - r),
                Point::new(j.x + r, j.y + r),
                Point::new(j.x - r, j.y + r),
            ];
        }
        let id = new_id();
        index.intersections.insert(j.id.clone(), id);
        map.intersections.insert(
            id,
            Intersection {
                id,
                polygon,
                arm_count: arms as u32,
                has_traffic_light: j.junction_type.starts_with("traffic_light"),
                lane_segment_ids: Vec::new(),
            },
        );
    }

    // --- Lane segments.
    // Opposite-direction edges, for the centre-line mark.
    let pairs: BTreeSet<(&str, &str)> =
        net.normal_edges().map(|e| (e.from.as_str(), e.to.as_str())).collect();
    // Turn direction of each internal lane, from the connection that enters or leaves it.
    let mut internal_dir: HashMap<String, TurnDirection> = HashMap::new();
    for c in &net.connections {
        if let Some(v) = &c.via {
            internal_dir.entry(v.clone()).or_insert(turn_direction(&c.dir));
        }
        if c.from.starts_with(':') {
            internal_dir.entry(c.from_lane_id()).or_insert(turn_direction(&c.dir));
        }
    }
    struct Pending {
        edge_function: EdgeFunction,
        has_opposite: bool,
    }
    let mut pending: Vec<(Id, Pending)> = Vec::new();
    for e in &net.edges {
        if !matches!(e.function, EdgeFunction::Normal | EdgeFunction::Internal) {
            continue;
        }
        let has_opposite = pairs.contains(&(e.to.as_str(), e.from.as_str()));
        for l in &e.lanes {
            let Some(lane_type) = l.kind().lane_type() else { continue };
            let centerline = dedup_points(&l.shape);
            if centerline.len() < 2 {
                continue;
            }
            let half = l.width / 2.0;
            let (is_intersection, intersection_id, turn) = if e.function == EdgeFunction::Internal {
                let junction = junction_of_lane.get(l.id.as_str()).copied().or(internal_edge_junction(&e.id));
                let ix = junction.and_then(|j| index.intersections.get(j).copied());
                let turn = internal_dir.get(&l.id).copied().unwrap_or(TurnDirection::Straight);
                (ix.is_some(), ix, turn)
            } else {
                (false, None, TurnDirection::Straight)
            };
            let id = new_id();
            index.lanes.insert(l.id.clone(), id);
            map.lane_segments.insert(
                id,
                LaneSegment {
                    id,
                    is_intersection,
                    lane_type,
                    left_lane_boundary: offset_polyline(&centerline, half),
                    right_lane_boundary: offset_polyline(&centerline, -half),
                    centerline,
                    left_lane_mark_type: MarkType::None,
                    right_lane_mark_type: MarkType::None,
                    successors: Vec::new(),
                    predecessors: Vec::new(),
                    left_neighbor_id: None,
                    right_neighbor_id: None,
                    width: l.width,
                    turn_direction: turn,
                    speed_limit: l.speed,
                    intersection_id,
                },
            );
            if let Some(ix) = intersection_id {
                if let Some(i) = map.intersections.get_mut(&ix) {
                    i.lane_segment_ids.push(id);
                }
            }
            pending.push((id, Pending { edge_function: e.function, has_opposite }));
        }
    }
    // Neighbours: same edge, index + 1 is to the left; only between lanes of one type.
    for e in &net.edges {
        let ids: Vec<Option<Id>> = e.lanes.iter().map(|l| index.lanes.get(&l.id).copied()).collect();
        for i in 0..ids.len() {
            let Some(me) = ids[i] else { continue };
            let my_type = map.lane_segments[&me].lane_type;
            let same = |o: Option<Id>| o.filter(|o| map.lane_segments[o].lane_type == my_type);
            let left = ids.get(i + 1).copied().flatten();
            let right = if i > 0 { ids[i - 1] } else { None };
            let (left, right) = (same(left), same(right));
            let lane = map.lane_segments.get_mut(&me).expect("just inserted");
            lane.left_neighbor_id = left;
            lane.right_neighbor_id = right;
        }
    }
    for (id, p) in &pending {
        let lane = map.lane_segments.get_mut(id).expect("just inserted");
        if p.edge_function == EdgeFunction::Internal {
            continue;
        }
        lane.left_lane_mark_type = if lane.left_neighbor_id.is_some() {
            MarkType::DashedWhite
        } else if p.has_opposite {
            MarkType::SolidYellow
        } else {
            MarkType::SolidWhite
        };
        lane.right_lane_mark_type =
            if lane.right_neighbor_id.is_some() { MarkType::DashedWhite } else { MarkType::SolidWhite };
    }
    // Successors and predecessors through internal lanes.
    let mut links: BTreeSet<(Id, Id)> = BTreeSet::new();
    for c in &net.connections {
        let Some(&from) = index.lanes.get(&c.from_lane_id()) else { continue };
        let to = match &c.via {
            Some(v) => index.lanes.get(v).copied(),
            None => index.lanes.get(&c.to_lane_id()).copied(),
        };
        if let Some(to) = to {
            links.insert((from, to));
        }
    }
    for &(from, to) in &links {
        if let Some(l) = map.lane_segments.get_mut(&from) {
            l.successors.push(to);
        }
        if let Some(l) = map.lane_segments.get_mut(&to) {
            l.predecessors.push(from);
        }
    }

    // --- Traffic lights: one per signal-controlled incoming lane, at its end.
    let mut controlled: BTreeMap<Id, BTreeSet<Id>> = BTreeMap::new();
    let mut controlled_order: Vec<Id> = Vec::new();
    for c in &net.connections {
        if c.tl.is_none() || c.from.starts_with(':') {
            continue;
        }
        let Some(&from) = index.lanes.get(&c.from_lane_id()) else { continue };
        let target = match &c.via {
            Some(v) => index.lanes.get(v).copied(),
            None => index.lanes.get(&c.to_lane_id()).copied(),
        };
        let entry = controlled.entry(from).or_insert_with(|| {
            controlled_order.push(from);
            BTreeSet::new()
        });
        if let Some(t) = target {
            entry.insert(t);
        }
    }
    for from in controlled_order {
        let lane = &map.lane_segments[&from];
        let end = *lane.centerline.last().expect("centerline has 2+ points");
        let id = new_id();
        map.traffic_lights.insert(
            id,
            TrafficLight {
                id,
                position: Point::new(end.x, end.y),
                lane_segment_ids: controlled[&from].iter().copied().collect(),
            },
        );
    }

    // --- Stop lines at the end of every lane entering an intersection.
    for e in net.normal_edges() {
        if !index.intersections.contains_key(&e.to) {
            continue;
        }
        for l in &e.lanes {
            let Some(&lid) = index.lanes.get(&l.id) else { continue };
            let lane = &map.lane_segments[&lid];
            let (Some(a), Some(b)) = (lane.left_lane_boundary.last(), lane.right_lane_boundary.last()) else {
                continue;
            };
            let id = new_id();
            map.stop_lines.insert(id, StopLine { id, line: [*a, *b], lane_segment_id: lid });
        }
    }

    // --- Pedestrian crossings, sidewalks and walking areas.
    for e in &net.edges {
        match e.function {
            EdgeFunction::Crossing => {
                let Some(l) = e.lanes.first() else { continue };
                let c = dedup_points(&l.shape);
                if c.len() < 2 {
                    continue;
                }
                let (a, b) = (c[0], c[c.len() - 1]);
                let line = [a, b];
                let e1 = offset_polyline(&line, l.width / 2.0);
                let e2 = offset_polyline(&line, -l.width / 2.0);
                let id = new_id();
                index.crossings.insert(e.id.clone(), id);
                map.pedestrian_crossings.insert(
                    id,
                    PedestrianCrossing {
                        id,
                        edge1: [e1[0], e1[1]],
                        edge2: [e2[0], e2[1]],
                        polygon: vec![e1[0], e1[1], e2[1], e2[0]],
                    },
                );
            }
            EdgeFunction::WalkingArea => {
                let Some(l) = e.lanes.first() else { continue };
                let poly = strip_closing_point(l.shape.clone());
                if poly.len() < 3 {
                    continue;
                }
                let id = new_id();
                index.sidewalks.insert(e.id.clone(), id);
                map.sidewalks.insert(id, Sidewalk { id, polygon: poly });
            }
            EdgeFunction::Normal => {
                for l in e.lanes.iter().filter(|l| l.kind() == LaneKind::Sidewalk) {
                    let c = dedup_points(&l.shape);
                    if c.len() < 2 {
                        continue;
                    }
                    let mut poly = offset_polyline(&c, l.width / 2.0);
                    poly.extend(offset_polyline(&c, -l.width / 2.0).into_iter().rev());
                    let id = new_id();
                    index.sidewalks.insert(l.id.clone(), id);
                    map.sidewalks.insert(id, Sidewalk { id, polygon: poly });
                }
            }
            _ => {}
        }
    }

    // --- Drivable areas: one per road edge, then the junctions.
    for e in net.normal_edges() {
        let drivable: Vec<&SumoLane> = e
            .lanes
            .iter()
            .filter(|l| {
                matches!(l.kind(), LaneKind::Vehicle | LaneKind::Bus | LaneKind::Bike | LaneKind::Strip)
            })
            .collect();
        if !drivable.iter().any(|l| matches!(l.kind(), LaneKind::Vehicle | LaneKind::Bus | LaneKind::Bike)) {
            continue;
        }
        let (lo, hi) = (drivable[0], drivable[drivable.len() - 1]);
        let (lo_c, hi_c) = (dedup_points(&lo.shape), dedup_points(&hi.shape));
        if lo_c.len() < 2 || hi_c.len() < 2 {
            continue;
        }
        let mut poly = offset_polyline(&hi_c, hi.width / 2.0);
        poly.extend(offset_polyline(&lo_c, -lo.width / 2.0).into_iter().rev());
        let id = new_id();
        index.edge_areas.insert(e.id.clone(), id);
        map.drivable_areas.insert(id, DrivableArea { id, area_boundary: poly });
    }
    for j in &net.junctions {
        if j.junction_type == "internal" {
            continue;
        }
        let has_road = j.inc_lanes.iter().chain(&j.int_lanes).any(|l| index.lanes.contains_key(l));
        let poly = strip_closing_point(j.shape.clone());
        if !has_road || poly.len() < 3 {
            continue;
        }
        let id = new_id();
        index.junction_areas.insert(j.id.clone(), id);
        map.drivable_areas.insert(id, DrivableArea { id, area_boundary: poly });
    }

    // --- Buildings.
    if buildings.is_empty() {
        index.generated_buildings = true;
        for (polygon, height) in generate_buildings(net) {
            let id = new_id();
            map.buildings.insert(id, Building { id, polygon, height });
        }
    } else {
        for b in buildings {
            let id = new_id();
            map.buildings.insert(id, Building { id, polygon: b.polygon.clone(), height: b.height });
        }
    }
    (map, index)
}

/// Plausible building footprints along the roads, set back from the outermost lane
/// (sidewalk included), never overlapping a lane, junction, crossing, walking area or
/// another building. Deterministic: each edge draws from a generator seeded by its id.
fn generate_buildings(net: &SumoNet) -> Vec<(Vec<Point>, f64)> {
    let mut obstacles = PolygonGrid::new(40.0);
    for e in &net.edges {
        for l in &e.lanes {
            if e.function == EdgeFunction::WalkingArea {
                obstacles.insert(strip_closing_point(l.shape.clone()));
                continue;
            }
            let c = dedup_points(&l.shape);
            if c.len() < 2 {
                continue;
            }
            // Keep a clearance of one metre around every lane, and room for vehicles that
            // SUMO parks beside the road.
            let extra = if e.function == EdgeFunction::Normal && l.index == 0 { 3.0 } else { 1.0 };
            let mut poly = offset_polyline(&c, l.width / 2.0 + 1.0);
            poly.extend(offset_polyline(&c, -(l.width / 2.0 + extra)).into_iter().rev());
            obstacles.insert(poly);
        }
    }
    for j in &net.junctions {
        let poly = strip_closing_point(j.shape.clone());
        if poly.len() >= 3 {
            obstacles.insert(poly);
        }
    }
    let pairs: BTreeSet<(&str, &str)> =
        net.normal_edges().map(|e| (e.from.as_str(), e.to.as_str())).collect();
    let mut placed = PolygonGrid::new(40.0);
    let mut out = Vec::new();
    for e in net.normal_edges() {
        let has_road = e.lanes.iter().any(|l| matches!(l.kind(), LaneKind::Vehicle | LaneKind::Bus));
        if !has_road {
            continue;
        }
        let mut sides: Vec<(Vec<Point>, f64)> = Vec::new();
        if let Some(l0) = e.lanes.first() {
            let c = dedup_points(&l0.shape);
            if c.len() >= 2 {
                sides.push((offset_polyline(&c, -l0.width / 2.0), -1.0));
            }
        }
        // One-way roads: buildings on the left as well.
        if !pairs.contains(&(e.to.as_str(), e.from.as_str())) {
            if let Some(ll) = e.lanes.last() {
                let c = dedup_points(&ll.shape);
                if c.len() >= 2 {
                    sides.push((offset_polyline(&c, ll.width / 2.0), 1.0));
                }
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(fnv1a(e.id.as_bytes()));
        for (kerb, side) in sides {
            let setback = rng.gen_range(4.0..7.0);
            let line = offset_polyline(&kerb, side * setback);
            let len = polyline_length(&line);
            let mut s = rng.gen_range(3.0..8.0);
            while s + 8.0 < len - 3.0 {
                let frontage: f64 = rng.gen_range(8.0..22.0_f64).min(len - 3.0 - s);
                let depth = rng.gen_range(9.0..18.0);
                let gap = rng.gen_range(2.0..6.0);
                let height =
                    if rng.gen_bool(0.15) { rng.gen_range(18.0..40.0) } else { rng.gen_range(5.0..16.0) };
                if frontage >= 6.0 {
                    let a = point_at(&line, s);
                    let b = point_at(&line, s + frontage);
                    let (dx, dy) = (b.x - a.x, b.y - a.y);
                    let l = dx.hypot(dy);
                    if l > 1.0 {
                        // Outward normal: right of travel for side -1, left for side +1.
                        let (nx, ny) = (-dy / l * side, dx / l * side);
                        let c = Point::new(b.x + nx * depth, b.y + ny * depth);
                        let d = Point::new(a.x + nx * depth, a.y + ny * depth);
                        let mut poly = vec![Point::new(a.x, a.y), Point::new(b.x, b.y), c, d];
                        if polygon_area_signed(&poly) < 0.0 {
                            poly.reverse();
                        }
                        if !obstacles.overlaps(&poly) && !placed.overlaps(&poly) {
                            placed.insert(poly.clone());
                            out.push((poly, height));
                        }
                    }
                }
                s += frontage + gap;
            }
        }
    }
    out
}

fn polygon_area_signed(poly: &[Point]) -> f64 {
    crate::geom::polygon_area(poly)
}

/// The point at arc length `s` along a polyline (clamped to its ends).
pub(crate) fn point_at(line: &[Point], s: f64) -> Point {
    let mut acc = 0.0;
    for w in line.windows(2) {
        let l = w[0].dist(w[1]);
        if acc + l >= s && l > 0.0 {
            let t = ((s - acc) / l).clamp(0.0, 1.0);
            return Point {
                x: w[0].x + (w[1].x - w[0].x) * t,
                y: w[0].y + (w[1].y - w[0].y) * t,
                z: w[0].z + (w[1].z - w[0].z) * t,
            };
        }
        acc += l;
    }
    line.last().copied().unwrap_or_default()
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

    #[test]
    fn offsets() {
        let line = [Point::new(0.0, 0.0), Point::new(10.0, 0.0), Point::new(10.0, 10.0)];
        let left = offset_polyline(&line, 1.0);
        assert!((left[0].y - 1.0).abs() < 1e-9);
        assert!((left[1].x - 9.0).abs() < 1e-9 && (left[1].y - 1.0).abs() < 1e-9);
        assert!((left[2].x - 9.0).abs() < 1e-9);
        let right = offset_polyline(&line, -1.0);
        assert!((right[0].y + 1.0).abs() < 1e-9);
        assert!((right[1].x - 11.0).abs() < 1e-9 && (right[1].y + 1.0).abs() < 1e-9);
    }

    #[test]
    fn overlap() {
        let a = [Point::new(0.0, 0.0), Point::new(2.0, 0.0), Point::new(2.0, 2.0), Point::new(0.0, 2.0)];
        let b: Vec<Point> = a.iter().map(|p| Point::new(p.x + 1.0, p.y + 1.0)).collect();
        let c: Vec<Point> = a.iter().map(|p| Point::new(p.x + 5.0, p.y)).collect();
        let inner: Vec<Point> = a.iter().map(|p| Point::new(0.5 + p.x / 4.0, 0.5 + p.y / 4.0)).collect();
        assert!(polygons_overlap(&a, &b));
        assert!(!polygons_overlap(&a, &c));
        assert!(polygons_overlap(&a, &inner));
    }

    #[test]
    fn shapes() {
        assert_eq!(parse_shape("1,2 3,4").unwrap().len(), 2);
        assert_eq!(parse_shape("1,2,5").unwrap()[0].z, 5.0);
        assert!(parse_shape("1,2 x,4").is_none());
        assert_eq!(internal_edge_junction(":cluster_1_2_7"), Some("cluster_1_2"));
    }
}
