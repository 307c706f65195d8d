//! The CAD reference against the default spline reference on the 200 ×
//! 140 lattice of `tests/cad_reference.rs` (a 30 × 21 mm freeform B-spline
//! face with 4 mm of sag, texture and waviness along the normal), in
//! process (the library, not the binary), median of 5 runs each:
//!
//!     cargo bench --bench cad
//!
//! "reference" is the stage that makes the reference surface and the feet
//! (the fit and its foot points; the CAD face's closest points, and its
//! alignment rounds); "total" the whole `pipeline::process`. The STEP file
//! is parsed once, as the daemon does (its time is printed apart).

#[path = "../tests/common/freeform.rs"]
mod freeform;

use freeformd::config::cad_reference;
use freeformd::pipeline::{process, FilterSettings, ProcessSettings, Reference};
use freeformd::scan::Scan;
use freeformd::surface::Align;
use std::time::Instant;

fn scan() -> Scan {
    let (nu, nv) = (200, 140);
    let mut s = Scan::new(nu, nv);
    for i in 0..nu {
        for j in 0..nv {
            let (u, v) = (i as f64 / (nu - 1) as f64, j as f64 / (nv - 1) as f64);
            let (p, _, _, n) = freeform::exact(u, v);
            let (x, y) = (freeform::LX * u, freeform::LY * v);
            let d = 1e-3 * (2.0 * std::f64::consts::PI * (x + 0.3 * y) / 0.45).sin()
                + 2e-3 * (2.0 * std::f64::consts::PI * y / 3.0).cos();
            s.set(i, j, [0, 1, 2].map(|a| p[a] + d * n[a]));
        }
    }
    s
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let dir = std::env::temp_dir().join(format!("freeformd-bench-cad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let path = dir.join("face.stp");
    std::fs::write(&path, freeform::freeform_step(false, 1.0)).expect("write STEP");
    let t0 = Instant::now();
    let cad = cad_reference(&path, None, Align::None).expect("parse");
    let parse_ms = t0.elapsed().as_secs_f64() * 1e3;
    let aligned = cad_reference(&path, None, Align::Rigid).expect("parse");
    let scan = scan();
    let filter = FilterSettings {
        cutoffs_mm: vec![1.5],
        ..FilterSettings::default()
    };
    println!("STEP parse (once per file version): {parse_ms:.1} ms");
    println!("| reference | reference stage ms | total ms | reference / spline |");
    println!("|---|---|---|---|");
    let mut spline = 0.0;
    for (name, reference) in [
        ("spline (default, auto)", Reference::Fit),
        ("CAD face", cad),
        ("CAD face, align rigid", aligned),
    ] {
        let settings = ProcessSettings {
            reference,
            filter: filter.clone(),
            ..ProcessSettings::default()
        };
        let (mut stage, mut total) = (Vec::new(), Vec::new());
        for _ in 0..5 {
            let t0 = Instant::now();
            let p = process(&scan, &settings).expect("process");
            total.push(t0.elapsed().as_secs_f64() * 1e3);
            stage.push(p.timings.fit + p.timings.foot_points);
        }
        let (s, t) = (median(stage), median(total));
        if spline == 0.0 {
            spline = s;
        }
        println!("| {name} | {s:.1} | {t:.1} | {:.2} |", s / spline);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
