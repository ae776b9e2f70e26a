//! sdvsearch: find when and where things happen in self-driving logs.
//!
//! The crate is organised by pipeline stage (see `ARCHITECTURE.md`):
//! [`log`] reads and writes MCAP logs, [`sim`] makes realistic logs with Eclipse SUMO,
//! [`labels`] computes ground-truth tags from actor tracks and the map, [`regions`] holds
//! the standard regions as BEV masks, [`query`] parses the query language, and [`cli`] is
//! the command line.

pub mod cli;
mod cursor;
pub mod eval;
pub mod export;
pub mod geom;
pub mod import;
pub mod index;
pub mod inspect;
pub mod labels;
#[cfg(test)]
mod layers;
pub mod log;
pub mod model;
pub mod places;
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

/// Tells mimalloc (the binary's and the benches' allocator) never to return freed memory
/// to the OS. Every network step frees and allocates tensors of tens of MB; with
/// mimalloc's default (purge after 10 ms), the kernel zeroed each of them again on its
/// first touch: 95,700 page faults and 70 % of a training step's CPU time in
/// `clear_page_erms` (`perf`, 8 training steps at the `paper` preset), against 930 faults
/// with this. The process keeps its peak footprint, which a network step reaches anyway.
pub fn keep_freed_memory() {
    // `mi_option_purge_delay` (-1: never purge) is entry 15 of `mi_option_t` in
    // mimalloc.h (v2 and v3), which libmimalloc-sys 0.1.49 has no constant for.
    const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    // SAFETY: sets one option of the linked mimalloc; any value is valid, and it only
    // changes when freed memory is given back.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}
