//! The attribute catalogue: the single list of every tag the crate knows.
//!
//! The query language, the indexer, the learned model and the ground-truth labeller all
//! refer to attributes through [`Attribute`]; nothing else should hard-code attribute
//! names. The order of [`Attribute::ALL`] is stable and is the channel order of every
//! per-attribute tensor (see [`Attribute::index`]).
//!
//! The 15 attributes of the paper's main table come first (Segal et al., CoRL 2020,
//! table 1: densities, actions, interactions, map topology, speed), followed by the 4
//! attributes of its continual-learning experiment. The exact labelling rules are in
//! `docs/ATTRIBUTES.md` and in [`crate::labels::LabelConfig`].

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::log::ActorClass;

/// One tag attribute.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Attribute {
    /// Vehicle boxes per cell; sums over a region to a vehicle count.
    VehicleDensity,
    /// Pedestrian boxes per cell; sums over a region to a pedestrian count.
    PedestrianDensity,
    /// A vehicle's smoothed speed in m/s.
    Speed,
    Parked,
    Stopped,
    Braking,
    KeepingLane,
    RightTurn,
    LeftTurn,
    RightLaneChange,
    LeftLaneChange,
    /// The vehicle is (nearly) stopped behind a stopped vehicle in its path.
    BlockedBy,
    /// The vehicle brakes with a slower or closing vehicle close ahead in its path.
    BrakingFor,
    /// Inside a 3-way (T or Y) intersection.
    ThreeWay,
    /// Inside a 4-way intersection.
    FourWay,
    /// Some vehicle is blocked by this one.
    CausesBlocked,
    /// Some vehicle brakes for this one.
    CausesBraking,
    /// The SDV is blocked by this vehicle.
    CausesSdvBlocked,
    /// The SDV brakes for this vehicle.
    CausesSdvBraking,
}

/// How an attribute's values are represented.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttributeKind {
    /// Box coverage; a cell holds the fraction of boxes it contains, so region sums are counts.
    Density,
    /// A real value per actor (m/s for speed).
    Continuous,
    /// 0/1 per actor or map location; a model outputs a probability.
    Discrete,
}

/// The paper's grouping of attributes (the column groups of its table 1, plus the
/// continual-learning set).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttributeGroup {
    Density,
    Speed,
    /// What one vehicle does.
    Action,
    /// Vehicle-to-vehicle interactions, from the affected (following) vehicle's side.
    Interaction,
    /// Road-map topology.
    Map,
    /// Interactions from the causing (leading) vehicle's side.
    Causal,
}

/// How values are pooled over a region `R` (the paper's `f_p`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pooling {
    /// Sum over the region: the (fractional) number of actors inside it.
    Sum,
    /// Maximum over the region: whether (the probability that) the attribute is present
    /// somewhere in it; for speed, the fastest vehicle in it.
    Max,
}

const VEHICLE: &[ActorClass] = &[ActorClass::Vehicle];
const VEHICLE_CYCLIST: &[ActorClass] = &[ActorClass::Vehicle, ActorClass::Cyclist];
const PEDESTRIAN: &[ActorClass] = &[ActorClass::Pedestrian];
const ALL_CLASSES: &[ActorClass] = &[ActorClass::Vehicle, ActorClass::Pedestrian, ActorClass::Cyclist];

