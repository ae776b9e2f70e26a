//! Streaming reader for SUMO's floating car data (`--fcd-output`).
//!
//! SUMO conventions, converted here to the project's ([`ActorState`]):
//!
//! * a vehicle's `x`,`y` is the midpoint of its **front bumper**; the box centre is half a
//!   length behind it along the heading. Persons are placed at their position;
//! * `angle` is in degrees, 0 = north, clockwise; the map yaw is `90° - angle` in radians,
//!   counter-clockwise from +x, wrapped to (-pi, pi];
//! * `speed` is along the heading, so the map-frame velocity is `speed * (cos yaw, sin yaw)`;
//! * boxes sit on the ground: the box centre `z` is the FCD `z` (0 on flat networks) plus
//!   half the height.

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};

use quick_xml::events::Event;
use quick_xml::Reader;

use crate::geom::wrap_angle;
use crate::log::{ActorClass, ActorState};
use crate::sim::net::{open_xml, Attrs, NetError};

/// All actors SUMO reported at one time step.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FcdFrame {
    pub time_s: f64,
    pub actors: Vec<ActorState>,
}

/// The box and class of a SUMO vehicle or person type.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActorType {
    /// length, width, height in metres.
    pub size: [f64; 3],
    pub class: ActorClass,
}

/// Box of persons whose type is unknown (SUMO's default pedestrian is 0.215 m long and
/// 0.478 m wide, which is the body only).
pub const PEDESTRIAN_SIZE: [f64; 3] = [0.5, 0.5, 1.75];
/// SUMO's default passenger car (`DEFAULT_VEHTYPE`): 5 m x 1.8 m x 1.5 m.
pub const DEFAULT_VEHICLE_SIZE: [f64; 3] = [5.0, 1.8, 1.5];
/// SUMO's default bicycle (`DEFAULT_BIKETYPE`) with its rider.
pub const DEFAULT_BICYCLE_SIZE: [f64; 3] = [1.6, 0.65, 1.7];

/// Why an FCD file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FcdError {
    #[error("cannot read FCD file {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("FCD file {path} is not well-formed XML at byte {position}: {message}")]
    Xml { path: PathBuf, position: u64, message: String },
    #[error("FCD file {path} is invalid at byte {position}: {message}")]
    Invalid { path: PathBuf, position: u64, message: String },
    #[error("FCD file {path} is truncated at byte {position} (inside {inside})")]
    Truncated { path: PathBuf, position: u64, inside: String },
}

/// What to keep from an FCD file.
#[derive(Clone, Debug)]
pub struct FcdOptions<'a> {
    /// Keep time steps in `[begin_s, end_s]` (with a microsecond tolerance).
    pub begin_s: f64,
    pub end_s: f64,
    /// The vehicle id of the SDV (gets `is_sdv = true`).
    pub sdv_id: &'a str,
    /// Sizes and classes by SUMO type id; unknown types fall back to SUMO's defaults.
    pub types: &'a BTreeMap<String, ActorType>,
}

/// Reads the time steps of `path` inside the record window.
pub fn read_fcd(path: &Path, opts: &FcdOptions) -> Result<Vec<FcdFrame>, FcdError> {
    let input = open_xml(path).map_err(|e| match e {
        NetError::Io { path, source } => FcdError::Io { path, source },
        other => FcdError::Io { path: path.to_path_buf(), source: std::io::Error::other(other.to_string()) },
    })?;
    read_fcd_from(input, path, opts)
}

/// Reads FCD XML from any buffered reader; `path` only names the input in errors.
pub fn read_fcd_from<R: BufRead>(
    input: R,
    path: &Path,
    opts: &FcdOptions,
) -> Result<Vec<FcdFrame>, FcdError> {
    const EPS: f64 = 1e-6;
    let mut reader = Reader::from_reader(input);
    let mut buf = Vec::new();
    let mut frames = Vec::new();
    let mut current: Option<FcdFrame> = None;
    // Whether the current time step is inside the window.
    let mut keep = false;
    let mut stack: Vec<String> = Vec::new();
    let mut saw_root = false;
    let invalid =
        |position: u64, message: String| FcdError::Invalid { path: path.to_path_buf(), position, message };
    loop {
        buf.clear();
        let pos = reader.buffer_position();
        let ev = reader.read_event_into(&mut buf).map_err(|e| FcdError::Xml {
            path: path.to_path_buf(),
            position: reader.error_position(),
            message: e.to_string(),
        })?;
        let (e, is_empty) = match &ev {
            Event::Start(e) => (e, false),
            Event::Empty(e) => (e, true),
            Event::End(e) => {
                stack.pop();
                if e.name().as_ref() == b"timestep" {
                    if let Some(f) = current.take() {
                        if keep {
                            frames.push(f);
                        }
                    }
                }
                continue;
            }
            Event::Eof => break,
            _ => continue,
        };
        let name = e.name();
        let name = name.as_ref();
        if !is_empty {
            stack.push(String::from_utf8_lossy(name).into_owned());
        }
        match name {
            b"fcd-export" => saw_root = true,
            b"timestep" => {
                let a = Attrs::parse(e).map_err(|m| invalid(pos, m))?;
                let t = a.f64_req("time", "timestep").map_err(|m| invalid(pos, m))?;
                if t > opts.end_s + EPS {
                    // Past the window: nothing more to keep.
                    return Ok(frames);
                }
                keep = t >= opts.begin_s - EPS;
                let frame = FcdFrame { time_s: t, actors: Vec::new() };
                if is_empty {
                    if keep {
                        frames.push(frame);
                    }
                } else {
                    current = Some(frame);
                }
            }
            b"vehicle" | b"person" if keep => {
                let Some(frame) = current.as_mut() else {
                    return Err(invalid(
                        pos,
                        format!("<{}> outside a <timestep>", String::from_utf8_lossy(name)),
                    ));
                };
                let a = Attrs::parse(e).map_err(|m| invalid(pos, m))?;
                let actor = convert(&a, name == b"person", opts).map_err(|m| invalid(pos, m))?;
                frame.actors.push(actor);
            }
            _ => {}
        }
    }
    if !stack.is_empty() || current.is_some() {
        return Err(FcdError::Truncated {
            path: path.to_path_buf(),
            position: reader.buffer_position(),
            inside: stack.last().cloned().unwrap_or_else(|| "timestep".to_string()),
        });
    }
    if !saw_root {
        return Err(invalid(
            reader.buffer_position(),
            "no <fcd-export> element: not an FCD file".to_string(),
        ));
    }
    Ok(frames)
}

