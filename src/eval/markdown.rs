//! The evaluation as markdown: the paper's table-1 layout (its "Full" row beside ours),
//! tables by region and by model, and the targets missed.

use super::*;

/// The paper's "Full" row (table 1): F1 in percent, L1 for densities and speed.
pub fn paper_full(a: Attribute) -> Option<f64> {
    use Attribute::*;
    Some(match a {
        Parked => 93.0,
        Stopped => 95.0,
        Braking => 83.0,
        KeepingLane => 98.0,
        RightTurn => 76.0,
        LeftTurn => 76.0,
        RightLaneChange => 44.0,
        LeftLaneChange => 53.0,
        BlockedBy => 66.0,
        BrakingFor => 67.0,
        ThreeWay => 99.0,
        FourWay => 99.0,
        VehicleDensity => 0.93,
        PedestrianDensity => 1.40,
        Speed => 0.62,
        _ => return None,
    })
}

/// The table-1 attributes in the paper's column order.
pub const TABLE_ATTRIBUTES: [Attribute; 15] = [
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
    Attribute::VehicleDensity,
    Attribute::PedestrianDensity,
    Attribute::Speed,
];

fn cell(t: &Table, a: Attribute, r: Region) -> String {
    match t.get(&(a, r)).and_then(|s| s.value(a.kind())) {
        Some(v) if a.kind() == AttributeKind::Discrete => format!("{v:.0}"),
        Some(v) => format!("{v:.2}"),
        None => "-".into(),
    }
}

fn header(attrs: &[Attribute], first: &str) -> String {
    let mut s = format!("| {first} |");
    for a in attrs {
        s += &format!(" {} |", a.name());
    }
    s += "\n|---|";
    for _ in attrs {
        s += "---:|";
    }
    s + "\n"
}

/// The scene-tagging table of one model: a row per region.
pub fn region_table(t: &Table, attrs: &[Attribute]) -> String {
    let mut s = header(attrs, "region");
    for &r in Region::ALL {
        s += &format!("| {} |", r.name());
        for &a in attrs {
            s += &format!(" {} |", cell(t, a, r));
        }
        s += "\n";
    }
    s
}

/// Rows of several tables (models or baselines) in one region.
pub fn rows_table(rows: &[(&str, &Table)], attrs: &[Attribute], region: Region, paper: bool) -> String {
    let mut s = header(attrs, "model");
    for (label, t) in rows {
        s += &format!("| {label} |");
        for &a in attrs {
            s += &format!(" {} |", cell(t, a, region));
        }
        s += "\n";
    }
    if paper {
        s += "| paper (Full) |";
        for &a in attrs {
            s += &match paper_full(a) {
                Some(v) if a.kind() == AttributeKind::Discrete => format!(" {v:.0} |"),
                Some(v) => format!(" {v:.2} |"),
                None => " - |".into(),
            };
        }
        s += "\n";
    }
    s
}

/// Where the model misses the paper's "Full" row in region `full`, by how much.
pub fn misses(t: &Table) -> Vec<(Attribute, f64, f64)> {
    TABLE_ATTRIBUTES
        .iter()
        .filter_map(|&a| {
            let ours = t.get(&(a, Region::Full))?.value(a.kind())?;
            let target = paper_full(a)?;
            let missed = if a.kind() == AttributeKind::Discrete { ours < target } else { ours > target };
            missed.then_some((a, ours, target))
        })
        .collect()
}
