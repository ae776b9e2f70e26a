//! Generated networks: netgenerate gives the topology (grid, spider, random) as plain
//! XML; this file gives every road a cross-section (lanes, widths, sidewalk, kerb parking
//! strip), removes a few grid roads for T junctions, chooses the signalised junctions,
//! writes the plain node and edge files back and has netconvert build the network.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::io;
use std::path::{Path, PathBuf};

use quick_xml::events::Event;
use quick_xml::Reader;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::network::NetworkSpec;
use super::tools::{run, SumoTools};
use super::{io_err, write_file, xml_document, Result, SumoError, XmlWriter};
use crate::sim::net::{fnv1a, Attrs};

struct PlainNode {
    id: String,
    x: f64,
    y: f64,
}

struct PlainEdge {
    id: String,
    from: String,
    to: String,
    shape: Option<String>,
}

fn read_plain(nod: &Path, edg: &Path) -> Result<(Vec<PlainNode>, Vec<PlainEdge>)> {
    let mut nodes = Vec::new();
    let mut edges = Vec::new();
    for path in [nod, edg] {
        let text = std::fs::read_to_string(path).map_err(io_err(path))?;
        let mut reader = Reader::from_str(&text);
        loop {
            let ev = reader.read_event().map_err(|e| SumoError::Output {
                path: path.to_path_buf(),
                message: format!("XML error at byte {}: {e}", reader.error_position()),
            })?;
            let e = match &ev {
                Event::Start(e) | Event::Empty(e) => e,
                Event::Eof => break,
                _ => continue,
            };
            let bad = |m: String| SumoError::Output { path: path.to_path_buf(), message: m };
            match e.name().as_ref() {
                b"node" => {
                    let a = Attrs::parse(e).map_err(bad)?;
                    nodes.push(PlainNode {
                        id: a.req("id", "node").map_err(bad)?.to_string(),
                        x: a.f64_req("x", "node").map_err(bad)?,
                        y: a.f64_req("y", "node").map_err(bad)?,
                    });
                }
                b"edge" => {
                    let a = Attrs::parse(e).map_err(bad)?;
                    edges.push(PlainEdge {
                        id: a.req("id", "edge").map_err(bad)?.to_string(),
                        from: a.req("from", "edge").map_err(bad)?.to_string(),
                        to: a.req("to", "edge").map_err(bad)?.to_string(),
                        shape: a.get("shape").map(str::to_string),
                    });
                }
                _ => {}
            }
        }
    }
    Ok((nodes, edges))
}

/// The cross-section of a road (both directions get the same).
#[derive(Clone, Copy, Debug)]
struct RoadProfile {
    lanes: u32,
    speed: f64,
    priority: i32,
    lane_width: f64,
    sidewalk_width: f64,
    /// A kerb-side parking strip between the sidewalk and the traffic lanes.
    parking_strip: Option<f64>,
    arterial: bool,
}

fn arterial(rng: &mut ChaCha8Rng) -> RoadProfile {
    RoadProfile {
        lanes: if rng.gen_bool(0.3) { 3 } else { 2 },
        speed: if rng.gen_bool(0.3) { 16.67 } else { 13.89 },
        priority: 3,
        lane_width: *[3.2, 3.3, 3.5].choose(rng).expect("non-empty"),
        sidewalk_width: rng.gen_range(2.5..3.5),
        parking_strip: rng.gen_bool(0.4).then(|| rng.gen_range(2.2..2.6)),
        arterial: true,
    }
}

fn residential(rng: &mut ChaCha8Rng) -> RoadProfile {
    RoadProfile {
        lanes: if rng.gen_bool(0.7) { 1 } else { 2 },
        speed: if rng.gen_bool(0.5) { 13.89 } else { 11.11 },
        priority: 1,
        lane_width: *[3.0, 3.2, 3.3].choose(rng).expect("non-empty"),
        sidewalk_width: rng.gen_range(1.8..2.8),
        parking_strip: rng.gen_bool(0.75).then(|| rng.gen_range(2.1..2.5)),
        arterial: false,
    }
}

type RoadKey = (String, String);

fn road_key(a: &str, b: &str) -> RoadKey {
    if a <= b {
        (a.to_string(), b.to_string())
    } else {
        (b.to_string(), a.to_string())
    }
}

