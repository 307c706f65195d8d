//! The S-filter against the exact answer on a plane: the rough part is the
//! S-L band, S-filtered minus L-filtered, whose ISO transmission is
//! `exp(−π(αλs/λ)²) − exp(−π(αλc/λ)²)`, `α = √(ln 2/π)`.

use freeformd::diffusion::gaussian_transmission;
use freeformd::pipeline::{process, FilterSettings, ProcessSettings, Processed};
use freeformd::scan::Scan;
use freeformd::surface::{ControlPoints, FitSettings};
use std::f64::consts::PI;

const LC: f64 = 0.8;
const LS: f64 = 0.25;
/// 64 nodes per λc, 20 per λs.
const H: f64 = LC / 64.0;
/// Nodes along i: 256 spacings, two λc and a half wave of every tested
/// wavelength a whole number of times (zero flux at both ends).
const NU: usize = 257;
const NV: usize = 81;

/// A plane carrying `cos(π m i/256)` µm along i (wavelength 512 h / m), fitted
/// by a plane only, so the residual is the cosine itself (less the plane
/// the fit takes of it, harmonic and so left alone by both filters).
fn processed(m: usize, s_filter_mm: Option<f64>) -> (Processed, Vec<f64>) {
    let mut scan = Scan::new(NU, NV);
    let wave = |i: usize| 1e-3 * (PI * (m * i) as f64 / (NU - 1) as f64).cos();
    for i in 0..NU {
        for j in 0..NV {
            scan.set(i, j, [i as f64 * H, j as f64 * H, 2.0 + wave(i)]);
        }
    }
    let settings = ProcessSettings {
        fit: FitSettings {
            degree: (1, 1),
            control_points: ControlPoints::Explicit(2, 2),
            ..FitSettings::default()
        },
        filter: FilterSettings {
            cutoffs_mm: vec![LC],
            s_filter_mm,
            ..FilterSettings::default()
        },
        ..ProcessSettings::default()
    };
    let p = process(&scan, &settings).expect("a plane is processed");
    let input = p.nodes.iter().map(|&(i, _)| wave(i)).collect();
    (p, input)
}

/// Least-squares amplitude ratio of the rough part to the input cosine over
/// the evaluated nodes, area weighted.
fn rough_transmission(p: &Processed, input: &[f64]) -> f64 {
    let f = &p.filters[0];
    let (mut num, mut den) = (0.0, 0.0);
    for (k, &x) in input.iter().enumerate() {
        if let (true, Some(r)) = (f.evaluated[k], p.rough_at(f, k)) {
            num += p.vertex_area[k] * x * r;
            den += p.vertex_area[k] * x * x;
        }
    }
    num / den
}

#[test]
fn the_rough_part_is_the_s_l_band_within_0_005_of_iso() {
    // m = 64, 32, 16, 8, 4, 2: λ = 0.1, 0.2, 0.4, 0.8, 1.6, 3.2 mm, from
    // below λs to beyond λc.
    for m in [64usize, 32, 16, 8, 4, 2] {
        let lambda = 512.0 * H / m as f64;
        let (p, input) = processed(m, Some(LS));
        assert_eq!(p.filters[0].s_filter_mm, Some(LS));
        let measured = rough_transmission(&p, &input);
        let iso = gaussian_transmission(LS, lambda) - gaussian_transmission(LC, lambda);
        eprintln!("λ = {lambda} mm: S-L band {measured:.5}, ISO {iso:.5}");
        assert!(
            (measured - iso).abs() <= 0.005,
            "λ = {lambda} mm: S-L band transmits {measured:.5}, ISO {iso:.5}"
        );
    }
}

#[test]
fn without_an_s_filter_the_rough_part_is_the_residual_minus_the_smooth_part() {
    let (p, input) = processed(32, None);
    assert!(p.s_filtered.is_none() && p.filters[0].s_filter_mm.is_none());
    let f = &p.filters[0];
    for k in 0..input.len() {
        if let Some(s) = f.smooth[k] {
            assert_eq!(p.rough_at(f, k), Some(p.fit.feet[k].residual - s));
        }
    }
    // λ = 0.2 mm: the high-pass transmits 1 − 0.5^16 to within the
    // discretisation error; the S-L band at λs = 0.25 mm much less.
    let plain = rough_transmission(&p, &input);
    assert!((plain - 1.0).abs() < 0.005, "{plain}");
    let (q, _) = processed(32, Some(LS));
    assert!(rough_transmission(&q, &input) < 0.6);
}

#[test]
fn an_s_filter_not_shorter_than_every_cut_off_is_refused_with_a_sentence() {
    let mut scan = Scan::new(9, 9);
    for i in 0..9 {
        for j in 0..9 {
            scan.set(i, j, [i as f64 * 0.5, j as f64 * 0.5, 0.0]);
        }
    }
    for (s, says) in [
        (0.8, "is not shorter than the cut-off 0.8 mm"),
        (2.0, "is not shorter than the cut-off 0.8 mm"),
        (-1.0, "is not a positive length"),
    ] {
        let settings = ProcessSettings {
            filter: FilterSettings {
                cutoffs_mm: vec![0.8, 2.5],
                s_filter_mm: Some(s),
                ..FilterSettings::default()
            },
            ..ProcessSettings::default()
        };
        let e = process(&scan, &settings).unwrap_err().to_string();
        assert!(e.contains(says), "{s}: {e}");
    }
}
