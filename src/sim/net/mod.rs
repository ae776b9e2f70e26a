//! (Being split by job; see the files of this folder.)

mod map;
pub use map::*;
