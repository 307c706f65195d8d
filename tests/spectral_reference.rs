//! Default settings against an exact spectral reference (issue 12's
//! Done-when): a periodic field over a 4 × 4 mm plane at 0.025 mm, made of
//! sinusoids with whole numbers of periods over the patch, so its Fourier
//! transform is exact and the ISO Gaussian's smooth part is each
//! component times `exp(−π(αλc/λ)²)`: the FFT reference in closed form,
//! evaluated on the same nodes and the same evaluated region as freeformd.
//!
//! The reference is levelled as established texture software levels a
//! flat part before its FFT filter: the least-squares plane of the field
//! over the measured nodes (computed here by ordinary least squares, not
//! taken from freeformd) is the form; the Gaussian keeps a plane, so it
//! leaves the roughness alone and comes off the waviness. The field's own
//! plane is not zero: a sinusoid with whole periods over the closed patch
//! still correlates with x (a 2 mm wave along x loses 12 % of its power to
//! it).
//!
//! Measured (`cargo test --test spectral_reference -- --nocapture`), at
//! λc = 0.25 / 0.8 / 2.5 mm, with the default settings (`control_points =
//! "auto"`, which on a patch shorter than two longest cut-offs is the
//! least-squares plane, `surface::auto`): roughness Sq −0.17 / −0.01 /
//! −0.00 %, Sa −0.17 / −0.01 / −0.00 %, waviness Sq −0.63 / −0.74 /
//! −0.55 % (the band λc … λf, λf = 12.5 mm: the 12.5 mm Gaussian passes
//! nothing of these waves, so the truth is still the smooth part at λc;
//! before the band +0.01 / −0.00 / +0.01 %, the difference being the
//! zero-flux diffusion to λf on a patch a third of λf long). Before the automatic fit knew short patches it was one bicubic
//! span here and lost 51–55 % of the waviness; a bilinear patch (degree 1,
//! 2 × 2 control points) still loses 10 % of it to its twist term.

use freeformd::areal::{areal_parameters, Facets, ParameterSettings};
use freeformd::pipeline::{process, ProcessSettings};
use freeformd::scan::Scan;
#[path = "common/periodic.rs"]
mod periodic;

use periodic::{components, field, H, N};

/// The ordinary least-squares plane `a + b x + c y` of `values` at the
/// nodes, solved by Cramer's rule on the 3 × 3 normal equations.
fn ls_plane(xy: &[(f64, f64)], values: &[f64]) -> impl Fn(f64, f64) -> f64 {
    let mut m = [[0.0; 3]; 3];
    let mut r = [0.0; 3];
    for (&(x, y), &z) in xy.iter().zip(values) {
        let basis = [1.0, x, y];
        for a in 0..3 {
            r[a] += basis[a] * z;
            for b in 0..3 {
                m[a][b] += basis[a] * basis[b];
            }
        }
    }
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&m);
    let coef: Vec<f64> = (0..3)
        .map(|k| {
            let mut mk = m;
            for (row, value) in mk.iter_mut().zip(r) {
                row[k] = value;
            }
            det(&mk) / d
        })
        .collect();
    move |x, y| coef[0] + coef[1] * x + coef[2] * y
}

/// Signed relative deviations (roughness Sq, Sa, waviness Sq) from the
/// levelled reference per cut-off, for these settings.
fn deviations(settings: &ProcessSettings) -> Vec<(f64, [f64; 3])> {
    let c = components();
    let mut scan = Scan::new(N, N);
    for i in 0..N {
        for j in 0..N {
            let (x, y) = (i as f64 * H, j as f64 * H);
            scan.set(i, j, [x, y, 3.0 + 0.01 * x + field(&c, x, y, None)]);
        }
    }
    let p = process(&scan, settings).unwrap();
    let xy: Vec<(f64, f64)> = p
        .nodes
        .iter()
        .map(|&(i, j)| (i as f64 * H, j as f64 * H))
        .collect();
    let at = |cutoff| -> Vec<f64> { xy.iter().map(|&(x, y)| field(&c, x, y, cutoff)).collect() };
    let full = at(None);
    let plane = ls_plane(&xy, &full);
    let form: Vec<f64> = xy.iter().map(|&(x, y)| plane(x, y)).collect();
    let mut out = Vec::new();
    for f in &p.filters {
        let gaussian = at(Some(f.cutoff_mm));
        let smooth: Vec<f64> = gaussian.iter().zip(&form).map(|(g, l)| g - l).collect();
        let rough: Vec<f64> = full.iter().zip(&gaussian).map(|(a, g)| a - g).collect();
        let evaluated = |v: usize| f.evaluated[v];
        // Heights only (Sq, Sa): no facets for the slopes.
        let (facets, settings) = (Facets::NONE, ParameterSettings::default());
        let r = areal_parameters(&rough, &p.vertex_area, evaluated, &facets, &settings).unwrap();
        let w = areal_parameters(&smooth, &p.vertex_area, evaluated, &facets, &settings).unwrap();
        let (rm, wm) = (f.roughness.as_ref().unwrap(), f.waviness.as_ref().unwrap());
        let d = [rm.Sq / r.Sq - 1.0, rm.Sa / r.Sa - 1.0, wm.Sq / w.Sq - 1.0];
        out.push((f.cutoff_mm, d));
    }
    out
}

fn print(name: &str, d: &[(f64, [f64; 3])]) {
    for (lc, [sq, sa, wq]) in d {
        eprintln!(
            "{name} λc {lc}: roughness Sq {:+.2} %, Sa {:+.2} %; waviness Sq {:+.2} %",
            sq * 100.0,
            sa * 100.0,
            wq * 100.0
        );
    }
}

fn assert_within_1_and_3_percent(d: &[(f64, [f64; 3])]) {
    for (lc, [sq, sa, wq]) in d {
        assert!(sq.abs() < 0.01 && sa.abs() < 0.01, "λc {lc}: {sq} {sa}");
        assert!(wq.abs() < 0.03, "λc {lc}: waviness {wq}");
    }
}

#[test]
fn default_settings_meet_1_percent_roughness_and_3_percent_waviness_at_every_cutoff() {
    let d = deviations(&ProcessSettings::default());
    print("default", &d);
    assert_within_1_and_3_percent(&d);
}

#[test]
fn on_this_patch_the_default_f_operator_is_the_least_squares_plane() {
    // 4 mm against a longest cut-off of 2.5 mm: no curved fit can tell
    // form from waviness here, so auto takes the plane (surface::auto).
    use freeformd::surface::SurfaceKind;
    let mut scan = Scan::new(N, N);
    for i in 0..N {
        for j in 0..N {
            scan.set(i, j, [i as f64 * H, j as f64 * H, 0.0]);
        }
    }
    let p = process(&scan, &ProcessSettings::default()).unwrap();
    assert_eq!(p.fit.kind, SurfaceKind::Plane);
    let at_longest = &p.transmission.last().unwrap().removed[0];
    let (u, v) = (at_longest.u.unwrap(), at_longest.v.unwrap());
    assert!(u < 0.1 && v < 0.1, "the plane removes {u} / {v} of 2.5 mm");
}

#[test]
fn an_explicit_plane_meets_1_and_3_percent_at_every_cutoff_too() {
    use freeformd::surface::{ControlPoints, FitSettings};
    let settings = ProcessSettings {
        fit: FitSettings {
            control_points: ControlPoints::Plane,
            ..FitSettings::default()
        },
        ..ProcessSettings::default()
    };
    let d = deviations(&settings);
    print("plane", &d);
    assert_within_1_and_3_percent(&d);
}
