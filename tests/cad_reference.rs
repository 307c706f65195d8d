//! A CAD face as the reference surface (issue 24, part 1), against a face
//! known in closed form (`tests/common/freeform.rs`: a polynomial written
//! as an exact B-spline, as an exact rational NURBS, as one face of three,
//! in inches, and as an STL), evaluated by the tests from the polynomial,
//! never by freeformd's spline code.
//!
//! The scan: a 200 × 140 lattice over the 30 × 21 mm face (4 mm of sag)
//! at the surface point plus a texture (40 sinusoids of 0.35–0.55 mm in
//! every direction, Sq 1 µm) and a waviness (2 µm amplitude, 3 mm along y:
//! 7 whole periods) along the exact normal, so the exact residual is that
//! field. With λc = 1.5 mm (about 10 node spacings) the texture lies
//! below the cut-off and the waviness above it. "Waviness" is, as the code
//! defines it today, the smooth part of the L-filter at λc; so the fields
//! put in are compared as the ISO Gaussian passes them: each sinusoid
//! times exp(−π(α λc/λ)²) in the smooth part and the rest in the rough
//! part, λ its wavelength along the surface (the metric of the face at the
//! node), and Sq taken over the nodes the filter evaluates. The Gaussian
//! passes 84 % of the 3 mm waviness and 1 % or less of the texture, so
//! both tolerances test the reference, not the filter's shape.

mod common;
#[path = "common/freeform.rs"]
mod freeform;

use freeform::{exact, LX, LY};
use freeformd::areal::{areal_parameters, Facets, ParameterSettings};
use freeformd::cad::file::read_cad_file;
use freeformd::config::cad_reference;
use freeformd::diffusion::gaussian_transmission;
use freeformd::output::record::{AlignmentRecord, Record, ReferenceRecord};
use freeformd::pipeline::{process, FilterSettings, ProcessSettings, Processed};
use freeformd::scan::Scan;
use freeformd::surface::Align;
use nalgebra::{Rotation3, Unit, Vector3};
use std::f64::consts::PI;
use std::path::{Path, PathBuf};
use std::process::Command;