fn connected(nodes: &BTreeSet<String>, roads: &BTreeSet<RoadKey>) -> bool {
    let Some(start) = nodes.iter().next() else { return true };
    let mut adj: HashMap<&str, Vec<&str>> = HashMap::new();
    for (a, b) in roads {
        adj.entry(a).or_default().push(b);
        adj.entry(b).or_default().push(a);
    }
    let mut seen: BTreeSet<&str> = BTreeSet::new();
    let mut stack = vec![start.as_str()];
    while let Some(n) = stack.pop() {
        if seen.insert(n) {
            stack.extend(adj.get(n).into_iter().flatten().copied());
        }
    }
    nodes.iter().filter(|n| adj.contains_key(n.as_str())).all(|n| seen.contains(n.as_str()))
}

/// Builds `{name}.net.xml` in `workdir`: netgenerate for the topology (plain XML), then
/// this project's cross-sections, removed roads and signals, then netconvert.
pub(super) fn generate_network(
    tools: &SumoTools,
    spec: &NetworkSpec,
    name: &str,
    workdir: &Path,
) -> Result<PathBuf> {
    let mut rng = ChaCha8Rng::seed_from_u64(fnv1a(name.as_bytes()));
    let raw_prefix = workdir.join(format!("{name}.raw"));
    let mut c = tools.command(&tools.netgenerate, workdir);
    let kind;
    match spec {
        NetworkSpec::Grid => {
            kind = "grid";
            let nx = rng.gen_range(4..=6);
            let ny = rng.gen_range(3..=5);
            let xl = 10.0 * rng.gen_range(9..=17) as f64;
            let yl = 10.0 * rng.gen_range(8..=15) as f64;
            c.args(["--grid", "--grid.x-number", &nx.to_string(), "--grid.y-number", &ny.to_string()]);
            c.args(["--grid.x-length", &xl.to_string(), "--grid.y-length", &yl.to_string()]);
        }
        NetworkSpec::Spider => {
            kind = "spider";
            let arms = rng.gen_range(4..=7);
            let circles = rng.gen_range(2..=3);
            let radius = 10.0 * rng.gen_range(8..=13) as f64;
            c.args(["--spider", "--spider.arm-number", &arms.to_string()]);
            c.args([
                "--spider.circle-number",
                &circles.to_string(),
                "--spider.space-radius",
                &radius.to_string(),
            ]);
            // Without the centre, only a third ring has crossroads (ring, ring, in, out).
            if circles == 3 && rng.gen_bool(0.4) {
                c.arg("--spider.omit-center");
            }
        }
        _ => {
            kind = "random";
            let iterations = rng.gen_range(60..=120);
            c.args(["--rand", "--rand.iterations", &iterations.to_string()]);
            c.args(["--rand.min-distance", "90", "--rand.max-distance", "220", "--rand.min-angle", "50"]);
            c.args([
                "--rand.neighbor-dist1",
                "0",
                "--rand.neighbor-dist2",
                "0",
                "--rand.neighbor-dist3",
                "10",
            ]);
            c.args([
                "--rand.neighbor-dist4",
                "12",
                "--rand.neighbor-dist5",
                "1",
                "--rand.neighbor-dist6",
                "0",
            ]);
            if rng.gen_bool(0.3) {
                c.arg("--rand.grid");
            }
        }
    }
    c.args(["--seed", &(fnv1a(name.as_bytes()) % 1_000_000).to_string()]);
    c.arg("--plain-output-prefix").arg(&raw_prefix);
    c.arg("-o").arg(workdir.join(format!("{name}.raw.net.xml")));
    c.arg("--no-warnings");
    run(c, "netgenerate")?;
    let nod = PathBuf::from(format!("{}.nod.xml", raw_prefix.display()));
    let edg = PathBuf::from(format!("{}.edg.xml", raw_prefix.display()));
    let (nodes, edges) = read_plain(&nod, &edg)?;
    let pos: HashMap<&str, (f64, f64)> = nodes.iter().map(|n| (n.id.as_str(), (n.x, n.y))).collect();

    let node_ids: BTreeSet<String> = nodes.iter().map(|n| n.id.clone()).collect();
    let known = |e: &&PlainEdge| {
        e.from != e.to && pos.contains_key(e.from.as_str()) && pos.contains_key(e.to.as_str())
    };
    let mut roads: BTreeSet<RoadKey> = edges.iter().filter(known).map(|e| road_key(&e.from, &e.to)).collect();
    let degree = |roads: &BTreeSet<RoadKey>, n: &str| roads.iter().filter(|(a, b)| a == n || b == n).count();

    // Road classes: arterial rows/columns on grids, radial arms on spiders, a random share
    // elsewhere; everything else residential.
    let mut profiles: BTreeMap<RoadKey, RoadProfile> = BTreeMap::new();
    let xs: BTreeSet<i64> = nodes.iter().map(|n| n.x.round() as i64).collect();
    let ys: BTreeSet<i64> = nodes.iter().map(|n| n.y.round() as i64).collect();
    let pick_inner = |s: &BTreeSet<i64>, rng: &mut ChaCha8Rng| -> Option<i64> {
        let v: Vec<i64> = s.iter().copied().collect();
        (v.len() > 2).then(|| v[rng.gen_range(1..v.len() - 1)])
    };
    let art_x = if kind == "grid" && rng.gen_bool(0.85) { pick_inner(&xs, &mut rng) } else { None };
    let art_y = if kind == "grid" && rng.gen_bool(0.85) { pick_inner(&ys, &mut rng) } else { None };
    let (cx, cy) = {
        let n = nodes.len().max(1) as f64;
        (nodes.iter().map(|p| p.x).sum::<f64>() / n, nodes.iter().map(|p| p.y).sum::<f64>() / n)
    };
    let radial_arterials = kind == "spider" && rng.gen_bool(0.6);
    for key in roads.iter() {
        let (a, b) = (pos[key.0.as_str()], pos[key.1.as_str()]);
        let is_arterial = match kind {
            "grid" => {
                let vertical = (a.0 - b.0).abs() < 0.5;
                let horizontal = (a.1 - b.1).abs() < 0.5;
                (vertical && Some(a.0.round() as i64) == art_x)
                    || (horizontal && Some(a.1.round() as i64) == art_y)
            }
            "spider" => {
                let ra = (a.0 - cx).hypot(a.1 - cy);
                let rb = (b.0 - cx).hypot(b.1 - cy);
                radial_arterials && (ra - rb).abs() > 20.0
            }
            _ => rng.gen_bool(0.25),
        };
        let p = if is_arterial { arterial(&mut rng) } else { residential(&mut rng) };
        profiles.insert(key.clone(), p);
    }

    // Grids: remove a few inner residential blocks' roads so that inner T junctions appear.
    if kind == "grid" {
        let mut candidates: Vec<RoadKey> = roads
            .iter()
            .filter(|k| !profiles[*k].arterial && degree(&roads, &k.0) >= 4 && degree(&roads, &k.1) >= 4)
            .cloned()
            .collect();
        candidates.shuffle(&mut rng);
        let crossroads =
            |roads: &BTreeSet<RoadKey>| node_ids.iter().filter(|n| degree(roads, n) >= 4).count();
        // Keep at least half of the crossroads (and two).
        let keep = (crossroads(&roads) / 2).max(2);
        let want = rng.gen_range(1..=3);
        let mut removed = 0;
        for k in candidates {
            if removed == want {
                break;
            }
            if degree(&roads, &k.0) < 4 || degree(&roads, &k.1) < 4 {
                continue;
            }
            let after = crossroads(&roads).saturating_sub(2);
            if after < keep {
                break;
            }
            let mut trial = roads.clone();
            trial.remove(&k);
            if connected(&node_ids, &trial) {
                roads = trial;
                removed += 1;
            }
        }
    }

    // Traffic lights: most crossroads, some T junctions on arterials; at least one
    // signalised and one unsignalised intersection.
    let degrees: Vec<usize> = nodes.iter().map(|n| degree(&roads, &n.id)).collect();
    let mut signalised: Vec<bool> = Vec::with_capacity(nodes.len());
    for (n, &deg) in nodes.iter().zip(&degrees) {
        let on_arterial =
            roads.iter().any(|k| (k.0 == n.id || k.1 == n.id) && profiles.get(k).is_some_and(|p| p.arterial));
        let p_tls = match (deg, on_arterial) {
            (0..=2, _) => 0.0,
            (3, true) => 0.35,
            (3, false) => 0.1,
            (_, true) => 0.9,
            (_, false) => 0.6,
        };
        signalised.push(rng.gen_bool(p_tls));
    }
    let junctions: Vec<usize> = (0..nodes.len()).filter(|&i| degrees[i] >= 3).collect();
    if !junctions.iter().any(|&i| signalised[i]) {
        if let Some(&busiest) = junctions.iter().max_by_key(|&&i| (degrees[i], std::cmp::Reverse(i))) {
            signalised[busiest] = true;
        }
    }
    if junctions.len() > 1 && junctions.iter().all(|&i| signalised[i]) {
        if let Some(&quietest) = junctions.iter().min_by_key(|&&i| (degrees[i], i)) {
            signalised[quietest] = false;
        }
    }
    let nod_xml = nodes_xml(&nodes, &signalised);
    let edg_xml = edges_xml(&edges, &roads, &profiles);
    let nod_file = workdir.join(format!("{name}.nod.xml"));
    let edg_file = workdir.join(format!("{name}.edg.xml"));
    write_file(&nod_file, &nod_xml)?;
    write_file(&edg_file, &edg_xml)?;

    let net_file = workdir.join(format!("{name}.net.xml"));
    let mut c = tools.command(&tools.netconvert, workdir);
    c.arg("-n").arg(&nod_file).arg("-e").arg(&edg_file);
    c.args([
        "--crossings.guess",
        "--crossings.guess.speed-threshold",
        "20",
        "--walkingareas",
        "--opposites.guess",
        "--no-turnarounds.tls",
        "--default.junctions.radius",
        "6",
        "--tls.default-type",
        "actuated",
        "--tls.cycle.time",
        "70",
        "--no-warnings",
    ]);
    if kind == "random" {
        c.arg("--junctions.join");
    }
    c.arg("-o").arg(&net_file);
    run(c, "netconvert")?;
    Ok(net_file)
}

