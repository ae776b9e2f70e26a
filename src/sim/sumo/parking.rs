//! Stopped vehicles: kerb-parked vehicles in road-side parking areas near the SDV's
//! route, delivery vans stopping in the lane ahead of the SDV, and in-lane stops (double
//! parking) for a share of the background traffic.

use std::collections::{BTreeSet, HashMap};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::config::TrafficConfig;
use super::routes::{write_route, write_stop, InLaneStop, RouteProximity, Routed};
use super::stats::NetStats;
use super::{xml_document, BLOCKER_PREFIX, PARKED_PREFIX};
use crate::sim::net::point_at;

/// A kerb-parked vehicle and its road-side parking area (`pa<N>`, vehicle `parked<N>`).
#[derive(Clone, Debug, PartialEq)]
pub(super) struct Parked {
    pub(super) vtype: &'static str,
    pub(super) edge: String,
    pub(super) lane: String,
    /// Index of `lane` in its edge.
    pub(super) lane_index: usize,
    /// The parking area along the lane, metres from its start.
    pub(super) start: f64,
    pub(super) end: f64,
    /// Lateral width of the space.
    pub(super) width: f64,
}

/// Kerb-parked vehicles: one road-side parkingArea per vehicle on the kerb lane, the
/// space on the parking strip (generated networks) or just outside the road (networks
/// whose rightmost lane is a traffic lane). Slots are 6.5 m along every kerb lane of 25 m
/// or more (8 m clear of its start and 10 m of its end); a share `parked_fraction` of
/// those within `parking_radius_m` of `route` are taken.
pub(super) fn parked_vehicles(stats: &NetStats, route: &[String], cfg: &TrafficConfig) -> Vec<Parked> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.sub_seed("parking"));
    let near = RouteProximity::new(stats, route, 50.0);
    let types = [("compact", 4.1), ("car", 4.7), ("suv", 4.85), ("van", 5.9)];
    let weights = [0.3, 0.35, 0.25, 0.1];
    let mut out = Vec::new();
    const SLOT: f64 = 6.5;
    for e in &stats.edges {
        let (Some(k), Some(width)) = (e.kerb_lane, e.parking_width) else { continue };
        let lane_len = e.lane_lengths[k];
        if lane_len < 25.0 || cfg.parked_fraction <= 0.0 {
            continue;
        }
        let mut s = 8.0;
        while s + SLOT <= lane_len - 10.0 {
            let here = point_at(&e.shape, s + SLOT / 2.0);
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
                out.push(Parked {
                    vtype: t.0,
                    edge: e.id.clone(),
                    lane: e.lane_ids[k].clone(),
                    lane_index: k,
                    start,
                    end,
                    width,
                });
            }
            s += SLOT;
        }
    }
    out
}

/// The parking areas (`parking.add.xml`) and the parked vehicles (`parked.rou.xml`).
pub(super) fn parking_xml(parked: &[Parked]) -> (String, String) {
    let add = xml_document(|w| {
        w.create_element("additional").write_inner_content(|w| {
            for (n, p) in parked.iter().enumerate() {
                let (id, start, end) = (format!("pa{n}"), format!("{:.2}", p.start), format!("{:.2}", p.end));
                let (width, length) = (format!("{:.2}", p.width), format!("{:.2}", p.end - p.start));
                w.create_element("parkingArea")
                    .with_attributes([
                        ("id", id.as_str()),
                        ("lane", p.lane.as_str()),
                        ("startPos", start.as_str()),
                        ("endPos", end.as_str()),
                        ("roadsideCapacity", "1"),
                        ("width", width.as_str()),
                        ("length", length.as_str()),
                    ])
                    .write_empty()?;
            }
            Ok(())
        })?;
        Ok(())
    });
    let rou = xml_document(|w| {
        w.create_element("routes").write_inner_content(|w| {
            for (n, p) in parked.iter().enumerate() {
                let (id, lane) = (format!("{PARKED_PREFIX}{n}"), p.lane_index.to_string());
                w.create_element("vehicle")
                    .with_attributes([
                        ("id", id.as_str()),
                        ("type", p.vtype),
                        ("depart", "0.00"),
                        ("departLane", lane.as_str()),
                        ("departPos", "stop"),
                        ("departSpeed", "0"),
                    ])
                    .write_inner_content(|w| {
                        write_route(w, std::slice::from_ref(&p.edge))?;
                        let pa = format!("pa{n}");
                        w.create_element("stop")
                            .with_attributes([
                                ("parkingArea", pa.as_str()),
                                ("parking", "true"),
                                ("duration", "1000000"),
                            ])
                            .write_empty()?;
                        Ok(())
                    })?;
            }
            Ok(())
        })?;
        Ok(())
    });
    (add, rou)
}