/// Turns one `<vehicle>` or `<person>` into an actor state.
fn convert(a: &Attrs, is_person: bool, opts: &FcdOptions) -> Result<ActorState, String> {
    let elem = if is_person { "person" } else { "vehicle" };
    let id = a.req("id", elem)?.to_string();
    let with_id = |m: String| format!("{elem} {id:?}: {m}");
    let x = a.f64_req("x", elem).map_err(with_id)?;
    let y = a.f64_req("y", elem).map_err(with_id)?;
    let z = a.f64_or("z", 0.0, elem).map_err(with_id)?;
    let angle = a.f64_req("angle", elem).map_err(with_id)?;
    let speed = a.f64_or("speed", 0.0, elem).map_err(with_id)?;
    let type_id = a.get("type").unwrap_or("");
    let known = opts.types.get(type_id).copied();
    let (size, class) = if is_person {
        (known.map_or(PEDESTRIAN_SIZE, |t| t.size), ActorClass::Pedestrian)
    } else {
        match known {
            Some(t) => (t.size, t.class),
            None if type_id.contains("BIKE") || type_id.contains("bicycle") => {
                (DEFAULT_BICYCLE_SIZE, ActorClass::Cyclist)
            }
            None => (DEFAULT_VEHICLE_SIZE, ActorClass::Vehicle),
        }
    };
    let yaw = wrap_angle((90.0 - angle).to_radians());
    let (s, c) = yaw.sin_cos();
    // Vehicles: SUMO's position is the front bumper; the centre is half a length back.
    let back = if is_person { 0.0 } else { size[0] / 2.0 };
    Ok(ActorState {
        is_sdv: !is_person && id == opts.sdv_id,
        track_id: id,
        class,
        x: x - back * c,
        y: y - back * s,
        z: z + size[2] / 2.0,
        yaw,
        size,
        velocity: [speed * c, speed * s],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn types() -> BTreeMap<String, ActorType> {
        let mut t = BTreeMap::new();
        t.insert("car".to_string(), ActorType { size: [4.0, 1.8, 1.5], class: ActorClass::Vehicle });
        t
    }

    #[test]
    fn front_bumper_to_centre() {
        let xml = r#"<fcd-export><timestep time="1.00">
            <vehicle id="sdv" x="10.00" y="5.00" angle="0.00" type="car" speed="2.00" pos="1" lane="a_0" slope="0"/>
            <vehicle id="v" x="10.00" y="5.00" angle="90.00" type="car" speed="1.00" pos="1" lane="a_0" slope="0"/>
            <person id="p" x="1.00" y="2.00" angle="180.00" type="DEFAULT_PEDTYPE" speed="1.20" pos="1" edge="a" slope="0"/>
        </timestep></fcd-export>"#;
        let t = types();
        let opts = FcdOptions { begin_s: 0.0, end_s: 2.0, sdv_id: "sdv", types: &t };
        let frames = read_fcd_from(xml.as_bytes(), Path::new("snippet.xml"), &opts).unwrap();
        assert_eq!(frames.len(), 1);
        let a = &frames[0].actors;
        // Heading north: the centre is 2 m south of the front bumper.
        assert!(a[0].is_sdv && (a[0].x - 10.0).abs() < 1e-9 && (a[0].y - 3.0).abs() < 1e-9);
        assert!((a[0].yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        assert!(a[0].velocity[0].abs() < 1e-9 && (a[0].velocity[1] - 2.0).abs() < 1e-9);
        assert!((a[0].z - 0.75).abs() < 1e-9);
        // Heading east.
        assert!(!a[1].is_sdv && (a[1].x - 8.0).abs() < 1e-9 && (a[1].y - 5.0).abs() < 1e-9);
        assert!(a[1].yaw.abs() < 1e-9);
        assert_eq!(a[2].class, ActorClass::Pedestrian);
        assert_eq!(a[2].size, PEDESTRIAN_SIZE);
        assert!((a[2].yaw + std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    }
}
