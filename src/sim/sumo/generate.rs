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

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::str::FromStr;

use quick_xml::events::Event;
use quick_xml::Reader;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geom::Point;
use crate::log::ActorClass;
use crate::sim::fcd::{
    read_fcd, ActorType, FcdError, FcdFrame, FcdOptions, DEFAULT_BICYCLE_SIZE, PEDESTRIAN_SIZE,
};
use crate::sim::net::{fnv1a, read_net, Attrs, LaneKind, NetError, SumoNet};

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

// ---------------------------------------------------------------------------------------
// Locating SUMO
// ---------------------------------------------------------------------------------------

/// Paths of the SUMO programs a run needs.
#[derive(Clone, Debug, PartialEq)]
pub struct SumoTools {
    pub sumo_home: PathBuf,
    pub sumo: PathBuf,
    pub netgenerate: PathBuf,
    pub netconvert: PathBuf,
    /// Optional: converts OSM building outlines for `.osm` networks.
    pub polyconvert: Option<PathBuf>,
    pub python: PathBuf,
    pub random_trips: PathBuf,
    /// The first line of `sumo --version`, e.g. `Eclipse SUMO sumo 1.28.0`.
    pub version: String,
}

fn find_on_path(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|d| d.join(name)).find(|p| is_executable(p))
}

fn is_executable(p: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(p).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}

fn valid_home(p: &Path) -> bool {
    p.join("tools").join("randomTrips.py").is_file()
}

impl SumoTools {
    /// Finds SUMO: `$SUMO_HOME`, else the Python `sumo` package (`pip install eclipse-sumo`),
    /// else the usual system locations and the `sumo` on `PATH`.
    pub fn locate() -> std::result::Result<SumoTools, SumoError> {
        let python = std::env::var_os("PYTHON")
            .map(PathBuf::from)
            .filter(|p| is_executable(p))
            .or_else(|| find_on_path("python3"))
            .or_else(|| find_on_path("python"))
            .ok_or_else(|| SumoError::NotFound { what: "python3 (needed for randomTrips.py)".into() })?;
        let mut candidates: Vec<PathBuf> = Vec::new();
        if let Some(h) = std::env::var_os("SUMO_HOME") {
            candidates.push(PathBuf::from(h));
        }
        if let Ok(out) = Command::new(&python)
            .args(["-c", "import sumo; print(sumo.SUMO_HOME)"])
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .output()
        {
            if out.status.success() {
                let s = String::from_utf8_lossy(&out.stdout).trim().to_string();
                if !s.is_empty() {
                    candidates.push(PathBuf::from(s));
                }
            }
        }
        candidates.extend(["/usr/share/sumo", "/usr/local/share/sumo", "/opt/sumo"].map(PathBuf::from));
        if let Some(bin) = find_on_path("sumo").and_then(|p| std::fs::canonicalize(p).ok()) {
            if let Some(home) = bin.parent().and_then(Path::parent) {
                candidates.push(home.to_path_buf());
            }
        }
        let sumo_home = candidates.into_iter().find(|c| valid_home(c)).ok_or_else(|| {
            SumoError::NotFound { what: "a SUMO installation (SUMO_HOME with tools/randomTrips.py)".into() }
        })?;
        let binary = |name: &str| -> std::result::Result<PathBuf, SumoError> {
            let in_home = sumo_home.join("bin").join(name);
            if is_executable(&in_home) {
                return Ok(in_home);
            }
            find_on_path(name)
                .ok_or_else(|| SumoError::NotFound { what: format!("the SUMO program `{name}`") })
        };
        let sumo = binary("sumo")?;
        let netgenerate = binary("netgenerate")?;
        let netconvert = binary("netconvert")?;
        let polyconvert = binary("polyconvert").ok();
        let random_trips = sumo_home.join("tools").join("randomTrips.py");
        let out = Command::new(&sumo)
            .arg("--version")
            .env("SUMO_HOME", &sumo_home)
            .stdin(Stdio::null())
            .output()
            .map_err(|source| SumoError::Spawn { program: sumo.display().to_string(), source })?;
        let version = String::from_utf8_lossy(&out.stdout).lines().next().unwrap_or("").trim().to_string();
        if !out.status.success() || !version.contains("SUMO") {
            return Err(SumoError::Failed {
                program: "sumo".into(),
                status: out.status.to_string(),
                command: format!("{} --version", sumo.display()),
                stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
            });
        }
        Ok(SumoTools { sumo_home, sumo, netgenerate, netconvert, polyconvert, python, random_trips, version })
    }

    /// The version number, e.g. `1.28.0`.
    pub fn version_number(&self) -> &str {
        self.version.split_whitespace().last().unwrap_or("")
    }

    fn command(&self, program: &Path, workdir: &Path) -> Command {
        let mut c = Command::new(program);
        c.env("SUMO_HOME", &self.sumo_home).current_dir(workdir).stdin(Stdio::null());
        c
    }

    fn random_trips(&self, workdir: &Path) -> Command {
        let mut c = self.command(&self.python, workdir);
        c.arg(&self.random_trips);
        c
    }
}

fn command_line(cmd: &Command) -> String {
    format!(
        "{} {}",
        cmd.get_program().to_string_lossy(),
        cmd.get_args().map(|a| a.to_string_lossy().into_owned()).collect::<Vec<_>>().join(" ")
    )
}

/// Runs a command, turning a failure into an error carrying the end of its stderr.
fn run(mut cmd: Command, program: &str) -> Result<String> {
    let command = command_line(&cmd);
    let out = cmd.output().map_err(|source| SumoError::Spawn { program: program.to_string(), source })?;
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    if !out.status.success() {
        let lines: Vec<&str> = stderr.lines().collect();
        let tail = lines[lines.len().saturating_sub(30)..].join("\n");
        return Err(SumoError::Failed {
            program: program.to_string(),
            status: out.status.to_string(),
            command,
            stderr: tail,
        });
    }
    Ok(stderr)
}

// ---------------------------------------------------------------------------------------
// Networks
// ---------------------------------------------------------------------------------------

/// Real networks shipped with SUMO (OpenStreetMap extracts under `tools/game`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum NamedNetwork {
    /// Berlin-Adlershof/Johannisthal, `tools/game/DRT/osm.net.xml`: 2.6 x 3.3 km, sidewalks,
    /// 503 crossings, 254 intersections (9 signalised).
    Berlin,
    /// Ingolstadt, `tools/game/fkk_in/ingolstadt.net.xml.gz`: a 400 m corridor, 7 intersections.
    Ingolstadt,
    /// Braunschweig, `tools/game/bs3d/bs.net.xml`: 1.6 x 2.1 km; sidewalks and crossings are
    /// added with netconvert (the file has none).
    Braunschweig,
    /// The A10 motorway junction Königs Wusterhausen with its town, `tools/game/A10KW`, with
    /// the OSM building outlines of `osm.poly.xml`; sidewalks and crossings added.
    A10kw,
}

impl NamedNetwork {
    pub const ALL: [NamedNetwork; 4] =
        [NamedNetwork::Berlin, NamedNetwork::Ingolstadt, NamedNetwork::Braunschweig, NamedNetwork::A10kw];

    pub fn name(self) -> &'static str {
        match self {
            NamedNetwork::Berlin => "berlin",
            NamedNetwork::Ingolstadt => "ingolstadt",
            NamedNetwork::Braunschweig => "braunschweig",
            NamedNetwork::A10kw => "a10kw",
        }
    }

    /// The network file, relative to SUMO_HOME.
    pub fn relative_path(self) -> &'static str {
        match self {
            NamedNetwork::Berlin => "tools/game/DRT/osm.net.xml",
            NamedNetwork::Ingolstadt => "tools/game/fkk_in/ingolstadt.net.xml.gz",
            NamedNetwork::Braunschweig => "tools/game/bs3d/bs.net.xml",
            NamedNetwork::A10kw => "tools/game/A10KW/osm.net.xml",
        }
    }

    fn poly_path(self) -> Option<&'static str> {
        match self {
            NamedNetwork::A10kw => Some("tools/game/A10KW/osm.poly.xml"),
            _ => None,
        }
    }

    /// Whether the shipped file lacks sidewalks and crossings, which netconvert adds.
    fn needs_pedestrian_infrastructure(self) -> bool {
        matches!(self, NamedNetwork::Braunschweig | NamedNetwork::A10kw)
    }
}

