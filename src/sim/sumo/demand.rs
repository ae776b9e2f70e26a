//! Demand: the vehicle and person types (`vtypes.add.xml`, and the sizes and classes
//! the FCD reader gives actors), randomTrips.py runs, the departure period that fills the
//! network to a target density, and keeping the pedestrians that can reach the SDV.

use std::collections::BTreeMap;
use std::path::Path;

use quick_xml::events::Event;
use quick_xml::Reader;

use super::config::TrafficConfig;
use super::tools::{run, SumoTools};
use super::{io_err, write_file, xml_document, Result, SumoError};
use crate::log::ActorClass;
use crate::sim::fcd::{ActorType, DEFAULT_BICYCLE_SIZE, PEDESTRIAN_SIZE};
use crate::sim::net::Attrs;

struct VTypeDef {
    id: &'static str,
    vclass: &'static str,
    /// length, width, height.
    size: [f64; 3],
    /// Share in the background traffic distribution (0 = not part of it).
    probability: f64,
    class: ActorClass,
    /// Driving behaviour (SUMO vType attributes).
    behaviour: &'static [(&'static str, &'static str)],
}

/// Lane-change behaviour of cars: eager to overtake (lcSpeedGain), keep right after
/// overtaking (lcKeepRight), assertive into gaps; imperfect drivers (sigma) that brake.
const CAR_BEHAVIOUR: &[(&str, &str)] = &[
    ("accel", "2.6"),
    ("decel", "4.5"),
    ("sigma", "0.5"),
    ("tau", "1.0"),
    ("minGap", "2.5"),
    ("speedFactor", "normc(1.0,0.1,0.7,1.3)"),
    ("lcStrategic", "1.0"),
    ("lcSpeedGain", "1.5"),
    ("lcKeepRight", "1.0"),
    ("lcCooperative", "0.9"),
    ("lcAssertive", "1.3"),
    ("lcImpatience", "0.5"),
];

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
            behaviour: &[
                ("accel", "2.0"),
                ("decel", "4.0"),
                ("sigma", "0.5"),
                ("minGap", "2.5"),
                ("maxSpeed", "33"),
                ("speedFactor", "normc(0.95,0.1,0.7,1.2)"),
                ("lcSpeedGain", "1.0"),
                ("lcKeepRight", "1.0"),
            ],
        },
        VTypeDef {
            id: "truck",
            vclass: "truck",
            size: [9.5, 2.5, 3.4],
            probability: 0.07,
            class: ActorClass::Vehicle,
            behaviour: &[
                ("accel", "1.3"),
                ("decel", "4.0"),
                ("sigma", "0.5"),
                ("minGap", "3.0"),
                ("maxSpeed", "25"),
                ("speedFactor", "normc(0.9,0.05,0.7,1.1)"),
                ("lcSpeedGain", "0.5"),
                ("lcKeepRight", "1.5"),
            ],
        },
        VTypeDef {
            id: "bus",
            vclass: "bus",
            size: [12.0, 2.55, 3.2],
            probability: 0.06,
            class: ActorClass::Vehicle,
            behaviour: &[
                ("accel", "1.2"),
                ("decel", "4.0"),
                ("sigma", "0.4"),
                ("minGap", "3.0"),
                ("maxSpeed", "22"),
                ("speedFactor", "normc(0.9,0.05,0.7,1.1)"),
                ("lcSpeedGain", "0.3"),
                ("lcKeepRight", "1.5"),
            ],
        },
        VTypeDef {
            id: "bike",
            vclass: "bicycle",
            size: [1.8, 0.65, 1.7],
            probability: 0.0,
            class: ActorClass::Cyclist,
            behaviour: &[
                ("accel", "1.2"),
                ("decel", "3.0"),
                ("sigma", "0.5"),
                ("minGap", "1.0"),
                ("maxSpeed", "7"),
                ("speedFactor", "normc(0.8,0.15,0.5,1.2)"),
            ],
        },
        VTypeDef {
            id: "ped",
            vclass: "pedestrian",
            size: PEDESTRIAN_SIZE,
            probability: 0.0,
            class: ActorClass::Pedestrian,
            behaviour: &[("speedFactor", "normc(1.0,0.15,0.6,1.4)")],
        },
    ]
}

