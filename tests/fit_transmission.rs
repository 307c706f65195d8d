//! The F-operator against exact answers: a plane carrying a known sinusoid,
//! where the right residual is the sinusoid itself.
//!
//! - `control_points = "auto"` leaves at least 90 % of a sinusoid of the
//!   cut-off's wavelength in the residual, along both lattice directions
//!   (it keeps λf, 5 λc by default: tests/waviness_band.rs);
//! - the reported `fit.transmission` is what the real (nonlinear, parameter
//!   corrected) fit does to a sinusoid, measured on its residual;
//! - explicit counts give the documented transmission: that of the
//!   cardinal cubic spline projection of a knot spacing Δ,
//!   `R(ω) = sinc⁸(ω/2) / Σ_k sinc⁸(ω/2 + πk)`, `ω = 2πΔ/λ`, where the
//!   patch holds many spans, and the finite-patch table of
//!   docs/metrology.md where it holds few;
//! - a plane-only fit and the auto fit are invariant under a rigid tilt.

mod common;

use common::plane_fit;
use freeformd::areal::Parameter;
use freeformd::pipeline::{process, ProcessSettings, Processed};
use freeformd::scan::Scan;
use freeformd::surface::{ControlPoints, FitSettings};
use std::f64::consts::PI;

/// A plane patch `side` mm square at spacing `h`, tilted (z = 5 + 0.01 x −
/// 0.02 y), carrying `z_extra(x, y)` along its normal's direction z (the
/// tilt is small, so the normal residual is the extra height times
/// cos(tilt), taken into account by the callers through `cos_tilt`).
fn plane_with(side: f64, h: f64, z_extra: impl Fn(f64, f64) -> f64) -> Scan {
    let n = (side / h).round() as usize + 1;
    let mut s = Scan::new(n, n);
    for i in 0..n {
        for j in 0..n {
            let (x, y) = (i as f64 * h, j as f64 * h);
            s.set(i, j, [x, y, 5.0 + 0.01 * x - 0.02 * y + z_extra(x, y)]);
        }
    }
    s
}

/// cos of the plane's tilt: the normal residual of a height `e` is `e·cos`.
fn cos_tilt() -> f64 {
    1.0 / (1.0 + 0.01f64.powi(2) + 0.02f64.powi(2)).sqrt()
}

fn settings(control_points: ControlPoints, cutoff: f64) -> ProcessSettings {
    let mut s = ProcessSettings {
        fit: FitSettings {
            control_points,
            ..FitSettings::default()
        },
        ..ProcessSettings::default()
    };
    s.filter.cutoffs_mm = vec![cutoff];
    s
}

/// The share of `wave` (per measured node) left in the fit's residual
/// over the nodes the first cut-off evaluates: `<r, s> / <s, s>`.
fn kept(p: &Processed, wave: &[f64]) -> f64 {
    let evaluated = &p.filters[0].evaluated;
    let (mut num, mut den) = (0.0, 0.0);
    for (k, foot) in p.fit.feet.iter().enumerate() {
        if evaluated[k] {
            num += foot.residual * wave[k];
            den += wave[k] * wave[k];
        }
    }
    num / den
}

/// The sinusoid `a sin(2π t / λ + φ)` at every node, `t` = x (along u) or
/// y (along v), as a normal residual.
fn wave_of(scan: &Scan, a: f64, lambda: f64, phase: f64, along_u: bool) -> Vec<f64> {
    scan.iter_measured()
        .map(|(_, _, p)| {
            let t = if along_u { p[0] } else { p[1] };
            a * cos_tilt() * (2.0 * PI * t / lambda + phase).sin()
        })
        .collect()
}

fn sinusoid_plane(side: f64, h: f64, a: f64, lambda: f64, phase: f64, along_u: bool) -> Scan {
    plane_with(side, h, |x, y| {
        let t = if along_u { x } else { y };
        a * (2.0 * PI * t / lambda + phase).sin()
    })
}

/// The cardinal cubic spline projection's transmission at ω = 2πΔ/λ.
fn cardinal_removed(knot_spacing: f64, lambda: f64) -> f64 {
    let sinc = |x: f64| if x == 0.0 { 1.0 } else { x.sin() / x };
    let half = PI * knot_spacing / lambda;
    let den: f64 = (-20..=20).map(|k| sinc(half + PI * k as f64).powi(8)).sum();
    sinc(half).powi(8) / den
}

