//! Reading SUMO files: the network (`.net.xml`, gzipped or not) into [`SumoNet`] and the
//! building outlines of a polygon file, shifted into the network's frame. Both fail with
//! the file and byte position on malformed or truncated input.

use std::path::Path;

use quick_xml::events::Event;
use quick_xml::Reader;

use super::model::{
    EdgeFunction, SumoConnection, SumoEdge, SumoJunction, SumoLane, SumoNet, DEFAULT_LANE_WIDTH,
};
use super::xml::{invalid, open_xml, parse_f64, parse_pair, parse_shape, xml_err, Attrs};
use super::{fnv1a, NetError};
use crate::geom::{polyline_length, Point};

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