/// The SDV: a mid-size electric robotaxi, smooth (low sigma) and keeping larger gaps.
pub(super) const SDV_TYPE: &str = "sdv_car";
const SDV_SIZE: [f64; 3] = [4.7, 1.9, 1.6];
/// The SDV's vType attributes before `maxSpeed` (from the config) and after it.
const SDV_BEHAVIOUR: &[(&str, &str)] =
    &[("accel", "2.0"), ("decel", "4.0"), ("sigma", "0.1"), ("tau", "1.3"), ("minGap", "2.5")];
const SDV_LOOK: &[(&str, &str)] = &[
    ("speedFactor", "1.0"),
    ("lcStrategic", "1.0"),
    ("lcSpeedGain", "1.2"),
    ("lcKeepRight", "1.0"),
    ("lcCooperative", "1.0"),
    ("color", "1,0,0"),
];

pub(super) fn vehicle_types() -> BTreeMap<String, ActorType> {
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

pub(super) fn vtypes_xml(cfg: &TrafficConfig) -> String {
    let defs = vtype_defs();
    let dims = |size: [f64; 3]| size.map(|v| v.to_string());
    xml_document(|w| {
        w.create_element("additional").write_inner_content(|w| {
            w.create_element("vTypeDistribution").with_attribute(("id", "traffic")).write_inner_content(
                |w| {
                    for d in defs.iter().filter(|d| d.probability > 0.0) {
                        let [l, wd, h] = dims(d.size);
                        let p = d.probability.to_string();
                        w.create_element("vType")
                            .with_attributes([
                                ("id", d.id),
                                ("vClass", d.vclass),
                                ("length", l.as_str()),
                                ("width", wd.as_str()),
                                ("height", h.as_str()),
                                ("probability", p.as_str()),
                            ])
                            .with_attributes(d.behaviour.iter().copied())
                            .write_empty()?;
                    }
                    Ok(())
                },
            )?;
            for d in defs.iter().filter(|d| d.probability == 0.0) {
                let [l, wd, h] = dims(d.size);
                w.create_element("vType")
                    .with_attributes([
                        ("id", d.id),
                        ("vClass", d.vclass),
                        ("length", l.as_str()),
                        ("width", wd.as_str()),
                        ("height", h.as_str()),
                    ])
                    .with_attributes(d.behaviour.iter().copied())
                    .write_empty()?;
            }
            let [l, wd, h] = dims(SDV_SIZE);
            let max_speed = format!("{:.2}", cfg.sdv_max_speed);
            w.create_element("vType")
                .with_attributes([
                    ("id", SDV_TYPE),
                    ("vClass", "passenger"),
                    ("length", l.as_str()),
                    ("width", wd.as_str()),
                    ("height", h.as_str()),
                ])
                .with_attributes(SDV_BEHAVIOUR.iter().copied())
                .with_attribute(("maxSpeed", max_speed.as_str()))
                .with_attributes(SDV_LOOK.iter().copied())
                .write_empty()?;
            Ok(())
        })?;
        Ok(())
    })
}

pub(super) fn fmt_s(v: f64) -> String {
    format!("{v:.2}")
}

/// Runs randomTrips.py (routing with duarouter when `route_file` is given).
#[allow(clippy::too_many_arguments)]
pub(super) fn random_trips(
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

/// Vehicles per second for a target density, given how long traffic has had to build up.
pub(super) fn departure_period(density_per_km: f64, lane_km: f64, fill_s: f64) -> Option<f64> {
    let target = density_per_km * lane_km;
    if target <= 0.0 || fill_s <= 0.0 {
        return None;
    }
    Some((fill_s / target).max(0.01))
}

/// Copies the `<person>`s of a randomTrips person file for which `keep(first edge,
/// departure time)` holds.
pub(super) fn filter_persons(src: &Path, dst: &Path, keep: impl Fn(&str, f64) -> bool) -> Result<()> {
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

#[cfg(test)]
mod tests {
    use super::super::testing::{attr, elements};
    use super::*;

    #[test]
    fn departure_periods_fill_the_lanes_in_time() {
        // 12 vehicles/km on 5 km of lanes = 60 vehicles over 60 s: one a second.
        assert_eq!(departure_period(12.0, 5.0, 60.0), Some(1.0));
        assert_eq!(departure_period(30.0, 2.0, 30.0), Some(0.5));
        // Never faster than 100 a second; nothing to fill, no traffic.
        assert_eq!(departure_period(1000.0, 100.0, 10.0), Some(0.01));
        assert_eq!(departure_period(0.0, 5.0, 60.0), None);
        assert_eq!(departure_period(12.0, 0.0, 60.0), None);
        assert_eq!(departure_period(12.0, 5.0, 0.0), None);
        assert_eq!(fmt_s(1.0 / 3.0), "0.33");
    }

    #[test]
    fn vtypes_file_matches_the_types_actors_get() {
        let cfg = TrafficConfig { sdv_max_speed: 12.345, ..TrafficConfig::default() };
        let els = elements(&vtypes_xml(&cfg));
        assert_eq!(els[0].0, "additional");
        assert_eq!((els[1].0.as_str(), attr(&els[1].1, "id")), ("vTypeDistribution", Some("traffic")));
        let vtypes: Vec<&Vec<(String, String)>> =
            els.iter().filter(|e| e.0 == "vType").map(|e| &e.1).collect();
        let known = vehicle_types();
        let mut probability = 0.0_f64;
        for a in &vtypes {
            let id = attr(a, "id").unwrap();
            let t = &known[id];
            let size: Vec<f64> =
                ["length", "width", "height"].map(|k| attr(a, k).unwrap().parse().unwrap()).into();
            assert_eq!(size, t.size, "{id}");
            probability += attr(a, "probability").map_or(0.0, |p| p.parse().unwrap());
        }
        assert!((probability - 1.0).abs() < 1e-9, "{probability}");
        let sdv = vtypes.iter().find(|a| attr(a, "id") == Some(SDV_TYPE)).unwrap();
        assert_eq!(
            (attr(sdv, "maxSpeed"), attr(sdv, "sigma"), attr(sdv, "color")),
            (Some("12.35"), Some("0.1"), Some("1,0,0"))
        );
        let bike = vtypes.iter().find(|a| attr(a, "id") == Some("bike")).unwrap();
        assert_eq!((attr(bike, "vClass"), attr(bike, "probability")), (Some("bicycle"), None));
        assert_eq!(known["bike"].class, ActorClass::Cyclist);
        // SUMO's own defaults are known too.
        for t in ["DEFAULT_VEHTYPE", "DEFAULT_PEDTYPE", "DEFAULT_BIKETYPE"] {
            assert!(known.contains_key(t), "{t}");
        }
    }

    #[test]
    fn persons_are_kept_by_first_edge_and_departure() {
        let dir = tempfile::tempdir().unwrap();
        let (src, dst) = (dir.path().join("all.rou.xml"), dir.path().join("kept.rou.xml"));
        let persons = r#"<routes>
    <person id="ped0" depart="1.00">
        <walk from="near" to="x"/>
    </person>
    <person id="ped1" depart="2.00">
        <walk edges="far y"/>
    </person>
    <person id="ped2" depart="90.00">
        <walk from="near" to="y"/>
    </person>
</routes>
"#;
        std::fs::write(&src, persons).unwrap();
        filter_persons(&src, &dst, |edge, t| edge == "near" && t < 50.0).unwrap();
        let els = elements(&std::fs::read_to_string(&dst).unwrap());
        let ids: Vec<&str> =
            els.iter().filter(|e| e.0 == "person").filter_map(|e| attr(&e.1, "id")).collect();
        assert_eq!(ids, ["ped0"]);
        assert_eq!(els.iter().filter(|e| e.0 == "walk").count(), 1);
        std::fs::write(&src, "<routes><person id='p'></walk></routes>").unwrap();
        filter_persons(&src, &dst, |_, _| true).unwrap_err();
    }
}
