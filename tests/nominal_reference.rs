//! A nominal surface as the reference (issue 12, item 1's last part),
//! against exact answers. The nominal and scan files go through the real
//! file system and freeformd's own readers; numbers are written with Rust's
//! shortest round-trip formatting, so every coordinate reads back to the
//! same bits and the only error left is the arithmetic of `(p − q)·N`.
//!
//! Tolerances: the exact residual `(p − q)·N` of coordinates of about
//! 20 mm carries a rounding error of a few ulp(20 mm) ≈ 1e-14 mm, so 1e-12
//! mm is a bound with two digits to spare. The rigid alignment iterates
//! until a step moves no point by more than 1e-12 mm; its recovered motion
//! is asserted to 1e-10 (mm, and rad for the rotation, whose lever arm is
//! about 5 mm).

mod common;
#[path = "common/periodic.rs"]
mod periodic;

use freeformd::areal::{areal_parameters, Facets, ParameterSettings};
use freeformd::config::{nominal_reference, read_nominal};
use freeformd::output::record::{AlignmentRecord, Record, ReferenceRecord};
use freeformd::pipeline::{process, ProcessSettings, Processed};
use freeformd::scan::{read_scan_file, Scan};
use freeformd::surface::{Align, NormalSource};
use nalgebra::{Matrix6, Rotation3, Vector3, Vector6};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

