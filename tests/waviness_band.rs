//! The waviness band λc … λf (issue 24, item 2) against an independent
//! reference: the ISO Gaussian band-pass `G(λc) f − G(λf) f` of the field
//! put on the part, computed here by direct separable convolution with the
//! ISO weighting function `s(x) = exp(−π (x / (α λ))²) / (α λ)`,
//! `α = √(ln 2 / π)`, on the developed lattice, never by freeformd's filter.
//!
//! The field is made of zero-flux cosines of the developed patch,
//! `cos(π m s / Lx) cos(π n y / Ly)` (s the arc length across, y along the
//! lattice), so its even extension is periodic and every boundary rule
//! agrees on its Gaussian: the convolution reflects at the edges, and is
//! checked against the closed form `exp(−ln 2 (λc / λ)²)` per component.
//! Texture: 40 such components of 0.2–0.4 mm (Sq 1 µm); waviness: 2 µm
//! amplitude at 3 mm across (patch lengths multiples of 1.5 mm for that).
//! Sq is taken over the nodes freeformd evaluated, with its vertex areas as
//! weights (the area-weighted RMS about the mean, written out here).
//!
//! Measured (`cargo test --test waviness_band -- --nocapture`) is in
//! docs/metrology.md, "The waviness band".

mod common;

use common::{csv_rows, process_in};
use freeformd::pipeline::{process, FilterSettings, ProcessSettings, Processed, WarningKind};
use freeformd::scan::Scan;
use std::f64::consts::PI;

const CUTOFF: f64 = 0.8;
/// The default λf: 5 × the longest cut-off.
const TOP: f64 = 4.0;
const KEPT: &str = "keeps 97 % only up to";
/// The form check's warning ([`freeformd::pipeline::WarningKind::FormInWavinessBand`]).
const FORM: &str = "leaves form in the waviness band";

/// How the developed lattice (s across, y along) sits in space.
#[derive(Clone, Copy, Debug)]
enum Shape {
    /// A plane tilted by 3° about y.
    Plane,
    /// A cylinder of this radius (mm) about y, curved across.
    Cylinder(f64),
    /// `z = A cos(2π x / L)` across (A, L in mm), crest in the middle: a
    /// curved form no quadratic follows, with L a bit longer than the
    /// patch. The developed s is its arc length ([`cosine_x`]).
    Cosine(f64, f64),
}

/// The x at arc length `s` from the crest of `z = a cos(2π x / l)`:
/// Newton on the arc length, itself by Simpson's rule (256 intervals; the
/// integrand is smooth, so far below 1e-12 mm).
fn cosine_x(a: f64, l: f64, s: f64) -> f64 {
    let k = 2.0 * PI / l;
    let speed = |x: f64| (1.0 + (a * k * (k * x).sin()).powi(2)).sqrt();
    let arc = |x: f64| {
        let n = 256;
        let h = x / n as f64;
        let inner: f64 = (1..n)
            .map(|i| speed(i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 })
            .sum();
        h / 3.0 * (speed(0.0) + inner + speed(x))
    };
    let mut x = s;
    for _ in 0..50 {
        let step = (arc(x) - s) / speed(x);
        x -= step;
        if step.abs() < 1e-13 {
            break;
        }
    }
    x
}

#[derive(Clone, Copy, Debug)]
struct Patch {
    lx: f64,
    ly: f64,
    h: f64,
    shape: Shape,
}

/// A field component: (m, n, amplitude mm) of `a cos(π m s/Lx) cos(π n y/Ly)`.
type Component = (f64, f64, f64);

impl Patch {
    /// Nodes per side: the lattice ends on the patch's edges (h divides
    /// both lengths), where the zero-flux cosines are even.
    fn nodes(&self) -> (usize, usize) {
        let count = |l: f64| {
            let spans = (l / self.h).round();
            assert!(
                (spans * self.h - l).abs() < 1e-9,
                "{} does not divide {l}",
                self.h
            );
            spans as usize + 1
        };
        (count(self.lx), count(self.ly))
    }

