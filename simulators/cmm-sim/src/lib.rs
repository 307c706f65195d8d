//! The simulated CMM as a library, for the `cmm-sim` binary and for the
//! tests and benches that start its devices in-process: the CMML/1 device
//! with fault injection, on a pty or TCP as a serial device server carries
//! it (`serial`, `wire`), the Modbus TCP/RTU register device (`modbus`) and
//! the I++ DME server (`ipp`).
//!
//! The parts and their textures (`freeformd::sim`) and the fault-free
//! CMML/1 device of `transport = "simulated"` stay in the product library,
//! which runs them; everything here serves only the simulator, tests and
//! benches, so the daemon does not carry it.

// `!(x > 0.0)` is deliberate, as in the library: it rejects NaN along with
// the out-of-range values, which `x <= 0.0` would let through.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod ipp;
pub mod modbus;
pub mod serial;
pub mod wire;

pub use freeformd::config::SurfaceName;
pub use freeformd::sim::{generate, Generated, Rng, ScanSpec, Surface, Texture, Truth};

/// The part a name plays (`cmm-sim --surface`); `radius` (mm) is used by
/// the sphere and the cylinder. The daemon maps `[simulated] surface` the
/// same way.
pub fn part(name: SurfaceName, radius: f64) -> Surface {
    match name {
        SurfaceName::Paper => Surface::Paper,
        SurfaceName::Knee => Surface::Knee,
        SurfaceName::Plane => Surface::Plane,
        SurfaceName::Sphere => Surface::Sphere { radius },
        SurfaceName::Cylinder => Surface::Cylinder { radius },
    }
}

/// Ground truth as CSV: `i,j,form_x,form_y,form_z,nx,ny,nz,texture`.
pub fn truth_csv(g: &Generated) -> String {
    use std::fmt::Write;
    let mut s = String::from("i,j,form_x,form_y,form_z,nx,ny,nz,texture\n");
    for (k, t) in g.truth.iter().enumerate() {
        if let Some(t) = t {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{}",
                k / g.scan.nv,
                k % g.scan.nv,
                t.form[0],
                t.form[1],
                t.form[2],
                t.normal[0],
                t.normal[1],
                t.normal[2],
                t.texture
            );
        }
    }
    s
}
