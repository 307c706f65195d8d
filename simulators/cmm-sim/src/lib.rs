//! The simulated CMM as a library, for tests that start it in-process. The
//! device code lives in `freeformd::sim` so that the daemon's `simulated`
//! transport runs the very same instrument; this crate is its binary.

pub use freeformd::sim::*;