    fn developed(&self, i: usize, j: usize) -> (f64, f64) {
        (i as f64 * self.h, j as f64 * self.h)
    }

    /// The surface point and unit normal at developed (s, y).
    fn place(&self, s: f64, y: f64) -> ([f64; 3], [f64; 3]) {
        match self.shape {
            Shape::Plane => {
                let (c, sn) = (3f64.to_radians().cos(), 3f64.to_radians().sin());
                ([s * c, y, 3.0 + s * sn], [-sn, 0.0, c])
            }
            Shape::Cylinder(r) => {
                let theta = (s - self.lx / 2.0) / r;
                let n = [theta.sin(), 0.0, theta.cos()];
                ([r * n[0], y, r * n[2] - r + 3.0], n)
            }
            Shape::Cosine(a, l) => {
                let (x, k) = (cosine_x(a, l, s - self.lx / 2.0), 2.0 * PI / l);
                let slope = -a * k * (k * x).sin();
                let norm = (1.0 + slope * slope).sqrt();
                (
                    [x, y, 3.0 + a * (k * x).cos()],
                    [-slope / norm, 0.0, 1.0 / norm],
                )
            }
        }
    }

    fn wavelength(&self, (m, n, _): Component) -> f64 {
        2.0 / ((m / self.lx).powi(2) + (n / self.ly).powi(2)).sqrt()
    }

    /// The texture (40 components of 0.2–0.4 mm, Sq 1 µm) and the 3 mm
    /// waviness across, 2 µm amplitude.
    fn components(&self) -> Vec<Component> {
        let mut seed: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut rnd = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let count = 40;
        // A product of two cosines has mean square a²/4.
        let a = 2.0 * 1e-3 / (count as f64).sqrt();
        let mut c: Vec<Component> = (0..count)
            .map(|_| {
                let (lambda, phi) = (0.2 + 0.2 * rnd(), 0.1 + 1.37 * rnd());
                let m = (2.0 * self.lx * phi.cos() / lambda).round().max(1.0);
                let n = (2.0 * self.ly * phi.sin() / lambda).round().max(1.0);
                (m, n, a)
            })
            .collect();
        c.push((2.0 * self.lx / 3.0, 0.0, 2e-3));
        c
    }

    fn field_at(c: &[Component], p: &Patch, s: f64, y: f64) -> f64 {
        c.iter()
            .map(|&(m, n, a)| a * (PI * m * s / p.lx).cos() * (PI * n * y / p.ly).cos())
            .sum()
    }

    /// The field on the lattice, row-major in (i, j).
    fn field(&self, c: &[Component]) -> Vec<f64> {
        let (nu, nv) = self.nodes();
        let mut f = Vec::with_capacity(nu * nv);
        for i in 0..nu {
            for j in 0..nv {
                let (s, y) = self.developed(i, j);
                f.push(Self::field_at(c, self, s, y));
            }
        }
        f
    }

    fn scan(&self, c: &[Component]) -> Scan {
        let (nu, nv) = self.nodes();
        let mut scan = Scan::new(nu, nv);
        for i in 0..nu {
            for j in 0..nv {
                let (s, y) = self.developed(i, j);
                let (p, n) = self.place(s, y);
                let d = Self::field_at(c, self, s, y);
                scan.set(i, j, [0, 1, 2].map(|a| p[a] + d * n[a]));
            }
        }
        scan
    }
}

/// `k` folded into `0..n` by reflection at both ends (the even extension,
/// period 2(n − 1)).
fn mirror(k: isize, n: usize) -> usize {
    let period = 2 * (n as isize - 1);
    let m = k.rem_euclid(period);
    (if m > n as isize - 1 { period - m } else { m }) as usize
}