#[test]
fn the_auto_fit_leaves_at_least_90_percent_of_a_sinusoid_of_the_cutoff() {
    // 4 mm square at λc/20 spacing, λc = 0.8 mm, amplitude 1 µm: the auto
    // rule keeps λf = 4 mm (5 λc), which on a patch this short only the
    // least-squares plane does (and even it takes part of λf: the waviness
    // band's warning, not the cut-off's).
    let (side, h, lc, a) = (4.0, 0.04, 0.8, 0.001);
    for along_u in [true, false] {
        for phase in [0.0, PI / 2.0] {
            let scan = sinusoid_plane(side, h, a, lc, phase, along_u);
            let p = process(&scan, &settings(ControlPoints::Auto, lc)).unwrap();
            assert_eq!(p.fit.kind, freeformd::surface::SurfaceKind::Plane, "auto");
            let wave = wave_of(&scan, a, lc, phase, along_u);
            let kept = kept(&p, &wave);
            assert!(kept >= 0.9, "along u {along_u}, phase {phase}: kept {kept}");
            let removed = &p.transmission[0].removed[0];
            let reported = if along_u { removed.u } else { removed.v }.unwrap();
            assert!(reported <= 0.1, "reported removal {reported}");
            let cutoff_warning =
                |w: &freeformd::pipeline::Warning| w.message.contains("(the longest cut-off)");
            assert!(!p.filters[0].warnings.iter().any(cutoff_warning));
        }
    }
}

#[test]
fn the_reported_transmission_is_what_the_fit_does_to_a_sinusoid() {
    // The report is the two-phase average of the linearised fit; the real
    // fit of each phase, measured on its residual, must agree within 0.01
    // (the parameter correction's second-order effect at a 1 µm amplitude
    // is far smaller; the phases differ by the patch's boundaries).
    let (side, h, lc, a) = (4.0, 0.04, 0.8, 0.001);
    for (counts, along_u) in [((13, 13), true), ((9, 17), false), ((23, 23), true)] {
        let cp = ControlPoints::Explicit(counts.0, counts.1);
        for (m, lambda) in [lc, 2.0 * lc, 4.0 * lc].into_iter().enumerate() {
            let mut kept_sum = 0.0;
            let mut reported = None;
            for phase in [0.0, PI / 2.0] {
                let scan = sinusoid_plane(side, h, a, lambda, phase, along_u);
                let p = process(&scan, &settings(cp, lc)).unwrap();
                let wave = wave_of(&scan, a, lambda, phase, along_u);
                kept_sum += kept(&p, &wave);
                let r = &p.transmission[0].removed[m];
                assert_eq!(r.wavelength_mm, lambda);
                reported = if along_u { r.u } else { r.v };
            }
            let measured = 1.0 - kept_sum / 2.0;
            let reported = reported.unwrap();
            assert!(
                (measured - reported).abs() < 0.01,
                "{counts:?} λ {lambda}: measured removal {measured}, reported {reported}"
            );
        }
    }
}

#[test]
fn explicit_counts_give_the_documented_transmission() {
    // Knot spacing Δ = side / spans on a 4 mm patch, λc = 0.8 mm. Where the
    // patch holds at least ten spans, the cardinal formula holds: within
    // 0.01 where it is flat (near 0 or 1) and 0.15 at the half point
    // (λ = 2Δ), where the slope is steepest. On fewer spans, with under
    // three wavelengths on the patch, the fit follows a long sinusoid like
    // a polynomial and removes far more than the formula says: those rows
    // are the table of docs/metrology.md (the finite-patch truth, checked
    // against the real fit by the test above), to 0.01.
    let (side, h, lc) = (4.0, 0.04, 0.8);
    let scan = plane_with(side, h, |x, y| 1e-4 * ((7.3 * x).sin() + (5.1 * y).cos()));
    let table: [(usize, [f64; 3]); 2] = [
        (2, [-0.0175, 0.0633, 0.9481]),
        (4, [0.0108, 0.6040, 0.9977]),
    ];
    for spans in [2usize, 4, 10, 20] {
        let spacing = side / spans as f64;
        let cp = ControlPoints::Explicit(spans + 3, spans + 3);
        let p = process(&scan, &settings(cp, lc)).unwrap();
        // The first three probes are λc, 2 λc and 4 λc (the fourth is λf).
        for (m, r) in p.transmission[0].removed.iter().take(3).enumerate() {
            let cardinal = cardinal_removed(spacing, r.wavelength_mm);
            let (expected, tol) = match table.iter().find(|t| t.0 == spans) {
                Some((_, row)) => (row[m], 0.01),
                None if (0.1..0.9).contains(&cardinal) => (cardinal, 0.15),
                None => (cardinal, 0.01),
            };
            for (d, got) in [('u', r.u.unwrap()), ('v', r.v.unwrap())] {
                assert!(
                    (got - expected).abs() < tol,
                    "Δ {spacing} λ {} along {d}: removed {got}, expected {expected} (cardinal {cardinal})",
                    r.wavelength_mm
                );
            }
        }
    }
}

