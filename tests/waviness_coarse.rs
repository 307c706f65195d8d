//! λf's smooth part on the coarse lattice (src/diffusion/coarse.rs) against
//! the same time diffused on the fine lattice: `scheme = "auto"` continues
//! λf from the longest cut-off on every k-th lattice line where the lattice
//! is complete and fine enough; `scheme = "polynomial"` diffuses it on the
//! fine lattice with the cut-offs. Both are held to 1e-4 per mode of the
//! Gaussian, the coarse continuation adds at most 9e-5 (its bias and its
//! interpolation, see the module), so they agree within 3e-4 of the
//! field's amplitude, and the cut-offs' own smooth parts, which the coarse
//! path never touches, are the same to the last digit.

use freeformd::diffusion::Scheme;
use freeformd::pipeline::{process, FilterSettings, ProcessSettings, Processed};
use freeformd::scan::Scan;
use freeformd::surface::{ControlPoints, FitSettings};
use std::f64::consts::PI;

/// 3 × 3 mm at 0.01 mm: λc 0.8 → λf 4 mm, coarse spacing ≤ 0.02 (step 2).
const N: usize = 301;
const H: f64 = 0.01;

/// Zero-flux cosines of the patch (so every boundary rule agrees): a
/// texture at 0.2–0.4 mm, 2 µm of waviness at 1.5 mm and 3 µm of long
/// waves at 3 mm (orthogonal to the plane the fit takes away), on z = 0.
fn field(x: f64, y: f64) -> f64 {
    let l = (N - 1) as f64 * H;
    let c = |m: f64, n: f64| (PI * m * x / l).cos() * (PI * n * y / l).cos();
    0.0005 * (c(15.0, 11.0) + c(23.0, 4.0) + c(9.0, 27.0))
        + 0.002 * c(4.0, 0.0)
        + 0.002 * c(1.0, 3.0)
        + 0.003 * (c(2.0, 0.0) + c(0.0, 2.0))
}

fn run(scheme: Scheme) -> Processed {
    let mut scan = Scan::new(N, N);
    for i in 0..N {
        for j in 0..N {
            let (x, y) = (i as f64 * H, j as f64 * H);
            scan.set(i, j, [x, y, field(x, y)]);
        }
    }
    let settings = ProcessSettings {
        fit: FitSettings {
            control_points: ControlPoints::Plane,
            ..FitSettings::default()
        },
        filter: FilterSettings {
            cutoffs_mm: vec![0.8],
            scheme,
            ..FilterSettings::default()
        },
        ..ProcessSettings::default()
    };
    process(&scan, &settings).unwrap()
}

#[test]
fn lambda_f_on_the_coarse_lattice_agrees_with_lambda_f_on_the_fine_one() {
    let coarse = run(Scheme::Auto { tolerance: 1e-4 });
    let fine = run(Scheme::Polynomial { tolerance: 1e-4 });
    assert_eq!(coarse.factorizations, 0, "auto factorised for λf");
    let (a, b) = (coarse.long_wave.unwrap(), fine.long_wave.unwrap());
    let amplitude = a.iter().map(|x| x.abs()).fold(0.0, f64::max);
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    eprintln!("λf: coarse against fine {worst:.3e} mm of {amplitude:.3e} mm");
    // The 3 mm waves pass λf 4 mm with 0.29 each: the field is there.
    assert!(amplitude > 0.0015, "{amplitude}");
    // Not the same digits: the coarse lattice did diffuse it.
    assert!(
        worst > 0.0,
        "auto did not continue λf on the coarse lattice"
    );
    assert!(worst < 3e-4 * 0.0085, "{worst:.3e} mm");
    let (fc, ff) = (&coarse.filters[0], &fine.filters[0]);
    let (rc, rf) = (
        fc.roughness.as_ref().unwrap(),
        ff.roughness.as_ref().unwrap(),
    );
    assert_eq!(rc.Sq, rf.Sq, "the cut-off's own smooth part changed");
    let (wc, wf) = (fc.waviness.as_ref().unwrap(), ff.waviness.as_ref().unwrap());
    let rel = (wc.Sq / wf.Sq - 1.0).abs();
    eprintln!(
        "waviness Sq {:.6} µm against {:.6} µm: {rel:.2e}",
        wc.Sq * 1e3,
        wf.Sq * 1e3
    );
    assert!(rel < 1e-3, "waviness Sq differs by {rel:.2e}");
}
