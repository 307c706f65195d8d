//! The periodic field of issue 12's Done-when, shared by
//! `tests/spectral_reference.rs` (the fit as the reference) and
//! `tests/nominal_reference.rs` (a nominal plane): a 4 × 4 mm plane at 0.025 mm carrying sinusoids with whole
//! numbers of periods over the patch, so the ISO Gaussian's smooth part is
//! each component times `exp(−π(αλc/λ)²)`, the FFT reference in closed
//! form. Include it with `#[path = "common/periodic.rs"] mod periodic;`.
#![allow(dead_code)]

use freeformd::diffusion::gaussian_transmission;
use std::f64::consts::PI;

/// Nodes per side and their spacing (mm).
pub const N: usize = 161;
pub const H: f64 = 0.025;

/// (periods along x, periods along y, amplitude mm, phase).
pub fn components() -> Vec<(f64, f64, f64, f64)> {
    let mut seed: u64 = 12345;
    let mut rnd = || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut c = Vec::new();
    for _ in 0..60 {
        let (kx, ky) = ((rnd() * 60.0) as i64 - 30, (rnd() * 60.0) as i64 - 30);
        // Texture: wavelengths below 0.25 mm (16 periods over 4 mm).
        if ((kx * kx + ky * ky) as f64).sqrt() >= 16.0 {
            c.push((kx as f64, ky as f64, 0.3e-3, rnd() * 2.0 * PI));
        }
    }
    // Waviness: 2.83 mm diagonal, 2 mm along x.
    c.push((1.0, 1.0, 2.0e-3, 0.4));
    c.push((2.0, 0.0, 1.0e-3, 1.1));
    c
}

/// The field at (x, y), or its ISO Gaussian smooth part for `cutoff`.
pub fn field(c: &[(f64, f64, f64, f64)], x: f64, y: f64, cutoff: Option<f64>) -> f64 {
    let side = (N - 1) as f64 * H;
    c.iter()
        .map(|&(a, b, amplitude, phase)| {
            let lambda = side / (a * a + b * b).sqrt();
            let t = cutoff.map_or(1.0, |lc| gaussian_transmission(lc, lambda));
            amplitude * t * (2.0 * PI * (a * x + b * y) / side + phase).cos()
        })
        .sum()
}
