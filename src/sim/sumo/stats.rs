//! What a run needs to know about the network ([`NetStats`]): per normal edge its length,
//! speed, kerb lane and kerb parking, and the network's vehicle-lane and sidewalk
//! kilometres, diagonal and mean speed, which size the demand.

use std::collections::HashMap;

use crate::geom::Point;
use crate::sim::net::{LaneKind, SumoNet};

/// What a run needs to know about one normal edge.
pub(super) struct EdgeInfo {
    pub(super) id: String,
    pub(super) from: String,
    pub(super) to: String,
    pub(super) length: f64,
    /// The highest lane speed limit.
    pub(super) speed: f64,
    /// Index (into `lanes`) of the rightmost general-traffic lane.
    pub(super) kerb_lane: Option<usize>,
    /// Kerb parking beside the kerb lane: (lateral width of the space).
    pub(super) parking_width: Option<f64>,
    pub(super) urban: bool,
    pub(super) lane_ids: Vec<String>,
    pub(super) lane_lengths: Vec<f64>,
    /// Ids of the general-traffic lanes.
    pub(super) vehicle_lanes: Vec<String>,
    /// Shape of the kerb lane, for distances.
    pub(super) shape: Vec<Point>,
}

pub(super) struct NetStats {
    pub(super) edges: Vec<EdgeInfo>,
    pub(super) by_id: HashMap<String, usize>,
    /// Lanes passenger cars may use (the background traffic and the SDV), km.
    pub(super) vehicle_lane_km: f64,
    pub(super) sidewalk_km: f64,
    pub(super) diagonal: f64,
    pub(super) mean_speed: f64,
}

pub(super) fn net_stats(net: &SumoNet) -> NetStats {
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

#[cfg(test)]
mod tests {
    use super::super::testing::{edge, street};
    use super::*;

    #[test]
    fn edges_know_their_kerb_lane_and_kerb_parking() {
        let s = street();
        assert_eq!(s.edges.len(), 7);
        let ab = &s.edges[s.by_id["ab"]];
        // Sidewalk, parking strip, two traffic lanes: the kerb lane is index 2 and the
        // strip beside it is the parking space.
        assert_eq!((ab.kerb_lane, ab.parking_width), (Some(2), Some(2.3)));
        assert_eq!(ab.vehicle_lanes, ["ab_2", "ab_3"]);
        assert!(ab.urban && (ab.length - 200.0).abs() < 1e-9);
        // Sidewalk then the traffic lane: no parking beside it.
        let de = &s.edges[s.by_id["de"]];
        assert_eq!((de.kerb_lane, de.parking_width), (Some(1), None));
        // Lanes of passenger cars and sidewalks size the demand.
        assert!((s.vehicle_lane_km - 2.5).abs() < 1e-9, "{}", s.vehicle_lane_km);
        assert!((s.sidewalk_km - 1.3).abs() < 1e-9, "{}", s.sidewalk_km);
        assert!((s.mean_speed - 13.89).abs() < 1e-9);
        assert!((s.diagonal - 600f64.hypot(20.0)).abs() < 1e-9);
    }

    #[test]
    fn fast_roads_and_bare_kerbs() {
        let mut fast = edge("m", "x", "y", (0.0, 100.0), 0.0, &[None, None]);
        fast.lanes.iter_mut().for_each(|l| l.speed = 27.8);
        let bus = edge("b", "y", "x", (100.0, 0.0), 10.0, &[Some("bus"), None]);
        let s = net_stats(&SumoNet {
            edges: vec![fast, bus],
            conv_boundary: Some([0.0, 0.0, 30.0, 40.0]),
            ..SumoNet::default()
        });
        // A 100 km/h road is not urban: no kerb parking even at a bare kerb.
        let m = &s.edges[s.by_id["m"]];
        assert_eq!((m.kerb_lane, m.parking_width, m.urban), (Some(0), None, false));
        // A bus lane at the kerb: the kerb lane is the first general lane, nobody parks.
        let b = &s.edges[s.by_id["b"]];
        assert_eq!((b.kerb_lane, b.parking_width), (Some(1), None));
        // The bus lane carries none of the passenger demand; the boundary gives the diagonal.
        assert!((s.vehicle_lane_km - 0.3).abs() < 1e-9, "{}", s.vehicle_lane_km);
        assert_eq!(s.diagonal, 50.0);
        assert!((s.mean_speed - (27.8 * 200.0 + 13.89 * 100.0) / 300.0).abs() < 1e-9);
    }
}
