//! Which network a run uses ([`NetworkSpec`]) and making it ready
//! ([`prepare_network`]): SUMO's shipped real networks (sidewalks and crossings added
//! with netconvert where they lack them), `.net.xml` files with their polygons beside
//! them, OpenStreetMap files through netconvert and polyconvert, and the generated ones
//! (`generate`), each built in a private scratch directory and renamed into place.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use super::generate::generate_network;
use super::tools::{run, SumoTools};
use super::{io_err, Result, SumoError};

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_name() {
        let cases: [(&str, NetworkSpec, &str); 8] = [
            ("grid", NetworkSpec::Grid, "grid-v3"),
            (" Spider ", NetworkSpec::Spider, "spider-v3"),
            ("rand", NetworkSpec::Random, "random-v3"),
            ("berlin-drt", NetworkSpec::Named(NamedNetwork::Berlin), "berlin"),
            ("bs3d", NetworkSpec::Named(NamedNetwork::Braunschweig), "braunschweig"),
            ("koenigs-wusterhausen", NetworkSpec::Named(NamedNetwork::A10kw), "a10kw"),
            ("maps/Town.net.xml.gz", NetworkSpec::File("maps/Town.net.xml.gz".into()), "Town"),
            ("x/City.OSM.xml", NetworkSpec::File("x/City.OSM.xml".into()), "City.OSM.xml"),
        ];
        for (text, spec, name) in cases {
            let parsed: NetworkSpec = text.parse().unwrap();
            assert_eq!(parsed, spec, "{text}");
            assert_eq!(parsed.name(3), name, "{text}");
        }
        let err = "town.xml".parse::<NetworkSpec>().unwrap_err();
        assert!(matches!(err, SumoError::Spec { .. }) && err.to_string().contains("town.xml"), "{err}");
    }

    #[test]
    fn file_stems_drop_the_network_suffixes() {
        for (path, stem) in [
            ("a/b.net.xml", "b"),
            ("b.net.xml.gz", "b"),
            ("c.osm", "c"),
            ("d.osm.xml.gz", "d"),
            ("e.xml", "e.xml"),
            ("/", "network"),
        ] {
            assert_eq!(file_stem(Path::new(path)), stem, "{path}");
        }
        for n in NamedNetwork::ALL {
            assert_eq!(NetworkSpec::from_str(n.name()).unwrap(), NetworkSpec::Named(n));
        }
    }
}