/// A delivery van standing in the SDV's way (`blocker<N>`).
#[derive(Clone, Debug, PartialEq)]
pub(super) struct Blocker {
    /// `N` of its id.
    pub(super) number: usize,
    pub(super) depart: f64,
    /// Index of the stop lane in its edge.
    pub(super) lane_index: usize,
    /// The edge it stands on and (up to) the two the SDV's route takes next.
    pub(super) edges: Vec<String>,
    pub(super) stop: InLaneStop,
}

/// Delivery vans stopping in the lane ahead of the SDV while it is recorded: each is
/// placed mid-block in the kerb lane of a multi-lane edge the SDV should reach during the
/// recording (so that the SDV and others change lanes around it), inserted standing a
/// few seconds before the SDV is expected there, and leaves after 20-40 s. Routes without
/// such an edge get no blocker. Numbered from `first_id`.
pub(super) fn blockers(
    stats: &NetStats,
    route: &[String],
    cfg: &TrafficConfig,
    depart: f64,
    first_id: usize,
) -> Vec<Blocker> {
    let salt = if first_id == 0 { "blockers".to_string() } else { format!("blockers{first_id}") };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.sub_seed(&salt));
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
    let mut out = Vec::new();
    for (_, i, k, start) in options.into_iter().take(cfg.sdv_blockers as usize) {
        let info = &stats.edges[k];
        let lane = info.kerb_lane.expect("filtered");
        let len = info.lane_lengths[lane];
        let end_pos = len * rng.gen_range(0.35..0.7);
        let duration = rng.gen_range(20.0..40.0);
        let expected = depart + (start + end_pos) / v;
        let dep = (expected - rng.gen_range(8.0..20.0)).clamp(0.0, cfg.warmup_s + cfg.record_s * 0.5);
        out.push(Blocker {
            number: first_id + out.len(),
            depart: dep,
            lane_index: lane,
            edges: route[i..(i + 3).min(route.len())].to_vec(),
            stop: InLaneStop { lane: info.lane_ids[lane].clone(), end_pos, duration },
        });
    }
    out
}

/// The blockers' route file (`blockers.rou.xml`).
pub(super) fn blockers_xml(blockers: &[Blocker]) -> String {
    xml_document(|w| {
        w.create_element("routes").write_inner_content(|w| {
            for b in blockers {
                let (id, depart) = (format!("{BLOCKER_PREFIX}{}", b.number), format!("{:.2}", b.depart));
                let lane = b.lane_index.to_string();
                w.create_element("vehicle")
                    .with_attributes([
                        ("id", id.as_str()),
                        ("type", "van"),
                        ("depart", depart.as_str()),
                        ("departLane", lane.as_str()),
                        ("departPos", "stop"),
                        ("departSpeed", "0"),
                    ])
                    .write_inner_content(|w| {
                        write_route(w, &b.edges)?;
                        write_stop(w, &b.stop)
                    })?;
            }
            Ok(())
        })?;
        Ok(())
    })
}

/// In-lane stops (double parking) for a share of the background vehicles.
pub(super) fn double_parking(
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
