//! The simulated parts are realistic enough for the pipeline: fitting the
//! paper and knee scans leaves a residual whose RMS is the injected texture.

use cmm_sim::{generate, ScanSpec, Surface};
use freeformd::pipeline::{process, ProcessSettings};
use freeformd::surface::{ControlPoints, FitSettings};

fn fit_rms(surface: Surface, degree: usize, ctrl: (usize, usize)) -> (f64, f64) {
    let spec = ScanSpec::for_surface(surface);
    let sq = spec.texture.random.map_or(0.0, |r| r.0);
    let g = generate(&spec);
    let settings = ProcessSettings {
        fit: FitSettings {
            degree: (degree, degree),
            control_points: ControlPoints::Explicit(ctrl.0, ctrl.1),
            ..FitSettings::default()
        },
        ..ProcessSettings::default()
    };
    let p = process(&g.scan, &settings).unwrap();
    (p.fit.rms, sq)
}

#[test]
fn paper_and_knee_fit_rms_is_the_injected_sq_within_20_percent() {
    // Tolerance 20 % (issue): the fit absorbs the texture's longest waves
    // (about n_ctrl / n_points of its variance) and adds its own form error.
    // The paper surface needs 10 x 10 quartic control points: its 6 x 6
    // generating net has knots the fit's averaging knots do not reproduce.
    for (surface, degree, ctrl) in [(Surface::Paper, 4, (10, 10)), (Surface::Knee, 3, (14, 17))] {
        let (rms, sq) = fit_rms(surface.clone(), degree, ctrl);
        assert!(
            ((rms - sq) / sq).abs() < 0.2,
            "{surface:?}: RMS {rms} vs Sq {sq}"
        );
    }
}