#[test]
fn a_fit_that_removes_the_cutoff_band_is_warned_about() {
    let (side, h, lc) = (4.0, 0.04, 0.8);
    let scan = plane_with(side, h, |x, y| 1e-4 * (7.3 * x).sin() * (5.1 * y).cos());
    let p = process(&scan, &settings(ControlPoints::Explicit(23, 23), lc)).unwrap();
    let w = p.filters[0]
        .warnings
        .iter()
        .find(|w| w.message.contains("the reference surface removes"))
        .map(|w| &w.message)
        .expect("a warning");
    assert!(w.contains("wavelength 0.8 mm (the longest cut-off)"), "{w}");
    assert!(w.contains("control_points = \"auto\""), "{w}");
    let p = process(&scan, &settings(ControlPoints::Auto, lc)).unwrap();
    let cutoff_warning =
        |w: &freeformd::pipeline::Warning| w.message.contains("(the longest cut-off)");
    assert!(!p.filters[0].warnings.iter().any(cutoff_warning));
}

/// A rigid rotation by `angle` about the y axis, then a shift.
fn tilted(scan: &Scan, angle: f64) -> Scan {
    let (c, s) = (angle.cos(), angle.sin());
    let mut t = Scan::new(scan.nu, scan.nv);
    for (i, j, p) in scan.iter_measured() {
        t.set(
            i,
            j,
            [
                c * p[0] + s * p[2] + 3.0,
                p[1] - 1.0,
                -s * p[0] + c * p[2] + 0.5,
            ],
        );
    }
    t
}

#[test]
fn a_plane_only_fit_and_the_auto_fit_are_invariant_under_a_tilt() {
    // Random-looking texture of about 1 µm on a 4 mm plane; a tilted copy
    // must give the same height parameters to 1e-9 relative (the issue
    // measured 6e-11 for the plane-only fit's Sq).
    let texture = |x: f64, y: f64| {
        1e-3 * ((17.0 * x + 3.0 * y).sin() * (11.0 * y - 5.0 * x).cos() + 0.4 * (29.0 * x).sin())
    };
    let scan = plane_with(4.0, 0.04, texture);
    let copy = tilted(&scan, 0.2);
    let mut auto = ProcessSettings::default();
    // 2.5 mm on a 4 mm patch leaves 60 evaluated nodes, where Sku differs
    // by 2e-8 relative between the copies: not a useful check.
    auto.filter.cutoffs_mm = vec![0.25, 0.8];
    let plane_only = plane_fit(auto.filter.clone());
    for st in [plane_only, auto] {
        let a = process(&scan, &st).unwrap();
        let b = process(&copy, &st).unwrap();
        for (fa, fb) in a.filters.iter().zip(&b.filters) {
            for (pa, pb) in [(&fa.roughness, &fb.roughness), (&fa.waviness, &fb.waviness)] {
                let (pa, pb) = (pa.as_ref().unwrap(), pb.as_ref().unwrap());
                for par in Parameter::ALL {
                    let (x, y) = (pa.get(par), pb.get(par));
                    // Heights to 1e-9 relative plus 1e-12 mm (round-off of
                    // coordinates of 5 mm is 1e-15 mm; the waviness of a
                    // 1 µm texture at 0.8 mm has Sp of 0.016 µm); the
                    // normalised moments, of order 1 and sums of cancelling
                    // terms, to 1e-8 absolute. Smr1 and Smr2 are read off
                    // the inverse of the material ratio curve at a height
                    // the least-squares line gives: a height round-off δ
                    // moves them by δ times the height density (measured
                    // 1.1e-9 relative), so 1e-8 relative.
                    let tol = match par {
                        Parameter::Ssk | Parameter::Sku => 1e-8,
                        Parameter::Smr1 | Parameter::Smr2 => 1e-8 * x.abs(),
                        _ => 1e-9 * x.abs() + 1e-12,
                    };
                    assert!(
                        (x - y).abs() <= tol,
                        "{:?} λc {} {par:?}: {x} against {y}",
                        st.fit.control_points,
                        fa.cutoff_mm
                    );
                }
            }
        }
    }
}
