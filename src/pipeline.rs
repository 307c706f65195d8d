//! One scan through the numerical core: fit → foot points → mesh →
//! operators → diffusion per cut-off → areal parameters. Pure: no I/O.

use crate::areal::{areal_parameters, ArealParameters};
use crate::diffusion::{diffuse, time_for_cutoff, Scheme};
use crate::mesh::{LatticeMesh, MassKind};
use crate::scan::Scan;
use crate::surface::{fit_scan, Fit, FitError, FitSettings};
use std::fmt;
use std::time::Instant;

/// Filter settings (`[filter]`).
#[derive(Clone, Debug, PartialEq)]
pub struct FilterSettings {
    pub cutoffs_mm: Vec<f64>,
    pub laplacian: MassKind,
    pub scheme: Scheme,
    /// Areal parameters use interior nodes at least `margin × λc` along the
    /// mesh from the boundary (the zero-flux boundary biases a band about
    /// λc/2 wide).
    pub margin_cutoffs: f64,
}

impl Default for FilterSettings {
    fn default() -> Self {
        FilterSettings {
            cutoffs_mm: vec![0.25, 0.8, 2.5],
            laplacian: MassKind::Meyer,
            scheme: Scheme::default(),
            margin_cutoffs: 0.5,
        }
    }
}

/// Everything the pipeline needs besides the scan.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ProcessSettings {
    pub fit: FitSettings,
    pub filter: FilterSettings,
}

/// Results of one cut-off.
#[derive(Clone, Debug)]
pub struct FilterOutcome {
    pub cutoff_mm: f64,
    pub time: f64,
    pub steps: usize,
    pub time_error_bound: f64,
    /// The scheme used for this cut-off (`Scheme::name`).
    pub scheme: &'static str,
    pub pole: Option<f64>,
    pub spectral_bound: Option<f64>,
    pub margin_mm: f64,
    pub evaluated_points: usize,
    /// Smooth (long-wave) part per measured node; `None` where not interior.
    pub smooth: Vec<Option<f64>>,
    /// Nodes the areal parameters use (interior and beyond the margin).
    pub evaluated: Vec<bool>,
    pub roughness: Option<ArealParameters>,
    pub waviness: Option<ArealParameters>,
    pub warnings: Vec<String>,
}

/// Wall time per stage (ms).
#[derive(Clone, Debug, Default)]
pub struct StageTimings {
    pub fit: f64,
    pub foot_points: f64,
    pub mesh: f64,
    pub operators: f64,
    pub factorisation: f64,
    pub solves: f64,
    /// The polynomial scheme's stencil products.
    pub polynomial: f64,
}

/// The processed scan.
#[derive(Clone, Debug)]
pub struct Processed {
    /// `(i, j)` of each measured node, in `(i, j)` order.
    pub nodes: Vec<(usize, usize)>,
    pub points: Vec<[f64; 3]>,
    pub fit: Fit,
    pub interior: Vec<bool>,
    pub vertex_area: Vec<f64>,
    pub filters: Vec<FilterOutcome>,
    pub factorizations: usize,
    pub factor_nnz: usize,
    pub median_spacing_mm: f64,
    pub degenerate_triangles: usize,
    pub timings: StageTimings,
}

/// Why a scan could not be processed.
#[derive(Clone, Debug)]
pub enum ProcessError {
    Settings(String),
    Fit(FitError),
    Mesh(String),
    Diffusion(String),
}

impl fmt::Display for ProcessError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ProcessError::Settings(s) => write!(f, "invalid filter settings: {s}"),
            ProcessError::Fit(e) => e.fmt(f),
            ProcessError::Mesh(s) => write!(f, "the mesh cannot be built: {s}"),
            ProcessError::Diffusion(s) => write!(f, "{s}"),
        }
    }
}

impl std::error::Error for ProcessError {}

