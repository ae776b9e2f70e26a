//! (Being split by job; see the files of this folder.)

mod generate;
pub use generate::*;