/// The ISO Gaussian (cut-off `cutoff`) of a row-major nu × nv field at
/// spacing h: the sampled weighting function to ±3 α λc, normalised,
/// along i and then along j, reflecting at the edges.
fn gaussian(values: &[f64], nu: usize, nv: usize, h: f64, cutoff: f64) -> Vec<f64> {
    let alpha = (2f64.ln() / PI).sqrt();
    let reach = (3.0 * alpha * cutoff / h).ceil() as isize;
    let w: Vec<f64> = (-reach..=reach)
        .map(|k| (-PI * (k as f64 * h / (alpha * cutoff)).powi(2)).exp())
        .collect();
    let total: f64 = w.iter().sum();
    let w: Vec<f64> = w.iter().map(|x| x / total).collect();
    let pass = |get: &dyn Fn(usize, usize) -> f64, along_i: bool| -> Vec<f64> {
        let mut out = vec![0.0; nu * nv];
        for i in 0..nu {
            for j in 0..nv {
                out[i * nv + j] = (-reach..=reach)
                    .zip(&w)
                    .map(|(k, wk)| match along_i {
                        true => wk * get(mirror(i as isize + k, nu), j),
                        false => wk * get(i, mirror(j as isize + k, nv)),
                    })
                    .sum();
            }
        }
        out
    };
    let first = pass(&|i, j| values[i * nv + j], true);
    pass(&|i, j| first[i * nv + j], false)
}

/// ISO's transmission of a sinusoid of wavelength `lambda` by the
/// Gaussian of cut-off `cutoff`.
fn transmission(cutoff: f64, lambda: f64) -> f64 {
    (-(2f64.ln()) * (cutoff / lambda).powi(2)).exp()
}

/// The area-weighted RMS about the area-weighted mean over the evaluated
/// nodes.
fn weighted_sq(values: &[f64], area: &[f64], evaluated: &[bool]) -> f64 {
    let nodes = || {
        values
            .iter()
            .zip(area)
            .zip(evaluated)
            .filter(|(_, &e)| e)
            .map(|((&v, &a), _)| (v, a))
    };
    let total: f64 = nodes().map(|(_, a)| a).sum();
    let mean = nodes().map(|(v, a)| v * a).sum::<f64>() / total;
    (nodes().map(|(v, a)| a * (v - mean).powi(2)).sum::<f64>() / total).sqrt()
}

/// What one patch gave: the signed relative deviations of roughness and
/// waviness Sq from the reference, freeformd's waviness warning if any.
#[derive(Debug)]
struct Outcome {
    rough: f64,
    wavy: f64,
    wavy_sq_um: f64,
    kept_mm: Option<f64>,
    warning: Option<String>,
    /// The form check's estimate (µm) and warning.
    leak_um: Option<f64>,
    form_warning: Option<String>,
    fit: String,
}

fn default_settings() -> ProcessSettings {
    ProcessSettings {
        filter: FilterSettings {
            cutoffs_mm: vec![CUTOFF],
            ..FilterSettings::default()
        },
        ..ProcessSettings::default()
    }
}

