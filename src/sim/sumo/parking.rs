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

#[cfg(test)]
mod tests {
    use super::super::testing::{attr, elements, route, street};
    use super::*;

    fn cfg(f: impl FnOnce(&mut TrafficConfig)) -> TrafficConfig {
        let mut c = TrafficConfig { seed: 3, ..TrafficConfig::default() };
        f(&mut c);
        c
    }

    #[test]
    fn every_free_slot_near_the_route_is_taken_at_fraction_one() {
        let s = street();
        let all = cfg(|c| (c.parked_fraction, c.parking_radius_m) = (1.0, 1e4));
        let parked = parked_vehicles(&s, &route(&["ab"]), &all);
        // Six 200 m kerbs with a parking strip (the spur has none): slots of 6.5 m from
        // 8 m to 10 m before the end, (200 - 18) / 6.5 = 28 each.
        assert_eq!(parked.len(), 6 * 28);
        for p in &parked {
            assert_eq!((p.lane_index, p.width), (2, 2.3));
            assert_eq!(p.lane, format!("{}_2", p.edge));
            assert!(p.start >= 8.0 && p.end <= 190.0 && p.end > p.start, "{p:?}");
            // A slot is 6.5 m: every vehicle fits with its margin, none beyond the slot.
            assert!(p.end - p.start <= 6.5 && p.end - p.start >= 4.5 - 1e-9, "{p:?}");
            assert!(["compact", "car", "suv", "van"].contains(&p.vtype));
        }
        // Deterministic for a seed.
        assert_eq!(parked, parked_vehicles(&s, &route(&["ab"]), &all));
        // Only near the route; none at fraction zero.
        let near = parked_vehicles(
            &s,
            &route(&["ab"]),
            &cfg(|c| (c.parked_fraction, c.parking_radius_m) = (1.0, 30.0)),
        );
        // All of ab's and ba's slots; on the next blocks only those within 30 m of the
        // route's end at x = 200 (bc starts there, cb ends there), none further.
        let on = |e: &str| near.iter().filter(|p| p.edge == e).collect::<Vec<_>>();
        assert_eq!((on("ab").len(), on("ba").len()), (28, 28));
        assert!(!on("bc").is_empty() && on("bc").iter().all(|p| p.start < 30.0), "{near:?}");
        assert!(!on("cb").is_empty() && on("cb").iter().all(|p| p.end > 200.0 - 30.0 - 6.5), "{near:?}");
        assert_eq!(on("bc").len() + on("cb").len() + 56, near.len());
        assert!(parked_vehicles(&s, &route(&["ab"]), &cfg(|c| c.parked_fraction = 0.0)).is_empty());
        let half = parked_vehicles(
            &s,
            &route(&["ab"]),
            &cfg(|c| (c.parked_fraction, c.parking_radius_m) = (0.5, 1e4)),
        );
        assert!((50..118).contains(&half.len()), "{}", half.len());
    }

    #[test]
    fn parking_files_pair_areas_and_vehicles() {
        let s = street();
        let parked = parked_vehicles(
            &s,
            &route(&["ab"]),
            &cfg(|c| (c.parked_fraction, c.parking_radius_m) = (1.0, 30.0)),
        );
        let (add, rou) = parking_xml(&parked);
        let areas: Vec<_> = elements(&add).into_iter().filter(|e| e.0 == "parkingArea").collect();
        let vehicles: Vec<_> = elements(&rou).into_iter().filter(|e| e.0 == "vehicle").collect();
        let stops: Vec<_> = elements(&rou).into_iter().filter(|e| e.0 == "stop").collect();
        assert_eq!((areas.len(), vehicles.len(), stops.len()), (parked.len(), parked.len(), parked.len()));
        for (n, ((a, v), st)) in areas.iter().zip(&vehicles).zip(&stops).enumerate() {
            assert_eq!(attr(&a.1, "id"), Some(format!("pa{n}").as_str()));
            assert_eq!(attr(&st.1, "parkingArea"), attr(&a.1, "id"));
            assert_eq!(attr(&v.1, "id"), Some(format!("{PARKED_PREFIX}{n}").as_str()));
            assert_eq!(
                (attr(&v.1, "departLane"), attr(&a.1, "lane")),
                (Some("2"), Some(parked[n].lane.as_str()))
            );
        }
    }