/// Runs the numerical pipeline on a scan.
pub fn process(scan: &Scan, settings: &ProcessSettings) -> Result<Processed, ProcessError> {
    let filter = &settings.filter;
    if let Some(c) = filter
        .cutoffs_mm
        .iter()
        .find(|c| !(c.is_finite() && **c > 0.0))
    {
        return Err(ProcessError::Settings(format!(
            "cut-off {c} mm is not a positive length"
        )));
    }
    if !(filter.margin_cutoffs.is_finite() && filter.margin_cutoffs >= 0.0) {
        return Err(ProcessError::Settings(
            "margin must be a non-negative number".into(),
        ));
    }
    if scan.measured() < 3 {
        return Err(ProcessError::Fit(FitError::RankDeficient(format!(
            "only {} point(s) measured; a surface needs many more",
            scan.measured()
        ))));
    }
    let fit = fit_scan(scan, &settings.fit).map_err(ProcessError::Fit)?;
    let mut timings = StageTimings {
        fit: fit.lsq_ms,
        foot_points: fit.projection_ms,
        ..Default::default()
    };
    let nodes: Vec<(usize, usize)> = scan.iter_measured().map(|(i, j, _)| (i, j)).collect();
    let points: Vec<[f64; 3]> = scan.iter_measured().map(|(_, _, p)| p).collect();

    let t0 = Instant::now();
    let mut feet_by_node = vec![None; scan.nu * scan.nv];
    for (&(i, j), foot) in nodes.iter().zip(&fit.feet) {
        feet_by_node[i * scan.nv + j] = Some(foot.point);
    }
    let mesh = LatticeMesh::new(scan.nu, scan.nv, &feet_by_node);
    let interior = mesh.interior();
    let dist = mesh.boundary_distance();
    let median_spacing_mm = median_spacing(&mesh);
    timings.mesh = ms(t0);

    let t0 = Instant::now();
    let ops = mesh.operators(filter.laplacian);
    timings.operators = ms(t0);
    if ops.mass.iter().all(|&m| m == 0.0) {
        return Err(ProcessError::Mesh(
            "no lattice quad has three measured corners, so there is no triangle to diffuse on"
                .into(),
        ));
    }

    let residual: Vec<f64> = fit.feet.iter().map(|f| f.residual).collect();
    let times: Vec<f64> = filter
        .cutoffs_mm
        .iter()
        .map(|&c| time_for_cutoff(c))
        .collect();
    let diffused = if times.is_empty() {
        None
    } else {
        Some(
            diffuse(&ops, &residual, &times, filter.scheme)
                .map_err(|e| ProcessError::Diffusion(e.to_string()))?,
        )
    };
    let mut filters = Vec::new();
    let (mut factorizations, mut factor_nnz) = (0, 0);
    if let Some(d) = &diffused {
        timings.factorisation = d.factor_ms;
        timings.solves = d.solve_ms;
        timings.polynomial = d.matvec_ms;
        factorizations = d.factorizations;
        factor_nnz = d.factor_nnz;
        for (k, &cutoff) in filter.cutoffs_mm.iter().enumerate() {
            let smooth_all = &d.values[k];
            let report = &d.reports[k];
            let margin_mm = filter.margin_cutoffs * cutoff;
            let evaluated = |v: usize| interior[v] && dist[v] >= margin_mm;
            let evaluated_points = (0..interior.len()).filter(|&v| evaluated(v)).count();
            let rough: Vec<f64> = residual
                .iter()
                .zip(smooth_all)
                .map(|(r, s)| r - s)
                .collect();
            let mut warnings = Vec::new();
            if cutoff < 8.0 * median_spacing_mm {
                warnings.push(format!(
                    "cut-off {cutoff} mm spans only {:.1} node spacings (median spacing {:.4} mm); \
                     at fewer than about 8 the discrete operator no longer follows the Gaussian",
                    cutoff / median_spacing_mm,
                    median_spacing_mm
                ));
            }
            if evaluated_points == 0 {
                warnings.push(format!(
                    "no interior node lies {margin_mm} mm or more from the boundary; areal parameters \
                     are not evaluated for this cut-off"
                ));
            }
            filters.push(FilterOutcome {
                cutoff_mm: cutoff,
                time: report.time,
                steps: report.steps,
                time_error_bound: report.time_error_bound,
                scheme: report.scheme,
                pole: report.pole,
                spectral_bound: report.spectral_bound,
                margin_mm,
                evaluated_points,
                evaluated: (0..interior.len()).map(evaluated).collect(),
                smooth: smooth_all
                    .iter()
                    .enumerate()
                    .map(|(v, &s)| interior[v].then_some(s))
                    .collect(),
                roughness: areal_parameters(&rough, &ops.mass, evaluated),
                waviness: areal_parameters(smooth_all, &ops.mass, evaluated),
                warnings,
            });
        }
    }
    Ok(Processed {
        nodes,
        points,
        fit,
        interior,
        vertex_area: ops.mass.clone(),
        filters,
        factorizations,
        factor_nnz,
        median_spacing_mm,
        degenerate_triangles: ops.degenerate_triangles,
        timings,
    })
}

fn ms(t0: Instant) -> f64 {
    t0.elapsed().as_secs_f64() * 1e3
}

/// Median length of the lattice-axis edges between measured neighbours.
fn median_spacing(mesh: &LatticeMesh) -> f64 {
    let mut lengths = Vec::with_capacity(2 * mesh.n_vertices());
    let (nu, nv) = (mesh.nu, mesh.nv);
    let pos = |i: usize, j: usize| {
        let v = mesh.vertex_of_node[i * nv + j];
        (v != crate::mesh::NO_VERTEX).then(|| mesh.positions[v as usize])
    };
    for i in 0..nu {
        for j in 0..nv {
            if let Some(a) = pos(i, j) {
                for b in [
                    if i + 1 < nu { pos(i + 1, j) } else { None },
                    if j + 1 < nv { pos(i, j + 1) } else { None },
                ]
                .into_iter()
                .flatten()
                {
                    let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                    lengths.push((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt());
                }
            }
        }
    }
    if lengths.is_empty() {
        return 0.0;
    }
    let mid = lengths.len() / 2;
    let (_, m, _) = lengths.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}