/// Runs freeformd with default settings (λc 0.8) on the patch and compares.
fn run(p: &Patch) -> (Outcome, Processed) {
    let c = p.components();
    let (nu, nv) = p.nodes();
    let field = p.field(&c);
    let smooth_c = gaussian(&field, nu, nv, p.h, CUTOFF);
    let smooth_f = gaussian(&field, nu, nv, p.h, TOP);
    // The convolution against the closed form per component, at a node in
    // the middle (the test's own check: 1e-6 of the amplitude sum).
    let (i0, j0) = (nu / 2, nv / 3);
    let (s0, y0) = p.developed(i0, j0);
    let closed = |cutoff: f64| -> f64 {
        c.iter()
            .map(|&k| {
                let t = transmission(cutoff, p.wavelength(k));
                t * Patch::field_at(&[k], p, s0, y0)
            })
            .sum()
    };
    for (conv, cutoff) in [(&smooth_c, CUTOFF), (&smooth_f, TOP)] {
        let d = conv[i0 * nv + j0] - closed(cutoff);
        assert!(
            d.abs() < 1e-9,
            "the convolution misses the closed form by {d} mm"
        );
    }
    let processed = process(&p.scan(&c), &default_settings()).unwrap();
    let f = &processed.filters[0];
    assert_eq!(f.waviness_band_mm, [CUTOFF, TOP]);
    let at = |v: &[f64]| -> Vec<f64> {
        processed
            .nodes
            .iter()
            .map(|&(i, j)| v[i * nv + j])
            .collect()
    };
    let band: Vec<f64> = smooth_c.iter().zip(&smooth_f).map(|(a, b)| a - b).collect();
    let rough: Vec<f64> = field.iter().zip(&smooth_c).map(|(a, b)| a - b).collect();
    let area = &processed.vertex_area;
    let expected_w = weighted_sq(&at(&band), area, &f.evaluated);
    let expected_r = weighted_sq(&at(&rough), area, &f.evaluated);
    let (rm, wm) = (f.roughness.as_ref().unwrap(), f.waviness.as_ref().unwrap());
    let outcome = Outcome {
        rough: rm.Sq / expected_r - 1.0,
        wavy: wm.Sq / expected_w - 1.0,
        wavy_sq_um: wm.Sq * 1e3,
        kept_mm: f.waviness_kept_mm,
        warning: f
            .warnings
            .iter()
            .find(|w| w.message.contains(KEPT))
            .map(|w| w.message.clone()),
        leak_um: f.form_leak_mm.map(|l| l * 1e3),
        form_warning: f
            .warnings
            .iter()
            .find(|w| w.kind == WarningKind::FormInWavinessBand)
            .map(|w| w.message.clone()),
        fit: match &processed.fit.surface {
            Some(s) => format!(
                "{:?} degree ({}, {}), {} x {}",
                processed.fit.kind,
                s.knots_u.degree(),
                s.knots_v.degree(),
                s.ncu(),
                s.knots_v.n_ctrl()
            ),
            None => format!("{:?}", processed.fit.kind),
        },
    };
    eprintln!(
        "{:?} {} x {} mm: {}: roughness Sq {:+.3} %, waviness Sq {:.4} µm ({:+.2} % of {:.4}), kept {:?}, form leak {:?} µm, form warning {}",
        p.shape,
        p.lx,
        p.ly,
        outcome.fit,
        outcome.rough * 100.0,
        outcome.wavy_sq_um,
        outcome.wavy * 100.0,
        expected_w * 1e3,
        outcome.kept_mm,
        outcome.leak_um,
        outcome.form_warning.is_some()
    );
    if let Some(w) = &outcome.form_warning {
        assert!(w.contains(FORM) && w.contains("CAD reference"), "{w}");
    }
    (outcome, processed)
}

/// Within 3 % of the band, or warned: with the wavelength the fit keeps,
/// or of the form it leaves. Within 3 % the form check stays quiet (no
/// false alarm where the band is met).
fn met_or_warned(what: &str, o: &Outcome) {
    assert!(o.rough.abs() < 0.01, "{what}: roughness {}", o.rough);
    if o.wavy.abs() < 0.03 {
        assert!(o.form_warning.is_none(), "{what}: the band is met: {o:?}");
        return;
    }
    if o.form_warning.is_some() {
        return;
    }
    let (Some(w), Some(kept)) = (&o.warning, o.kept_mm) else {
        panic!(
            "{what}: waviness {:+.2} % of its band and no warning",
            o.wavy * 100.0
        );
    };
    assert!(kept < TOP && w.contains(KEPT), "{what}: {w}");
}

#[test]
fn default_settings_on_a_12_mm_plane_meet_1_percent_roughness_and_3_percent_of_the_band() {
    let p = Patch {
        lx: 12.0,
        ly: 12.0,
        h: 0.04,
        shape: Shape::Plane,
    };
    let (o, processed) = run(&p);
    assert!(o.rough.abs() < 0.01, "roughness {}", o.rough);
    assert!(o.wavy.abs() < 0.03, "waviness {}", o.wavy);
    assert!(o.warning.is_none() && o.kept_mm.is_none(), "{o:?}");
    assert!(o.form_warning.is_none(), "{o:?}");
    let r = processed.filters[0].remainder.unwrap();
    assert!(r.sq >= 0.0 && r.max >= r.sq, "{r:?}");
}

