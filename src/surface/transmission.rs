//! How much of a sinusoid the reference surface takes away: the F-operator's
//! transmission, measured on the scan's own parameterisation.
//!
//! A normal displacement `s` of the measured points that is small against
//! the form moves the least-squares surface by the least-squares fit of `s`
//! itself at the points' parameters, with the same knots (the fit is linear
//! in the data for fixed parameters; parameter correction changes this only
//! to second order in the slope of `s`). So the share of `s` the fit removes
//! is that of the scalar least-squares fit at the parameters the surface was
//! solved at (the fit's last solve, whose factor is reused; where the fit
//! made none, the final foot parameters, equal to first order), and nothing
//! is assumed about uniform knots or an infinite patch: boundaries, holes
//! and uneven spacing are all in it.
//!
//! For each wavelength λ and lattice direction the probe is a sinusoid of
//! the arc length along that direction's lattice lines on the reference
//! surface, in two phases (sine and cosine, so the answer does not depend
//! on where the crests fall). The removed fraction is the in-phase amplitude
//! of the fitted part, `Σ_φ <P s_φ, s_φ> / Σ_φ <s_φ, s_φ>` over the nodes
//! of interest (for an orthogonal projection P and all nodes, a number in
//! [0, 1]: 0 the fit leaves the sinusoid whole in the residual, 1 it removes
//! it).

use super::bspline::BSplineSurface;
use super::normal_equations::{factored, local_basis, sum_chunk, LocalBasis};
use super::parameterisation::arc_lengths;
use super::types::{Fit, FitError, NormalEquations};
use crate::scan::Scan;
use crate::util::trig::sin_cos_many;
use rayon::prelude::*;

/// One probe: a wavelength, and over which measured nodes (in
/// `Scan::iter_measured` order) its removed fraction is taken.
#[derive(Clone, Copy, Debug)]
pub struct Probe<'a> {
    pub wavelength_mm: f64,
    pub nodes: &'a [bool],
}

/// The fraction of a sinusoid the fit removes along u (lattice index i) and
/// v (index j); `None` where the probe has no node.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Removed {
    pub wavelength_mm: f64,
    pub u: Option<f64>,
    pub v: Option<f64>,
}

/// The removed fraction of every probe, from one factorisation of the
/// fit's normal equations at its foot parameters.
pub fn removed_fractions(
    scan: &Scan,
    fit: &Fit,
    probes: &[Probe],
) -> Result<Vec<Removed>, FitError> {
    Ok(SplineProbes::new(scan, fit)?.removed(probes))
}

/// What every probe of one fit shares: the spline, its normal equations
/// at the parameters it was solved at (factored) and the nodes' arc
/// lengths along the lattice lines. Made once for all the probes a
/// processing asks (the cut-offs' and a kept-wavelength ladder's, five
/// passes on a large patch), not once a pass.
pub struct SplineProbes<'a> {
    surface: &'a BSplineSurface,
    equations: std::borrow::Cow<'a, NormalEquations>,
    arc: Vec<[f64; 2]>,
}