type V = [f64; 3];

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("freeformd-nominal-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A lattice of nominal points and unit normals, `i * nv + j`.
struct Lattice {
    nu: usize,
    nv: usize,
    q: Vec<V>,
    n: Vec<V>,
}

impl Lattice {
    fn of(nu: usize, nv: usize, at: impl Fn(usize, usize) -> (V, V)) -> Lattice {
        let (mut q, mut n) = (Vec::new(), Vec::new());
        for i in 0..nu {
            for j in 0..nv {
                let (p, m) = at(i, j);
                q.push(p);
                n.push(m);
            }
        }
        Lattice { nu, nv, q, n }
    }

    /// The nominal file: with normals (the plan format) or without.
    fn write(&self, path: &Path, normals: bool, skip: Option<(usize, usize)>) {
        let mut s = String::from(if normals {
            "i,j,x,y,z,nx,ny,nz\n"
        } else {
            "i,j,x,y,z\n"
        });
        for i in 0..self.nu {
            for j in 0..self.nv {
                if skip == Some((i, j)) {
                    continue;
                }
                let (q, n) = (self.q[i * self.nv + j], self.n[i * self.nv + j]);
                let _ = write!(s, "{i},{j},{},{},{}", q[0], q[1], q[2]);
                if normals {
                    let _ = write!(s, ",{},{},{}", n[0], n[1], n[2]);
                }
                s.push('\n');
            }
        }
        std::fs::write(path, s).unwrap();
    }

    /// The measured scan `q + d·N`, moved by `motion`, written and read
    /// back by freeformd's scan reader.
    fn scan(&self, path: &Path, d: &[f64], motion: impl Fn(V) -> V) -> Scan {
        let mut scan = Scan::new(self.nu, self.nv);
        for i in 0..self.nu {
            for j in 0..self.nv {
                let k = i * self.nv + j;
                let (q, n) = (self.q[k], self.n[k]);
                scan.set(i, j, motion([0, 1, 2].map(|a| q[a] + d[k] * n[a])));
            }
        }
        std::fs::write(path, scan.to_csv()).unwrap();
        read_scan_file(path).unwrap().0
    }
}

fn unit(v: V) -> V {
    let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.map(|x| x / l)
}

/// A cylinder of radius 20 mm about y, 0.6 rad of it by 6 mm, with its
/// exact outward normals (i along the angle, j along y: `q_i × q_j` is
/// outward, the fit's orientation).
fn cylinder() -> Lattice {
    let r = 20.0;
    Lattice::of(61, 31, |i, j| {
        let (t, y) = (-0.3 + 0.01 * i as f64, 0.2 * j as f64);
        ([r * t.sin(), y, r * t.cos()], [t.sin(), 0.0, t.cos()])
    })
}

/// A texture of 1 µm at wavelengths about 1 mm, on the lattice's nodes.
fn texture(l: &Lattice) -> Vec<f64> {
    (0..l.nu * l.nv)
        .map(|k| {
            let (i, j) = ((k / l.nv) as f64, (k % l.nv) as f64);
            1e-3 * (0.9 * i + 0.3).sin() * (1.1 * j).cos() + 4e-4 * (0.7 * i - 0.5 * j).sin()
        })
        .collect()
}

fn settings_with(path: &Path, align: Align) -> ProcessSettings {
    ProcessSettings {
        reference: nominal_reference(path, align).unwrap(),
        ..ProcessSettings::default()
    }
}

/// max |residual − d| over the measured nodes: how far the residuals are
/// from the known normal field `d`.
fn largest_residual_error(p: &Processed, d: &[f64]) -> f64 {
    p.fit
        .feet
        .iter()
        .zip(d)
        .map(|(f, d)| (f.residual - d).abs())
        .fold(0.0, f64::max)
}

fn nominal_of(p: &Processed) -> &freeformd::pipeline::NominalOutcome {
    p.nominal.as_ref().expect("a nominal reference")
}

#[test]
fn residuals_on_a_nominal_cylinder_equal_the_known_normal_field_to_1e_12_mm() {
    let d = dir("cylinder");
    let l = cylinder();
    l.write(&d.join("nominal.csv"), true, None);
    let field = texture(&l);
    let scan = l.scan(&d.join("scan.csv"), &field, |p| p);
    let p = process(&scan, &settings_with(&d.join("nominal.csv"), Align::None)).unwrap();
    assert!(p.fit.surface.is_none(), "no spline is fitted");
    assert_eq!(nominal_of(&p).normals, NormalSource::File);
    let mut worst: f64 = 0.0;
    for (k, foot) in p.fit.feet.iter().enumerate() {
        worst = worst.max((foot.residual - field[k]).abs());
        assert_eq!(foot.point, l.q[k], "the foot is the nominal node");
    }
    eprintln!("cylinder, file normals: max |residual − d| = {worst:.2e} mm");
    assert!(worst < 1e-12, "{worst}");
    // Nothing is fitted, so nothing of any wavelength is removed.
    for t in &p.transmission {
        assert!(t
            .removed
            .iter()
            .all(|r| r.u == Some(0.0) && r.v == Some(0.0)));
    }
}

#[test]
fn normals_derived_from_the_lattice_are_exact_inside_and_point_like_the_fit_s() {
    let d = dir("derived");
    let l = cylinder();
    l.write(&d.join("nominal.csv"), false, None);
    let field = texture(&l);
    let scan = l.scan(&d.join("scan.csv"), &field, |p| p);
    let p = process(&scan, &settings_with(&d.join("nominal.csv"), Align::None)).unwrap();
    assert_eq!(nominal_of(&p).normals, NormalSource::Lattice);
    // A central difference of a circle sampled evenly in angle is parallel
    // to its tangent, so inside the normals are exact to round-off; the
    // one-sided differences at the edges are second order (Δθ² = 1e-4).
    for (k, foot) in p.fit.feet.iter().enumerate() {
        let (i, j) = p.nodes[k];
        let edge = i == 0 || j == 0 || i == l.nu - 1 || j == l.nv - 1;
        let e = (0..3)
            .map(|a| (foot.normal[a] - l.n[k][a]).abs())
            .fold(0.0, f64::max);
        assert!(e < if edge { 1e-4 } else { 1e-12 }, "node ({i}, {j}): {e}");
    }
    // The same part through the default B-spline fit: the residuals agree
    // in sign (the fit keeps most of a 1 mm texture).
    let fit = process(&scan, &ProcessSettings::default()).unwrap();
    let dot = |a: &Processed, b: &Processed| -> f64 {
        a.fit
            .feet
            .iter()
            .zip(&b.fit.feet)
            .map(|(x, y)| x.residual * y.residual)
            .sum()
    };
    let correlation = dot(&p, &fit) / (dot(&p, &p) * dot(&fit, &fit)).sqrt();
    eprintln!("correlation of nominal and fit residuals: {correlation:.4}");
    assert!(correlation > 0.9, "{correlation}");
}

/// `f` with its least-squares part in the six rigid modes of the nominal
/// (columns `[N, (q − c) × N]`) taken out: a normal field the rigid
/// alignment has no reason to move.
fn orthogonal_to_rigid_modes(l: &Lattice, f: &[f64]) -> Vec<f64> {
    let c = l.q.iter().fold([0.0; 3], |s, q| {
        [0, 1, 2].map(|a| s[a] + q[a] / l.q.len() as f64)
    });
    let column = |k: usize| {
        let (q, n) = (Vector3::from(l.q[k]), Vector3::from(l.n[k]));
        let m = (q - Vector3::from(c)).cross(&n);
        Vector6::new(n[0], n[1], n[2], m[0], m[1], m[2])
    };
    let mut gram = Matrix6::zeros();
    let mut rhs = Vector6::zeros();
    for (k, fk) in f.iter().enumerate() {
        gram += column(k) * column(k).transpose();
        rhs += column(k) * *fk;
    }
    // Rank-deficient for a plane: the pseudo-inverse projects on the modes
    // the nominal has.
    let x = gram.pseudo_inverse(1e-9).unwrap() * rhs;
    f.iter()
        .enumerate()
        .map(|(k, fk)| fk - column(k).dot(&x))
        .collect()
}

/// A rigid motion about the nominal's centroid `c` (rotation of `degrees`
/// about `axis`, translation `t`) with its part along the modes the
/// nominal does not determine taken out, in the scaled metric `[t, ω L]`.
fn free_motion(
    l: &Lattice,
    t: V,
    axis: V,
    degrees: f64,
) -> (Rotation3<f64>, Vector3<f64>, Vector3<f64>) {
    let c =
        l.q.iter()
            .fold(Vector3::zeros(), |s, q| s + Vector3::from(*q))
            / l.q.len() as f64;
    let lever =
        (l.q.iter()
            .map(|q| (Vector3::from(*q) - c).norm_squared())
            .sum::<f64>()
            / l.q.len() as f64)
            .sqrt();
    let mut gram = Matrix6::zeros();
    for (q, n) in l.q.iter().zip(&l.n) {
        let n = Vector3::from(*n);
        let m = (Vector3::from(*q) - c).cross(&n) / lever;
        let a = Vector6::new(n[0], n[1], n[2], m[0], m[1], m[2]);
        gram += a * a.transpose();
    }
    let eigen = gram.symmetric_eigen();
    let w = Vector3::from(unit(axis)) * degrees.to_radians() * lever;
    let mut x = Vector6::new(t[0], t[1], t[2], w[0], w[1], w[2]);
    for k in 0..6 {
        if eigen.eigenvalues[k] < 1e-6 * eigen.eigenvalues.max() {
            let v = eigen.eigenvectors.column(k);
            x -= v * v.dot(&x);
        }
    }
    let rotation = Rotation3::new(Vector3::new(x[3], x[4], x[5]) / lever);
    (rotation, Vector3::new(x[0], x[1], x[2]), c)
}

/// The bowl `z = 0.08 x² + 0.15 y² + 0.02 xy + 0.01 x³` over 8 × 6 mm:
/// curved differently along x and y and not a quadric, so it fixes all six
/// rigid modes (the smallest eigenvalue of the scaled normal equations is
/// 4e-3 of the largest; a shallower bowl, 0.02 x² + 0.05 y², has 4e-7,
/// nearly a sphere's screw mode, and is held fixed as one).
fn bowl() -> Lattice {
    Lattice::of(41, 31, |i, j| {
        let (x, y) = (-4.0 + 0.2 * i as f64, -3.0 + 0.2 * j as f64);
        let z = 0.08 * x * x + 0.15 * y * y + 0.02 * x * y + 0.01 * x * x * x;
        let (fx, fy) = (0.16 * x + 0.02 * y + 0.03 * x * x, 0.3 * y + 0.02 * x);
        ([x, y, z], unit([-fx, -fy, 1.0]))
    })
}

/// 0.1° about (1, 2, 3) and (0.05, −0.03, 0.04) mm.
fn misalignment() -> (Rotation3<f64>, Vector3<f64>) {
    let axis = Vector3::new(1.0, 2.0, 3.0).normalize();
    (
        Rotation3::new(axis * 0.1f64.to_radians()),
        Vector3::new(0.05, -0.03, 0.04),
    )
}

#[test]
fn a_rigid_alignment_recovers_a_known_misalignment_and_leaves_the_texture() {
    let d = dir("rigid");
    let l = bowl();
    l.write(&d.join("nominal.csv"), true, None);
    let field = orthogonal_to_rigid_modes(&l, &texture(&l));
    let (r0, t0) = misalignment();
    let moved = |p: V| (r0 * Vector3::from(p) + t0).into();
    let scan = l.scan(&d.join("scan.csv"), &field, moved);
    let p = process(&scan, &settings_with(&d.join("nominal.csv"), Align::Rigid)).unwrap();
    let a = nominal_of(&p).alignment.as_ref().expect("an alignment");
    // The inverse motion: R = R0ᵀ, t = −R0ᵀ t0.
    let (r_want, t_want) = (r0.inverse(), -(r0.inverse() * t0));
    // The matrices' largest difference (an angle from acos of the trace
    // would lose half the digits near the identity).
    let r_got = nalgebra::Matrix3::from(a.rotation).transpose(); // rows
    let r_err = (r_got - r_want.matrix()).abs().max();
    let t_err = (Vector3::from(a.translation_mm) - t_want).norm();
    let d_err = largest_residual_error(&p, &field);
    eprintln!(
        "rigid: {} iterations, rotation error {r_err:.1e} rad, translation error {t_err:.1e} mm, \
         max |residual − d| {d_err:.1e} mm; RMS {:?}",
        a.iterations, a.rms_history
    );
    assert!(
        a.converged && a.iterations <= 10,
        "{} iterations",
        a.iterations
    );
    assert!(
        r_err < 1e-10 && t_err < 1e-10 && d_err < 1e-10,
        "{r_err} {t_err} {d_err}"
    );
    let rv = Vector3::from(a.rotation_rad);
    assert!((rv - r_want.scaled_axis()).norm() < 1e-10);
    assert!(a.held_fixed.translations.is_empty() && a.held_fixed.rotations.is_empty());
    assert!(
        a.rms_history[0] > 1e-3,
        "the misalignment was there: {:?}",
        a.rms_history
    );
}

#[test]
fn on_a_plane_the_alignment_holds_the_in_plane_modes_fixed_and_removes_the_rest() {
    let d = dir("plane");
    let n = unit([-0.01, 0.0, 1.0]);
    let l = Lattice::of(41, 31, |i, j| {
        let (x, y) = (0.1 * i as f64, 0.1 * j as f64);
        ([x, y, 2.0 + 0.01 * x], n)
    });
    l.write(&d.join("nominal.csv"), true, None);
    let field = orthogonal_to_rigid_modes(&l, &texture(&l));
    // A spin about the normal through the centre, an in-plane shift, and
    // the determined part: an offset of 20 µm and a tilt of 0.05°.
    let c = Vector3::new(2.0, 1.5, 2.02);
    let spin = Rotation3::new(Vector3::from(n) * 0.1f64.to_radians());
    let tilt = Rotation3::new(Vector3::new(0.0, 1.0, 0.0) * 0.05f64.to_radians());
    let shift = Vector3::new(0.03, -0.02, 0.0) + Vector3::from(n) * 0.02;
    let moved = |p: V| (tilt * (spin * (Vector3::from(p) - c)) + c + shift).into();
    let scan = l.scan(&d.join("scan.csv"), &field, moved);
    let p = process(&scan, &settings_with(&d.join("nominal.csv"), Align::Rigid)).unwrap();
    let a = nominal_of(&p).alignment.as_ref().unwrap();
    let d_err = largest_residual_error(&p, &field);
    eprintln!(
        "plane: {} iterations, max |residual − d| {d_err:.1e} mm, held fixed {:?}",
        a.iterations, a.held_fixed
    );
    assert!(a.converged && d_err < 1e-10, "{d_err}");
    let along_n = |v: &V| (v[0] * n[0] + v[1] * n[1] + v[2] * n[2]).abs();
    assert_eq!(a.held_fixed.translations.len(), 2);
    assert!(a.held_fixed.translations.iter().all(|t| along_n(t) < 1e-9));
    assert_eq!(a.held_fixed.rotations.len(), 1);
    let spin = a.held_fixed.rotations[0];
    assert!(
        (along_n(&spin.axis) - 1.0).abs() < 1e-9 && spin.pitch_mm.abs() < 1e-9,
        "{spin:?}"
    );
}

#[test]
fn with_a_nominal_plane_and_default_filters_every_cut_off_meets_1_and_3_percent() {
    use periodic::{components, field, H, N};
    let d = dir("spectral");
    // The plane z = 3 + 0.01 x, its normals derived from the lattice (exact
    // on a plane); the residual is the field times N_z, so is the reference.
    let nz = 1.0 / (1.0f64 + 1e-4).sqrt();
    let plane = Lattice::of(N, N, |i, j| {
        let (x, y) = (i as f64 * H, j as f64 * H);
        ([x, y, 3.0 + 0.01 * x], [0.0; 3])
    });
    plane.write(&d.join("nominal.csv"), false, None);
    let c = components();
    let z: Vec<f64> = (0..N * N)
        .map(|k| field(&c, (k / N) as f64 * H, (k % N) as f64 * H, None))
        .collect();
    let mut scan = Scan::new(N, N);
    for (k, q) in plane.q.iter().enumerate() {
        scan.set(k / N, k % N, [q[0], q[1], q[2] + z[k]]);
    }
    let p = process(&scan, &settings_with(&d.join("nominal.csv"), Align::None)).unwrap();
    for f in &p.filters {
        let at = |cutoff| -> Vec<f64> {
            p.nodes
                .iter()
                .map(|&(i, j)| nz * field(&c, i as f64 * H, j as f64 * H, cutoff))
                .collect()
        };
        let (full, smooth) = (at(None), at(Some(f.cutoff_mm)));
        let rough: Vec<f64> = full.iter().zip(&smooth).map(|(a, b)| a - b).collect();
        let evaluated = |v: usize| f.evaluated[v];
        let (facets, settings) = (Facets::NONE, ParameterSettings::default());
        let r = areal_parameters(&rough, &p.vertex_area, evaluated, &facets, &settings).unwrap();
        let w = areal_parameters(&smooth, &p.vertex_area, evaluated, &facets, &settings).unwrap();
        let (rm, wm) = (f.roughness.as_ref().unwrap(), f.waviness.as_ref().unwrap());
        let (sq, sa, wq) = (rm.Sq / r.Sq - 1.0, rm.Sa / r.Sa - 1.0, wm.Sq / w.Sq - 1.0);
        eprintln!(
            "nominal plane λc {}: roughness Sq {:+.3} %, Sa {:+.3} %; waviness Sq {:+.3} %",
            f.cutoff_mm,
            sq * 100.0,
            sa * 100.0,
            wq * 100.0
        );
        assert!(
            sq.abs() < 0.01 && sa.abs() < 0.01,
            "λc {}: {sq} {sa}",
            f.cutoff_mm
        );
        assert!(wq.abs() < 0.03, "λc {}: waviness {wq}", f.cutoff_mm);
    }
}

fn small_plane(nu: usize, nv: usize) -> Lattice {
    Lattice::of(nu, nv, |i, j| {
        ([0.5 * i as f64, 0.5 * j as f64, 1.0], [0.0, 0.0, 1.0])
    })
}

fn process_error(nominal: &Lattice, skip: Option<(usize, usize)>, scan_of: &Lattice) -> String {
    let d =
        dir(&format!("err-{}x{}-{skip:?}", nominal.nu, nominal.nv)
            .replace([' ', '(', ')', ','], "_"));
    nominal.write(&d.join("nominal.csv"), true, skip);
    let scan = scan_of.scan(
        &d.join("scan.csv"),
        &vec![0.0; scan_of.nu * scan_of.nv],
        |p| p,
    );
    let settings = ProcessSettings {
        filter: freeformd::pipeline::FilterSettings {
            cutoffs_mm: vec![2.0],
            ..Default::default()
        },
        ..settings_with(&d.join("nominal.csv"), Align::None)
    };
    process(&scan, &settings).unwrap_err().to_string()
}

#[test]
fn a_measured_node_missing_from_the_nominal_is_named() {
    let e = process_error(&small_plane(11, 9), Some((3, 4)), &small_plane(11, 9));
    assert_eq!(
        e,
        "measured node (3, 4) has no nominal point, so it has no reference"
    );
}

#[test]
fn a_nominal_of_another_lattice_size_is_refused_with_both_sizes() {
    let e = process_error(&small_plane(10, 9), None, &small_plane(11, 9));
    assert!(
        e.contains("the nominal is a 10 x 9 lattice but the scan is 11 x 9"),
        "{e}"
    );
}

#[test]
fn bad_normals_are_refused_naming_the_node_and_the_line() {
    let d = dir("normals");
    for (normal, says) in [
        ("0,0,2", "has length 2, not 1"),
        ("0,0,0", "has length 0, not 1"),
    ] {
        let path = d.join("nominal.csv");
        std::fs::write(
            &path,
            format!("i,j,x,y,z,nx,ny,nz\n0,0,0,0,0,0,0,1\n0,1,0,1,0,{normal}\n"),
        )
        .unwrap();
        let e = read_nominal(&path).unwrap_err().to_string();
        assert!(e.starts_with(&format!("{}:3: ", path.display())), "{e}");
        assert!(e.contains("of node (0, 1)") && e.contains(says), "{e}");
    }
    // A lattice one node wide has no normal to derive.
    let path = d.join("line.csv");
    std::fs::write(&path, "i,j,x,y,z\n0,0,0,0,0\n1,0,1,0,0\n2,0,2,0,0\n").unwrap();
    let e = read_nominal(&path).unwrap_err().to_string();
    assert!(
        e.contains("the normal of nominal node (0, 0) cannot be derived"),
        "{e}"
    );
}

fn freeformd(args: &[&str]) -> std::process::Output {
    Command::new(common::bin()).args(args).output().unwrap()
}

#[test]
fn process_with_nominal_and_align_rigid_reports_the_motion_in_result_json() {
    let d = dir("cli");
    let l = bowl();
    l.write(&d.join("nominal.csv"), true, None);
    let field = orthogonal_to_rigid_modes(&l, &texture(&l));
    let (r0, t0) = misalignment();
    l.scan(&d.join("scan.csv"), &field, |p| {
        (r0 * Vector3::from(p) + t0).into()
    });
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let (scan, out, nominal) = (
        s(&d.join("scan.csv")),
        s(&d.join("out")),
        s(&d.join("nominal.csv")),
    );
    let o = freeformd(&[
        "process",
        &scan,
        "--out",
        &out,
        "--nominal",
        &nominal,
        "--align",
        "rigid",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains(&format!("nominal {nominal} (rigidly aligned by")),
        "{stdout}"
    );
    let text = std::fs::read_to_string(d.join("out/result.json")).unwrap();
    common::assert_schema("result-file", &serde_json::from_str(&text).unwrap());
    let Record::Result(r) = Record::load(&d.join("out")).unwrap() else {
        panic!("no result")
    };
    let Some(ReferenceRecord::Nominal(reference)) =
        r.reference.expect("result.json names the reference").into()
    else {
        panic!("a nominal reference")
    };
    assert_eq!(reference.nominal_file, nominal);
    let AlignmentRecord::Rigid(a) = reference.alignment else {
        panic!("not rigid")
    };
    let t_want = -(r0.inverse() * t0);
    assert!((Vector3::from(a.translation_mm) - t_want).norm() < 1e-10);
    assert!((a.rotation_deg - 0.1).abs() < 1e-9, "{}", a.rotation_deg);
    assert!(
        r.fit.degree.is_none() && r.fit.knots_u.is_none(),
        "no spline to report"
    );
    assert!(
        r.fit.max_abs < 2e-3,
        "the residual is the texture: {}",
        r.fit.max_abs
    );
    // Without a nominal there is nothing to align.
    let o = freeformd(&["process", &scan, "--out", &out, "--align", "rigid"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(
        e.contains("reference.align: aligns the scan to a nominal surface"),
        "{e}"
    );
}

#[test]
fn check_config_names_the_reference_key_of_a_missing_nominal_or_a_missing_path() {
    let d = dir("check");
    let write = |body: &str| {
        let p = d.join("c.toml");
        std::fs::write(
            &p,
            format!(
                "[instrument]\nname = \"cmm\"\ntransport = \"simulated\"\n\n[reference]\n{body}\n"
            ),
        )
        .unwrap();
        p
    };
    let c = write("surface = \"nominal\"\nnominal = \"nowhere.csv\"");
    let o = freeformd(&["check-config", "--no-environment", c.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(
        e.contains("c.toml:7")
            && e.contains("key reference.nominal")
            && e.contains("nowhere.csv cannot be read"),
        "{e}"
    );
    let c = write("surface = \"nominal\"");
    let o = freeformd(&["check-config", "--no-environment", c.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("c.toml:6")
            && e.contains("key reference.surface")
            && e.contains("needs nominal"),
        "{e}"
    );
    let c = write("align = \"twisted\"");
    let o = freeformd(&["check-config", "--no-environment", c.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("c.toml:6") && e.contains("align"), "{e}");
    // A good one: the nominal's own errors are at its file and line.
    let l = small_plane(5, 5);
    l.write(&d.join("n.csv"), true, None);
    let c = write("surface = \"nominal\"\nnominal = \"n.csv\"\nalign = \"rigid\"");
    let o = freeformd(&["check-config", "--no-environment", c.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::write(
        d.join("n.csv"),
        "i,j,x,y,z,nx,ny,nz\n0,0,0,0,0,0,0,1\n0,1,0,1,nan,0,0,1\n",
    )
    .unwrap();
    let o = freeformd(&["check-config", "--no-environment", c.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("n.csv:3") && e.contains("not a finite number"),
        "{e}"
    );
}

#[test]
fn on_a_cylinder_the_alignment_holds_the_axial_translation_and_rotation_fixed() {
    let d = dir("cylinder-rigid");
    let l = cylinder();
    l.write(&d.join("nominal.csv"), true, None);
    let field = orthogonal_to_rigid_modes(&l, &texture(&l));
    // A misalignment of 0.1° and 0.06 mm with nothing along the held modes
    // (in the alignment's metric: translation and rotation times the RMS
    // lever L about the centroid): what is held stays in the result, and
    // with fixed node correspondences an axial rotation φ left in shows as
    // a residual of order R φ² (1e-6 mm for a general 0.1° misalignment).
    let (r0, t0, c) = free_motion(&l, [0.05, 0.02, 0.03], [1.0, 2.0, 3.0], 0.1);
    let scan = l.scan(&d.join("scan.csv"), &field, |p| {
        (r0 * (Vector3::from(p) - c) + c + t0).into()
    });
    let p = process(&scan, &settings_with(&d.join("nominal.csv"), Align::Rigid)).unwrap();
    let a = nominal_of(&p).alignment.as_ref().unwrap();
    let h = &a.held_fixed;
    let d_err = largest_residual_error(&p, &field);
    eprintln!(
        "cylinder: {} iterations, max |residual − d| {d_err:.1e} mm, held fixed {h:?}",
        a.iterations
    );
    // The axis is y: translation along it, and rotation about it (through
    // x = z = 0, not the patch's centroid), no pitch.
    let is_y = |v: V| v[0] == 0.0 && v[2] == 0.0 && (v[1] - 1.0).abs() < 1e-12;
    assert!(
        h.translations.len() == 1 && is_y(h.translations[0]),
        "{h:?}"
    );
    assert_eq!(h.rotations.len(), 1);
    let r = h.rotations[0];
    assert!(is_y(r.axis), "{r:?}");
    assert!(
        r.point_mm[0].abs() < 1e-9 && r.point_mm[2].abs() < 1e-9,
        "{r:?}"
    );
    assert!(r.pitch_mm.abs() < 1e-9, "{r:?}");
    assert!(a.converged && d_err < 1e-9, "{d_err}");
}

/// The I++ daemon path: `[reference] surface = "nominal"` without a file
/// takes the `[ipp] plan`. The simulated part is the knee of the plan plus
/// a 3 µm, 2 mm cosine along x, so each node's residual is the stored
/// point's distance from its plan point along the plan normal, computed
/// here from scan.csv and plan.csv by plain parsing.
#[test]
fn with_transport_ipp_the_plan_is_the_nominal_reference() {
    use cmm_sim::ipp::{plan_csv, IppOptions, IppSim};
    use common::Env;
    use freeformd::output::record::NormalsFrom;
    use freeformd::protocol::ipp::Csy;
    use freeformd::sim::Surface;
    const POSE: [f64; 6] = [120.0, 80.0, -40.0, 12.0, 30.0, -20.0];
    let env = Env::new("nominal-ipp");
    let opts = IppOptions {
        surface: Surface::Knee,
        sine: Some((0.003, 2.0)),
        tip_radius: 1.0,
        pose: Csy::new(POSE),
        ..IppOptions::default()
    };
    let sim = IppSim::start(opts, "127.0.0.1:0".parse().unwrap()).unwrap();
    let plan = env.dir.join("plan.csv");
    std::fs::write(&plan, plan_csv(&Surface::Knee, 30, 20, 0.5)).unwrap();
    let instrument = format!(
        "transport = \"ipp\"\naddress = \"{}\"\ntimeout_ms = 3000",
        sim.addr
    );
    let extra = format!(
        "[ipp]\nplan = \"plan.csv\"\ntool = \"Probe1\"\npart_csy = {POSE:?}\n\n[reference]\nsurface = \"nominal\"\n"
    );
    let cfg = env.config(&instrument, &extra);
    env.run(&cfg, 1, std::time::Duration::from_secs(240));
    common::assert_schema("result-file", &env.result(1));
    let Record::Result(r) = Record::load(&env.grid_dir(1)).unwrap() else {
        panic!("no result: {}", env.log())
    };
    let Some(ReferenceRecord::Nominal(reference)) =
        r.reference.expect("the plan is the reference").into()
    else {
        panic!("a nominal reference")
    };
    assert_eq!(reference.nominal_file, plan.display().to_string());
    assert_eq!(reference.normals, NormalsFrom::File);
    assert!(matches!(reference.alignment, AlignmentRecord::None));
    // Plain CSV parsing, independent of freeformd's readers.
    let rows = |name: &Path| -> Vec<Vec<f64>> {
        let text = std::fs::read_to_string(name).unwrap();
        text.lines()
            .skip(1)
            .map(|l| {
                l.split(',')
                    .map(|f| f.parse().unwrap_or(f64::NAN))
                    .collect()
            })
            .collect()
    };
    let key = |r: &[f64]| (r[0] as usize, r[1] as usize);
    let nominal: std::collections::HashMap<_, _> =
        rows(&plan).into_iter().map(|r| (key(&r), r)).collect();
    let measured: std::collections::HashMap<_, _> = rows(&env.grid_dir(1).join("scan.csv"))
        .into_iter()
        .map(|r| (key(&r), r))
        .collect();
    let points = rows(&env.grid_dir(1).join("points.csv"));
    assert_eq!(points.len(), 600, "{}", env.log());
    let mut largest: f64 = 0.0;
    for row in &points {
        let (q, m) = (&nominal[&key(row)], &measured[&key(row)]);
        let want: f64 = (0..3).map(|a| (m[2 + a] - q[2 + a]) * q[5 + a]).sum();
        assert!(
            (row[10] - want).abs() < 1e-12,
            "node {:?}: {} against {want}",
            key(row),
            row[10]
        );
        assert_eq!(&row[7..10], &q[2..5], "the foot is the plan point");
        largest = largest.max(want.abs());
    }
    // The cosine is all the part deviates by (its normal component).
    assert!(largest > 0.0025 && largest < 0.003 + 1e-6, "{largest}");
}