    #[test]
    fn blockers_stand_on_multi_lane_edges_ahead_of_the_sdv() {
        let s = street();
        let r = route(&["ab", "bc", "cd", "de"]);
        // The SDV departs at 45 s and is recorded from 60 s to 120 s, at about 7 m/s from
        // 134 m to 550 m along its route: the middle edges bc and cd are the candidates
        // (not the first, not the last, multi-lane and urban).
        let c = cfg(|c| (c.sdv_blockers, c.record_s) = (5, 60.0));
        let vans = blockers(&s, &r, &c, 45.0, 4);
        assert_eq!(vans.len(), 2, "{vans:?}");
        let mut on: Vec<&str> = vans.iter().map(|b| b.edges[0].as_str()).collect();
        on.sort();
        assert_eq!(on, ["bc", "cd"]);
        for (i, b) in vans.iter().enumerate() {
            assert_eq!(b.number, 4 + i);
            assert_eq!((b.lane_index, b.stop.lane.as_str()), (2, format!("{}_2", b.edges[0]).as_str()));
            assert!((70.0..140.0).contains(&b.stop.end_pos), "{b:?}");
            assert!((20.0..40.0).contains(&b.stop.duration), "{b:?}");
            assert!(b.depart >= 0.0 && b.depart <= c.warmup_s + c.record_s * 0.5, "{b:?}");
            let i = r.iter().position(|e| *e == b.edges[0]).unwrap();
            assert_eq!(b.edges, r[i..(i + 3).min(r.len())]);
        }
        assert_eq!(blockers(&s, &r, &cfg(|c| (c.sdv_blockers, c.record_s) = (1, 60.0)), 45.0, 0).len(), 1);
        // A 25 s recording ends at about 307 m: cd (from 400 m) is out of reach.
        let short = blockers(&s, &r, &cfg(|c| c.sdv_blockers = 5), 45.0, 0);
        assert_eq!(short.iter().map(|b| b.edges[0].as_str()).collect::<Vec<_>>(), ["bc"]);
        assert!(blockers(&s, &r, &cfg(|c| c.sdv_blockers = 0), 45.0, 0).is_empty());
        // A two-edge route has no middle edge.
        assert!(blockers(&s, &route(&["ab", "bc"]), &c, 45.0, 0).is_empty());
        let els = elements(&blockers_xml(&vans));
        assert_eq!(attr(&els[1].1, "id"), Some("blocker4"));
        assert_eq!(attr(&els[1].1, "type"), Some("van"));
        assert_eq!(els.iter().filter(|e| e.0 == "stop").count(), 2);
    }

    #[test]
    fn double_parking_picks_middle_edges_not_avoided() {
        let s = street();
        let v =
            |id: &str, edges: &[&str]| Routed { attrs: vec![("id".into(), id.into())], edges: route(edges) };
        let vehicles = [
            v("veh0", &["ab", "bc", "cd"]),
            v("veh1", &["ab", "cd"]),
            v("veh2", &["ba", "de", "cd"]),
            v("veh3", &["dc", "cb", "ba"]),
        ];
        let avoid: BTreeSet<String> = ["cb".to_string()].into();
        let stops = double_parking(&s, &vehicles, &cfg(|c| c.double_parking_rate = 1.0), &avoid);
        // veh1 has no middle edge, veh3's is avoided; veh2 stops on the 100 m spur.
        let mut ids: Vec<&str> = stops.keys().map(String::as_str).collect();
        ids.sort();
        assert_eq!(ids, ["veh0", "veh2"]);
        let st = &stops["veh0"];
        assert_eq!(st.lane, "bc_2");
        assert!((20.0..=20.0 + 165.0).contains(&st.end_pos) && (10.0..40.0).contains(&st.duration), "{st:?}");
        assert_eq!(stops["veh2"].lane, "de_1");
        assert!(double_parking(&s, &vehicles, &cfg(|c| c.double_parking_rate = 0.0), &avoid).is_empty());
    }
}