impl Attribute {
    /// Every attribute, in channel order (`ALL[a.index()] == a`).
    pub const ALL: &'static [Attribute] = &[
        Attribute::VehicleDensity,
        Attribute::PedestrianDensity,
        Attribute::Speed,
        Attribute::Parked,
        Attribute::Stopped,
        Attribute::Braking,
        Attribute::KeepingLane,
        Attribute::RightTurn,
        Attribute::LeftTurn,
        Attribute::RightLaneChange,
        Attribute::LeftLaneChange,
        Attribute::BlockedBy,
        Attribute::BrakingFor,
        Attribute::ThreeWay,
        Attribute::FourWay,
        Attribute::CausesBlocked,
        Attribute::CausesBraking,
        Attribute::CausesSdvBlocked,
        Attribute::CausesSdvBraking,
    ];

    /// Number of attributes (the length of [`Attribute::ALL`]).
    pub const COUNT: usize = 19;

    /// Position in [`Attribute::ALL`]; the channel index in per-attribute tensors.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The attribute at channel `i`.
    pub fn from_index(i: usize) -> Option<Attribute> {
        Attribute::ALL.get(i).copied()
    }

    pub fn is_density(self) -> bool {
        self.kind() == AttributeKind::Density
    }

    pub fn is_continuous(self) -> bool {
        self.kind() == AttributeKind::Continuous
    }

    /// Whether values are 0/1 per actor or location (probabilities when predicted).
    pub fn is_discrete(self) -> bool {
        self.kind() == AttributeKind::Discrete
    }

    /// The 15 attributes of the paper's main table, in channel order.
    pub fn original() -> impl Iterator<Item = Attribute> {
        Attribute::ALL.iter().copied().filter(|a| a.is_original())
    }

    /// Canonical snake_case name, used as the tag key in [`crate::log::ActorTags`].
    pub fn name(self) -> &'static str {
        match self {
            Attribute::VehicleDensity => "vehicle_density",
            Attribute::PedestrianDensity => "pedestrian_density",
            Attribute::Speed => "speed",
            Attribute::Parked => "parked",
            Attribute::Stopped => "stopped",
            Attribute::Braking => "braking",
            Attribute::KeepingLane => "keeping_lane",
            Attribute::RightTurn => "right_turn",
            Attribute::LeftTurn => "left_turn",
            Attribute::RightLaneChange => "right_lane_change",
            Attribute::LeftLaneChange => "left_lane_change",
            Attribute::BlockedBy => "blocked_by",
            Attribute::BrakingFor => "braking_for",
            Attribute::ThreeWay => "three_way",
            Attribute::FourWay => "four_way",
            Attribute::CausesBlocked => "causes_blocked",
            Attribute::CausesBraking => "causes_braking",
            Attribute::CausesSdvBlocked => "causes_sdv_blocked",
            Attribute::CausesSdvBraking => "causes_sdv_braking",
        }
    }

    /// Other accepted spellings, including the paper's short names (table 1 column
    /// heads such as `KL`, `3-way`) and common phrasings. [`Attribute::parse`] compares
    /// them after lower-casing and mapping `-` and spaces to `_`.
    pub fn aliases(self) -> &'static [&'static str] {
        match self {
            Attribute::VehicleDensity => &["veh", "vehicles", "vehicle_count", "veh_density", "car_density"],
            Attribute::PedestrianDensity => &["ped", "pedestrians", "pedestrian_count", "ped_density"],
            Attribute::Speed => &["vehicle_speed", "velocity"],
            Attribute::Parked => &["p", "park"],
            Attribute::Stopped => &["s", "stop", "stationary"],
            Attribute::Braking => &["b", "brake", "brakes"],
            Attribute::KeepingLane => &["kl", "keep_lane", "lane_keeping", "lane_keep"],
            Attribute::RightTurn => &["rt", "turn_right", "turning_right"],
            Attribute::LeftTurn => &["lt", "turn_left", "turning_left"],
            Attribute::RightLaneChange => &["rc", "right_change", "lane_change_right", "right_lc"],
            Attribute::LeftLaneChange => &["lc", "left_change", "lane_change_left", "left_lc"],
            Attribute::BlockedBy => &["bb", "blocked", "blocked_by_vehicle"],
            Attribute::BrakingFor => &["bf", "braking_for_vehicle"],
            Attribute::ThreeWay => &["3-way", "3way", "3_way_intersection", "t_junction"],
            Attribute::FourWay => &["4-way", "4way", "4_way_intersection", "crossroads"],
            Attribute::CausesBlocked => &["causes_block", "blocking"],
            Attribute::CausesBraking => &["causes_brake", "braking_cause"],
            Attribute::CausesSdvBlocked => &["causes_sdv_block", "blocks_sdv", "blocking_sdv"],
            Attribute::CausesSdvBraking => &["causes_sdv_brake", "sdv_brakes_for"],
        }
    }

    pub fn kind(self) -> AttributeKind {
        match self {
            Attribute::VehicleDensity | Attribute::PedestrianDensity => AttributeKind::Density,
            Attribute::Speed => AttributeKind::Continuous,
            _ => AttributeKind::Discrete,
        }
    }

    pub fn group(self) -> AttributeGroup {
        use Attribute::*;
        match self {
            VehicleDensity | PedestrianDensity => AttributeGroup::Density,
            Speed => AttributeGroup::Speed,
            Parked | Stopped | Braking | KeepingLane | RightTurn | LeftTurn | RightLaneChange
            | LeftLaneChange => AttributeGroup::Action,
            BlockedBy | BrakingFor => AttributeGroup::Interaction,
            ThreeWay | FourWay => AttributeGroup::Map,
            CausesBlocked | CausesBraking | CausesSdvBlocked | CausesSdvBraking => AttributeGroup::Causal,
        }
    }

    /// The actor classes that carry this tag. Map tags are also painted from the map
    /// itself, independent of actors (see [`crate::labels::grid`]).
    pub fn classes(self) -> &'static [ActorClass] {
        match self {
            Attribute::VehicleDensity => VEHICLE,
            Attribute::PedestrianDensity => PEDESTRIAN,
            Attribute::Speed => VEHICLE_CYCLIST,
            Attribute::ThreeWay | Attribute::FourWay => ALL_CLASSES,
            _ => VEHICLE,
        }
    }

    pub fn applies_to(self, class: ActorClass) -> bool {
        self.classes().contains(&class)
    }

    /// Whether the attribute is one of the 15 in the paper's main table (false for the
    /// 4 `causes_*` attributes of its continual-learning experiment).
    pub fn is_original(self) -> bool {
        self.group() != AttributeGroup::Causal
    }

    /// How values pool over a region.
    pub fn pooling(self) -> Pooling {
        match self.kind() {
            AttributeKind::Density => Pooling::Sum,
            _ => Pooling::Max,
        }
    }

    /// Unit of the values: `count`, `m/s` or `probability`.
    pub fn unit(self) -> &'static str {
        match self.kind() {
            AttributeKind::Density => "count",
            AttributeKind::Continuous => "m/s",
            AttributeKind::Discrete => "probability",
        }
    }

    /// One line for help texts.
    pub fn description(self) -> &'static str {
        match self {
            Attribute::VehicleDensity => "number of vehicles (box coverage; sums to a count over a region)",
            Attribute::PedestrianDensity => {
                "number of pedestrians (box coverage; sums to a count over a region)"
            }
            Attribute::Speed => "speed of a vehicle or cyclist in m/s, smoothed",
            Attribute::Parked => {
                "vehicle stationary off the travel lanes (at the kerb) for its whole track or a long time"
            }
            Attribute::Stopped => "vehicle stationary (speed < 0.5 m/s) and not parked",
            Attribute::Braking => "vehicle moving and decelerating harder than 1.5 m/s^2",
            Attribute::KeepingLane => "vehicle moving along its lane, not turning or changing lanes",
            Attribute::RightTurn => "vehicle turning right through an intersection",
            Attribute::LeftTurn => "vehicle turning left (or making a U-turn) through an intersection",
            Attribute::RightLaneChange => "vehicle changing into the lane on its right",
            Attribute::LeftLaneChange => "vehicle changing into the lane on its left",
            Attribute::BlockedBy => "vehicle (nearly) stopped behind a stopped vehicle in its path",
            Attribute::BrakingFor => {
                "vehicle braking for a slower or closing vehicle close ahead in its path"
            }
            Attribute::ThreeWay => "location inside a 3-way intersection",
            Attribute::FourWay => "location inside a 4-way intersection",
            Attribute::CausesBlocked => "vehicle that another vehicle is blocked by",
            Attribute::CausesBraking => "vehicle that another vehicle is braking for",
            Attribute::CausesSdvBlocked => "vehicle that the SDV is blocked by",
            Attribute::CausesSdvBraking => "vehicle that the SDV is braking for",
        }
    }

    /// The map attribute for an intersection with `arms` arms: 3 -> `three_way`,
    /// 4 -> `four_way`, anything else (2, or more than 4 arms) -> neither, as in the paper.
    pub fn for_arm_count(arms: u32) -> Option<Attribute> {
        match arms {
            3 => Some(Attribute::ThreeWay),
            4 => Some(Attribute::FourWay),
            _ => None,
        }
    }

    /// Parses a canonical name or alias, case-insensitively; `-` and spaces count as `_`.
    pub fn parse(s: &str) -> Option<Attribute> {
        let key = normalize(s);
        Attribute::ALL
            .iter()
            .copied()
            .find(|a| a.name() == key || a.aliases().iter().any(|alias| normalize(alias) == key))
    }

    /// The attribute whose name or alias is closest to `s` by edit distance, for "did
    /// you mean" suggestions; `None` when nothing is reasonably close (more than a third
    /// of the input's length, and at least 2 edits, away).
    pub fn nearest(s: &str) -> Option<Attribute> {
        let key = normalize(s);
        if key.is_empty() {
            return None;
        }
        let mut best: Option<(usize, Attribute)> = None;
        for &a in Attribute::ALL {
            let names = std::iter::once(a.name()).chain(a.aliases().iter().copied());
            for candidate in names {
                let candidate = normalize(candidate);
                // One-letter aliases would match almost any short typo.
                if candidate.len() < 3 && candidate != key {
                    continue;
                }
                let d = edit_distance(&key, &candidate);
                if best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, a));
                }
            }
        }
        let limit = (key.chars().count() / 3).max(2);
        best.filter(|&(d, _)| d <= limit).map(|(_, a)| a)
    }

    /// The canonical name of [`Attribute::nearest`].
    pub fn nearest_name(s: &str) -> Option<&'static str> {
        Attribute::nearest(s).map(Attribute::name)
    }
}

