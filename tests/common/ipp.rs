//! The I++ DME cell of tests/ipp.rs (touch) and tests/ipp_scan.rs
//! (scanning): cmm-sim's true-surface server in a rotated part frame, a
//! 30 × 20 plan on the knee, and what a stored result is checked against.

use super::{Env, FAST};
use cmm_sim::ipp::{height, plan_csv, IppOptions, IppSim};
use freeformd::scan::Scan;
use freeformd::sim::Surface;

/// The part frame in machine coordinates: translated and rotated about
/// all three axes, so that no frame error can hide.
pub const POSE: [f64; 6] = [120.0, 80.0, -40.0, 12.0, 30.0, -20.0];
pub const NU: usize = 30;
pub const NV: usize = 20;
pub const SPACING: f64 = 0.5;

/// The simulated server on a free loopback port.
pub fn start(opts: &IppOptions) -> IppSim {
    IppSim::start(opts.clone(), "127.0.0.1:0".parse().unwrap()).unwrap()
}

/// The plan beside the config, and the config: the `[ipp]` table's common
/// keys, then `ipp_lines` (the method and anything a test adds).
pub fn configure(env: &Env, sim: &IppSim, ipp_lines: &str) -> std::path::PathBuf {
    std::fs::write(
        env.dir.join("plan.csv"),
        plan_csv(&Surface::Knee, NU, NV, SPACING),
    )
    .unwrap();
    let instrument = format!(
        "transport = \"ipp\"\naddress = \"{}\"\ntimeout_ms = 3000",
        sim.addr
    );
    let extra = format!(
        "{FAST}\n[ipp]\nplan = \"plan.csv\"\ntool = \"Probe1\"\nclearance_mm = 3\napproach_mm = 2\nsearch_mm = 4\nretract_mm = 1\npart_csy = {POSE:?}\n{ipp_lines}\n"
    );
    env.config(&instrument, &extra)
}

/// The scan.csv of grid `grid`'s result.
pub fn stored(env: &Env, grid: u32) -> Scan {
    let path = env.grid_dir(grid).join("scan.csv");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e}\n{}", path.display(), env.log()));
    Scan::from_csv(&text).unwrap()
}

/// Every stored point on the true surface (part frame) within 1e-6 mm:
/// the simulator's surface points are exact, and the client's only error
/// is the rounding of the printed coordinates (1e-10 mm and less).
pub fn assert_on_surface(scan: &Scan, opts: &IppOptions) {
    for p in scan.nodes.iter().flatten() {
        let h = height(opts, p[0], p[1]).unwrap();
        assert!(
            (p[2] - h).abs() < 1e-6,
            "point {p:?} is {} mm off the true surface",
            p[2] - h
        );
    }
}