#[test]
fn the_issue_s_patches_meet_3_percent_of_the_band_or_say_which_wavelength_the_fit_keeps() {
    // The issue measured 4, 10 and 20 mm plane patches and a cylinder
    // patch (waviness Sq −85, −66, −52 and −67 % with the old default);
    // here 4.5, 10.5 and 19.5 mm, so the 3 mm waviness is a zero-flux
    // cosine of the patch, and a 10.5 mm patch of a 20 mm cylinder.
    for (l, shape) in [
        (4.5, Shape::Plane),
        (10.5, Shape::Plane),
        (19.5, Shape::Plane),
        (10.5, Shape::Cylinder(20.0)),
    ] {
        let p = Patch {
            lx: l,
            ly: l,
            h: 0.05,
            shape,
        };
        let (o, _) = run(&p);
        met_or_warned(&format!("{shape:?} {l} mm"), &o);
    }
}

#[test]
fn a_small_curved_patch_meets_the_band_or_result_json_names_the_wavelength_the_fit_keeps() {
    // 4.5 mm of a 10 mm cylinder (1.1° a node, 0.25 mm of sag): a plane
    // would leave the form in the band, a quadratic takes part of λf.
    let p = Patch {
        lx: 4.5,
        ly: 4.5,
        h: 0.0375,
        shape: Shape::Cylinder(10.0),
    };
    let (o, _) = run(&p);
    met_or_warned("cylinder R 10, 4.5 mm", &o);
    let (nu, nv) = p.nodes();
    let scan = p.scan(&p.components());
    let points: Vec<(usize, usize, [f64; 3])> = (0..nu)
        .flat_map(|i| (0..nv).map(move |j| (i, j)))
        .filter_map(|(i, j)| scan.get(i, j).map(|q| (i, j, q)))
        .collect();
    let config = "[filter]\ncutoffs_mm = [0.8]\n\n[plots]\nenabled = false\n";
    let (_, r) = process_in("waviness-band-curved", &csv_rows(&points), config);
    let f = &r["filters"][0];
    assert_eq!(f["waviness_band_mm"], serde_json::json!([0.8, 4.0]));
    assert!(f["remainder"]["Sq"].as_f64().is_some(), "{f}");
    let warned = f["warnings"]
        .as_array()
        .unwrap()
        .iter()
        .any(|w| w.as_str().unwrap().contains(KEPT));
    assert_eq!(warned, o.warning.is_some(), "{f}");
    assert_eq!(f["waviness_kept_mm"].as_f64(), o.kept_mm, "{f}");
    if o.wavy.abs() >= 0.03 {
        assert!(
            warned,
            "waviness {:+.2} % of its band and no warning",
            o.wavy * 100.0
        );
    }
}

