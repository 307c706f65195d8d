//! freeformd: freeform surface texture from CMM lattice scans.
//!
//! The numerical core (`surface`, `mesh`, `diffusion`, `areal`) is pure: no
//! I/O, no async, no global state. `pipeline` strings it together for one scan.

pub mod linalg;
pub mod scan;
pub mod surface;
pub mod diffusion;
pub mod mesh;
