//! The robust (Tukey-reweighted) diffusion filter on spikes: single-node
//! spikes of 50 µm in 1 µm texture leave the smooth part unchanged against
//! the spike-free run, where the plain filter smears each over λc; the
//! reweighting converges to a fixed point.

use freeformd::diffusion::robust::{robust_smooth, CONVERGENCE, MAX_ITERATIONS};
use freeformd::diffusion::{diffuse, time_for_cutoff, Scheme};
use freeformd::mesh::{LatticeMesh, MassKind, Operators};
use freeformd::pipeline::{process, FilterSettings, ProcessSettings};
use freeformd::scan::Scan;
use freeformd::surface::{ControlPoints, FitSettings};
use std::f64::consts::PI;

const LC: f64 = 0.8;
const H: f64 = 0.025;
const N: usize = 97;

/// 1 µm of texture (three sinusoids and a deterministic pseudo-random
/// part) over 2 µm of waviness of wavelength 2 mm, in mm.
fn texture(i: usize, j: usize) -> f64 {
    let (x, y) = (i as f64 * H, j as f64 * H);
    let noise = (((i * 7919 + j * 104_729) % 1000) as f64 / 1000.0 - 0.5) * 0.6;
    1e-3 * (0.6 * (2.0 * PI * x / 0.13 + 0.3).cos() * (2.0 * PI * y / 0.17).cos()
        + 0.5 * (2.0 * PI * (x + y) / 0.21).sin()
        + noise
        + 2.0 * (2.0 * PI * x / 2.0).sin())
}

/// Nine single-node spikes of 50 µm, 0.6 mm apart.
fn spikes() -> Vec<(usize, usize)> {
    let at = [24usize, 48, 72];
    at.iter()
        .flat_map(|&i| at.iter().map(move |&j| (i, j)))
        .collect()
}

fn mesh() -> LatticeMesh {
    let pos: Vec<_> = (0..N * N)
        .map(|k| Some([(k / N) as f64 * H, (k % N) as f64 * H, 0.0]))
        .collect();
    LatticeMesh::new(N, N, &pos)
}

fn fields(mesh: &LatticeMesh) -> (Vec<f64>, Vec<f64>) {
    let clean: Vec<f64> = mesh
        .node_of_vertex
        .iter()
        .map(|&k| texture(k / N, k % N))
        .collect();
    let mut spiky = clean.clone();
    for (i, j) in spikes() {
        spiky[i * N + j] += 0.050;
    }
    (clean, spiky)
}

fn plain(ops: &Operators, f: &[f64]) -> Vec<f64> {
    diffuse(ops, f, &[time_for_cutoff(LC)], Scheme::default())
        .unwrap()
        .values
        .swap_remove(0)
}

fn robust(ops: &Operators, f: &[f64]) -> (Vec<f64>, freeformd::diffusion::robust::RobustReport) {
    let start = plain(ops, f);
    robust_smooth(ops, f, time_for_cutoff(LC), Scheme::default(), 0.0, &start).unwrap()
}

fn max_abs_diff(a: &[f64], b: &[f64], select: impl Fn(usize) -> bool) -> f64 {
    (0..a.len())
        .filter(|&v| select(v))
        .map(|v| (a[v] - b[v]).abs())
        .fold(0.0, f64::max)
}

