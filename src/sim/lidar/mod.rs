//! (Being split by job; see the files of this folder.)

mod caster;
pub use caster::*;
