//! Route files and the SDV's routes: reading duarouter's vehicles and writing them back
//! (with in-lane stops), the SDV candidates from randomTrips (long, urban, few U-turns),
//! grouping them for several SDVs, and the distance to an SDV route that decides which
//! vehicles, parking and pedestrians a run keeps.

use std::collections::HashMap;
use std::io;
use std::path::Path;

use quick_xml::events::Event;
use quick_xml::Reader;

use super::config::TrafficConfig;
use super::demand::{fmt_s, random_trips, SDV_TYPE};
use super::stats::NetStats;
use super::tools::SumoTools;
use super::{io_err, write_file, xml_document, Result, SumoError, XmlWriter, SDV_ID};
use crate::geom::Point;
use crate::sim::net::{point_at, Attrs};

/// A vehicle of a route file: its attributes and route.
#[derive(Clone, Debug)]
pub(super) struct Routed {
    pub(super) attrs: Vec<(String, String)>,
    pub(super) edges: Vec<String>,
}

impl Routed {
    pub(super) fn id(&self) -> &str {
        self.attrs.iter().find(|(k, _)| k == "id").map_or("", |(_, v)| v)
    }
}

/// Reads the `<vehicle>`s of a duarouter route file (other elements are dropped).
pub(super) fn read_routes(path: &Path) -> Result<Vec<Routed>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let mut reader = Reader::from_str(&text);
    let mut out = Vec::new();
    let mut current: Option<Routed> = None;
    loop {
        let ev = reader.read_event().map_err(|e| SumoError::Output {
            path: path.to_path_buf(),
            message: format!("XML error at byte {}: {e}", reader.error_position()),
        })?;
        let bad = |m: String| SumoError::Output { path: path.to_path_buf(), message: m };
        match &ev {
            Event::Start(e) | Event::Empty(e) => match e.name().as_ref() {
                b"vehicle" => {
                    let a = Attrs::parse(e).map_err(bad)?;
                    let r = Routed { attrs: a.0, edges: Vec::new() };
                    if matches!(ev, Event::Empty(_)) {
                        out.push(r);
                    } else {
                        current = Some(r);
                    }
                }
                b"route" => {
                    if let Some(r) = current.as_mut() {
                        let a = Attrs::parse(e).map_err(bad)?;
                        r.edges =
                            a.get("edges").unwrap_or("").split_whitespace().map(str::to_string).collect();
                    }
                }
                _ => {}
            },
            Event::End(e) if e.name().as_ref() == b"vehicle" => {
                if let Some(r) = current.take() {
                    if !r.edges.is_empty() {
                        out.push(r);
                    }
                }
            }
            Event::Eof => break,
            _ => {}
        }
    }
    Ok(out)
}

/// A stop of a vehicle: `<stop lane=... endPos=... duration=... parking="false"/>`.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct InLaneStop {
    pub(super) lane: String,
    pub(super) end_pos: f64,
    pub(super) duration: f64,
}

pub(super) fn write_routes(
    path: &Path,
    vehicles: &[Routed],
    stops: &HashMap<String, InLaneStop>,
) -> Result<()> {
    write_file(path, &routes_xml(vehicles, stops))
}

/// A route file of `vehicles` (attributes as read), each with its in-lane stop if any.
fn routes_xml(vehicles: &[Routed], stops: &HashMap<String, InLaneStop>) -> String {
    xml_document(|w| {
        w.create_element("routes").write_inner_content(|w| {
            for v in vehicles {
                let attrs = v.attrs.iter().map(|(k, v)| (k.as_str(), v.as_str()));
                w.create_element("vehicle").with_attributes(attrs).write_inner_content(|w| {
                    write_route(w, &v.edges)?;
                    if let Some(st) = stops.get(v.id()) {
                        write_stop(w, st)?;
                    }
                    Ok(())
                })?;
            }
            Ok(())
        })?;
        Ok(())
    })
}

/// `<route edges="a b c"/>`.
pub(super) fn write_route<S: AsRef<str>>(w: &mut XmlWriter, edges: &[S]) -> io::Result<()> {
    let edges: Vec<&str> = edges.iter().map(AsRef::as_ref).collect();
    w.create_element("route").with_attribute(("edges", edges.join(" ").as_str())).write_empty()?;
    Ok(())
}

