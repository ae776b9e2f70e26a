//! Eclipse SUMO as the traffic source: locating the tools, building road networks and
//! running one traffic simulation around the SDV.
//!
//! Everything here drives SUMO's own programs (`netgenerate`, `netconvert`, `sumo`,
//! `randomTrips.py` with `duarouter`); nothing simulates traffic itself. A run is a pure
//! function of the network, the [`TrafficConfig`] and its seed: every random choice is
//! seeded, SUMO gets `--seed`, and no step depends on the wall clock (SUMO's output files
//! carry a "generated on" date in their header comment, which readers ignore).
//!
//! A run writes into its work directory:
//!
//! | file | content |
//! |---|---|
//! | `vtypes.add.xml` | vehicle/person types: car, compact, SUV, van, truck, bus, bicycle, pedestrian, SDV |
//! | `parking.add.xml` | one road-side `parkingArea` per parked vehicle |
//! | `sdv.rou.xml` | the SDV (`id="sdv"`) and its route |
//! | `vehicles.rou.xml` | background traffic from `randomTrips.py` (duarouter), some with in-lane stops |
//! | `bicycles.rou.xml` | cyclists from `randomTrips.py` |
//! | `persons.all.rou.xml`, `persons.rou.xml` | pedestrians from `randomTrips.py`; those that can reach the SDV |
//! | `parked.rou.xml`, `blockers.rou.xml` | kerb-parked vehicles; vans stopping in the SDV's way |
//! | `fcd.xml` | the FCD output: every 0.1 s, all objects within the radius of the SDV |
//! | `sumo.cmd`, `sumo-warnings.log` | the SUMO command line (run it in the work directory to replay), its warnings |
//! | `attempts.txt`, `timings.txt` | retried SDV routes, step timings |
//!
//! Vehicles and pedestrians that cannot come near the part of the SDV route it can reach
//! during the run are left out of the simulation: on city-sized networks they are most of
//! them and would only cost time. A work directory holds one run at a time.
//!
//! One file per job: `tools` finds SUMO and runs its programs, `network` prepares named
//! and file networks, `generate` builds the generated ones, `config` holds the run's
//! knobs, `stats` what a run needs of the network, `demand` the vehicle types and the
//! randomTrips demand, `routes` route files and the SDV routes, `parking` the parked,
//! blocking and double-parked vehicles, and `run` the SUMO run itself. Every XML file
//! handed to SUMO is written with quick-xml (`xml_document`).

use std::io;
use std::path::{Path, PathBuf};

use quick_xml::Writer;

use crate::sim::fcd::FcdError;
use crate::sim::net::NetError;

mod config;
mod demand;
mod generate;
mod network;
mod parking;
mod routes;
mod run;
mod stats;
mod tools;

pub use config::TrafficConfig;
pub use network::{prepare_network, NamedNetwork, NetworkSpec, PreparedNetwork};
pub use routes::sdv_id_of;
pub use run::{run_traffic, TrafficRun};
pub use tools::{SumoSearch, SumoTools};

/// The SUMO release the project is tested with (see `scripts/install-deps.sh`).
pub const PINNED_SUMO_VERSION: &str = "1.28.0";
/// How to install SUMO, quoted in every "not found" error.
pub const INSTALL_HINT: &str = "install Eclipse SUMO with `scripts/install-deps.sh` (or `pip install \
     eclipse-sumo==1.28.0`), or set SUMO_HOME to an existing SUMO installation";
/// The SDV's vehicle id in every run.
pub const SDV_ID: &str = "sdv";
/// Id prefixes of the vehicles a run adds besides the SDV.
pub const PARKED_PREFIX: &str = "parked";
pub const BLOCKER_PREFIX: &str = "blocker";
pub const VEHICLE_PREFIX: &str = "veh";
pub const BICYCLE_PREFIX: &str = "bike";
pub const PERSON_PREFIX: &str = "ped";