/// The plain node file: each node at its position, signalised or a priority junction.
fn nodes_xml(nodes: &[PlainNode], signalised: &[bool]) -> String {
    xml_document(|w| {
        w.create_element("nodes").write_inner_content(|w| {
            for (n, tls) in nodes.iter().zip(signalised) {
                let (x, y) = (format!("{:.2}", n.x), format!("{:.2}", n.y));
                let ty = if *tls { "traffic_light" } else { "priority" };
                w.create_element("node")
                    .with_attributes([("id", n.id.as_str()), ("x", &x), ("y", &y), ("type", ty)])
                    .write_empty()?;
            }
            Ok(())
        })?;
        Ok(())
    })
}

/// The plain edge file: the edges of the kept `roads`, each with its cross-section from
/// `profiles`, lane 0 the sidewalk, then the parking strip if any, then the traffic lanes.
fn edges_xml(
    edges: &[PlainEdge],
    roads: &BTreeSet<RoadKey>,
    profiles: &BTreeMap<RoadKey, RoadProfile>,
) -> String {
    xml_document(|w| {
        w.create_element("edges").write_inner_content(|w| {
            for e in edges {
                let key = road_key(&e.from, &e.to);
                if e.from == e.to || !roads.contains(&key) {
                    continue;
                }
                write_edge(w, e, &profiles[&key])?;
            }
            Ok(())
        })?;
        Ok(())
    })
}