/// `<stop lane=... endPos=... duration=... parking="false"/>`.
pub(super) fn write_stop(w: &mut XmlWriter, st: &InLaneStop) -> io::Result<()> {
    let (end_pos, duration) = (format!("{:.2}", st.end_pos), format!("{:.1}", st.duration));
    w.create_element("stop")
        .with_attributes([
            ("lane", st.lane.as_str()),
            ("endPos", end_pos.as_str()),
            ("duration", duration.as_str()),
            ("parking", "false"),
        ])
        .write_empty()?;
    Ok(())
}

/// The SDVs' route file: SDV `ids[i]` drives `routes[i]`, all departing at `depart`.
pub(super) fn sdv_routes_xml(ids: &[String], routes: &[&Vec<String>], depart: f64) -> String {
    let depart = format!("{depart:.2}");
    xml_document(|w| {
        w.create_element("routes").write_inner_content(|w| {
            for (id, route) in ids.iter().zip(routes) {
                w.create_element("vehicle")
                    .with_attributes([
                        ("id", id.as_str()),
                        ("type", SDV_TYPE),
                        ("depart", depart.as_str()),
                        ("departLane", "best"),
                        ("departPos", "free"),
                        ("departSpeed", "max"),
                    ])
                    .write_inner_content(|w| write_route(w, route))?;
            }
            Ok(())
        })?;
        Ok(())
    })
}

/// The edges of `route` that start within `length` metres of its start.
pub(super) fn route_prefix<'r>(stats: &NetStats, route: &'r [String], length: f64) -> &'r [String] {
    let mut acc = 0.0;
    for (i, e) in route.iter().enumerate() {
        if acc > length {
            return &route[..i];
        }
        acc += stats.by_id.get(e).map_or(0.0, |&k| stats.edges[k].length);
    }
    route
}

pub(super) fn count_uturns(stats: &NetStats, edges: &[String]) -> usize {
    edges
        .windows(2)
        .filter(|w| {
            let (Some(&a), Some(&b)) = (stats.by_id.get(&w[0]), stats.by_id.get(&w[1])) else { return false };
            stats.edges[a].from == stats.edges[b].to && stats.edges[a].to == stats.edges[b].from
        })
        .count()
}

pub(super) fn route_length(stats: &NetStats, edges: &[String]) -> f64 {
    edges.iter().filter_map(|e| stats.by_id.get(e)).map(|&i| stats.edges[i].length).sum()
}

