//! sdvsearch: find when and where things happen in self-driving logs.
//!
//! The crate is organised by pipeline stage (see `ARCHITECTURE.md`):
//! [`log`] reads and writes MCAP logs, [`sim`] makes realistic logs with Eclipse SUMO,
//! [`labels`] computes ground-truth tags from actor tracks and the map, [`regions`] holds
//! the standard regions as BEV masks, [`query`] parses the query language, and [`cli`] is
//! the command line.

pub mod cli;
pub mod eval;
pub mod export;
pub mod geom;
pub mod index;
pub mod inspect;
pub mod labels;
pub mod log;
pub mod model;
pub mod pool;
pub mod query;
pub mod raster;
pub mod regions;
pub mod render;
pub mod report;
pub mod retrieval;
pub mod saved_queries;
pub mod sim;
pub mod tagger;
pub mod train;