/// Which road network a run uses.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum NetworkSpec {
    /// A Manhattan grid (netgenerate `--grid`).
    Grid,
    /// Rings and spokes (netgenerate `--spider`).
    Spider,
    /// An irregular network (netgenerate `--rand`).
    Random,
    Named(NamedNetwork),
    /// A `.net.xml`, `.net.xml.gz`, or an OpenStreetMap `.osm`/`.osm.xml` (converted with
    /// netconvert, buildings with polyconvert).
    File(PathBuf),
}

impl FromStr for NetworkSpec {
    type Err = SumoError;

    fn from_str(s: &str) -> Result<NetworkSpec> {
        let t = s.trim();
        let lower = t.to_ascii_lowercase();
        match lower.as_str() {
            "grid" => return Ok(NetworkSpec::Grid),
            "spider" => return Ok(NetworkSpec::Spider),
            "random" | "rand" => return Ok(NetworkSpec::Random),
            "berlin" | "berlin-drt" => return Ok(NetworkSpec::Named(NamedNetwork::Berlin)),
            "ingolstadt" => return Ok(NetworkSpec::Named(NamedNetwork::Ingolstadt)),
            "braunschweig" | "bs3d" => return Ok(NetworkSpec::Named(NamedNetwork::Braunschweig)),
            "a10kw" | "koenigs-wusterhausen" => return Ok(NetworkSpec::Named(NamedNetwork::A10kw)),
            _ => {}
        }
        const EXTS: [&str; 5] = [".net.xml", ".net.xml.gz", ".osm", ".osm.xml", ".osm.xml.gz"];
        if EXTS.iter().any(|e| lower.ends_with(e)) {
            return Ok(NetworkSpec::File(PathBuf::from(t)));
        }
        Err(SumoError::Spec {
            spec: s.to_string(),
            message: "expected grid, spider, random, berlin, ingolstadt, braunschweig, a10kw, or a path \
                      ending in .net.xml, .net.xml.gz, .osm or .osm.xml"
                .to_string(),
        })
    }
}

impl NetworkSpec {
    /// The stable network name for `variant`: `grid-v3`, `berlin`, or the file stem.
    pub fn name(&self, variant: u32) -> String {
        match self {
            NetworkSpec::Grid => format!("grid-v{variant}"),
            NetworkSpec::Spider => format!("spider-v{variant}"),
            NetworkSpec::Random => format!("random-v{variant}"),
            NetworkSpec::Named(n) => n.name().to_string(),
            NetworkSpec::File(p) => file_stem(p),
        }
    }
}

fn file_stem(p: &Path) -> String {
    let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "network".into());
    for ext in [".net.xml.gz", ".net.xml", ".osm.xml.gz", ".osm.xml", ".osm"] {
        if let Some(s) = name.strip_suffix(ext) {
            return s.to_string();
        }
    }
    name
}

/// A network ready for simulation.
#[derive(Clone, Debug, PartialEq)]
pub struct PreparedNetwork {
    /// Stable name: `grid-v3`, `berlin`, a file stem.
    pub name: String,
    pub net_file: PathBuf,
    /// Building outlines, when the network comes with them.
    pub poly_file: Option<PathBuf>,
}

/// Makes the network `spec` available under `workdir`.
///
/// Generated networks depend only on `(spec, variant)`, so that a name such as `grid-v3`
/// always denotes the same map; `seed` is accepted for symmetry with the traffic run and
/// is not used for geometry. Named and file networks ignore `variant`.
pub fn prepare_network(
    tools: &SumoTools,
    spec: &NetworkSpec,
    variant: u32,
    seed: u64,
    workdir: &Path,
) -> Result<PreparedNetwork> {
    let _ = seed;
    std::fs::create_dir_all(workdir).map_err(io_err(workdir))?;
    // SUMO's tools run inside scratch directories, so every path handed to them must be
    // absolute (a relative `--out` would otherwise resolve against the wrong directory).
    let workdir = &std::fs::canonicalize(workdir).map_err(io_err(workdir))?;
    let name = spec.name(variant);
    match spec {
        NetworkSpec::Grid | NetworkSpec::Spider | NetworkSpec::Random => {
            let scratch = Scratch::new(workdir, &name)?;
            generate_network(tools, spec, &name, &scratch.dir)?;
            let net_file = scratch.publish(&format!("{name}.net.xml"), workdir)?;
            Ok(PreparedNetwork { name, net_file, poly_file: None })
        }
        NetworkSpec::Named(n) => {
            let src = tools.sumo_home.join(n.relative_path());
            if !src.is_file() {
                return Err(SumoError::NotFound { what: format!("the SUMO network {}", src.display()) });
            }
            let poly_file = n.poly_path().map(|p| tools.sumo_home.join(p)).filter(|p| p.is_file());
            let net_file = if n.needs_pedestrian_infrastructure() {
                let scratch = Scratch::new(workdir, &name)?;
                let file = format!("{name}.net.xml");
                let mut c = tools.command(&tools.netconvert, &scratch.dir);
                c.arg("-s").arg(&src).args(PEDESTRIAN_GUESS).arg("--no-warnings").arg("-o").arg(&file);
                run(c, "netconvert")?;
                scratch.publish(&file, workdir)?
            } else {
                src
            };
            Ok(PreparedNetwork { name, net_file, poly_file })
        }
        NetworkSpec::File(p) => prepare_file(tools, p, &name, workdir),
    }
}

/// A private directory inside the work directory for one preparation, so that
/// concurrent preparations of the same network never see each other's half-written
/// files: results are moved into the work directory with an atomic rename.
struct Scratch {
    dir: PathBuf,
}

