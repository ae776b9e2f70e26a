//! Network -> [`HdMap`]: lane segments (boundaries, neighbours, marks, successors
//! through internal lanes, turn directions), intersections, traffic lights, stop lines,
//! crossings, sidewalks, drivable areas and the buildings, with the [`NetIndex`] of which
//! SUMO element became which map element.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use super::buildings::generate_buildings;
use super::geometry::{dedup_points, offset_polyline, strip_closing_point};
use super::model::{EdgeFunction, LaneKind, SumoEdge, SumoLane, SumoNet};
use super::parse::{read_net, read_poly_buildings, PolyBuilding};
use super::NetError;
use crate::geom::Point;
use crate::log::map::{
    Building, DrivableArea, HdMap, Id, Intersection, LaneSegment, MarkType, PedestrianCrossing, Sidewalk,
    StopLine, TrafficLight, TurnDirection,
};

/// Ids of the map elements made from each SUMO element, for debugging and tests.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NetIndex {
    /// SUMO lane id -> lane segment id.
    pub lanes: BTreeMap<String, Id>,
    /// SUMO junction id -> intersection id (junctions where three or more roads meet).
    pub intersections: BTreeMap<String, Id>,
    /// SUMO crossing edge id -> pedestrian crossing id.
    pub crossings: BTreeMap<String, Id>,
    /// SUMO sidewalk lane id or walking-area edge id -> sidewalk id.
    pub sidewalks: BTreeMap<String, Id>,
    /// SUMO normal edge id -> drivable area id of the edge's roadway.
    pub edge_areas: BTreeMap<String, Id>,
    /// SUMO junction id -> drivable area id of the junction.
    pub junction_areas: BTreeMap<String, Id>,
    /// The network's `netOffset` (network = projected + offset).
    pub net_offset: [f64; 2],
    /// Whether the buildings were generated rather than read from a polygon file.
    pub generated_buildings: bool,
}

/// Loads a SUMO network (and optionally its polygon file) as an HD map in network
/// coordinates, which are also the coordinates of SUMO's FCD output.
pub fn load_network(net_file: &Path, poly_file: Option<&Path>) -> Result<(HdMap, NetIndex), NetError> {
    let net = read_net(net_file)?;
    let poly = match poly_file {
        Some(p) => read_poly_buildings(p, net.net_offset)?,
        None => Vec::new(),
    };
    let source = net_file.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let (map, index) = build_map(&net, &poly, source);
    map.validate().map_err(|source| NetError::Map { path: net_file.to_path_buf(), source })?;
    Ok((map, index))
}

/// The junction an internal edge `:J_3` belongs to.
fn internal_edge_junction(edge_id: &str) -> Option<&str> {
    edge_id.strip_prefix(':')?.rsplit_once('_').map(|(j, _)| j)
}

fn turn_direction(dir: &str) -> TurnDirection {
    match dir {
        "l" | "L" => TurnDirection::Left,
        "r" | "R" => TurnDirection::Right,
        "t" | "T" => TurnDirection::Uturn,
        _ => TurnDirection::Straight,
    }
}

