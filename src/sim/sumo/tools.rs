//! Locating SUMO (`$SUMO_HOME`, the `eclipse-sumo` Python package, the usual system
//! places) and running its programs: a failure becomes an error carrying the command
//! line and the end of its stderr.

use std::ffi::{OsStr, OsString};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use super::{Result, SumoError};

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

fn find_on_path(path: Option<&OsStr>, name: &str) -> Option<PathBuf> {
    std::env::split_paths(path?).map(|d| d.join(name)).find(|p| is_executable(p))
}

/// Where [`SumoTools::locate_in`] looks: the process environment's `PATH`, `SUMO_HOME` and
/// `PYTHON`, and the usual system locations, each replaceable (the tests look in an empty
/// world without changing the process environment).
#[derive(Clone, Debug)]
pub struct SumoSearch {
    pub path: Option<OsString>,
    pub sumo_home: Option<OsString>,
    pub python: Option<OsString>,
    pub system_homes: Vec<PathBuf>,
}

impl SumoSearch {
    /// This process's environment and the usual system locations.
    pub fn from_env() -> SumoSearch {
        SumoSearch {
            path: std::env::var_os("PATH"),
            sumo_home: std::env::var_os("SUMO_HOME"),
            python: std::env::var_os("PYTHON"),
            system_homes: ["/usr/share/sumo", "/usr/local/share/sumo", "/opt/sumo"]
                .map(PathBuf::from)
                .to_vec(),
        }
    }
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
        SumoTools::locate_in(&SumoSearch::from_env())
    }

    /// [`SumoTools::locate`] in the places `search` names.
    pub fn locate_in(search: &SumoSearch) -> std::result::Result<SumoTools, SumoError> {
        let path = search.path.as_deref();
        let python = search
            .python
            .clone()
            .map(PathBuf::from)
            .filter(|p| is_executable(p))
            .or_else(|| find_on_path(path, "python3"))
            .or_else(|| find_on_path(path, "python"))
            .ok_or_else(|| SumoError::NotFound { what: "python3 (needed for randomTrips.py)".into() })?;
        let mut candidates: Vec<PathBuf> = Vec::new();
        if let Some(h) = &search.sumo_home {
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
        candidates.extend(search.system_homes.iter().cloned());
        if let Some(bin) = find_on_path(path, "sumo").and_then(|p| std::fs::canonicalize(p).ok()) {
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
            find_on_path(path, name)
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

    pub(super) fn command(&self, program: &Path, workdir: &Path) -> Command {
        let mut c = Command::new(program);
        c.env("SUMO_HOME", &self.sumo_home).current_dir(workdir).stdin(Stdio::null());
        c
    }

    pub(super) fn random_trips(&self, workdir: &Path) -> Command {
        let mut c = self.command(&self.python, workdir);
        c.arg(&self.random_trips);
        c
    }
}

pub(super) fn command_line(cmd: &Command) -> String {
    format!(
        "{} {}",
        cmd.get_program().to_string_lossy(),
        cmd.get_args().map(|a| a.to_string_lossy().into_owned()).collect::<Vec<_>>().join(" ")
    )
}

/// Runs a command, turning a failure into an error carrying the end of its stderr.
pub(super) fn run(mut cmd: Command, program: &str) -> Result<String> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn command_lines_and_versions() {
        let mut c = Command::new("/usr/bin/sumo");
        c.args(["-n", "a.net.xml", "--seed", "3"]);
        assert_eq!(command_line(&c), "/usr/bin/sumo -n a.net.xml --seed 3");
        let tools = SumoTools {
            sumo_home: "/opt/sumo".into(),
            sumo: "/opt/sumo/bin/sumo".into(),
            netgenerate: "/opt/sumo/bin/netgenerate".into(),
            netconvert: "/opt/sumo/bin/netconvert".into(),
            polyconvert: None,
            python: "/usr/bin/python3".into(),
            random_trips: "/opt/sumo/tools/randomTrips.py".into(),
            version: "Eclipse SUMO sumo 1.28.0".into(),
        };
        assert_eq!(tools.version_number(), "1.28.0");
        let c = tools.random_trips(Path::new("/tmp"));
        assert_eq!(command_line(&c), "/usr/bin/python3 /opt/sumo/tools/randomTrips.py");
    }

    #[test]
    fn a_failing_program_reports_its_command_and_stderr() {
        let mut c = Command::new("sh");
        c.args(["-c", "echo oops >&2; exit 3"]);
        match run(c, "sh") {
            Err(SumoError::Failed { program, command, stderr, .. }) => {
                assert_eq!(program, "sh");
                assert!(command.starts_with("sh -c"), "{command}");
                assert_eq!(stderr, "oops");
            }
            other => panic!("{other:?}"),
        }
        let err = run(Command::new("/nonexistent/sumo"), "sumo").unwrap_err();
        assert!(matches!(err, SumoError::Spawn { .. }) && err.to_string().contains(INSTALL_HINT_START));
    }

    const INSTALL_HINT_START: &str = "install Eclipse SUMO";
}