impl Scratch {
    fn new(workdir: &Path, name: &str) -> Result<Scratch> {
        static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = workdir.join(format!(".prepare-{name}-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        Ok(Scratch { dir })
    }

    fn publish(&self, file: &str, workdir: &Path) -> Result<PathBuf> {
        let (from, to) = (self.dir.join(file), workdir.join(file));
        std::fs::rename(&from, &to).map_err(io_err(&to))?;
        Ok(to)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// netconvert options that add sidewalks, crossings and walking areas to a network.
const PEDESTRIAN_GUESS: [&str; 5] =
    ["--sidewalks.guess", "--sidewalks.guess.max-speed", "16.7", "--crossings.guess", "--walkingareas"];

fn prepare_file(tools: &SumoTools, p: &Path, name: &str, workdir: &Path) -> Result<PreparedNetwork> {
    if !p.is_file() {
        return Err(SumoError::Spec { spec: p.display().to_string(), message: "no such file".into() });
    }
    let full = p.to_string_lossy();
    let lower = full.to_ascii_lowercase();
    let net_suffix = [".net.xml.gz", ".net.xml"].into_iter().find(|s| lower.ends_with(s));
    if let Some(suffix) = net_suffix {
        // A polygon file beside the network: `X.net.xml` -> `X.poly.xml`.
        let base = &full[..full.len() - suffix.len()];
        let poly = [format!("{base}.poly.xml"), format!("{base}.poly.xml.gz")]
            .into_iter()
            .map(PathBuf::from)
            .find(|q| q.is_file());
        return Ok(PreparedNetwork { name: name.to_string(), net_file: p.to_path_buf(), poly_file: poly });
    }
    // OpenStreetMap: netconvert with SUMO's typemaps (pedestrian infrastructure included).
    let scratch = Scratch::new(workdir, name)?;
    let net_name = format!("{name}.net.xml");
    let net_file = scratch.dir.join(&net_name);
    let typemaps = tools.sumo_home.join("data").join("typemap");
    let types = ["osmNetconvert.typ.xml", "osmNetconvertUrbanDe.typ.xml", "osmNetconvertPedestrians.typ.xml"]
        .map(|t| typemaps.join(t).to_string_lossy().into_owned())
        .join(",");
    let p = &std::fs::canonicalize(p).map_err(io_err(p))?;
    let mut c = tools.command(&tools.netconvert, &scratch.dir);
    c.arg("--osm-files").arg(p).arg("--type-files").arg(types).args([
        "--geometry.remove",
        "--ramps.guess",
        "--roundabouts.guess",
        "--junctions.join",
        "--tls.guess-signals",
        "--tls.discard-simple",
        "--tls.join",
        "--crossings.guess",
        "--walkingareas",
        "--no-warnings",
        "-o",
    ]);
    c.arg(&net_file);
    run(c, "netconvert")?;
    let mut poly_file = None;
    if let Some(pc) = &tools.polyconvert {
        let poly_name = format!("{name}.poly.xml");
        let out = scratch.dir.join(&poly_name);
        let mut c = tools.command(pc, &scratch.dir);
        c.arg("--net-file")
            .arg(&net_file)
            .arg("--osm-files")
            .arg(p)
            .arg("--type-file")
            .arg(typemaps.join("osmPolyconvert.typ.xml"))
            .arg("--osm.keep-full-type")
            .arg("--no-warnings")
            .arg("-o")
            .arg(&out);
        // Buildings are optional: without them the map gets generated footprints.
        if run(c, "polyconvert").is_ok() && out.is_file() {
            poly_file = Some(scratch.publish(&poly_name, workdir)?);
        }
    }
    let net_file = scratch.publish(&net_name, workdir)?;
    Ok(PreparedNetwork { name: name.to_string(), net_file, poly_file })
}

// --- Generated networks -----------------------------------------------------------------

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
fn generate_network(tools: &SumoTools, spec: &NetworkSpec, name: &str, workdir: &Path) -> Result<PathBuf> {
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
    let mut nod_xml = String::from("<nodes>\n");
    for (n, tls) in nodes.iter().zip(&signalised) {
        let ty = if *tls { "traffic_light" } else { "priority" };
        let _ = writeln!(
            nod_xml,
            r#"  <node id="{}" x="{:.2}" y="{:.2}" type="{ty}"/>"#,
            xml_escape(&n.id),
            n.x,
            n.y
        );
    }
    nod_xml.push_str("</nodes>\n");

    let mut edg_xml = String::from("<edges>\n");
    for e in &edges {
        let key = road_key(&e.from, &e.to);
        if e.from == e.to || !roads.contains(&key) {
            continue;
        }
        let p = profiles[&key];
        let strip = p.parking_strip.is_some() as u32;
        let num = 1 + strip + p.lanes;
        let _ = write!(
            edg_xml,
            r#"  <edge id="{}" from="{}" to="{}" priority="{}" numLanes="{num}" speed="{:.2}""#,
            xml_escape(&e.id),
            xml_escape(&e.from),
            xml_escape(&e.to),
            p.priority,
            p.speed
        );
        if let Some(s) = &e.shape {
            let _ = write!(edg_xml, r#" shape="{}""#, xml_escape(s));
        }
        edg_xml.push_str(">\n");
        let _ =
            writeln!(edg_xml, r#"    <lane index="0" allow="pedestrian" width="{:.2}"/>"#, p.sidewalk_width);
        if let Some(w) = p.parking_strip {
            let _ = writeln!(edg_xml, r#"    <lane index="1" disallow="all" width="{w:.2}"/>"#);
        }
        for i in 0..p.lanes {
            let _ = writeln!(
                edg_xml,
                r#"    <lane index="{}" disallow="pedestrian" width="{:.2}"/>"#,
                1 + strip + i,
                p.lane_width
            );
        }
        edg_xml.push_str("  </edge>\n");
    }
    edg_xml.push_str("</edges>\n");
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

pub(crate) fn xml_escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c => out.push(c),
        }
    }
    out
}

// ---------------------------------------------------------------------------------------
// Traffic
// ---------------------------------------------------------------------------------------

/// How a traffic run is set up. The defaults aim at busy urban traffic around the SDV:
/// see the field docs for what each knob makes happen and why it has its value.
#[derive(Clone, Debug, PartialEq)]
pub struct TrafficConfig {
    /// Seeds every random choice (trips, parking, SUMO's `--seed`).
    pub seed: u64,
    /// Simulated seconds before recording starts, for traffic to build up. 60 s fills the
    /// network to the target density (vehicles depart all over the network, not only at
    /// its fringe) and gives traffic lights time to form queues.
    pub warmup_s: f64,
    /// Recorded seconds after the warm-up.
    pub record_s: f64,
    /// Simulation and FCD step (SUMO `--step-length`); 0.1 s is the LiDAR frame rate.
    pub step_s: f64,
    /// Target moving vehicles per km of vehicle lane when recording starts. 12/km is
    /// busy city traffic well below jam density (~140/km): 10-40 vehicles within 120 m
    /// of the SDV that brake for leaders, queue at red lights and change lanes to
    /// overtake, while junctions still clear (at 16-22/km grids and Berlin's priority
    /// junctions start to lock up and the SDV spends most of the recording standing).
    pub vehicle_density_per_km: f64,
    /// Overrides the density with a fixed departure period (seconds between vehicles).
    pub vehicle_period_s: Option<f64>,
    /// Target cyclists per km of vehicle lane (they ride in traffic on generated networks).
    pub bicycle_density_per_km: f64,
    /// Target pedestrians per km of sidewalk; 30/km puts several people on every block.
    pub pedestrian_density_per_km: f64,
    /// Overrides the pedestrian density with a fixed departure period.
    pub pedestrian_period_s: Option<f64>,
    /// Share of kerb-side parking slots (6 m each) that hold a parked vehicle.
    pub parked_fraction: f64,
    /// Kerb parking is only placed within this distance of the part of the SDV's route it
    /// can reach during the run (vehicles elsewhere would only cost simulation time).
    pub parking_radius_m: f64,
    /// Share of background vehicles that stop once in their lane (double parking,
    /// deliveries) for 10-40 s, blocking the lane for the vehicles behind them. Never on
    /// the first two edges of the SDV's route, where it would trap the SDV at departure.
    pub double_parking_rate: f64,
    /// Delivery vans placed stopping in the lane ahead of the SDV during the recording,
    /// so that the SDV (and traffic around it) is blocked or changes lanes around them.
    pub sdv_blockers: u32,
    /// FCD recording radius around the SDV (SUMO `--device.fcd.radius`).
    pub fcd_radius_m: f64,
    /// Lane changes take this long instead of one step (SUMO `--lanechange.duration`).
    pub lanechange_duration_s: f64,
    /// The SDV departs this long before recording starts, so it is up to speed.
    pub sdv_depart_lead_s: f64,
    /// The SDV's maximum speed (a cautious urban robotaxi).
    pub sdv_max_speed: f64,
    /// SUMO `--time-to-teleport`: how long a vehicle may be stuck before SUMO moves it.
    pub time_to_teleport_s: f64,
    /// SDVs driving in one run (ids `sdv`, `sdv1`, `sdv2`, ...), each recorded as its own
    /// log. One run serves several logs, so SUMO's start-up, demand generation and warm-up
    /// are paid once per batch instead of once per log.
    pub sdv_count: usize,
}

impl Default for TrafficConfig {
    fn default() -> TrafficConfig {
        TrafficConfig {
            seed: 0,
            warmup_s: 60.0,
            record_s: 25.0,
            step_s: 0.1,
            vehicle_density_per_km: 12.0,
            vehicle_period_s: None,
            bicycle_density_per_km: 1.0,
            pedestrian_density_per_km: 30.0,
            pedestrian_period_s: None,
            parked_fraction: 0.45,
            parking_radius_m: 250.0,
            double_parking_rate: 0.04,
            sdv_blockers: 1,
            fcd_radius_m: 120.0,
            lanechange_duration_s: 3.0,
            sdv_depart_lead_s: 15.0,
            sdv_max_speed: 15.3,
            time_to_teleport_s: 300.0,
            sdv_count: 1,
        }
    }
}

impl TrafficConfig {
    fn validate(&self) -> Result<()> {
        let pos = |v: f64, name: &str| -> Result<()> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(SumoError::Config(format!("{name} must be a positive number, got {v}")))
            }
        };
        let nonneg = |v: f64, name: &str| -> Result<()> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(SumoError::Config(format!("{name} must be zero or positive, got {v}")))
            }
        };
        pos(self.record_s, "record_s")?;
        pos(self.step_s, "step_s")?;
        if self.step_s > 1.0 {
            return Err(SumoError::Config(format!("step_s must be at most 1 s, got {}", self.step_s)));
        }
        nonneg(self.warmup_s, "warmup_s")?;
        nonneg(self.vehicle_density_per_km, "vehicle_density_per_km")?;
        nonneg(self.bicycle_density_per_km, "bicycle_density_per_km")?;
        nonneg(self.pedestrian_density_per_km, "pedestrian_density_per_km")?;
        nonneg(self.parking_radius_m, "parking_radius_m")?;
        nonneg(self.lanechange_duration_s, "lanechange_duration_s")?;
        nonneg(self.sdv_depart_lead_s, "sdv_depart_lead_s")?;
        pos(self.fcd_radius_m, "fcd_radius_m")?;
        pos(self.sdv_max_speed, "sdv_max_speed")?;
        pos(self.time_to_teleport_s, "time_to_teleport_s")?;
        if self.sdv_count == 0 || self.sdv_count > 32 {
            return Err(SumoError::Config(format!(
                "sdv_count must be within [1, 32], got {}",
                self.sdv_count
            )));
        }
        for (v, name) in
            [(self.parked_fraction, "parked_fraction"), (self.double_parking_rate, "double_parking_rate")]
        {
            if !(0.0..=1.0).contains(&v) {
                return Err(SumoError::Config(format!("{name} must be within [0, 1], got {v}")));
            }
        }
        for (v, name) in
            [(self.vehicle_period_s, "vehicle_period_s"), (self.pedestrian_period_s, "pedestrian_period_s")]
        {
            if let Some(v) = v {
                pos(v, name)?;
            }
        }
        Ok(())
    }

    /// A seed for one consumer, derived from the run seed.
    fn sub_seed(&self, tag: &str) -> u64 {
        let mut bytes = self.seed.to_le_bytes().to_vec();
        bytes.extend_from_slice(tag.as_bytes());
        fnv1a(&bytes) % 2_000_000_000
    }
}

/// The result of one SUMO run.
#[derive(Clone, Debug, PartialEq)]
pub struct TrafficRun {
    pub fcd_file: PathBuf,
    pub sdv_id: String,
    /// Size and class by SUMO type id (the types of `vtypes.add.xml` and SUMO's defaults).
    pub vehicle_types: BTreeMap<String, ActorType>,
    pub sumo_version: String,
    /// The record window: FCD time steps in `[begin_s, end_s]` every `step_s`.
    pub begin_s: f64,
    pub end_s: f64,
    pub step_s: f64,
    pub network: String,
    /// The SDV's route (SUMO edge ids).
    pub sdv_route: Vec<String>,
    /// Every SDV that is in every recorded step (the first is `sdv_id`), with its route.
    /// SDVs that left the network or were inserted late are not listed.
    pub sdvs: Vec<(String, Vec<String>)>,
    /// Vehicles parked at the kerb (ids `parked<N>`) and vans stopping ahead of the SDV
    /// (ids `blocker<N>`).
    pub parked_vehicles: usize,
    pub blockers: usize,
    /// SDV routes tried until one kept the SDV in every recorded step.
    pub attempts: u32,
}

impl TrafficRun {
    /// Reads the recorded frames.
    pub fn frames(&self) -> std::result::Result<Vec<FcdFrame>, FcdError> {
        self.frames_of(&self.sdv_id)
    }