fn write_edge(w: &mut XmlWriter, e: &PlainEdge, p: &RoadProfile) -> io::Result<()> {
    let strip = p.parking_strip.is_some() as u32;
    let (priority, num, speed) =
        (p.priority.to_string(), (1 + strip + p.lanes).to_string(), format!("{:.2}", p.speed));
    let mut edge = w.create_element("edge").with_attributes([
        ("id", e.id.as_str()),
        ("from", &e.from),
        ("to", &e.to),
        ("priority", &priority),
        ("numLanes", &num),
        ("speed", &speed),
    ]);
    if let Some(s) = &e.shape {
        edge = edge.with_attribute(("shape", s.as_str()));
    }
    edge.write_inner_content(|w| {
        let lane = |w: &mut XmlWriter, index: u32, access: (&str, &str), width: f64| -> io::Result<()> {
            let (index, width) = (index.to_string(), format!("{width:.2}"));
            w.create_element("lane")
                .with_attributes([("index", index.as_str()), access, ("width", &width)])
                .write_empty()?;
            Ok(())
        };
        lane(w, 0, ("allow", "pedestrian"), p.sidewalk_width)?;
        if let Some(width) = p.parking_strip {
            lane(w, 1, ("disallow", "all"), width)?;
        }
        for i in 0..p.lanes {
            lane(w, 1 + strip + i, ("disallow", "pedestrian"), p.lane_width)?;
        }
        Ok(())
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::testing::{attr, elements};
    use super::*;

    fn set(roads: &[(&str, &str)]) -> BTreeSet<RoadKey> {
        roads.iter().map(|(a, b)| road_key(a, b)).collect()
    }

    #[test]
    fn roads_are_undirected_and_connectivity_ignores_isolated_nodes() {
        assert_eq!(road_key("b", "a"), road_key("a", "b"));
        let nodes: BTreeSet<String> = ["a", "b", "c", "d", "lonely"].map(String::from).into();
        assert!(connected(&nodes, &set(&[("a", "b"), ("c", "b"), ("c", "d")])));
        assert!(!connected(&nodes, &set(&[("a", "b"), ("c", "d")])));
        assert!(connected(&BTreeSet::new(), &BTreeSet::new()));
    }

    fn profile(lanes: u32, parking_strip: Option<f64>) -> RoadProfile {
        RoadProfile {
            lanes,
            speed: 13.889,
            priority: 3,
            lane_width: 3.3,
            sidewalk_width: 2.5,
            parking_strip,
            arterial: true,
        }
    }

    #[test]
    fn plain_files_carry_the_cross_sections() {
        let nodes = [
            PlainNode { id: "a&1".into(), x: 0.0, y: 1.234 },
            PlainNode { id: "b".into(), x: 100.0, y: 0.0 },
        ];
        let xml = nodes_xml(&nodes, &[true, false]);
        let els = elements(&xml);
        assert_eq!(els[0].0, "nodes");
        assert_eq!(attr(&els[1].1, "id"), Some("a&1"), "{xml}");
        assert_eq!((attr(&els[1].1, "y"), attr(&els[1].1, "type")), (Some("1.23"), Some("traffic_light")));
        assert_eq!(attr(&els[2].1, "type"), Some("priority"));
        assert!(xml.contains("a&amp;1"), "{xml}");

        let edge = |id: &str, from: &str, to: &str| PlainEdge {
            id: id.into(),
            from: from.into(),
            to: to.into(),
            shape: (id == "ab").then(|| "0,0 50,5 100,0".to_string()),
        };
        let edges =
            [edge("ab", "a", "b"), edge("ba", "b", "a"), edge("loop", "a", "a"), edge("bc", "b", "c")];
        let roads = set(&[("a", "b"), ("a", "a")]);
        let profiles: BTreeMap<RoadKey, RoadProfile> =
            [(road_key("a", "b"), profile(2, Some(2.4))), (road_key("a", "a"), profile(1, None))].into();
        let els = elements(&edges_xml(&edges, &roads, &profiles));
        // The removed road (bc) and the self-loop are left out.
        let ids: Vec<&str> = els.iter().filter(|e| e.0 == "edge").filter_map(|e| attr(&e.1, "id")).collect();
        assert_eq!(ids, ["ab", "ba"]);
        let ab = &els[1].1;
        assert_eq!(attr(ab, "numLanes"), Some("4"));
        assert_eq!((attr(ab, "speed"), attr(ab, "priority")), (Some("13.89"), Some("3")));
        assert_eq!(attr(ab, "shape"), Some("0,0 50,5 100,0"));
        assert_eq!(attr(&els[6].1, "shape"), None);
        // Lane 0 the sidewalk, lane 1 the parking strip, then the traffic lanes.
        let lanes: Vec<[Option<&str>; 4]> = els[2..6]
            .iter()
            .map(|(_, a)| [attr(a, "index"), attr(a, "allow"), attr(a, "disallow"), attr(a, "width")])
            .collect();
        assert_eq!(
            lanes,
            [
                [Some("0"), Some("pedestrian"), None, Some("2.50")],
                [Some("1"), None, Some("all"), Some("2.40")],
                [Some("2"), None, Some("pedestrian"), Some("3.30")],
                [Some("3"), None, Some("pedestrian"), Some("3.30")],
            ]
        );
    }
}
