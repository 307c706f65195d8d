//! What the benchmarks that publish or serve a result share: one synthetic
//! lattice and a processed, judged result record of it.
// Each benchmark uses its own subset.
#![allow(dead_code)]

use freeformd::config::Config;
use freeformd::output::record::{InputInfo, ResultRecord};
use freeformd::pipeline::{process, ProcessSettings, Processed};
use freeformd::scan::Scan;
use freeformd::surface::{ControlPoints, FitSettings};
use freeformd::verdict::Verdict;
use std::path::Path;

/// `n` × `n` nodes `spacing` mm apart: a parabolic cylinder (form) with
/// 2 µm of texture.
pub fn lattice(n: usize, spacing: f64) -> Scan {
    let mut s = Scan::new(n, n);
    for i in 0..n {
        for j in 0..n {
            let (x, y) = (i as f64 * spacing, j as f64 * spacing);
            let z = 0.05 * (x - 1.0).powi(2) + 0.002 * (12.0 * x).sin() * (9.0 * y).cos();
            s.set(i, j, [x, y, z]);
        }
    }
    s
}

/// [`lattice`] processed with `control` × `control` control points and
/// judged by `cfg`'s tolerance, as the worker would record it.
pub fn processed_record(
    n: usize,
    spacing: f64,
    control: usize,
    cfg: &Config,
) -> Result<(Processed, Verdict, ResultRecord), String> {
    let settings = ProcessSettings {
        fit: FitSettings {
            control_points: ControlPoints::Explicit(control, control),
            ..FitSettings::default()
        },
        ..ProcessSettings::default()
    };
    let p = process(&lattice(n, spacing), &settings).map_err(|e| e.to_string())?;
    let verdict = freeformd::verdict::judge(&p, 1.0, &cfg.tolerance);
    let input = InputInfo::of(Path::new("scan.csv"), b"bench");
    let r = ResultRecord::new(&p, cfg, &input, &verdict, 0.0, 0.0);
    Ok((p, verdict, r))
}
