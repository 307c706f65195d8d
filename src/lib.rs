//! freeformd: freeform surface texture from CMM lattice scans.
//!
//! The numerical core (`surface`, `mesh`, `diffusion`, `areal`) is pure: no
//! I/O, no async, no global state. `pipeline` strings it together for one scan.

// `!(x > 0.0)` is deliberate throughout: it rejects NaN along with the
// out-of-range values, which `x <= 0.0` would let through. Index loops mirror
// the textbook algorithms (Piegl & Tiller) they implement.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

pub mod areal;
pub mod config;
pub mod daemon;
pub mod diffusion;
pub mod linalg;
pub mod mesh;
pub mod pipeline;
pub mod plots;
pub mod protocol;
pub mod report;
pub mod scan;
pub mod sim;
pub mod sinks;
pub mod surface;
pub mod unix;
pub mod verdict;
