//! freeformd: freeform surface texture from CMM lattice scans.
//!
//! # Layers
//!
//! A module imports only from its own layer or below (`tests/layers.rs`
//! checks every `use crate::` and `super::` path of every file):
//!
//! | layer | modules | what it is |
//! |---|---|---|
//! | 0 | `util` | file, time, backoff and fd helpers; imports nothing of the crate |
//! | 1 | `scan` `surface` `cad` `mesh` `linalg` `diffusion` `areal` `pipeline` `verdict` | the pure numerical domain |
//! | 1 | `protocol` | the wire codecs (CMML/1, the Modbus map, xyz formats, I++ DME), pure, shared with `cmm-sim` |
//! | 1 | `sim` | the built-in instrument of `transport = "simulated"`: generated parts (pure) and the fault-free CMML/1 device on a pty (a thread and pty I/O) |
//! | 2 | `config` | every TOML table: schema, defaults, validation, located errors |
//! | 3 | `output` `runtime` | result files and typed records; the daemon's shared state |
//! | 4 | `sources` `sinks` | one file per transport; one file per sink; never each other |
//! | 4 | `history` `http` | the SQLite result index; the operator's web page, JSON API and /metrics |
//! | 5 | `daemon` | recover → spawn → supervise → stop, journal, queue, worker, replay |
//!
//! The numerical core (layer 1 without `protocol` and `sim`) is pure: no
//! I/O, no async, no global state. `pipeline` strings it together for one
//! scan. `sim::device` is the one part of layer 1 that runs a thread and
//! does I/O: it sits there because it needs only the codecs and the parts.
//! The simulators with faults, on TCP, over Modbus and I++ are the
//! `cmm-sim` crate's (`simulators/cmm-sim`), not this library's.

// `!(x > 0.0)` is deliberate throughout: it rejects NaN along with the
// out-of-range values, which `x <= 0.0` would let through. Index loops mirror
// the textbook algorithms (Piegl & Tiller) they implement.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

// Layer 0.
pub mod util;

// Layer 1.
pub mod areal;
pub mod cad;
pub mod diffusion;
pub mod linalg;
pub mod mesh;
pub mod pipeline;
pub mod protocol;
pub mod scan;
pub mod sim;
pub mod surface;
pub mod verdict;

// Layer 2.
pub mod config;

// Layer 3.
pub mod output;
pub mod runtime;

// Layer 4.
pub mod history;
pub mod http;
pub mod sinks;
pub mod sources;

// Layer 5.
pub mod daemon;