impl<'a> SplineProbes<'a> {
    /// The shared part of `fit`'s probes; an error for a reference that is
    /// no spline (a nominal surface) or whose equations cannot be solved.
    pub fn new(scan: &Scan, fit: &'a Fit) -> Result<SplineProbes<'a>, FitError> {
        let Some(surface) = &fit.surface else {
            return Err(FitError::BadSettings(
                "a nominal reference has no spline to measure the transmission of".into(),
            ));
        };
        // The fit's own last solve where it made one; otherwise the normal
        // equations at the feet (the complete lattice fitted once, the plane).
        let equations = match &fit.normal_equations {
            Some(ne) => std::borrow::Cow::Borrowed(ne),
            None => {
                let params = fit.feet.iter().map(|f| (f.u, f.v)).collect();
                std::borrow::Cow::Owned(factored(params, &surface.knots_u, &surface.knots_v)?)
            }
        };
        Ok(SplineProbes {
            surface,
            equations,
            arc: arc_lengths(scan, &fit.feet),
        })
    }

    /// The removed fraction of every probe.
    pub fn removed(&self, probes: &[Probe]) -> Vec<Removed> {
        if probes.is_empty() {
            return Vec::new();
        }
        let (params, factor) = (&self.equations.params[..], &*self.equations.factor);
        let sums = probe_sums(params, &self.arc, probes, self.surface);
        let n = factor.n();
        let functions = 4 * probes.len();
        // Column-major right-hand sides, one column per function.
        let mut coef = vec![0.0; n * functions];
        for col in 0..n {
            for f in 0..functions {
                let i = col * functions + f;
                coef[f * n + col] = sums.rhs_inside[i] + sums.rhs_outside[i];
            }
        }
        factor.solve_in_place(&mut coef, functions);
        let in_phase = |f: usize| -> f64 {
            (0..n)
                .map(|col| coef[f * n + col] * sums.rhs_inside[col * functions + f])
                .sum()
        };
        probes
            .iter()
            .enumerate()
            .map(|(k, probe)| {
                let fraction = |first: usize| {
                    let norm = sums.norm[first] + sums.norm[first + 1];
                    (norm > 0.0).then(|| (in_phase(first) + in_phase(first + 1)) / norm)
                };
                Removed {
                    wavelength_mm: probe.wavelength_mm,
                    u: fraction(4 * k),
                    v: fraction(4 * k + 2),
                }
            })
            .collect()
    }
}

/// `acc += w · x`, element by element.
fn add_scaled(acc: &mut [f64], w: f64, x: &[f64]) {
    acc.iter_mut().zip(x).for_each(|(a, x)| *a += w * x);
}

/// The sums every probe needs: `Nᵀ s` over the nodes inside the probe's
/// region and over those outside it (their sum is the fit's `Nᵀ s`, over
/// all nodes), and `<s, s>` over the probe's nodes. Function `4k + 2d + φ`
/// is probe k along direction d (0 = u) in phase φ (0 = sine). Each node
/// adds to one of the two halves of a function, so the cost is that of the
/// fit's own right-hand side whatever the regions.
struct ProbeSums {
    rhs_inside: Vec<f64>,
    rhs_outside: Vec<f64>,
    norm: Vec<f64>,
}

impl ProbeSums {
    fn zeros(n: usize, functions: usize) -> ProbeSums {
        ProbeSums {
            rhs_inside: vec![0.0; n * functions],
            rhs_outside: vec![0.0; n * functions],
            norm: vec![0.0; functions],
        }
    }

    fn add(&mut self, other: &ProbeSums) {
        let add = |a: &mut Vec<f64>, b: &Vec<f64>| a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
        add(&mut self.rhs_inside, &other.rhs_inside);
        add(&mut self.rhs_outside, &other.rhs_outside);
        add(&mut self.norm, &other.norm);
    }
}

/// One node's probe values: the arguments `ω·arc` per probe and direction,
/// their sines and cosines, the values in function order, and which probes
/// count the node.
struct NodeValues {
    args: Vec<f64>,
    sin: Vec<f64>,
    cos: Vec<f64>,
    values: Vec<f64>,
    inside: Vec<bool>,
}

impl NodeValues {
    fn new(probes: usize) -> NodeValues {
        NodeValues {
            args: vec![0.0; 2 * probes],
            sin: vec![0.0; 2 * probes],
            cos: vec![0.0; 2 * probes],
            values: vec![0.0; 4 * probes],
            inside: vec![false; probes],
        }
    }

