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
pub use tools::SumoTools;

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
