//! Ground truth: the attribute catalogue, the tagging rules, and BEV rasterisation.
//!
//! * [`Attribute`] is the single list of tag attributes (names, aliases, kinds, classes);
//! * [`label_log`] computes per-actor, per-frame tag values from actor tracks and the HD
//!   map, with every threshold in [`LabelConfig`];
//! * [`grid`] rasterises one frame's tags into per-attribute BEV grids in the SDV frame
//!   ([`BevGrid`], [`rasterize_frame`]);
//! * [`observed`] tells which actors the LiDAR saw (the ground truth a sensor tagger is
//!   trained and measured on).
//!
//! The rules are documented attribute by attribute in `docs/ATTRIBUTES.md`.

pub mod attribute;
pub mod config;
pub mod grid;
mod lanes;
pub mod observed;
pub mod region;
mod rules;
mod tagged;

pub use attribute::{rule, Attribute, AttributeGroup, AttributeKind, Pooling, Rule, UnknownAttribute};
pub use config::LabelConfig;
pub use grid::{
    map_tag_grid, rasterize_frame, rasterize_sdv_frame, sdv_pose, vehicle_cell_threshold, AttributeGrids,
    BevGrid, Grid, TYPICAL_CAR_AREA_M2,
};
pub use observed::{observed_actors, observed_frame};
pub use region::Region;
pub use rules::label_log;
pub use tagged::{Footprint, TaggedFrame};
