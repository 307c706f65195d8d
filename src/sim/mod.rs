//! The simulated CMM the daemon runs itself (`transport = "simulated"`):
//! deterministic lattice scans of known parts, and the fault-free CMML/1
//! device that streams them over a pty pair (`device`, on `pty`). The
//! `cmm-sim` crate builds its devices (faults, TCP, Modbus, I++) on these
//! parts; they are not in this library.
//!
//! Surfaces are in mm. A scan is `form + texture · n`, where `form` is the
//! part's nominal point at a lattice node, `n` its unit normal and `texture`
//! the sum of an optional sinusoid in a *geodesic* (arc-length) coordinate
//! and an optional Gaussian random field. The ground truth (form point and
//! texture value per node) is returned with the scan so tests can check
//! results against it.

pub mod device;
pub mod pty;

use crate::scan::Scan;
use crate::surface::{BSplineSurface, KnotVector};
use crate::util::vec3::normalise;
use std::f64::consts::PI;

/// A part to probe.
#[derive(Clone, Debug, PartialEq)]
pub enum Surface {
    /// The paper's simulated reference: degree (4, 4) B-spline, 6 × 6
    /// control points over 10 × 10 mm with a few mm of freeform height,
    /// probed on a uniform parameter lattice.
    Paper,
    /// A doubly curved condyle-like patch, about 30 × 17 mm, probed on a
    /// jittered rectangular instrument grid.
    Knee,
    Plane,
    /// Sphere of the given radius, probed on an (x, y) instrument grid
    /// around its pole.
    Sphere {
        radius: f64,
    },
    /// Cylinder of the given radius along y, probed on an (x, y) grid.
    Cylinder {
        radius: f64,
    },
}

/// Texture added along the normal.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Texture {
    /// Sinusoid amplitude (mm) and geodesic wavelength (mm) along the first
    /// lattice direction.
    pub sine: Option<(f64, f64)>,
    /// Gaussian random field: target Sq (mm) and correlation length (mm).
    pub random: Option<(f64, f64)>,
}

/// What to generate.
#[derive(Clone, Debug, PartialEq)]
pub struct ScanSpec {
    pub surface: Surface,
    pub nu: usize,
    pub nv: usize,
    /// Node spacing on the instrument grid (mm); ignored for `Paper`.
    pub spacing: f64,
    /// Probe position jitter (standard deviation, mm) in the grid plane.
    pub jitter: f64,
    pub texture: Texture,
    pub seed: u64,
}

impl ScanSpec {
    /// The default scan of a surface (lattice and spacing as in the paper).
    pub fn for_surface(surface: Surface) -> ScanSpec {
        let (nu, nv, spacing, jitter) = match surface {
            Surface::Paper => (60, 60, 10.0 / 59.0, 0.0),
            Surface::Knee => (60, 35, 0.5, 0.02),
            _ => (101, 101, 0.05, 0.0),
        };
        ScanSpec {
            surface,
            nu,
            nv,
            spacing,
            jitter,
            texture: Texture {
                sine: None,
                random: Some((0.001, 0.1)),
            },
            seed: 1,
        }
    }
}

/// Ground truth of one node.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Truth {
    pub form: [f64; 3],
    pub normal: [f64; 3],
    pub texture: f64,
}

/// A generated scan with its ground truth (`None` where not measured).
#[derive(Clone, Debug)]
pub struct Generated {
    pub scan: Scan,
    pub truth: Vec<Option<Truth>>,
}

/// Small, fast, reproducible PRNG (xorshift64*), so outputs are bit-for-bit
/// identical for a seed on every platform.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
    }
}

fn paper_surface() -> BSplineSurface {
    let k = KnotVector::new(
        4,
        vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0],
    );
    let mut control = Vec::new();
    for a in 0..6 {
        for b in 0..6 {
            let (x, y) = (a as f64 * 2.0, b as f64 * 2.0);
            let z =
                2.0 * ((a as f64) * 0.9).sin() * ((b as f64) * 0.7).cos() + 0.15 * (a * b) as f64;
            control.push([x, y, z]);
        }
    }
    BSplineSurface::new(k.clone(), k, control)
}

/// Nominal point, unit normal and geodesic coordinate along the first
/// lattice direction at instrument-grid position (x, y) (or parameters
/// (u, v) for the paper surface).
fn nominal(surface: &Surface, paper: &BSplineSurface, a: f64, b: f64) -> ([f64; 3], [f64; 3], f64) {
    match *surface {
        Surface::Paper => {
            let p = paper.eval(a, b);
            let n = paper.normal(a, b).unwrap_or([0.0, 0.0, 1.0]);
            // Arc length along u at this v by trapezoidal quadrature.
            let steps = 64;
            let mut s = 0.0;
            let mut prev = paper.eval(0.0, b);
            for k in 1..=steps {
                let q = paper.eval(a * k as f64 / steps as f64, b);
                s += ((q[0] - prev[0]).powi(2)
                    + (q[1] - prev[1]).powi(2)
                    + (q[2] - prev[2]).powi(2))
                .sqrt();
                prev = q;
            }
            (p, n, s)
        }
        Surface::Plane => ([a, b, 0.0], [0.0, 0.0, 1.0], a),
        Surface::Knee => {
            // Condyle-like: convex along both directions, asymmetric.
            let z =
                20.0 - (a - 15.0).powi(2) / 40.0 - (b - 8.5).powi(2) / 18.0 + 0.4 * (a / 9.0).sin();
            let zx = -(a - 15.0) / 20.0 + 0.4 / 9.0 * (a / 9.0).cos();
            let zy = -(b - 8.5) / 9.0;
            let n = normalise([-zx, -zy, 1.0]).unwrap_or([0.0, 0.0, 1.0]);
            (
                [a, b, z],
                n,
                // Geodesic coordinate approximated by the arc length of the
                // x-section through y = b (exact for the sinusoid test only
                // on sections; the knee is not used for transmission tests).
                a,
            )
        }
        Surface::Sphere { radius: r } => {
            let z = (r * r - a * a - b * b).max(0.0).sqrt();
            (
                [a, b, z],
                [a / r, b / r, z / r],
                r * (a / r).clamp(-1.0, 1.0).asin(),
            )
        }
        Surface::Cylinder { radius: r } => {
            let z = (r * r - a * a).max(0.0).sqrt();
            (
                [a, b, z],
                [a / r, 0.0, z / r],
                r * (a / r).clamp(-1.0, 1.0).asin(),
            )
        }
    }
}

