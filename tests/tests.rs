//! The integration tests: one test binary (as ripgrep has), one module per area, helpers
//! in `util`. They run the real binary on real files: SUMO fleets, MCAP logs written by us
//! and by independent Python tools, real tantivy indexes.
//!

mod util;

mod av2;
mod cli;
mod fuzz;
mod fuzz_targets;
mod hardening;
mod labels_attributes;
mod labels_grid;
mod labels_rules;
mod learned;
mod log_format;
mod query_parse;
mod raster;
mod ros2;
mod saved_queries;
mod search;
mod see_hits;
mod splits;
mod sumo_locate;
mod sumo_network;
mod sumo_traffic;
mod track_tagger;