/// `freeformd process` of the 4.5 mm plane with `args`, in a fresh
/// directory: its exit status, stderr and result.json (if written).
fn process_plane(name: &str, args: &[&str]) -> (bool, String, Option<serde_json::Value>) {
    let p = Patch {
        lx: 4.5,
        ly: 4.5,
        h: 0.05,
        shape: Shape::Plane,
    };
    let scan = p.scan(&p.components());
    let points: Vec<(usize, usize, [f64; 3])> = scan.iter_measured().collect();
    let dir = std::env::temp_dir().join(format!("freeformd-band-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("scan.csv"), csv_rows(&points)).unwrap();
    std::fs::write(dir.join("c.toml"), "[plots]\nenabled = false\n").unwrap();
    let out = dir.join("out");
    let o = std::process::Command::new(common::bin())
        .arg("process")
        .arg(dir.join("scan.csv"))
        .arg("--out")
        .arg(&out)
        .arg("--config")
        .arg(dir.join("c.toml"))
        .args(args)
        .output()
        .unwrap();
    let result = std::fs::read_to_string(out.join("result.json"))
        .ok()
        .map(|t| serde_json::from_str(&t).unwrap());
    let summary = String::from_utf8_lossy(&o.stdout).to_string();
    let stderr = String::from_utf8_lossy(&o.stderr).to_string();
    (o.status.success(), summary + &stderr, result)
}

#[test]
fn waviness_max_sets_the_band_top_and_one_not_above_the_cutoff_is_refused_with_a_sentence() {
    let (ok, text, r) = process_plane("top", &["--cutoff", "0.8", "--waviness-max", "3.5"]);
    assert!(ok, "{text}");
    let r = r.unwrap();
    common::assert_schema("result-file", &r);
    assert_eq!(
        r["filters"][0]["waviness_band_mm"],
        serde_json::json!([0.8, 3.5])
    );
    assert_eq!(r["filters"][0]["remainder"]["above_mm"], 3.5);
    let probes = r["fit"]["transmission"][0]["removed"].as_array().unwrap();
    assert_eq!(probes.last().unwrap()["wavelength_mm"], 3.5);
    assert!(text.contains("waviness (band 0.8–3.5 mm)"), "{text}");
    let (ok, text, _) = process_plane("low", &["--cutoff", "0.8", "--waviness-max", "0.8"]);
    assert!(!ok, "{text}");
    assert!(
        text.contains("the waviness band's top λf 0.8 mm is not longer than the cut-off 0.8 mm"),
        "{text}"
    );
}

#[test]
fn a_curved_non_quadratic_patch_meets_the_band_or_warns_of_the_form_the_fit_leaves() {
    // 19.5 mm across a cosine of 21 mm (and 10.5 mm of one of 12 mm): the
    // quadratic (at 1 µm, the plane) leaves the form's quartic and higher
    // terms, which the band passes in part. On 19.5 mm the fit keeps λf, so
    // main warned of nothing there (+12.7 % at A = 0.03 mm, +99 % at 0.1).
    // Above A 0.1 mm the form's curvature reaches the roughness too.
    let outcomes: Vec<(f64, Outcome)> = [
        (0.1, 19.5),
        (0.03, 19.5),
        (0.01, 19.5),
        (0.003, 19.5),
        (0.03, 10.5),
        (0.01, 10.5),
        (0.001, 10.5),
    ]
    .into_iter()
    .map(|(a, l)| {
        let p = Patch {
            lx: l,
            ly: 10.5,
            h: 0.05,
            shape: Shape::Cosine(a, l + 1.5),
        };
        (a, run(&p).0)
    })
    .collect();
    for (a, o) in &outcomes {
        let what = format!("cosine A {a} mm");
        assert!(o.rough.abs() < 0.01, "{what}: roughness {}", o.rough);
        // Where the fit keeps λf (main was silent there) a waviness 3 % off
        // has the form warning; where it does not, the λf warning is there
        // too (and says the form left can raise the waviness as well).
        let explained = match o.kept_mm {
            None => o.form_warning.is_some(),
            Some(_) => o.warning.is_some(),
        };
        assert!(
            o.wavy.abs() < 0.03 || explained,
            "{what}: waviness {:+.2} % of its band and not warned why",
            o.wavy * 100.0
        );
        assert!(
            o.wavy.abs() >= 0.03 || o.form_warning.is_none(),
            "{what}: {o:?}"
        );
    }
    assert!(
        outcomes
            .iter()
            .any(|(_, o)| o.kept_mm.is_none() && o.wavy > 0.03 && o.form_warning.is_some()),
        "no case where the fit keeps λf and still leaves the band 3 % off"
    );
}

/// The sim's knee as the demo scans it (20 × 12 mm at 0.08 mm, no
/// jitter), 1 µm random texture and 3 µm of 5 mm waviness.
fn condyle() -> freeformd::sim::Generated {
    use freeformd::sim::{generate, ScanSpec, Surface, Texture};
    generate(&ScanSpec {
        surface: Surface::Knee,
        nu: 250,
        nv: 150,
        spacing: 0.08,
        jitter: 0.0,
        texture: Texture {
            sine: Some((0.003, 5.0)),
            random: Some((0.001, 0.1)),
        },
        seed: 1,
    })
}

#[test]
fn the_demo_s_condyle_with_auto_and_a_6_mm_band_warns_of_the_form_the_fit_leaves() {
    let (nu, nv, h, top) = (250, 150, 0.08, 6.0);
    let g = condyle();
    let texture: Vec<f64> = g.truth.iter().map(|t| t.unwrap().texture).collect();
    // The band's truth, approximately: the convolution on the lattice at
    // the grid spacing (the knee's slopes, up to 0.75 along x, stretch the
    // arc length by up to 25 % at its edge, so a few % at most).
    let band: Vec<f64> = gaussian(&texture, nu, nv, h, CUTOFF)
        .iter()
        .zip(gaussian(&texture, nu, nv, h, top))
        .map(|(a, b)| a - b)
        .collect();
    // The demo's cut-offs: the λf test runs on the 2.5 mm cut-off's nodes,
    // where the quadratic keeps λf, so main warned of nothing here.
    let mut settings = default_settings();
    settings.filter.cutoffs_mm = vec![CUTOFF, 2.5];
    settings.filter.waviness_max_mm = Some(top);
    let processed = process(&g.scan, &settings).unwrap();
    assert!(processed
        .filters
        .iter()
        .all(|f| f.waviness_kept_mm.is_none()));
    let f = &processed.filters[0];
    let truth = weighted_sq(&band, &processed.vertex_area, &f.evaluated);
    let measured = f.waviness.as_ref().unwrap().Sq;
    let warning = f
        .warnings
        .iter()
        .find(|w| w.kind == WarningKind::FormInWavinessBand);
    eprintln!(
        "condyle, auto, λf {top}: {:?}, waviness Sq {:.4} µm against the band's {:.4} ({:+.1} %), \
         form leak {:?} µm, warned {}",
        processed.fit.kind,
        measured * 1e3,
        truth * 1e3,
        (measured / truth - 1.0) * 100.0,
        f.form_leak_mm.map(|l| l * 1e3),
        warning.is_some()
    );
    // Far beyond 3 % (and beyond the truth's approximation): main gave it
    // silently; now result.json warns.
    assert!(measured / truth - 1.0 > 0.5, "{measured} {truth}");
    let w = warning.expect("the form warning on the condyle");
    assert!(
        w.message.contains("CAD reference") && !w.invalidates_filter,
        "{w:?}"
    );
    assert!(processed.filters[1]
        .warnings
        .iter()
        .any(|w| w.kind == WarningKind::FormInWavinessBand));
    // The same through `freeformd process`: the filter's sentence and the
    // verdict's typed warning in result.json.
    let points: Vec<(usize, usize, [f64; 3])> = g.scan.iter_measured().collect();
    let config =
        "[filter]\ncutoffs_mm = [0.8, 2.5]\nwaviness_max_mm = 6.0\n\n[plots]\nenabled = false\n";
    let (_, r) = process_in("waviness-band-condyle", &csv_rows(&points), config);
    let sentences = r["filters"][0]["warnings"].as_array().unwrap();
    assert!(
        sentences.iter().any(|s| s.as_str().unwrap().contains(FORM)),
        "{sentences:?}"
    );
    assert!(r["filters"][0]["form_leak_mm"].as_f64().unwrap() > 0.03 * measured);
    let typed = r["verdict"]["warnings"].as_array().unwrap();
    assert!(
        typed.iter().any(|w| w["kind"] == "form_in_waviness_band"
            && w["cutoff_mm"] == 0.8
            && w["invalidates_filter"] == false),
        "{typed:?}"
    );
}