    /// Reads the recorded frames with `sdv_id` as the SDV. With several SDVs in a run the
    /// frames hold everything near any of them; the caller keeps what is near its own.
    pub fn frames_of(&self, sdv_id: &str) -> std::result::Result<Vec<FcdFrame>, FcdError> {
        read_fcd(
            &self.fcd_file,
            &FcdOptions { begin_s: self.begin_s, end_s: self.end_s, sdv_id, types: &self.vehicle_types },
        )
    }
}

struct VTypeDef {
    id: &'static str,
    vclass: &'static str,
    /// length, width, height.
    size: [f64; 3],
    /// Share in the background traffic distribution (0 = not part of it).
    probability: f64,
    class: ActorClass,
    /// Driving behaviour (SUMO vType attributes).
    behaviour: &'static str,
}

/// Lane-change behaviour of cars: eager to overtake (lcSpeedGain), keep right after
/// overtaking (lcKeepRight), assertive into gaps; imperfect drivers (sigma) that brake.
const CAR_BEHAVIOUR: &str = r#"accel="2.6" decel="4.5" sigma="0.5" tau="1.0" minGap="2.5" speedFactor="normc(1.0,0.1,0.7,1.3)" lcStrategic="1.0" lcSpeedGain="1.5" lcKeepRight="1.0" lcCooperative="0.9" lcAssertive="1.3" lcImpatience="0.5""#;

fn vtype_defs() -> Vec<VTypeDef> {
    vec![
        VTypeDef {
            id: "compact",
            vclass: "passenger",
            size: [4.1, 1.75, 1.45],
            probability: 0.25,
            class: ActorClass::Vehicle,
            behaviour: CAR_BEHAVIOUR,
        },
        VTypeDef {
            id: "car",
            vclass: "passenger",
            size: [4.7, 1.82, 1.47],
            probability: 0.30,
            class: ActorClass::Vehicle,
            behaviour: CAR_BEHAVIOUR,
        },
        VTypeDef {
            id: "suv",
            vclass: "passenger",
            size: [4.85, 1.95, 1.75],
            probability: 0.22,
            class: ActorClass::Vehicle,
            behaviour: CAR_BEHAVIOUR,
        },
        VTypeDef {
            id: "van",
            vclass: "delivery",
            size: [5.9, 2.02, 2.6],
            probability: 0.10,
            class: ActorClass::Vehicle,
            behaviour: r#"accel="2.0" decel="4.0" sigma="0.5" minGap="2.5" maxSpeed="33" speedFactor="normc(0.95,0.1,0.7,1.2)" lcSpeedGain="1.0" lcKeepRight="1.0""#,
        },
        VTypeDef {
            id: "truck",
            vclass: "truck",
            size: [9.5, 2.5, 3.4],
            probability: 0.07,
            class: ActorClass::Vehicle,
            behaviour: r#"accel="1.3" decel="4.0" sigma="0.5" minGap="3.0" maxSpeed="25" speedFactor="normc(0.9,0.05,0.7,1.1)" lcSpeedGain="0.5" lcKeepRight="1.5""#,
        },
        VTypeDef {
            id: "bus",
            vclass: "bus",
            size: [12.0, 2.55, 3.2],
            probability: 0.06,
            class: ActorClass::Vehicle,
            behaviour: r#"accel="1.2" decel="4.0" sigma="0.4" minGap="3.0" maxSpeed="22" speedFactor="normc(0.9,0.05,0.7,1.1)" lcSpeedGain="0.3" lcKeepRight="1.5""#,
        },
        VTypeDef {
            id: "bike",
            vclass: "bicycle",
            size: [1.8, 0.65, 1.7],
            probability: 0.0,
            class: ActorClass::Cyclist,
            behaviour: r#"accel="1.2" decel="3.0" sigma="0.5" minGap="1.0" maxSpeed="7" speedFactor="normc(0.8,0.15,0.5,1.2)""#,
        },
        VTypeDef {
            id: "ped",
            vclass: "pedestrian",
            size: PEDESTRIAN_SIZE,
            probability: 0.0,
            class: ActorClass::Pedestrian,
            behaviour: r#"speedFactor="normc(1.0,0.15,0.6,1.4)""#,
        },
    ]
}

/// The SDV: a mid-size electric robotaxi, smooth (low sigma) and keeping larger gaps.
const SDV_TYPE: &str = "sdv_car";
const SDV_SIZE: [f64; 3] = [4.7, 1.9, 1.6];

fn vehicle_types() -> BTreeMap<String, ActorType> {
    let mut m: BTreeMap<String, ActorType> = vtype_defs()
        .into_iter()
        .map(|d| (d.id.to_string(), ActorType { size: d.size, class: d.class }))
        .collect();
    m.insert(SDV_TYPE.to_string(), ActorType { size: SDV_SIZE, class: ActorClass::Vehicle });
    m.insert(
        "DEFAULT_VEHTYPE".into(),
        ActorType { size: crate::sim::fcd::DEFAULT_VEHICLE_SIZE, class: ActorClass::Vehicle },
    );
    m.insert("DEFAULT_PEDTYPE".into(), ActorType { size: PEDESTRIAN_SIZE, class: ActorClass::Pedestrian });
    m.insert("DEFAULT_BIKETYPE".into(), ActorType { size: DEFAULT_BICYCLE_SIZE, class: ActorClass::Cyclist });
    m
}

fn vtypes_xml(cfg: &TrafficConfig) -> String {
    let defs = vtype_defs();
    let mut s = String::from("<additional>\n  <vTypeDistribution id=\"traffic\">\n");
    for d in defs.iter().filter(|d| d.probability > 0.0) {
        let _ = writeln!(
            s,
            r#"    <vType id="{}" vClass="{}" length="{}" width="{}" height="{}" probability="{}" {}/>"#,
            d.id, d.vclass, d.size[0], d.size[1], d.size[2], d.probability, d.behaviour
        );
    }
    s.push_str("  </vTypeDistribution>\n");
    for d in defs.iter().filter(|d| d.probability == 0.0) {
        let _ = writeln!(
            s,
            r#"  <vType id="{}" vClass="{}" length="{}" width="{}" height="{}" {}/>"#,
            d.id, d.vclass, d.size[0], d.size[1], d.size[2], d.behaviour
        );
    }
    let _ = writeln!(
        s,
        r#"  <vType id="{SDV_TYPE}" vClass="passenger" length="{}" width="{}" height="{}" accel="2.0" decel="4.0" sigma="0.1" tau="1.3" minGap="2.5" maxSpeed="{:.2}" speedFactor="1.0" lcStrategic="1.0" lcSpeedGain="1.2" lcKeepRight="1.0" lcCooperative="1.0" color="1,0,0"/>"#,
        SDV_SIZE[0], SDV_SIZE[1], SDV_SIZE[2], cfg.sdv_max_speed
    );
    s.push_str("</additional>\n");
    s
}

/// What a run needs to know about one normal edge.
struct EdgeInfo {
    id: String,
    from: String,
    to: String,
    length: f64,
    /// The highest lane speed limit.
    speed: f64,
    /// Index (into `lanes`) of the rightmost general-traffic lane.
    kerb_lane: Option<usize>,
    /// Kerb parking beside the kerb lane: (lateral width of the space).
    parking_width: Option<f64>,
    urban: bool,
    lane_ids: Vec<String>,
    lane_lengths: Vec<f64>,
    /// Ids of the general-traffic lanes.
    vehicle_lanes: Vec<String>,
    /// Shape of the kerb lane, for distances.
    shape: Vec<Point>,
}

struct NetStats {
    edges: Vec<EdgeInfo>,
    by_id: HashMap<String, usize>,
    /// Lanes passenger cars may use (the background traffic and the SDV), km.
    vehicle_lane_km: f64,
    sidewalk_km: f64,
    diagonal: f64,
    mean_speed: f64,
}

fn net_stats(net: &SumoNet) -> NetStats {
    let mut edges = Vec::new();
    let mut vehicle_m = 0.0;
    let mut sidewalk_m = 0.0;
    let mut speed_len = 0.0;
    let mut pts: Vec<Point> = Vec::new();
    for e in net.normal_edges() {
        let kinds: Vec<LaneKind> = e.lanes.iter().map(|l| l.kind()).collect();
        for (l, k) in e.lanes.iter().zip(&kinds) {
            match k {
                // Demand is sized by the lanes the traffic can drive on (passenger cars):
                // lanes for other road vehicles only (a race track's `vip` lanes) carry
                // none of it, and counting them floods the rest of the network.
                LaneKind::Vehicle if l.allows("passenger") => {
                    vehicle_m += l.length;
                    speed_len += l.speed * l.length;
                }
                LaneKind::Sidewalk => sidewalk_m += l.length,
                _ => {}
            }
        }
        let kerb_lane = kinds.iter().position(|k| *k == LaneKind::Vehicle);
        let Some(first) = e.lanes.first() else { continue };
        pts.push(first.shape[0]);
        let speed = e.lanes.iter().map(|l| l.speed).fold(0.0, f64::max);
        let motorway = e.edge_type.contains("motorway") || e.edge_type.contains("trunk");
        let urban = speed <= 16.8 && !motorway;
        let parking_width = kerb_lane.and_then(|k| {
            if !urban || !e.lanes[k].allows("passenger") {
                return None;
            }
            match k.checked_sub(1).map(|b| kinds[b]) {
                None => Some(2.2),
                Some(LaneKind::Strip) => Some(e.lanes[k - 1].width),
                _ => None,
            }
        });
        let shape = kerb_lane.map(|k| e.lanes[k].shape.clone()).unwrap_or_else(|| first.shape.clone());
        edges.push(EdgeInfo {
            id: e.id.clone(),
            from: e.from.clone(),
            to: e.to.clone(),
            length: kerb_lane.map_or(first.length, |k| e.lanes[k].length),
            speed,
            kerb_lane,
            parking_width,
            urban,
            lane_ids: e.lanes.iter().map(|l| l.id.clone()).collect(),
            vehicle_lanes: e
                .lanes
                .iter()
                .zip(&kinds)
                .filter(|(_, k)| **k == LaneKind::Vehicle)
                .map(|(l, _)| l.id.clone())
                .collect(),
            lane_lengths: e.lanes.iter().map(|l| l.length).collect(),
            shape,
        });
    }
    let diagonal = match net.conv_boundary {
        Some([x0, y0, x1, y1]) if x1 > x0 => (x1 - x0).hypot(y1 - y0),
        _ => crate::geom::bounds(&pts).map_or(1000.0, |(lo, hi)| (hi.x - lo.x).hypot(hi.y - lo.y)),
    };
    let by_id = edges.iter().enumerate().map(|(i, e)| (e.id.clone(), i)).collect();
    NetStats {
        edges,
        by_id,
        vehicle_lane_km: vehicle_m / 1000.0,
        sidewalk_km: sidewalk_m / 1000.0,
        diagonal,
        mean_speed: if vehicle_m > 0.0 { speed_len / vehicle_m } else { 13.89 },
    }
}

/// A vehicle of a route file: its attributes and route.
#[derive(Clone, Debug)]
struct Routed {
    attrs: Vec<(String, String)>,
    edges: Vec<String>,
}

impl Routed {
    fn id(&self) -> &str {
        self.attrs.iter().find(|(k, _)| k == "id").map_or("", |(_, v)| v)
    }
}

/// Reads the `<vehicle>`s of a duarouter route file (other elements are dropped).
fn read_routes(path: &Path) -> Result<Vec<Routed>> {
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

fn attrs_xml(attrs: &[(String, String)]) -> String {
    attrs.iter().map(|(k, v)| format!(r#" {k}="{}""#, xml_escape(v))).collect()
}

/// A stop of a vehicle: `<stop lane=... endPos=... duration=... parking="false"/>`.
struct InLaneStop {
    lane: String,
    end_pos: f64,
    duration: f64,
}

fn write_routes(path: &Path, vehicles: &[Routed], stops: &HashMap<String, InLaneStop>) -> Result<()> {
    let mut s = String::from("<routes>\n");
    for v in vehicles {
        let _ = writeln!(s, "  <vehicle{}>", attrs_xml(&v.attrs));
        let _ = writeln!(s, r#"    <route edges="{}"/>"#, xml_escape(&v.edges.join(" ")));
        if let Some(st) = stops.get(v.id()) {
            let _ = writeln!(
                s,
                r#"    <stop lane="{}" endPos="{:.2}" duration="{:.1}" parking="false"/>"#,
                xml_escape(&st.lane),
                st.end_pos,
                st.duration
            );
        }
        s.push_str("  </vehicle>\n");
    }
    s.push_str("</routes>\n");
    write_file(path, &s)
}

fn fmt_s(v: f64) -> String {
    format!("{v:.2}")
}

/// Runs randomTrips.py (routing with duarouter when `route_file` is given).
#[allow(clippy::too_many_arguments)]
fn random_trips(
    tools: &SumoTools,
    workdir: &Path,
    net: &Path,
    seed: u64,
    prefix: &str,
    trips_file: &str,
    route_file: Option<&str>,
    extra: &[String],
) -> Result<()> {
    let mut c = tools.random_trips(workdir);
    c.arg("-n").arg(net).arg("-a").arg("vtypes.add.xml");
    c.args(["--seed", &seed.to_string(), "--prefix", prefix, "-o", trips_file]);
    if let Some(r) = route_file {
        c.args(["-r", r]);
    }
    c.args(extra);
    run(c, "randomTrips.py")?;
    Ok(())
}

/// The edges of `route` that start within `length` metres of its start.
fn route_prefix<'r>(stats: &NetStats, route: &'r [String], length: f64) -> &'r [String] {
    let mut acc = 0.0;
    for (i, e) in route.iter().enumerate() {
        if acc > length {
            return &route[..i];
        }
        acc += stats.by_id.get(e).map_or(0.0, |&k| stats.edges[k].length);
    }
    route
}

fn count_uturns(stats: &NetStats, edges: &[String]) -> usize {
    edges
        .windows(2)
        .filter(|w| {
            let (Some(&a), Some(&b)) = (stats.by_id.get(&w[0]), stats.by_id.get(&w[1])) else { return false };
            stats.edges[a].from == stats.edges[b].to && stats.edges[a].to == stats.edges[b].from
        })
        .count()
}

fn route_length(stats: &NetStats, edges: &[String]) -> f64 {
    edges.iter().filter_map(|e| stats.by_id.get(e)).map(|&i| stats.edges[i].length).sum()
}

/// SDV routes from randomTrips, best first: long enough to last the recording, mostly on
/// urban streets, with few U-turns.
fn sdv_candidates(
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
fn sdv_groups(candidates: &[Vec<String>], k: usize, attempts: usize) -> Vec<Vec<&Vec<String>>> {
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
struct RouteProximity {
    cell: f64,
    cells: HashMap<(i64, i64), Vec<Point>>,
}

impl RouteProximity {
    fn new(stats: &NetStats, route: &[String], cell: f64) -> RouteProximity {
        let mut cells: HashMap<(i64, i64), Vec<Point>> = HashMap::new();
        for e in route.iter().filter_map(|e| stats.by_id.get(e)) {
            let shape = &stats.edges[*e].shape;
            let len = crate::geom::polyline_length(shape);
            let n = (len / 10.0).ceil().max(1.0) as usize;
            for i in 0..=n {
                let p = crate::sim::net::point_at(shape, len * i as f64 / n as f64);
                cells.entry(((p.x / cell).floor() as i64, (p.y / cell).floor() as i64)).or_default().push(p);
            }
        }
        RouteProximity { cell, cells }
    }

    fn within(&self, p: Point, r: f64) -> bool {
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

/// Kerb-parked vehicles: one road-side parkingArea per vehicle on the kerb lane, the
/// space on the parking strip (generated networks) or just outside the road (networks
/// whose rightmost lane is a traffic lane). Returns (additional xml, routes xml, count).
fn parked_vehicles(stats: &NetStats, route: &[String], cfg: &TrafficConfig) -> (String, String, usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.sub_seed("parking"));
    let near = RouteProximity::new(stats, route, 50.0);
    let types = [("compact", 4.1), ("car", 4.7), ("suv", 4.85), ("van", 5.9)];
    let weights = [0.3, 0.35, 0.25, 0.1];
    let mut add = String::from("<additional>\n");
    let mut rou = String::from("<routes>\n");
    let mut n = 0;
    const SLOT: f64 = 6.5;
    for e in &stats.edges {
        let (Some(k), Some(width)) = (e.kerb_lane, e.parking_width) else { continue };
        let lane_len = e.lane_lengths[k];
        if lane_len < 25.0 || cfg.parked_fraction <= 0.0 {
            continue;
        }
        let mut s = 8.0;
        while s + SLOT <= lane_len - 10.0 {
            let here = crate::sim::net::point_at(&e.shape, s + SLOT / 2.0);
            let occupied = rng.gen_bool(cfg.parked_fraction);
            let pick: f64 = rng.gen();
            let jitter: f64 = rng.gen_range(0.0..0.6);
            if occupied && near.within(here, cfg.parking_radius_m) {
                let mut acc = 0.0;
                let mut t = types[0];
                for (ty, w) in types.iter().zip(weights) {
                    acc += w;
                    t = *ty;
                    if pick < acc {
                        break;
                    }
                }
                let start = s + jitter;
                let end = (start + t.1 + 0.4).min(s + SLOT);
                let pa = format!("pa{n}");
                let _ = writeln!(
                    add,
                    r#"  <parkingArea id="{pa}" lane="{}" startPos="{start:.2}" endPos="{end:.2}" roadsideCapacity="1" width="{width:.2}" length="{:.2}"/>"#,
                    xml_escape(&e.lane_ids[k]),
                    end - start
                );
                let _ = writeln!(
                    rou,
                    r#"  <vehicle id="{PARKED_PREFIX}{n}" type="{}" depart="0.00" departLane="{k}" departPos="stop" departSpeed="0">"#,
                    t.0
                );
                let _ = writeln!(rou, r#"    <route edges="{}"/>"#, xml_escape(&e.id));
                let _ = writeln!(rou, r#"    <stop parkingArea="{pa}" parking="true" duration="1000000"/>"#);
                rou.push_str("  </vehicle>\n");
                n += 1;
            }
            s += SLOT;
        }
    }
    add.push_str("</additional>\n");
    rou.push_str("</routes>\n");
    (add, rou, n)
}

/// Delivery vans stopping in the lane ahead of the SDV while it is recorded: each is
/// placed mid-block in the kerb lane of a multi-lane edge the SDV should reach during the
/// recording (so that the SDV and others change lanes around it), inserted standing a
/// few seconds before the SDV is expected there, and leaves after 20-40 s. Routes without
/// such an edge get no blocker.
fn blockers(
    stats: &NetStats,
    route: &[String],
    cfg: &TrafficConfig,
    depart: f64,
    first_id: usize,
) -> (String, usize) {
    let salt = if first_id == 0 { "blockers".to_string() } else { format!("blockers{first_id}") };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.sub_seed(&salt));
    let mut rou = String::new();
    // Where the SDV roughly is at the start and end of the recording (urban average speed).
    let v = 0.5 * cfg.sdv_max_speed.min(stats.mean_speed.max(8.0));
    let d0 = (cfg.warmup_s - depart) * v + 30.0;
    let d1 = d0 + cfg.record_s * v;
    let mut acc = 0.0;
    // (multi-lane?, route index, edge index, distance of the edge start along the route)
    let mut options: Vec<(bool, usize, usize, f64)> = Vec::new();
    for (i, e) in route.iter().enumerate() {
        let Some(&k) = stats.by_id.get(e) else { continue };
        let info = &stats.edges[k];
        let start = acc;
        acc += info.length;
        if i == 0 || i + 1 == route.len() || !info.urban || info.length < 45.0 {
            continue;
        }
        let Some(lane) = info.kerb_lane else { continue };
        // Only where the SDV can change lanes around the van: on single-lane streets it
        // would wait out the whole stop (the background double parkers cover that case).
        let multi = info.lane_ids.get(lane + 1).is_some_and(|l| info.vehicle_lanes.contains(l));
        if multi && acc >= d0 && start <= d1 && !route[..i].contains(e) {
            options.push((multi, i, k, start));
        }
    }
    options.shuffle(&mut rng);
    let mut n = 0;
    for (_, i, k, start) in options.into_iter().take(cfg.sdv_blockers as usize) {
        let info = &stats.edges[k];
        let lane = info.kerb_lane.expect("filtered");
        let len = info.lane_lengths[lane];
        let end_pos = len * rng.gen_range(0.35..0.7);
        let duration = rng.gen_range(20.0..40.0);
        let expected = depart + (start + end_pos) / v;
        let dep = (expected - rng.gen_range(8.0..20.0)).clamp(0.0, cfg.warmup_s + cfg.record_s * 0.5);
        let edges: Vec<&str> = route[i..(i + 3).min(route.len())].iter().map(String::as_str).collect();
        let _ = writeln!(
            rou,
            r#"  <vehicle id="{BLOCKER_PREFIX}{}" type="van" depart="{dep:.2}" departLane="{lane}" departPos="stop" departSpeed="0">"#,
            first_id + n
        );
        let _ = writeln!(rou, r#"    <route edges="{}"/>"#, xml_escape(&edges.join(" ")));
        let _ = writeln!(
            rou,
            r#"    <stop lane="{}" endPos="{end_pos:.2}" duration="{duration:.1}" parking="false"/>"#,
            xml_escape(&info.lane_ids[lane])
        );
        rou.push_str("  </vehicle>\n");
        n += 1;
    }
    (rou, n)
}

/// In-lane stops (double parking) for a share of the background vehicles.
fn double_parking(
    stats: &NetStats,
    vehicles: &[Routed],
    cfg: &TrafficConfig,
    avoid: &BTreeSet<String>,
) -> HashMap<String, InLaneStop> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.sub_seed("double-parking"));
    let mut out = HashMap::new();
    for v in vehicles {
        let chosen = rng.gen_bool(cfg.double_parking_rate);
        let r: f64 = rng.gen();
        let d: f64 = rng.gen_range(10.0..40.0);
        if !chosen || v.edges.len() < 3 {
            continue;
        }
        let middle: Vec<usize> = v.edges[1..v.edges.len() - 1]
            .iter()
            .filter_map(|e| stats.by_id.get(e).copied())
            .filter(|&k| {
                let e = &stats.edges[k];
                e.urban && e.kerb_lane.is_some() && e.length >= 60.0 && !avoid.contains(&e.id)
            })
            .collect();
        if middle.is_empty() {
            continue;
        }
        let k = middle[((r * middle.len() as f64) as usize).min(middle.len() - 1)];
        let info = &stats.edges[k];
        let lane = info.kerb_lane.expect("filtered");
        let len = info.lane_lengths[lane];
        out.insert(
            v.id().to_string(),
            InLaneStop {
                lane: info.lane_ids[lane].clone(),
                end_pos: 20.0 + r * (len - 35.0).max(1.0),
                duration: d,
            },
        );
    }
    out
}

fn join_worker<T>(h: std::thread::ScopedJoinHandle<'_, Result<T>>) -> Result<T> {
    h.join().unwrap_or_else(|_| Err(SumoError::Config("a randomTrips worker thread panicked".into())))
}

/// Copies the `<person>`s of a randomTrips person file for which `keep(first edge,
/// departure time)` holds.
fn filter_persons(src: &Path, dst: &Path, keep: impl Fn(&str, f64) -> bool) -> Result<()> {
    let text = std::fs::read_to_string(src).map_err(io_err(src))?;
    let mut reader = Reader::from_str(&text);
    let mut out = String::from("<routes>\n");
    // (start byte, departure time, decision)
    let mut start: Option<(usize, f64, Option<bool>)> = None;
    loop {
        let pos = reader.buffer_position() as usize;
        let ev = reader.read_event().map_err(|e| SumoError::Output {
            path: src.to_path_buf(),
            message: format!("XML error at byte {}: {e}", reader.error_position()),
        })?;
        let bad = |m: String| SumoError::Output { path: src.to_path_buf(), message: m };
        match &ev {
            Event::Start(e) if e.name().as_ref() == b"person" => {
                let a = Attrs::parse(e).map_err(bad)?;
                let t = a.get("depart").and_then(|d| d.parse::<f64>().ok()).unwrap_or(0.0);
                start = Some((pos, t, None));
            }
            Event::Start(e) | Event::Empty(e) => {
                if let Some((_, t, decided @ None)) = start.as_mut() {
                    let a = Attrs::parse(e).map_err(bad)?;
                    let from = a.get("from").map(str::to_string).or_else(|| {
                        a.get("edges").and_then(|s| s.split_whitespace().next()).map(str::to_string)
                    });
                    if let Some(f) = from {
                        *decided = Some(keep(&f, *t));
                    }
                }
            }
            Event::End(e) if e.name().as_ref() == b"person" => {
                if let Some((p0, _, decided)) = start.take() {
                    if decided.unwrap_or(true) {
                        let end = reader.buffer_position() as usize;
                        out.push_str("    ");
                        out.push_str(text[p0..end].trim_start());
                        out.push('\n');
                    }
                }
            }
            Event::Eof => break,
            _ => {}
        }
    }
    out.push_str("</routes>\n");
    write_file(dst, &out)
}

/// Vehicles per second for a target density, given how long traffic has had to build up.
fn departure_period(density_per_km: f64, lane_km: f64, fill_s: f64) -> Option<f64> {
    let target = density_per_km * lane_km;
    if target <= 0.0 || fill_s <= 0.0 {
        return None;
    }
    Some((fill_s / target).max(0.01))
}

/// Runs one traffic simulation on `net` and records FCD around the SDV.
///
/// The SDV gets a long route from randomTrips (via intermediate waypoints on small
/// networks) and departs `sdv_depart_lead_s` before the recording starts; if it is not in
/// every recorded step (late insertion, early arrival, teleport), the run is repeated with
/// the next candidate route, up to three times (`attempts.txt` in the work directory says
/// why). The randomTrips jobs (SDV, vehicles, bicycles, persons) run in parallel.
pub fn run_traffic(
    tools: &SumoTools,
    net: &PreparedNetwork,
    cfg: &TrafficConfig,
    workdir: &Path,
) -> Result<TrafficRun> {
    cfg.validate()?;
    let clock = std::time::Instant::now();
    let mut timings = String::new();
    let mut lap = |what: &str| {
        let _ = writeln!(timings, "{:8.2} s  {what}", clock.elapsed().as_secs_f64());
    };
    std::fs::create_dir_all(workdir).map_err(io_err(workdir))?;
    let workdir = &std::fs::canonicalize(workdir).map_err(io_err(workdir))?;
    let net_file = std::fs::canonicalize(&net.net_file).map_err(io_err(&net.net_file))?;
    let sumo_net = read_net(&net_file)?;
    lap("read network");
    let stats = net_stats(&sumo_net);
    if stats.vehicle_lane_km <= 0.0 {
        return Err(SumoError::Output { path: net_file, message: "the network has no vehicle lanes".into() });
    }
    write_file(&workdir.join("vtypes.add.xml"), &vtypes_xml(cfg))?;

    let begin_s = cfg.warmup_s;
    let end_s = cfg.warmup_s + cfg.record_s;
    let sim_end = end_s + cfg.step_s;
    let depart = (cfg.warmup_s - cfg.sdv_depart_lead_s).max(0.0);
    // How far along its route the SDV can get by the end of the recording.
    let sdv_reach = cfg.sdv_max_speed * (end_s - depart) + 50.0;

    // Background traffic departs all over the network (more on long, multi-lane edges)
    // at random positions along the first and last edge. The departure rate fills the
    // network to the target density by the end of the warm-up (or of a typical trip).
    let trip_len = (0.5 * stats.diagonal).max(300.0) * 1.3;
    let trip_s = trip_len / (0.55 * stats.mean_speed).max(3.0);
    let fill_s = cfg.warmup_s.min(trip_s).max(20.0);
    let common = |period: f64| -> Vec<String> {
        let mut v: Vec<String> = ["-b", "0", "-e"].map(String::from).to_vec();
        v.push(fmt_s(sim_end));
        v.extend(["-p".to_string(), format!("{period:.4}")]);
        v.extend(
            ["--random-departpos", "--random-arrivalpos", "--threads", "1", "--min-distance"]
                .map(String::from),
        );
        v.push(fmt_s((0.25 * stats.diagonal).min(300.0)));
        v
    };
    let vehicle_period = cfg
        .vehicle_period_s
        .or_else(|| departure_period(cfg.vehicle_density_per_km, stats.vehicle_lane_km, fill_s));
    let bike_period =
        departure_period(cfg.bicycle_density_per_km, stats.vehicle_lane_km, cfg.warmup_s.max(20.0));
    let ped_period = cfg.pedestrian_period_s.or_else(|| {
        departure_period(cfg.pedestrian_density_per_km, stats.sidewalk_km, cfg.warmup_s.max(20.0))
    });

    let vehicles_job = || -> Result<Vec<Routed>> {
        let Some(p) = vehicle_period else { return Ok(Vec::new()) };
        let mut extra = common(p);
        extra.extend(
            ["--vclass", "passenger", "-l", "-L", "--fringe-factor", "3", "--remove-loops"].map(String::from),
        );
        extra.extend(["-t".to_string(), r#"type="traffic" departLane="best" departSpeed="max""#.to_string()]);
        let out = "vehicles.duarouter.rou.xml";
        random_trips(
            tools,
            workdir,
            &net_file,
            cfg.sub_seed("vehicles"),
            VEHICLE_PREFIX,
            "vehicles.trips.xml",
            Some(out),
            &extra,
        )?;
        read_routes(&workdir.join(out))
    };
    let bikes_job = || -> Result<Vec<Routed>> {
        let Some(p) = bike_period else { return Ok(Vec::new()) };
        let mut extra = common(p);
        extra.extend(["--vclass", "bicycle", "-t", r#"type="bike" departLane="best""#].map(String::from));
        let out = "bicycles.duarouter.rou.xml";
        random_trips(
            tools,
            workdir,
            &net_file,
            cfg.sub_seed("bicycles"),
            BICYCLE_PREFIX,
            "bicycles.trips.xml",
            Some(out),
            &extra,
        )?;
        read_routes(&workdir.join(out))
    };
    let persons_job = || -> Result<bool> {
        let Some(p) = ped_period else { return Ok(false) };
        let mut extra = common(p);
        // No validation: routing thousands of walks through duarouter takes longer than
        // the simulation; SUMO drops the few unroutable ones (--ignore-route-errors).
        extra.extend(["--pedestrians", "--no-validate", "-t", r#"type="ped""#].map(String::from));
        random_trips(
            tools,
            workdir,
            &net_file,
            cfg.sub_seed("persons"),
            PERSON_PREFIX,
            "persons.all.rou.xml",
            None,
            &extra,
        )?;
        Ok(true)
    };
    let sdv_job = || sdv_candidates(tools, workdir, &net_file, &stats, cfg, depart);
    let (candidates, vehicles, bikes, have_persons) = std::thread::scope(|s| {
        let v = s.spawn(vehicles_job);
        let b = s.spawn(bikes_job);
        let p = s.spawn(persons_job);
        let c = sdv_job();
        let (v, b, p) = (join_worker(v), join_worker(b), join_worker(p));
        Ok::<_, SumoError>((c?, v?, b?, p?))
    })?;
    lap("randomTrips (SDV, vehicles, bicycles, persons)");

    let groups = sdv_groups(&candidates, cfg.sdv_count, 3);
    let avoid: BTreeSet<String> = groups.iter().flatten().flat_map(|r| r.iter().take(2).cloned()).collect();
    let stops = double_parking(&stats, &vehicles, cfg, &avoid);
    let mut route_files =
        vec!["sdv.rou.xml", "vehicles.rou.xml", "bicycles.rou.xml", "parked.rou.xml", "blockers.rou.xml"];
    if have_persons {
        route_files.push("persons.rou.xml");
    }

    let types = vehicle_types();
    let fcd_file = workdir.join("fcd.xml");
    let expected_frames = (cfg.record_s / cfg.step_s).round() as usize + 1;
    let mut report = String::new();
    for (attempt, group) in groups.iter().enumerate() {
        let ids: Vec<String> = (0..group.len()).map(sdv_id_of).collect();
        let mut sdv = String::from("<routes>\n");
        for (id, route) in ids.iter().zip(group) {
            let _ = writeln!(
                sdv,
                "  <vehicle id=\"{id}\" type=\"{SDV_TYPE}\" depart=\"{depart:.2}\" departLane=\"best\" departPos=\"free\" departSpeed=\"max\">\n    <route edges=\"{}\"/>\n  </vehicle>",
                xml_escape(&route.join(" "))
            );
        }
        sdv.push_str("</routes>\n");
        write_file(&workdir.join("sdv.rou.xml"), &sdv)?;
        let reachable: Vec<String> =
            group.iter().flat_map(|r| route_prefix(&stats, r, sdv_reach).iter().cloned()).collect();
        let reachable = &reachable[..];
        let (parking_add, parked_rou, parked) = parked_vehicles(&stats, reachable, cfg);
        write_file(&workdir.join("parking.add.xml"), &parking_add)?;
        write_file(&workdir.join("parked.rou.xml"), &parked_rou)?;
        let mut blocker_rou = String::from("<routes>\n");
        let mut n_blockers = 0;
        for route in group {
            let (rou, n) = blockers(&stats, route, cfg, depart, n_blockers);
            blocker_rou.push_str(&rou);
            n_blockers += n;
        }
        blocker_rou.push_str("</routes>\n");
        write_file(&workdir.join("blockers.rou.xml"), &blocker_rou)?;
        // Vehicles whose routes never come near the part of the route the SDV can reach
        // cannot be recorded and only cost simulation time (on large networks most of them).
        let near = RouteProximity::new(&stats, reachable, 100.0);
        let edge_near: Vec<bool> = stats
            .edges
            .iter()
            .map(|e| {
                let mid = crate::sim::net::point_at(&e.shape, e.length / 2.0);
                near.within(mid, cfg.fcd_radius_m + 150.0 + e.length / 2.0)
            })
            .collect();
        let passes_near =
            |v: &&Routed| v.edges.iter().any(|e| stats.by_id.get(e).is_none_or(|&k| edge_near[k]));
        let kept: Vec<Routed> = vehicles.iter().filter(passes_near).cloned().collect();
        write_routes(&workdir.join("vehicles.rou.xml"), &kept, &stops)?;
        let kept: Vec<Routed> = bikes.iter().filter(passes_near).cloned().collect();
        write_routes(&workdir.join("bicycles.rou.xml"), &kept, &HashMap::new())?;
        if have_persons {
            // People who cannot walk (at 2 m/s at most) into the recording radius before
            // the recording ends only cost simulation time.
            filter_persons(
                &workdir.join("persons.all.rou.xml"),
                &workdir.join("persons.rou.xml"),
                |edge, t| {
                    let reach = cfg.fcd_radius_m + 2.0 * (end_s - t).max(0.0) + 20.0;
                    stats.by_id.get(edge).is_none_or(|&k| {
                        let e = &stats.edges[k];
                        let mid = crate::sim::net::point_at(&e.shape, e.length / 2.0);
                        near.within(mid, reach + e.length / 2.0)
                    })
                },
            )?;
        }

        let mut c = tools.command(&tools.sumo, workdir);
        c.arg("-n").arg(&net_file);
        c.args(["-a", "vtypes.add.xml,parking.add.xml", "-r", &route_files.join(",")]);
        c.args(["--seed", &cfg.sub_seed("sumo").to_string()]);
        c.args(["--step-length", &format!("{}", cfg.step_s), "-b", "0", "-e", &format!("{sim_end:.3}")]);
        c.args(["--fcd-output", "fcd.xml", "--device.fcd.explicit", &ids.join(",")]);
        c.args([
            "--device.fcd.radius",
            &fmt_s(cfg.fcd_radius_m),
            "--device.fcd.begin",
            &format!("{begin_s:.3}"),
        ]);
        // Persons get no FCD device of their own, so only those near the SDV are written.
        c.args(["--person-device.fcd.probability", "0"]);
        c.args(["--lanechange.duration", &fmt_s(cfg.lanechange_duration_s)]);
        c.args(["--time-to-teleport", &fmt_s(cfg.time_to_teleport_s), "--max-depart-delay", "120"]);
        // Drivers waiting at a give-way line grow impatient within 30 s (SUMO's default is
        // 300 s) and force their way into busy main roads, as people do, instead of
        // standing through the whole recording.
        c.args(["--time-to-impatience", "30"]);
        c.args([
            "--ignore-route-errors",
            "--no-step-log",
            "--duration-log.disable",
            "--xml-validation",
            "never",
        ]);
        c.args(["--error-log", "sumo-warnings.log"]);
        lap("route files");
        let _ = std::fs::write(workdir.join("sumo.cmd"), command_line(&c));
        run(c, "sumo")?;
        lap("sumo");

        let frames = read_fcd(&fcd_file, &FcdOptions { begin_s, end_s, sdv_id: &ids[0], types: &types })?;
        let present = |id: &str| frames.iter().filter(|f| f.actors.iter().any(|a| a.track_id == id)).count();
        let complete: Vec<(String, Vec<String>)> = ids
            .iter()
            .zip(group)
            .filter(|(id, _)| frames.len() == expected_frames && present(id) == expected_frames)
            .map(|(id, r)| (id.clone(), (*r).clone()))
            .collect();
        let with_sdv: Vec<f64> =
            frames.iter().filter(|f| f.actors.iter().any(|a| a.is_sdv)).map(|f| f.time_s).collect();
        lap("check FCD");
        if let Some((first_id, route)) = complete.first().cloned() {
            let _ = std::fs::write(workdir.join("attempts.txt"), &report);
            let _ = std::fs::write(workdir.join("timings.txt"), &timings);
            return Ok(TrafficRun {
                fcd_file,
                sdv_id: first_id,
                sdvs: complete,
                vehicle_types: types,
                sumo_version: tools.version.clone(),
                begin_s,
                end_s,
                step_s: cfg.step_s,
                network: net.name.clone(),
                sdv_route: route.clone(),
                parked_vehicles: parked,
                blockers: n_blockers,
                attempts: attempt as u32 + 1,
            });
        }
        let seen = match (with_sdv.first(), with_sdv.last()) {
            (Some(a), Some(b)) => format!("was there only from {a:.1} s to {b:.1} s"),
            _ => "never entered it (its first edge stayed full, or it left before)".to_string(),
        };
        let _ = write!(
            report,
            "{}attempt {}: {} of {expected_frames} steps recorded, the SDV {seen}",
            if attempt == 0 { "" } else { "; " },
            attempt + 1,
            frames.len(),
        );
        let _ = std::fs::rename(
            workdir.join("sumo-warnings.log"),
            workdir.join(format!("sumo-warnings.attempt{attempt}.log")),
        );
    }
    let _ = std::fs::write(workdir.join("attempts.txt"), &report);
    Err(SumoError::NoSdvRoute {
        network: net.name.clone(),
        message: format!(
            "no SDV stayed in the simulation through the recording ({begin_s:.1} s to {end_s:.1} s): {report}"
        ),
    })
}