const NU: usize = 200;
const NV: usize = 140;
const CUTOFF: f64 = 1.5;

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("freeformd-cad-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// (wave vector in (x, y) mm⁻¹ · 2π, amplitude mm, phase).
fn components() -> Vec<([f64; 2], f64, f64)> {
    let mut seed: u64 = 0x2545F4914F6CDD1D;
    let mut rnd = || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    let n = 40;
    let amplitude = (2.0 / n as f64).sqrt() * 1e-3;
    let mut c: Vec<([f64; 2], f64, f64)> = (0..n)
        .map(|_| {
            let lambda = 0.35 + 0.2 * rnd();
            let angle = 2.0 * PI * rnd();
            let k = 2.0 * PI / lambda;
            (
                [k * angle.cos(), k * angle.sin()],
                amplitude,
                2.0 * PI * rnd(),
            )
        })
        .collect();
    // The waviness: cos(2π y / 3), 7 whole periods over LY.
    c.push(([0.0, 2.0 * PI / 3.0], 2e-3, 0.0));
    c
}

/// The field at node (i, j): raw, and its ISO Gaussian smooth part.
fn field(c: &[([f64; 2], f64, f64)], u: f64, v: f64) -> (f64, f64) {
    let (x, y) = (LX * u, LY * v);
    // The metric of z(x, y): κ² = |k|² − (k·∇z)² / (1 + |∇z|²).
    let (_, su, sv, _) = exact(u, v);
    let g = [su[2] / LX, sv[2] / LY];
    let g2 = 1.0 + g[0] * g[0] + g[1] * g[1];
    let (mut raw, mut smooth) = (0.0, 0.0);
    for &(k, a, phase) in c {
        let kg = k[0] * g[0] + k[1] * g[1];
        let kappa = (k[0] * k[0] + k[1] * k[1] - kg * kg / g2).sqrt();
        let value = a * (k[0] * x + k[1] * y + phase).cos();
        raw += value;
        smooth += gaussian_transmission(CUTOFF, 2.0 * PI / kappa) * value;
    }
    (raw, smooth)
}

fn uv(i: usize, j: usize) -> (f64, f64) {
    (i as f64 / (NU - 1) as f64, j as f64 / (NV - 1) as f64)
}

/// The scan: surface point plus the field along the exact normal, then
/// `motion`.
fn scan(motion: impl Fn([f64; 3]) -> [f64; 3]) -> Scan {
    let c = components();
    let mut s = Scan::new(NU, NV);
    for i in 0..NU {
        for j in 0..NV {
            let (u, v) = uv(i, j);
            let (p, _, _, n) = exact(u, v);
            let d = field(&c, u, v).0;
            s.set(i, j, motion([0, 1, 2].map(|a| p[a] + d * n[a])));
        }
    }
    s
}

fn settings(path: &Path, face: Option<usize>, align: Align) -> ProcessSettings {
    ProcessSettings {
        reference: cad_reference(path, face, align).unwrap(),
        filter: FilterSettings {
            cutoffs_mm: vec![CUTOFF],
            ..FilterSettings::default()
        },
        ..ProcessSettings::default()
    }
}

/// Measured and expected roughness and waviness Sq (mm) over the nodes
/// the filter evaluated.
fn sq(p: &Processed) -> [(f64, f64); 2] {
    let c = components();
    let f = &p.filters[0];
    let (mut rough, mut smooth) = (Vec::new(), Vec::new());
    for &(i, j) in &p.nodes {
        let (u, v) = uv(i, j);
        let (raw, s) = field(&c, u, v);
        rough.push(raw - s);
        smooth.push(s);
    }
    let evaluated = |v: usize| f.evaluated[v];
    let (facets, ps) = (Facets::NONE, ParameterSettings::default());
    let r = areal_parameters(&rough, &p.vertex_area, evaluated, &facets, &ps).unwrap();
    let w = areal_parameters(&smooth, &p.vertex_area, evaluated, &facets, &ps).unwrap();
    let (rm, wm) = (f.roughness.as_ref().unwrap(), f.waviness.as_ref().unwrap());
    [(rm.Sq, r.Sq), (wm.Sq, w.Sq)]
}

/// Asserts 1 % / 3 % and says by how much.
fn meets_the_fields(what: &str, p: &Processed) -> [f64; 2] {
    let [(r, re), (w, we)] = sq(p);
    let (er, ew) = (r / re - 1.0, w / we - 1.0);
    eprintln!(
        "{what}: roughness Sq {:.4} µm ({:+.3} % of {:.4}), waviness Sq {:.4} µm ({:+.3} % of {:.4}); \
         {} points, median spacing {:.4} mm",
        r * 1e3,
        er * 100.0,
        re * 1e3,
        w * 1e3,
        ew * 100.0,
        we * 1e3,
        p.nodes.len(),
        p.median_spacing_mm
    );
    assert!(er.abs() < 0.01, "{what}: roughness {er}");
    assert!(ew.abs() < 0.03, "{what}: waviness {ew}");
    [r, w]
}

fn write(d: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = d.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn b_spline_feet_equal_the_polynomial_s_points_and_normals() {
    // The B-spline is the polynomial exactly: a point 0.01 mm off the
    // exact surface along the exact normal has that foot, normal and
    // residual to rounding (coordinates of 30 mm: 1e-9 leaves 5 digits).
    let d = dir("feet");
    for (name, text) in [
        ("plain.stp", freeform::freeform_step(false, 1.0)),
        ("rational.stp", freeform::freeform_step(true, 1.0)),
        ("inch.stp", freeform::freeform_step(false, 25.4)),
    ] {
        let m = read_cad_file(&write(&d, name, text.as_bytes())).unwrap();
        let face = m.face(1).unwrap();
        for i in 0..=10 {
            for j in 0..=10 {
                let (u, v) = (i as f64 / 10.0, j as f64 / 10.0);
                let (s, _, _, n) = exact(u, v);
                let p = [0, 1, 2].map(|a| s[a] + 0.01 * n[a]);
                let f = face.foot(p, None).unwrap();
                let e = (0..3).map(|a| (f.point[a] - s[a]).abs().max((f.normal[a] - n[a]).abs()));
                let e = e.fold(0.0, f64::max);
                assert!(e < 1e-9, "{name} ({u}, {v}): {e:e} {f:?}");
                assert!((f.residual - 0.01).abs() < 1e-10, "{name}: {}", f.residual);
                // On the edges u, v = 0, 1 the foot is on the loop, whose
                // polyline chords leave it within their sagitta (0.2 mm
                // chords on this curvature: 2e-4 mm; the distance off the
                // face is only ever compared with a lattice spacing).
                assert!(f.outside_mm < 1e-3, "{name}: {}", f.outside_mm);
            }
        }
        // 0.5 mm beyond the edge u = 1 (along S_u) is 0.5 mm off the face.
        let (s, su, _, _) = exact(1.0, 0.5);
        let l = (su[0] * su[0] + su[1] * su[1] + su[2] * su[2]).sqrt();
        let f = face
            .foot([0, 1, 2].map(|a| s[a] + 0.5 * su[a] / l), None)
            .unwrap();
        assert!(
            (f.outside_mm - 0.5).abs() < 1e-4,
            "{name}: {}",
            f.outside_mm
        );
    }
}

#[test]
fn with_cad_the_freeform_face_meets_1_and_3_percent_as_step_rational_three_faces_and_stl() {
    let d = dir("fields");
    let s = scan(|p| p);
    let cases: Vec<(&str, PathBuf, Option<usize>)> = vec![
        (
            "B-spline",
            write(
                &d,
                "plain.stp",
                freeform::freeform_step(false, 1.0).as_bytes(),
            ),
            None,
        ),
        (
            "rational",
            write(
                &d,
                "rational.stp",
                freeform::freeform_step(true, 1.0).as_bytes(),
            ),
            None,
        ),
        (
            "face 2 of 3",
            write(&d, "three.stp", freeform::three_faces_step().as_bytes()),
            Some(2),
        ),
        ("nearest of 3", d.join("three.stp"), None),
        (
            "STL 0.1 mm",
            write(&d, "face.stl", &freeform::freeform_stl(300, 210)),
            None,
        ),
    ];
    let mut results = Vec::new();
    for (what, path, face) in cases {
        let p = process(&s, &settings(&path, face, Align::None)).unwrap();
        let cad = p.nominal.as_ref().unwrap().cad.as_ref().unwrap();
        let want = if what.contains("of 3") { 2 } else { 1 };
        assert_eq!(cad.face, want, "{what}");
        assert_eq!(cad.left_out, 0, "{what}");
        results.push(meets_the_fields(what, &p));
    }
    // The same surface: the same numbers (the STL within its chords).
    for (k, r) in results.iter().enumerate() {
        let tol = if k == 4 { 2e-3 } else { 1e-9 };
        assert!(
            (r[0] / results[0][0] - 1.0).abs() < tol,
            "case {k}: {r:?} {:?}",
            results[0]
        );
        assert!(
            (r[1] / results[0][1] - 1.0).abs() < tol,
            "case {k}: {r:?} {:?}",
            results[0]
        );
    }
}

/// 0.3 mm and 0.2° about an oblique axis through the patch.
fn motion() -> (Rotation3<f64>, Vector3<f64>) {
    let axis = Unit::new_normalize(Vector3::new(0.3, 0.5, 0.8));
    (
        Rotation3::from_axis_angle(&axis, 0.2f64.to_radians()),
        Vector3::new(0.2, -0.15, 0.17).normalize() * 0.3,
    )
}

#[test]
fn moved_by_0_3_mm_and_0_2_degrees_and_aligned_the_result_is_within_0_2_percent_of_the_unmoved() {
    let d = dir("align");
    let path = write(
        &d,
        "plain.stp",
        freeform::freeform_step(false, 1.0).as_bytes(),
    );
    let (r, t) = motion();
    let c = Vector3::new(LX / 2.0, LY / 2.0, 2.0);
    let moved = scan(|p| (r * (Vector3::from(p) - c) + c + t).into());
    for path in [
        path.clone(),
        write(&d, "face.stl", &freeform::freeform_stl(300, 210)),
    ] {
        let unmoved = process(&scan(|p| p), &settings(&path, None, Align::None)).unwrap();
        let still = meets_the_fields("unmoved", &unmoved);
        // The alignment of the unmoved scan: what the rigid modes take of
        // the field itself (their share of it, reported as
        // fit.transmission).
        let aligned = process(&scan(|p| p), &settings(&path, None, Align::Rigid)).unwrap();
        let still_aligned = meets_the_fields("unmoved, aligned", &aligned);
        let p = process(&moved, &settings(&path, None, Align::Rigid)).unwrap();
        let n = p.nominal.as_ref().unwrap();
        let a = n.alignment.as_ref().unwrap();
        let cad = n.cad.as_ref().unwrap();
        eprintln!(
            "{}: {} alignment rounds, {} steps, left out {}, rotation {:.6}°, rms {:.3e}",
            path.display(),
            cad.rounds,
            a.iterations,
            cad.left_out,
            Vector3::from(a.rotation_rad).norm().to_degrees(),
            p.fit.rms
        );
        assert!(a.held_fixed.translations.is_empty() && a.held_fixed.rotations.is_empty());
        let got = meets_the_fields("moved, aligned", &p);
        // The motion found undoes the one applied, to a few µm across the
        // face (the texture and waviness pull on it a little).
        let m =
            Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_fn(|i, k| a.rotation[i][k]));
        for q in [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(LX, LY, 0.0),
            Vector3::new(LX, 0.0, 4.0),
        ] {
            let e = m * (r * (q - c) + c + t) + Vector3::from(a.translation_mm) - q;
            eprintln!("undone at {q:?}: {e:?}");
            assert!(e.norm() < 2e-2, "{e:?}");
        }
        // Within 0.2 % of the unmoved scan aligned the same way (the motion
        // is undone), and within 0.5 % of the unmoved scan not aligned at
        // all (the alignment also takes the field's own share along the
        // rigid modes: 0.3 % of the waviness here).
        for k in 0..2 {
            let (e, e0) = (got[k] / still_aligned[k] - 1.0, got[k] / still[k] - 1.0);
            eprintln!(
                "component {k}: {:+.4} % of the unmoved aligned, {:+.4} % of the unmoved",
                e * 100.0,
                e0 * 100.0
            );
            assert!(e.abs() < 2e-3, "{k}: {got:?} vs {still_aligned:?}");
            assert!(e0.abs() < 5e-3, "{k}: {got:?} vs {still:?}");
        }
    }
}

fn freeformd(args: &[&str]) -> std::process::Output {
    Command::new(common::bin()).args(args).output().unwrap()
}

#[test]
fn process_with_cad_face_and_align_rigid_reports_the_face_and_the_motion_in_result_json() {
    let d = dir("cli");
    let cad = write(&d, "three.stp", freeform::three_faces_step().as_bytes());
    let (r, t) = motion();
    let c = Vector3::new(LX / 2.0, LY / 2.0, 2.0);
    std::fs::write(
        d.join("scan.csv"),
        scan(|p| (r * (Vector3::from(p) - c) + c + t).into()).to_csv(),
    )
    .unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let (scan_csv, out, cad_s) = (s(&d.join("scan.csv")), s(&d.join("out")), s(&cad));
    let o = freeformd(&[
        "process", &scan_csv, "--out", &out, "--cad", &cad_s, "--face", "2", "--align", "rigid",
        "--cutoff", "1.5",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains(&format!(
            "cad {cad_s} face 2 B_SPLINE_SURFACE_WITH_KNOTS (rigidly aligned by"
        )),
        "{stdout}"
    );
    let text = std::fs::read_to_string(d.join("out/result.json")).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    common::assert_schema("result-file", &json);
    assert_eq!(json["reference"]["kind"], "cad");
    assert_eq!(json["reference"]["face"], 2);
    assert_eq!(json["reference"]["align"], "rigid");
    let Record::Result(rec) = Record::load(&d.join("out")).unwrap() else {
        panic!("no result")
    };
    let Some(ReferenceRecord::Cad(c)) = rec.reference else {
        panic!("not cad")
    };
    assert_eq!(
        (c.faces, c.face_chosen.as_str(), c.left_out_points),
        (3, "given", 0)
    );
    let AlignmentRecord::Rigid(a) = &c.alignment else {
        panic!("not rigid")
    };
    assert!((a.rotation_deg - 0.2).abs() < 1e-3, "{}", a.rotation_deg);
    assert!(c.deviation.rms_mm < 3e-3, "{:?}", c.deviation);
    // The nearest face without --face is face 2 too, said so.
    let o = freeformd(&[
        "process", &scan_csv, "--out", &out, "--cad", &cad_s, "--cutoff", "1.5",
    ]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("face 2 (nearest)"));
    // A plan of 5 x 4 nodes on face 2 lies on the polynomial.
    let plan = d.join("plan.csv");
    let o = freeformd(&[
        "plan",
        "--cad",
        &cad_s,
        "--face",
        "2",
        "--lattice",
        "5,4",
        "--spacing",
        "2",
        "--out",
        &s(&plan),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows: Vec<Vec<f64>> = std::fs::read_to_string(&plan)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 20);
    for r in &rows {
        let (u, v) = (r[2] / LX, r[3] / LY);
        let (p, _, _, n) = exact(u, v);
        assert!(
            (p[2] - r[4]).abs() < 1e-9 && (0..3).all(|k| (n[k] - r[5 + k]).abs() < 1e-9),
            "{r:?}"
        );
    }
}

#[test]
fn bad_cad_input_is_one_sentence_and_no_result() {
    let d = dir("bad");
    std::fs::write(d.join("scan.csv"), scan(|p| p).to_csv()).unwrap();
    let text = freeform::three_faces_step();
    let cut = write(&d, "cut.stp", &text.as_bytes()[..text.len() / 2]);
    let noface = write(
        &d,
        "none.stp",
        text.replace("ADVANCED_FACE", "ADVANCED_FACEX").as_bytes(),
    );
    let torus = write(
        &d,
        "torus.stp",
        text.replacen("CYLINDRICAL_SURFACE", "TOROIDAL_SURFACE", 1)
            .as_bytes(),
    );
    let far = write(&d, "far.stp", freeform::three_faces_step().as_bytes());
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let cases: Vec<(PathBuf, Vec<&str>, &str)> = vec![
        (cut, vec![], "truncated"),
        (noface, vec![], "no ADVANCED_FACE"),
        (
            d.join("three-missing.stp"),
            vec![],
            "cannot read the CAD file",
        ),
        (
            far.clone(),
            vec!["--face", "4"],
            "there is no face 4: it has 3 faces, numbered 1 to 3",
        ),
        (
            torus,
            vec!["--face", "3"],
            "TOROIDAL_SURFACE is not an entity freeformd reads",
        ),
        (
            far,
            vec!["--face", "3"],
            "more than the 1 mm a CAD reference allows",
        ),
    ];
    for (k, (cad, extra, want)) in cases.iter().enumerate() {
        let out = d.join(format!("out{k}"));
        let mut args = vec![
            "process".to_string(),
            s(&d.join("scan.csv")),
            "--out".into(),
            s(&out),
            "--cad".into(),
            s(cad),
        ];
        args.extend(extra.iter().map(|a| a.to_string()));
        let o = Command::new(common::bin()).args(&args).output().unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(matches!(o.status.code(), Some(1) | Some(2)), "{want}: {e}");
        assert!(e.contains(want), "{want}: {e}");
        assert_eq!(e.trim_end().lines().count(), 1, "one sentence: {e}");
        assert!(!out.exists(), "{want}: a result was written");
    }
}