/// Why a SUMO step failed.
#[derive(Debug, thiserror::Error)]
pub enum SumoError {
    #[error("{what} not found: {INSTALL_HINT}")]
    NotFound { what: String },
    #[error("cannot start {program}: {source}; {INSTALL_HINT}")]
    Spawn { program: String, source: std::io::Error },
    #[error("{program} failed ({status}) running `{command}`:\n{stderr}")]
    Failed { program: String, status: String, command: String, stderr: String },
    #[error("bad network spec {spec:?}: {message}")]
    Spec { spec: String, message: String },
    #[error("invalid traffic config: {0}")]
    Config(String),
    #[error("I/O error on {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("unexpected content in {path}: {message}")]
    Output { path: PathBuf, message: String },
    #[error("no usable SDV route on network {network}: {message}")]
    NoSdvRoute { network: String, message: String },
    #[error(transparent)]
    Net(#[from] NetError),
    #[error(transparent)]
    Fcd(#[from] FcdError),
}

type Result<T> = std::result::Result<T, SumoError>;

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SumoError + '_ {
    move |source| SumoError::Io { path: path.to_path_buf(), source }
}

fn write_file(path: &Path, content: &str) -> Result<()> {
    std::fs::write(path, content).map_err(io_err(path))
}

/// A SUMO XML document (an additional or route file) written with quick-xml into memory,
/// two spaces per level; attribute values are escaped by the writer.
type XmlWriter = Writer<Vec<u8>>;

/// Writes one XML document with `body` and returns its text.
fn xml_document(body: impl FnOnce(&mut XmlWriter) -> io::Result<()>) -> String {
    let mut w = Writer::new_with_indent(Vec::new(), b' ', 2);
    // Writing into a `Vec` cannot fail, and quick-xml writes the UTF-8 it is given.
    body(&mut w).expect("writing XML into memory");
    let mut s = String::from_utf8(w.into_inner()).expect("quick-xml writes UTF-8");
    s.push('\n');
    s
}

/// Fixtures for the unit tests: a small synthetic network and an XML element lister.
#[cfg(test)]
mod testing {
    use quick_xml::events::Event;
    use quick_xml::Reader;

    use super::stats::{net_stats, NetStats};
    use crate::geom::Point;
    use crate::sim::net::{Attrs, EdgeFunction, SumoEdge, SumoLane, SumoNet};

    /// Every start or empty element of `xml` as (name, attributes), in document order.
    pub(super) fn elements(xml: &str) -> Vec<(String, Vec<(String, String)>)> {
        let mut reader = Reader::from_str(xml);
        let mut out = Vec::new();
        loop {
            match reader.read_event().expect("well-formed XML") {
                Event::Start(e) | Event::Empty(e) => {
                    let name = String::from_utf8(e.name().as_ref().to_vec()).unwrap();
                    out.push((name, Attrs::parse(&e).unwrap().0));
                }
                Event::Eof => return out,
                _ => {}
            }
        }
    }

    /// The value of `key` in an element's attributes.
    pub(super) fn attr<'a>(attrs: &'a [(String, String)], key: &str) -> Option<&'a str> {
        attrs.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
    }

    /// A lane from `a` to `b` (straight), allowed to `allow` (None: everything).
    pub(super) fn lane(
        edge: &str,
        index: u32,
        allow: Option<&str>,
        a: (f64, f64),
        b: (f64, f64),
    ) -> SumoLane {
        let shape = vec![Point::new(a.0, a.1), Point::new(b.0, b.1)];
        SumoLane {
            id: format!("{edge}_{index}"),
            index,
            speed: 13.89,
            length: (b.0 - a.0).hypot(b.1 - a.1),
            width: if allow == Some("none") { 2.3 } else { 3.2 },
            allow: allow.filter(|a| *a != "none").map(str::to_string),
            disallow: (allow == Some("none")).then(|| "all".to_string()),
            shape,
        }
    }

    /// A normal edge `from -> to` along x at height `y`, with the given lanes' permissions
    /// (lane 0 first; `"none"` for a parking strip).
    pub(super) fn edge(
        id: &str,
        from: &str,
        to: &str,
        x: (f64, f64),
        y: f64,
        lanes: &[Option<&str>],
    ) -> SumoEdge {
        SumoEdge {
            id: id.to_string(),
            function: EdgeFunction::Normal,
            from: from.to_string(),
            to: to.to_string(),
            priority: 1,
            edge_type: String::new(),
            lanes: lanes
                .iter()
                .enumerate()
                .map(|(i, a)| lane(id, i as u32, *a, (x.0, y - i as f64 * 3.0), (x.1, y - i as f64 * 3.0)))
                .collect(),
        }
    }

    /// A street of three 200 m blocks `a -> b -> c -> d` and back, each direction with a
    /// sidewalk, a parking strip and two traffic lanes, and a one-lane spur `d -> e`.
    pub(super) fn street() -> NetStats {
        let full = [Some("pedestrian"), Some("none"), None, None];
        let mut edges = Vec::new();
        for (i, (f, t)) in [("a", "b"), ("b", "c"), ("c", "d")].into_iter().enumerate() {
            let x = (i as f64 * 200.0, (i + 1) as f64 * 200.0);
            edges.push(edge(&format!("{f}{t}"), f, t, x, 0.0, &full));
            edges.push(edge(&format!("{t}{f}"), t, f, (x.1, x.0), 20.0, &full));
        }
        edges.push(edge("de", "d", "e", (600.0, 700.0), 0.0, &[Some("pedestrian"), None]));
        net_stats(&SumoNet { edges, ..SumoNet::default() })
    }

    pub(super) fn route(edges: &[&str]) -> Vec<String> {
        edges.iter().map(|e| e.to_string()).collect()
    }
}