#[test]
fn spikes_leave_the_robust_smooth_part_unchanged_and_the_plain_one_smeared() {
    let mesh = mesh();
    let ops = mesh.operators(MassKind::Meyer);
    let interior = mesh.interior();
    let (clean, spiky) = fields(&mesh);
    let (plain_clean, plain_spiky) = (plain(&ops, &clean), plain(&ops, &spiky));
    let (robust_clean, _) = robust(&ops, &clean);
    let (robust_spiky, report) = robust(&ops, &spiky);
    // Away from the spikes: farther than 2 node spacings from every one.
    let away = |v: usize| {
        let (i, j) = (v / N, v % N);
        interior[v]
            && spikes()
                .iter()
                .all(|&(a, b)| i.abs_diff(a).max(j.abs_diff(b)) > 2)
    };
    // The plain filter spreads each spike's 50 µm · h² over the kernel's
    // area: about 0.2 µm at the spike, still above 0.02 µm a third of λc away.
    let smear = max_abs_diff(&plain_spiky, &plain_clean, away);
    let (i, j) = spikes()[4];
    let off = i * N + j + (LC / 3.0 / H) as usize;
    let at_third = (plain_spiky[off] - plain_clean[off]).abs();
    // The robust filter ignores them: against its own spike-free run within
    // 0.005 µm (1/200 of the texture, 1/10⁴ of the spikes). (Against the
    // plain spike-free run it differs by up to about 0.18 µm on this texture,
    // spikes or not: the biweight also down-weights the texture's own
    // extremes, about 9 % of the nodes here; that is the robust filter, not
    // the spikes, so the spike-free comparison is with itself.)
    let robust_vs_robust = max_abs_diff(&robust_spiky, &robust_clean, away);
    let robust_vs_plain = max_abs_diff(&robust_spiky, &plain_clean, away);
    eprintln!(
        "plain smear {:.4} µm (at λc/3 {:.4} µm); robust vs robust clean {:.5} µm, vs plain clean \
         {:.5} µm; {report:?}",
        smear * 1e3,
        at_third * 1e3,
        robust_vs_robust * 1e3,
        robust_vs_plain * 1e3
    );
    assert!(smear > 1e-4 && at_third > 2e-5, "{smear} {at_third}");
    assert!(robust_vs_robust <= 5e-6, "{robust_vs_robust}");
    assert!(robust_vs_plain < 2.5e-4, "{robust_vs_plain}");
    // Every spike is rejected outright, a handful of texture nodes with
    // them; the sinusoid-heavy texture has many nodes near its extremes,
    // about 9 % of them below weight 0.5.
    assert!((9..30).contains(&report.rejected), "{report:?}");
    assert!(report.down_weighted < N * N / 8, "{report:?}");
    assert!(
        report.converged && report.iterations < MAX_ITERATIONS,
        "{report:?}"
    );
}

#[test]
fn the_reweighting_converges_to_a_fixed_point() {
    let mesh = mesh();
    let ops = mesh.operators(MassKind::Meyer);
    let (_, spiky) = fields(&mesh);
    let (w, report) = robust(&ops, &spiky);
    assert!(report.converged, "{report:?}");
    // One more reweighting from the result moves nothing by more than the
    // convergence threshold (CONVERGENCE × σ̂, σ̂ = c/3) and stops at once.
    let t = time_for_cutoff(LC);
    let (again, second) = robust_smooth(&ops, &spiky, t, Scheme::default(), 0.0, &w).unwrap();
    let moved = max_abs_diff(&again, &w, |_| true);
    assert_eq!(second.iterations, 1, "{second:?}");
    assert!(moved <= CONVERGENCE * report.tukey_c_mm / 3.0, "{moved}");
    // Without outliers or spread (a constant) it stops before reweighting
    // and keeps the constant.
    let c = vec![0.25; spiky.len()];
    let (kept, r) = robust_smooth(&ops, &c, t, Scheme::default(), 0.0, &c).unwrap();
    assert_eq!((r.iterations, r.converged), (0, true));
    assert_eq!(kept, c);
}

#[test]
fn process_with_robust_reports_the_iterations_and_the_rejected_spikes() {
    let mut scan = Scan::new(N, N);
    for i in 0..N {
        for j in 0..N {
            scan.set(i, j, [i as f64 * H, j as f64 * H, 1.0 + texture(i, j)]);
        }
    }
    for (i, j) in spikes() {
        let p = scan.get(i, j).unwrap();
        scan.set(i, j, [p[0], p[1], p[2] + 0.050]);
    }
    let settings = |robust| ProcessSettings {
        fit: FitSettings {
            degree: (1, 1),
            control_points: ControlPoints::Explicit(2, 2),
            ..FitSettings::default()
        },
        filter: FilterSettings {
            cutoffs_mm: vec![LC],
            robust,
            ..FilterSettings::default()
        },
        reference: Default::default(),
        parameters: Default::default(),
    };
    let p = process(&scan, &settings(true)).unwrap();
    let r = p.filters[0].robust.expect("a robust report");
    assert!(r.converged && r.rejected >= 9, "{r:?}");
    assert!(process(&scan, &settings(false)).unwrap().filters[0]
        .robust
        .is_none());
}
