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
mod rules;

pub use attribute::{Attribute, AttributeGroup, AttributeKind, Pooling, UnknownAttribute};
pub use config::LabelConfig;
pub use grid::{rasterize_frame, rasterize_sdv_frame, sdv_pose, AttributeGrids, BevGrid, Grid};
pub use observed::{observed_actors, observed_frame};
pub use rules::label_log;
