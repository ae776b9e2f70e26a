//! The attribute catalogue: order, names, aliases, kinds, parsing and suggestions.

use std::collections::HashSet;

use sdvsearch::labels::{Attribute, AttributeGroup, AttributeKind, Pooling};
use sdvsearch::log::ActorClass;

#[test]
fn nineteen_attributes_in_channel_order() {
    let names: Vec<&str> = Attribute::ALL.iter().map(|a| a.name()).collect();
    assert_eq!(
        names,
        [
            "vehicle_density",
            "pedestrian_density",
            "speed",
            "parked",
            "stopped",
            "braking",
            "keeping_lane",
            "right_turn",
            "left_turn",
            "right_lane_change",
            "left_lane_change",
            "blocked_by",
            "braking_for",
            "three_way",
            "four_way",
            "causes_blocked",
            "causes_braking",
            "causes_sdv_blocked",
            "causes_sdv_braking",
        ]
    );
    assert_eq!(Attribute::ALL.len(), Attribute::COUNT);
    for (i, &a) in Attribute::ALL.iter().enumerate() {
        assert_eq!(a.index(), i);
        assert_eq!(Attribute::from_index(i), Some(a));
        assert!(!a.description().is_empty());
    }
    assert_eq!(Attribute::from_index(19), None);
}

#[test]
fn kinds_groups_classes() {
    let count = |f: &dyn Fn(Attribute) -> bool| Attribute::ALL.iter().filter(|&&a| f(a)).count();
    assert_eq!(count(&|a| a.is_original()), 15);
    assert_eq!(Attribute::original().count(), 15);
    assert_eq!(count(&|a| a.kind() == AttributeKind::Density), 2);
    assert_eq!(count(&|a| a.kind() == AttributeKind::Continuous), 1);
    assert_eq!(count(&|a| a.kind() == AttributeKind::Discrete), 16);
    assert_eq!(count(&|a| a.group() == AttributeGroup::Action), 8);
    assert_eq!(count(&|a| a.group() == AttributeGroup::Interaction), 2);
    assert_eq!(count(&|a| a.group() == AttributeGroup::Map), 2);
    assert_eq!(count(&|a| a.group() == AttributeGroup::Causal), 4);
    assert!(!Attribute::CausesSdvBraking.is_original());
    assert_eq!(Attribute::VehicleDensity.pooling(), Pooling::Sum);
    assert_eq!(Attribute::LeftTurn.pooling(), Pooling::Max);
    assert_eq!(Attribute::Speed.unit(), "m/s");
    assert!(Attribute::PedestrianDensity.applies_to(ActorClass::Pedestrian));
    assert!(!Attribute::PedestrianDensity.applies_to(ActorClass::Vehicle));
    assert!(Attribute::FourWay.applies_to(ActorClass::Pedestrian));
    assert!(!Attribute::Braking.applies_to(ActorClass::Pedestrian));
    assert!(Attribute::Speed.applies_to(ActorClass::Cyclist));
    assert_eq!(Attribute::for_arm_count(3), Some(Attribute::ThreeWay));
    assert_eq!(Attribute::for_arm_count(4), Some(Attribute::FourWay));
    assert_eq!(Attribute::for_arm_count(5), None);
    assert_eq!(Attribute::for_arm_count(2), None);
}

#[test]
fn parse_names_and_aliases() {
    for &a in Attribute::ALL {
        assert_eq!(Attribute::parse(a.name()), Some(a));
        assert_eq!(Attribute::parse(&a.name().to_uppercase()), Some(a));
        for alias in a.aliases() {
            assert_eq!(Attribute::parse(alias), Some(a), "alias {alias}");
        }
    }
    let cases = [
        ("3-way", Attribute::ThreeWay),
        ("4-WAY", Attribute::FourWay),
        ("blocked_by", Attribute::BlockedBy),
        ("Blocked-By", Attribute::BlockedBy),
        ("lane_change_left", Attribute::LeftLaneChange),
        ("lane change right", Attribute::RightLaneChange),
        ("  Keeping Lane ", Attribute::KeepingLane),
        ("KL", Attribute::KeepingLane),
        ("BF", Attribute::BrakingFor),
        ("veh", Attribute::VehicleDensity),
        ("ped", Attribute::PedestrianDensity),
    ];
    for (s, a) in cases {
        assert_eq!(Attribute::parse(s), Some(a), "{s}");
        assert_eq!(s.parse::<Attribute>(), Ok(a));
    }
    assert_eq!(Attribute::parse("teleporting"), None);
    assert_eq!(Attribute::parse(""), None);
}

#[test]
fn aliases_are_unambiguous() {
    let mut seen = HashSet::new();
    for &a in Attribute::ALL {
        for s in std::iter::once(a.name()).chain(a.aliases().iter().copied()) {
            let key = s.to_lowercase().replace(['-', ' '], "_");
            assert!(seen.insert(key.clone()), "{key} used twice");
        }
    }
}

#[test]
fn did_you_mean() {
    assert_eq!(Attribute::nearest_name("brakng"), Some("braking"));
    assert_eq!(Attribute::nearest_name("left_trun"), Some("left_turn"));
    assert_eq!(Attribute::nearest_name("pedestrian_densty"), Some("pedestrian_density"));
    assert_eq!(Attribute::nearest_name("causes_sdv_blocekd"), Some("causes_sdv_blocked"));
    assert_eq!(Attribute::nearest_name("3-wya"), Some("three_way"));
    assert_eq!(Attribute::nearest_name("xyzzy_quux"), None);
    assert_eq!(Attribute::nearest_name(""), None);
    let err = "brakeing".parse::<Attribute>().unwrap_err();
    assert_eq!(err.suggestion, Some("braking"));
    assert!(err.to_string().contains("did you mean \"braking\""), "{err}");
}

#[test]
fn serde_uses_canonical_names() {
    let json = serde_json::to_string(&Attribute::ALL).unwrap();
    assert!(json.starts_with("[\"vehicle_density\",\"pedestrian_density\",\"speed\""));
    let back: Vec<Attribute> = serde_json::from_str(&json).unwrap();
    assert_eq!(back, Attribute::ALL);
    let a: Attribute = serde_json::from_str("\"4-way\"").unwrap();
    assert_eq!(a, Attribute::FourWay);
    assert!(serde_json::from_str::<Attribute>("\"nope\"").is_err());
    assert_eq!(Attribute::ThreeWay.to_string(), "three_way");
}