/// Builds the map from a parsed network and building outlines (generating footprints
/// when `buildings` is empty). Does not validate.
pub fn build_map(net: &SumoNet, buildings: &[PolyBuilding], source: String) -> (HdMap, NetIndex) {
    let mut map = HdMap::new(source);
    let mut index = NetIndex { net_offset: net.net_offset, ..NetIndex::default() };
    let mut next_id: Id = 1;
    let mut new_id = || {
        let id = next_id;
        next_id += 1;
        id
    };

    let road_edge = |e: &SumoEdge| {
        e.function == EdgeFunction::Normal
            && e.lanes.iter().any(|l| matches!(l.kind(), LaneKind::Vehicle | LaneKind::Bus))
    };

    // --- Intersections: junctions where three or more roads meet.
    let mut neighbours: HashMap<&str, BTreeSet<&str>> = HashMap::new();
    for e in net.edges.iter().filter(|e| road_edge(e)) {
        if e.from != e.to && !e.from.is_empty() && !e.to.is_empty() {
            neighbours.entry(e.to.as_str()).or_default().insert(e.from.as_str());
            neighbours.entry(e.from.as_str()).or_default().insert(e.to.as_str());
        }
    }
    let junction_of_lane: HashMap<&str, &str> = net
        .junctions
        .iter()
        .flat_map(|j| j.int_lanes.iter().map(move |l| (l.as_str(), j.id.as_str())))
        .collect();
    for j in &net.junctions {
        if matches!(j.junction_type.as_str(), "internal" | "dead_end") {
            continue;
        }
        let arms = neighbours.get(j.id.as_str()).map_or(0, |s| s.len());
        if arms < 3 {
            continue;
        }
        let mut polygon = strip_closing_point(j.shape.clone());
        if polygon.len() < 3 {
            let r = 5.0;
            polygon = vec![
                Point::new(j.x - r, j.y - r),
                Point::new(j.x + r, j.y - r),
                Point::new(j.x + r, j.y + r),
                Point::new(j.x - r, j.y + r),
            ];
        }
        let id = new_id();
        index.intersections.insert(j.id.clone(), id);
        map.intersections.insert(
            id,
            Intersection {
                id,
                polygon,
                arm_count: arms as u32,
                has_traffic_light: j.junction_type.starts_with("traffic_light"),
                lane_segment_ids: Vec::new(),
            },
        );
    }

    // --- Lane segments.
    // Opposite-direction edges, for the centre-line mark.
    let pairs: BTreeSet<(&str, &str)> =
        net.normal_edges().map(|e| (e.from.as_str(), e.to.as_str())).collect();
    // Turn direction of each internal lane, from the connection that enters or leaves it.
    let mut internal_dir: HashMap<String, TurnDirection> = HashMap::new();
    for c in &net.connections {
        if let Some(v) = &c.via {
            internal_dir.entry(v.clone()).or_insert(turn_direction(&c.dir));
        }
        if c.from.starts_with(':') {
            internal_dir.entry(c.from_lane_id()).or_insert(turn_direction(&c.dir));
        }
    }
    struct Pending {
        edge_function: EdgeFunction,
        has_opposite: bool,
    }
    let mut pending: Vec<(Id, Pending)> = Vec::new();
    for e in &net.edges {
        if !matches!(e.function, EdgeFunction::Normal | EdgeFunction::Internal) {
            continue;
        }
        let has_opposite = pairs.contains(&(e.to.as_str(), e.from.as_str()));
        for l in &e.lanes {
            let Some(lane_type) = l.kind().lane_type() else { continue };
            let centerline = dedup_points(&l.shape);
            if centerline.len() < 2 {
                continue;
            }
            let half = l.width / 2.0;
            let (is_intersection, intersection_id, turn) = if e.function == EdgeFunction::Internal {
                let junction = junction_of_lane.get(l.id.as_str()).copied().or(internal_edge_junction(&e.id));
                let ix = junction.and_then(|j| index.intersections.get(j).copied());
                let turn = internal_dir.get(&l.id).copied().unwrap_or(TurnDirection::Straight);
                (ix.is_some(), ix, turn)
            } else {
                (false, None, TurnDirection::Straight)
            };
            let id = new_id();
            index.lanes.insert(l.id.clone(), id);
            map.lane_segments.insert(
                id,
                LaneSegment {
                    id,
                    is_intersection,
                    lane_type,
                    left_lane_boundary: offset_polyline(&centerline, half),
                    right_lane_boundary: offset_polyline(&centerline, -half),
                    centerline,
                    left_lane_mark_type: MarkType::None,
                    right_lane_mark_type: MarkType::None,
                    successors: Vec::new(),
                    predecessors: Vec::new(),
                    left_neighbor_id: None,
                    right_neighbor_id: None,
                    width: l.width,
                    turn_direction: turn,
                    speed_limit: l.speed,
                    intersection_id,
                },
            );
            if let Some(ix) = intersection_id {
                if let Some(i) = map.intersections.get_mut(&ix) {
                    i.lane_segment_ids.push(id);
                }
            }
            pending.push((id, Pending { edge_function: e.function, has_opposite }));
        }
    }
    // Neighbours: same edge, index + 1 is to the left; only between lanes of one type.
    for e in &net.edges {
        let ids: Vec<Option<Id>> = e.lanes.iter().map(|l| index.lanes.get(&l.id).copied()).collect();
        for i in 0..ids.len() {
            let Some(me) = ids[i] else { continue };
            let my_type = map.lane_segments[&me].lane_type;
            let same = |o: Option<Id>| o.filter(|o| map.lane_segments[o].lane_type == my_type);
            let left = ids.get(i + 1).copied().flatten();
            let right = if i > 0 { ids[i - 1] } else { None };
            let (left, right) = (same(left), same(right));
            let lane = map.lane_segments.get_mut(&me).expect("just inserted");
            lane.left_neighbor_id = left;
            lane.right_neighbor_id = right;
        }
    }
    for (id, p) in &pending {
        let lane = map.lane_segments.get_mut(id).expect("just inserted");
        if p.edge_function == EdgeFunction::Internal {
            continue;
        }
        lane.left_lane_mark_type = if lane.left_neighbor_id.is_some() {
            MarkType::DashedWhite
        } else if p.has_opposite {
            MarkType::SolidYellow
        } else {
            MarkType::SolidWhite
        };
        lane.right_lane_mark_type =
            if lane.right_neighbor_id.is_some() { MarkType::DashedWhite } else { MarkType::SolidWhite };
    }
    // Successors and predecessors through internal lanes.
    let mut links: BTreeSet<(Id, Id)> = BTreeSet::new();
    for c in &net.connections {
        let Some(&from) = index.lanes.get(&c.from_lane_id()) else { continue };
        let to = match &c.via {
            Some(v) => index.lanes.get(v).copied(),
            None => index.lanes.get(&c.to_lane_id()).copied(),
        };
        if let Some(to) = to {
            links.insert((from, to));
        }
    }
    for &(from, to) in &links {
        if let Some(l) = map.lane_segments.get_mut(&from) {
            l.successors.push(to);
        }
        if let Some(l) = map.lane_segments.get_mut(&to) {
            l.predecessors.push(from);
        }
    }

    // --- Traffic lights: one per signal-controlled incoming lane, at its end.
    let mut controlled: BTreeMap<Id, BTreeSet<Id>> = BTreeMap::new();
    let mut controlled_order: Vec<Id> = Vec::new();
    for c in &net.connections {
        if c.tl.is_none() || c.from.starts_with(':') {
            continue;
        }
        let Some(&from) = index.lanes.get(&c.from_lane_id()) else { continue };
        let target = match &c.via {
            Some(v) => index.lanes.get(v).copied(),
            None => index.lanes.get(&c.to_lane_id()).copied(),
        };
        let entry = controlled.entry(from).or_insert_with(|| {
            controlled_order.push(from);
            BTreeSet::new()
        });
        if let Some(t) = target {
            entry.insert(t);
        }
    }
    for from in controlled_order {
        let lane = &map.lane_segments[&from];
        let end = *lane.centerline.last().expect("centerline has 2+ points");
        let id = new_id();
        map.traffic_lights.insert(
            id,
            TrafficLight {
                id,
                position: Point::new(end.x, end.y),
                lane_segment_ids: controlled[&from].iter().copied().collect(),
            },
        );
    }

    // --- Stop lines at the end of every lane entering an intersection.
    for e in net.normal_edges() {
        if !index.intersections.contains_key(&e.to) {
            continue;
        }
        for l in &e.lanes {
            let Some(&lid) = index.lanes.get(&l.id) else { continue };
            let lane = &map.lane_segments[&lid];
            let (Some(a), Some(b)) = (lane.left_lane_boundary.last(), lane.right_lane_boundary.last()) else {
                continue;
            };
            let id = new_id();
            map.stop_lines.insert(id, StopLine { id, line: [*a, *b], lane_segment_id: lid });
        }
    }

    // --- Pedestrian crossings, sidewalks and walking areas.
    for e in &net.edges {
        match e.function {
            EdgeFunction::Crossing => {
                let Some(l) = e.lanes.first() else { continue };
                let c = dedup_points(&l.shape);
                if c.len() < 2 {
                    continue;
                }
                let (a, b) = (c[0], c[c.len() - 1]);
                let line = [a, b];
                let e1 = offset_polyline(&line, l.width / 2.0);
                let e2 = offset_polyline(&line, -l.width / 2.0);
                let id = new_id();
                index.crossings.insert(e.id.clone(), id);
                map.pedestrian_crossings.insert(
                    id,
                    PedestrianCrossing {
                        id,
                        edge1: [e1[0], e1[1]],
                        edge2: [e2[0], e2[1]],
                        polygon: vec![e1[0], e1[1], e2[1], e2[0]],
                    },
                );
            }
            EdgeFunction::WalkingArea => {
                let Some(l) = e.lanes.first() else { continue };
                let poly = strip_closing_point(l.shape.clone());
                if poly.len() < 3 {
                    continue;
                }
                let id = new_id();
                index.sidewalks.insert(e.id.clone(), id);
                map.sidewalks.insert(id, Sidewalk { id, polygon: poly });
            }
            EdgeFunction::Normal => {
                for l in e.lanes.iter().filter(|l| l.kind() == LaneKind::Sidewalk) {
                    let c = dedup_points(&l.shape);
                    if c.len() < 2 {
                        continue;
                    }
                    let mut poly = offset_polyline(&c, l.width / 2.0);
                    poly.extend(offset_polyline(&c, -l.width / 2.0).into_iter().rev());
                    let id = new_id();
                    index.sidewalks.insert(l.id.clone(), id);
                    map.sidewalks.insert(id, Sidewalk { id, polygon: poly });
                }
            }
            _ => {}
        }
    }

    // --- Drivable areas: one per road edge, then the junctions.
    for e in net.normal_edges() {
        let drivable: Vec<&SumoLane> = e
            .lanes
            .iter()
            .filter(|l| {
                matches!(l.kind(), LaneKind::Vehicle | LaneKind::Bus | LaneKind::Bike | LaneKind::Strip)
            })
            .collect();
        if !drivable.iter().any(|l| matches!(l.kind(), LaneKind::Vehicle | LaneKind::Bus | LaneKind::Bike)) {
            continue;
        }
        let (lo, hi) = (drivable[0], drivable[drivable.len() - 1]);
        let (lo_c, hi_c) = (dedup_points(&lo.shape), dedup_points(&hi.shape));
        if lo_c.len() < 2 || hi_c.len() < 2 {
            continue;
        }
        let mut poly = offset_polyline(&hi_c, hi.width / 2.0);
        poly.extend(offset_polyline(&lo_c, -lo.width / 2.0).into_iter().rev());
        let id = new_id();
        index.edge_areas.insert(e.id.clone(), id);
        map.drivable_areas.insert(id, DrivableArea { id, area_boundary: poly });
    }
    for j in &net.junctions {
        if j.junction_type == "internal" {
            continue;
        }
        let has_road = j.inc_lanes.iter().chain(&j.int_lanes).any(|l| index.lanes.contains_key(l));
        let poly = strip_closing_point(j.shape.clone());
        if !has_road || poly.len() < 3 {
            continue;
        }
        let id = new_id();
        index.junction_areas.insert(j.id.clone(), id);
        map.drivable_areas.insert(id, DrivableArea { id, area_boundary: poly });
    }

    // --- Buildings.
    if buildings.is_empty() {
        index.generated_buildings = true;
        for (polygon, height) in generate_buildings(net) {
            let id = new_id();
            map.buildings.insert(id, Building { id, polygon, height });
        }
    } else {
        for b in buildings {
            let id = new_id();
            map.buildings.insert(id, Building { id, polygon: b.polygon.clone(), height: b.height });
        }
    }
    (map, index)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn internal_edges_belong_to_their_junction() {
        assert_eq!(internal_edge_junction(":cluster_1_2_7"), Some("cluster_1_2"));
        assert_eq!(internal_edge_junction(":J3_0"), Some("J3"));
        assert_eq!(internal_edge_junction("J3_0"), None);
    }
}