/// A Gaussian random field on the lattice with the given Sq and correlation
/// length: white noise smoothed by a separable Gaussian kernel, rescaled to
/// the exact target Sq.
fn random_field(nu: usize, nv: usize, spacing: f64, sq: f64, corr: f64, rng: &mut Rng) -> Vec<f64> {
    let white: Vec<f64> = (0..nu * nv).map(|_| rng.normal()).collect();
    let sigma = (corr / spacing).max(0.5);
    let half = (3.0 * sigma).ceil() as isize;
    let kernel: Vec<f64> = (-half..=half)
        .map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let blur = |data: &[f64], along_i: bool| -> Vec<f64> {
        let mut out = vec![0.0; data.len()];
        for i in 0..nu {
            for j in 0..nv {
                let mut s = 0.0;
                for (t, &w) in kernel.iter().enumerate() {
                    let o = t as isize - half;
                    let (ii, jj) = if along_i {
                        (i as isize + o, j as isize)
                    } else {
                        (i as isize, j as isize + o)
                    };
                    if ii >= 0 && jj >= 0 && (ii as usize) < nu && (jj as usize) < nv {
                        s += w * data[ii as usize * nv + jj as usize];
                    }
                }
                out[i * nv + j] = s;
            }
        }
        out
    };
    let field = blur(&blur(&white, true), false);
    let mean = field.iter().sum::<f64>() / field.len() as f64;
    let rms = (field.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / field.len() as f64).sqrt();
    field.iter().map(|x| (x - mean) / rms * sq).collect()
}

/// Generates a scan.
pub fn generate(spec: &ScanSpec) -> Generated {
    let mut rng = Rng::new(spec.seed);
    let paper = paper_surface();
    let (nu, nv) = (spec.nu, spec.nv);
    let random = spec
        .texture
        .random
        .map(|(sq, corr)| random_field(nu, nv, spec.spacing, sq, corr, &mut rng));
    let mut scan = Scan::new(nu, nv);
    let mut truth = vec![None; nu * nv];
    let (cx, cy) = match spec.surface {
        Surface::Sphere { .. } | Surface::Cylinder { .. } | Surface::Plane => (
            (nu - 1) as f64 * spec.spacing / 2.0,
            (nv - 1) as f64 * spec.spacing / 2.0,
        ),
        _ => (0.0, 0.0),
    };
    for i in 0..nu {
        for j in 0..nv {
            let (a, b) = match spec.surface {
                Surface::Paper => (
                    i as f64 / (nu - 1).max(1) as f64,
                    j as f64 / (nv - 1).max(1) as f64,
                ),
                _ => (
                    i as f64 * spec.spacing - cx + spec.jitter * rng.normal(),
                    j as f64 * spec.spacing - cy + spec.jitter * rng.normal(),
                ),
            };
            let (form, n, s) = nominal(&spec.surface, &paper, a, b);
            let mut tex = 0.0;
            if let Some((amp, wl)) = spec.texture.sine {
                tex += amp * (2.0 * PI * s / wl).cos();
            }
            if let Some(f) = &random {
                tex += f[i * nv + j];
            }
            let p = [
                form[0] + tex * n[0],
                form[1] + tex * n[1],
                form[2] + tex * n[2],
            ];
            scan.set(i, j, p);
            truth[i * nv + j] = Some(Truth {
                form,
                normal: n,
                texture: tex,
            });
        }
    }
    Generated { scan, truth }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generation_is_bit_for_bit_reproducible_for_a_seed() {
        for surface in [
            Surface::Paper,
            Surface::Knee,
            Surface::Sphere { radius: 10.0 },
        ] {
            let spec = ScanSpec::for_surface(surface);
            let a = generate(&spec).scan.to_csv();
            let b = generate(&spec).scan.to_csv();
            assert_eq!(a, b);
            let other = generate(&ScanSpec { seed: 2, ..spec }).scan.to_csv();
            assert_ne!(a, other);
        }
    }

    #[test]
    fn random_texture_has_the_requested_sq_along_the_normal() {
        let mut spec = ScanSpec::for_surface(Surface::Sphere { radius: 20.0 });
        spec.texture = Texture {
            sine: None,
            random: Some((0.002, 0.2)),
        };
        let g = generate(&spec);
        let sq = (g
            .truth
            .iter()
            .flatten()
            .map(|t| t.texture * t.texture)
            .sum::<f64>()
            / g.truth.len() as f64)
            .sqrt();
        assert!((sq - 0.002).abs() < 1e-12);
        for (k, t) in g.truth.iter().enumerate() {
            let t = t.unwrap();
            let p = g.scan.nodes[k].unwrap();
            let d: f64 = (0..3).map(|c| (p[c] - t.form[c]) * t.normal[c]).sum();
            assert!((d - t.texture).abs() < 1e-12);
        }
    }
}