/// Lower case, with `-` and white space as `_`: the form names are compared in.
pub(crate) fn normalize(s: &str) -> String {
    s.trim().to_lowercase().chars().map(|c| if c == '-' || c.is_whitespace() { '_' } else { c }).collect()
}

/// Levenshtein distance over chars.
pub(crate) fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    let mut cur = vec![0; b.len() + 1];
    for (i, ca) in a.chars().enumerate() {
        cur[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let sub = prev[j] + usize::from(ca != cb);
            cur[j + 1] = sub.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[b.len()]
}

impl fmt::Display for Attribute {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Error of [`Attribute::from_str`], carrying a suggestion when one is close.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown attribute {input:?}{}", suggestion.map(|s| format!(" (did you mean {s:?}?)")).unwrap_or_default())]
pub struct UnknownAttribute {
    pub input: String,
    pub suggestion: Option<&'static str>,
}

impl FromStr for Attribute {
    type Err = UnknownAttribute;

    fn from_str(s: &str) -> Result<Attribute, UnknownAttribute> {
        Attribute::parse(s)
            .ok_or_else(|| UnknownAttribute { input: s.to_string(), suggestion: Attribute::nearest_name(s) })
    }
}

impl Serialize for Attribute {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for Attribute {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Attribute, D::Error> {
        let s = String::deserialize(deserializer)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// How an attribute is pooled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rule {
    Sum,
    Max,
    /// `max` of V where a vehicle is present.
    MaxWhereVehicle,
}

/// The pooling rule of an attribute ([`crate::pool`]): a sum for densities and summed
/// tags, the maximum over the region for map tags, else the maximum over the vehicles.
pub fn rule(attribute: Attribute) -> Rule {
    match (attribute.kind(), attribute.group(), attribute.pooling()) {
        (AttributeKind::Density, _, _) | (_, _, Pooling::Sum) => Rule::Sum,
        (_, AttributeGroup::Map, _) => Rule::Max,
        _ => Rule::MaxWhereVehicle,
    }
}
