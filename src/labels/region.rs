//! The named regions of the SDV's surroundings that a query can scope to (`IN front`).

use super::attribute::{edit_distance, normalize};
use std::fmt;

/// A region of the bird's-eye-view grid around the SDV.
///
/// The geometry of each region is defined by the execution engine; the query front end
/// only names them. `intersection` and `crosswalk` are map-defined regions (the cells
/// that lie inside an intersection or a crosswalk); the others are fixed areas relative
/// to the SDV.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Region {
    /// The whole grid.
    Full,
    /// Ahead of the SDV.
    Front,
    /// Behind the SDV.
    Behind,
    /// Close around the SDV, in every direction.
    Around,
    /// Cells inside an intersection.
    Intersection,
    /// Cells on a crosswalk.
    Crosswalk,
}

impl Region {
    /// Every region, in a stable order.
    pub const ALL: &'static [Region] = &[
        Region::Full,
        Region::Front,
        Region::Behind,
        Region::Around,
        Region::Intersection,
        Region::Crosswalk,
    ];

    /// Canonical lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Region::Full => "full",
            Region::Front => "front",
            Region::Behind => "behind",
            Region::Around => "around",
            Region::Intersection => "intersection",
            Region::Crosswalk => "crosswalk",
        }
    }

    /// Other accepted spellings.
    pub fn aliases(self) -> &'static [&'static str] {
        match self {
            Region::Full => &["all", "anywhere"],
            Region::Front => &["ahead"],
            Region::Behind => &["rear", "back"],
            Region::Around => &["near", "nearby"],
            Region::Intersection => &["junction"],
            Region::Crosswalk => &["crossing"],
        }
    }

    /// Parses a name or alias, case-insensitively (`-` and spaces count as `_`).
    pub fn parse(s: &str) -> Option<Region> {
        let key = normalize(s);
        Region::ALL.iter().copied().find(|r| r.name() == key || r.aliases().contains(&key.as_str()))
    }

    /// The closest region to `s` by edit distance, with that distance; `None` when nothing
    /// is reasonably close (the same rule as [`crate::labels::Attribute::nearest`]).
    pub fn nearest_with_distance(s: &str) -> Option<(Region, usize)> {
        let key = normalize(s);
        if key.is_empty() {
            return None;
        }
        let mut best: Option<(usize, Region)> = None;
        for &r in Region::ALL {
            for candidate in std::iter::once(r.name()).chain(r.aliases().iter().copied()) {
                let d = edit_distance(&key, candidate);
                if best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, r));
                }
            }
        }
        let limit = (key.chars().count() / 3).max(2);
        best.filter(|&(d, _)| d <= limit).map(|(d, r)| (r, d))
    }

    /// The canonical name of the closest region, for "did you mean" suggestions.
    pub fn nearest_name(s: &str) -> Option<&'static str> {
        Region::nearest_with_distance(s).map(|(r, _)| r.name())
    }
}

impl fmt::Display for Region {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}