    /// The sinusoids of every probe at arc lengths `arc`, and the node's
    /// region flags; how many probes count it.
    fn at(&mut self, wavenumbers: &[f64], arc: [f64; 2], probes: &[Probe], k: usize) -> usize {
        for (pk, w) in wavenumbers.iter().enumerate() {
            self.args[2 * pk] = w * arc[0];
            self.args[2 * pk + 1] = w * arc[1];
        }
        sin_cos_many(&self.args, &mut self.sin, &mut self.cos);
        for (f, (s, c)) in self
            .values
            .chunks_exact_mut(2)
            .zip(self.sin.iter().zip(&self.cos))
        {
            f[0] = *s;
            f[1] = *c;
        }
        for (flag, probe) in self.inside.iter_mut().zip(probes) {
            *flag = probe.nodes.get(k).copied().unwrap_or(false);
        }
        self.inside.iter().filter(|f| **f).count()
    }
}

fn probe_sums(
    params: &[(f64, f64)],
    arc: &[[f64; 2]],
    probes: &[Probe],
    surface: &BSplineSurface,
) -> ProbeSums {
    let (ku, kv) = (&surface.knots_u, &surface.knots_v);
    let (p, q) = (ku.degree(), kv.degree());
    let ncv = kv.n_ctrl();
    let n = ku.n_ctrl() * ncv;
    let functions = 4 * probes.len();
    let wavenumbers: Vec<f64> = probes
        .iter()
        .map(|pr| 2.0 * std::f64::consts::PI / pr.wavelength_mm)
        .collect();
    let all = probes.len();
    // A node's basis, values and norms; how many probes count it.
    let prepare = |sums: &mut ProbeSums, node: &mut NodeValues, k: usize| {
        let b = local_basis(ku, kv, params[k].0, params[k].1);
        let inside = node.at(&wavenumbers, arc[k], probes, k);
        for (pk, _) in node.inside.iter().enumerate().filter(|f| *f.1) {
            for f in 4 * pk..4 * pk + 4 {
                sums.norm[f] += node.values[f] * node.values[f];
            }
        }
        (b, inside)
    };
    // Contiguous in the function index, so the loops vectorise; only a
    // node inside some probes' regions and outside others' goes probe by
    // probe.
    let add_one = |sums: &mut ProbeSums, node: &NodeValues, b: &LocalBasis, inside: usize| {
        let values = &node.values;
        for r in 0..=p {
            for c in 0..=q {
                let w = b.nu[r] * b.nv[c];
                let base = ((b.a0 + r) * ncv + b.b0 + c) * functions;
                let range = base..base + functions;
                if inside == all {
                    add_scaled(&mut sums.rhs_inside[range], w, values);
                } else if inside == 0 {
                    add_scaled(&mut sums.rhs_outside[range], w, values);
                } else {
                    for (pk, &is_in) in node.inside.iter().enumerate() {
                        let f = base + 4 * pk..base + 4 * pk + 4;
                        let half = if is_in {
                            &mut sums.rhs_inside
                        } else {
                            &mut sums.rhs_outside
                        };
                        add_scaled(&mut half[f], w, &values[4 * pk..4 * pk + 4]);
                    }
                }
            }
        }
    };
    // Two neighbours in one knot cell and one half (the common case in
    // lattice order) in one pass over the cell's rows: half the loads and
    // stores of the sums.
    let add_two = |half: &mut [f64],
                   (n0, b0): (&NodeValues, &LocalBasis),
                   (n1, b1): (&NodeValues, &LocalBasis)| {
        for r in 0..=p {
            for c in 0..=q {
                let (w0, w1) = (b0.nu[r] * b0.nv[c], b1.nu[r] * b1.nv[c]);
                let base = ((b0.a0 + r) * ncv + b0.b0 + c) * functions;
                let row = &mut half[base..base + functions];
                for ((a, x), y) in row.iter_mut().zip(&n0.values).zip(&n1.values) {
                    *a += w0 * x + w1 * y;
                }
            }
        }
    };
    // Fixed chunks (at most 32, so the partial sums stay small) summed in
    // order: the same digits on every run.
    let len = params.len();
    let chunk = sum_chunk(len);
    let partials: Vec<ProbeSums> = (0..len.div_ceil(chunk))
        .into_par_iter()
        .map(|c| {
            let mut sums = ProbeSums::zeros(n, functions);
            let (mut first, mut second) = (NodeValues::new(all), NodeValues::new(all));
            let nodes = c * chunk..((c + 1) * chunk).min(len);
            for k in nodes.clone().step_by(2) {
                let (b0, in0) = prepare(&mut sums, &mut first, k);
                if k + 1 == nodes.end {
                    add_one(&mut sums, &first, &b0, in0);
                    break;
                }
                let (b1, in1) = prepare(&mut sums, &mut second, k + 1);
                let uniform = in0 == in1 && (in0 == 0 || in0 == all);
                if uniform && (b0.a0, b0.b0) == (b1.a0, b1.b0) {
                    let half = match in0 {
                        0 => &mut sums.rhs_outside,
                        _ => &mut sums.rhs_inside,
                    };
                    add_two(half, (&first, &b0), (&second, &b1));
                } else {
                    add_one(&mut sums, &first, &b0, in0);
                    add_one(&mut sums, &second, &b1, in1);
                }
            }
            sums
        })
        .collect();
    let mut total = ProbeSums::zeros(n, functions);
    for s in &partials {
        total.add(s);
    }
    total
}