/// SDV routes from randomTrips, best first: long enough to last the recording, mostly on
/// urban streets, with few U-turns.
pub(super) fn sdv_candidates(
    tools: &SumoTools,
    workdir: &Path,
    net: &Path,
    stats: &NetStats,
    cfg: &TrafficConfig,
    depart: f64,
) -> Result<Vec<Vec<String>>> {
    let drive_s = cfg.warmup_s + cfg.record_s - depart + 20.0;
    let needed = drive_s * cfg.sdv_max_speed.min(stats.mean_speed.max(8.0) * 1.1);
    let leg = (0.45 * stats.diagonal).max(100.0);
    let mut vias = ((needed / leg).ceil() as i64 - 1).clamp(0, 12) as u32;
    for attempt in 0..4 {
        let file = format!("sdv_candidates{attempt}.rou.xml");
        let extra: Vec<String> = vec![
            "--vclass".into(),
            "passenger".into(),
            "-t".into(),
            format!(r#"type="{SDV_TYPE}""#),
            "-b".into(),
            "0".into(),
            "-e".into(),
            "24".into(),
            "-p".into(),
            "1".into(),
            "-i".into(),
            vias.to_string(),
            "--min-distance".into(),
            fmt_s((0.3 * stats.diagonal).min(1500.0)),
            "--remove-loops".into(),
        ];
        let seed = cfg.sub_seed(&format!("sdv{attempt}"));
        random_trips(
            tools,
            workdir,
            net,
            seed,
            "sdvc",
            &format!("sdv_candidates{attempt}.trips.xml"),
            Some(&file),
            &extra,
        )?;
        let routes = read_routes(&workdir.join(&file))?;
        let mut scored: Vec<(bool, bool, usize, usize, Vec<String>)> = routes
            .into_iter()
            .enumerate()
            .map(|(i, r)| {
                let len = route_length(stats, &r.edges);
                let urban_len: f64 = r
                    .edges
                    .iter()
                    .filter_map(|e| stats.by_id.get(e))
                    .filter(|&&k| stats.edges[k].urban)
                    .map(|&k| stats.edges[k].length)
                    .sum();
                let urban = len > 0.0 && urban_len / len >= 0.7;
                // The SDV is inserted on its first edge while traffic is dense: short edges
                // and slow single-lane side streets are often full (queues to the next
                // junction), main roads rarely.
                let roomy = r.edges.first().and_then(|e| stats.by_id.get(e)).is_some_and(|&k| {
                    let e = &stats.edges[k];
                    e.length >= 40.0 && (e.vehicle_lanes.len() >= 2 || e.speed >= 13.8)
                });
                (len < needed, !(urban && roomy), count_uturns(stats, &r.edges), i, r.edges)
            })
            .collect();
        scored.sort_by_key(|a| (a.0, a.1, a.2, a.3));
        let good: Vec<Vec<String>> = scored.into_iter().filter(|s| !s.0).map(|s| s.4).collect();
        if good.len() >= 3 * cfg.sdv_count.min(3) || (attempt == 3 && !good.is_empty()) {
            return Ok(good);
        }
        vias = (vias + 1) * 2;
    }
    Err(SumoError::NoSdvRoute {
        network: net.display().to_string(),
        message: format!("randomTrips found no passenger route of {needed:.0} m or more"),
    })
}

/// The id of the `i`-th SDV of a run: `sdv`, `sdv1`, `sdv2`, ...
pub fn sdv_id_of(i: usize) -> String {
    if i == 0 {
        SDV_ID.to_string()
    } else {
        format!("{SDV_ID}{i}")
    }
}

/// Up to `attempts` groups of up to `k` SDV routes, best routes first, each group's routes
/// starting on distinct edges so that the SDVs are not inserted on top of each other.
pub(super) fn sdv_groups(candidates: &[Vec<String>], k: usize, attempts: usize) -> Vec<Vec<&Vec<String>>> {
    let mut groups: Vec<Vec<&Vec<String>>> = Vec::new();
    let mut rest: Vec<&Vec<String>> = candidates.iter().filter(|r| !r.is_empty()).collect();
    while groups.len() < attempts && !rest.is_empty() {
        let mut group: Vec<&Vec<String>> = Vec::new();
        rest.retain(|r| {
            let taken = group.len() >= k || group.iter().any(|g| g[0] == r[0]);
            if !taken {
                group.push(r);
            }
            taken
        });
        groups.push(group);
    }
    groups
}

/// Distance from `p` to the nearest sample of the SDV route.
pub(super) struct RouteProximity {
    cell: f64,
    cells: HashMap<(i64, i64), Vec<Point>>,
}

impl RouteProximity {
    pub(super) fn new(stats: &NetStats, route: &[String], cell: f64) -> RouteProximity {
        let mut cells: HashMap<(i64, i64), Vec<Point>> = HashMap::new();
        for e in route.iter().filter_map(|e| stats.by_id.get(e)) {
            let shape = &stats.edges[*e].shape;
            let len = crate::geom::polyline_length(shape);
            let n = (len / 10.0).ceil().max(1.0) as usize;
            for i in 0..=n {
                let p = point_at(shape, len * i as f64 / n as f64);
                cells.entry(((p.x / cell).floor() as i64, (p.y / cell).floor() as i64)).or_default().push(p);
            }
        }
        RouteProximity { cell, cells }
    }

    pub(super) fn within(&self, p: Point, r: f64) -> bool {
        let (cx, cy) = ((p.x / self.cell).floor() as i64, (p.y / self.cell).floor() as i64);
        let k = (r / self.cell).ceil() as i64;
        for dx in -k..=k {
            for dy in -k..=k {
                if let Some(v) = self.cells.get(&(cx + dx, cy + dy)) {
                    if v.iter().any(|q| q.dist(p) <= r) {
                        return true;
                    }
                }
            }
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing::{attr, elements, route, street};
    use super::*;

    #[test]
    fn route_lengths_prefixes_and_uturns() {
        let s = street();
        let r = route(&["ab", "bc", "cb", "bc", "cd", "unknown"]);
        // Unknown edges count nothing.
        assert!((route_length(&s, &r) - 1000.0).abs() < 1e-9);
        // bc -> cb and cb -> bc turn back.
        assert_eq!(count_uturns(&s, &r), 2);
        assert_eq!(count_uturns(&s, &route(&["ab", "bc", "cd", "de"])), 0);
        // Edges that start within 250 m of the route's start: ab (0 m), bc (200 m).
        assert_eq!(route_prefix(&s, &r, 250.0), &r[..2]);
        assert_eq!(route_prefix(&s, &r, 0.0), &r[..1]);
        assert_eq!(route_prefix(&s, &r, 1e6), &r[..]);
    }

    #[test]
    fn sdv_groups_start_on_distinct_edges() {
        let c = [
            route(&["a", "x"]),
            route(&["a", "y"]),
            route(&["b", "z"]),
            vec![],
            route(&["c"]),
            route(&["a"]),
        ];
        let groups = sdv_groups(&c, 2, 10);
        let firsts: Vec<Vec<&str>> =
            groups.iter().map(|g| g.iter().map(|r| r[0].as_str()).collect()).collect();
        // Best first, at most two per group, never two on one first edge; empty routes dropped.
        assert_eq!(firsts, [vec!["a", "b"], vec!["a", "c"], vec!["a"]]);
        assert_eq!(groups[1][0], &c[1]);
        assert_eq!(sdv_groups(&c, 3, 1).len(), 1);
        assert_eq!(sdv_groups(&c, 3, 1)[0].len(), 3);
        assert!(sdv_groups(&[], 2, 3).is_empty());
        assert_eq!(
            (sdv_id_of(0), sdv_id_of(1), sdv_id_of(12)),
            ("sdv".into(), "sdv1".into(), "sdv12".into())
        );
    }

    #[test]
    fn proximity_to_the_route() {
        let s = street();
        let near = RouteProximity::new(&s, &route(&["ab"]), 50.0);
        // The kerb lane of ab runs along y = -6 from x = 0 to 200.
        assert!(near.within(Point::new(100.0, 10.0), 20.0));
        assert!(!near.within(Point::new(100.0, 20.0), 20.0));
        assert!(near.within(Point::new(230.0, -6.0), 31.0));
        assert!(!near.within(Point::new(400.0, -6.0), 150.0));
        assert!(!RouteProximity::new(&s, &[], 50.0).within(Point::new(0.0, 0.0), 1e3));
    }

    #[test]
    fn route_files_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.rou.xml");
        let attrs =
            |id: &str| vec![("id".to_string(), id.to_string()), ("type".to_string(), "a\"b&<c>".to_string())];
        let vehicles = [
            Routed { attrs: attrs("veh0"), edges: route(&["ab", "bc"]) },
            Routed { attrs: attrs("veh1"), edges: route(&["ba"]) },
        ];
        let stops: HashMap<String, InLaneStop> =
            [("veh1".to_string(), InLaneStop { lane: "ba_2".into(), end_pos: 12.345, duration: 20.06 })]
                .into();
        write_routes(&path, &vehicles, &stops).unwrap();
        let back = read_routes(&path).unwrap();
        assert_eq!(back.len(), 2);
        for (a, b) in back.iter().zip(&vehicles) {
            assert_eq!((&a.attrs, &a.edges, a.id()), (&b.attrs, &b.edges, b.id()));
        }
        let els = elements(&std::fs::read_to_string(&path).unwrap());
        let stop = &els.iter().find(|e| e.0 == "stop").unwrap().1;
        assert_eq!(
            [attr(stop, "lane"), attr(stop, "endPos"), attr(stop, "duration"), attr(stop, "parking")],
            [Some("ba_2"), Some("12.35"), Some("20.1"), Some("false")]
        );
    }

    #[test]
    fn sdv_route_file() {
        let (r0, r1) = (route(&["ab", "bc"]), route(&["ba"]));
        let els = elements(&sdv_routes_xml(&[sdv_id_of(0), sdv_id_of(1)], &[&r0, &r1], 45.0));
        let names: Vec<&str> = els.iter().map(|e| e.0.as_str()).collect();
        assert_eq!(names, ["routes", "vehicle", "route", "vehicle", "route"]);
        assert_eq!(
            [attr(&els[1].1, "id"), attr(&els[1].1, "type"), attr(&els[1].1, "depart")],
            [Some("sdv"), Some(SDV_TYPE), Some("45.00")]
        );
        assert_eq!(attr(&els[2].1, "edges"), Some("ab bc"));
        assert_eq!((attr(&els[3].1, "id"), attr(&els[4].1, "edges")), (Some("sdv1"), Some("ba")));
    }
}
