//! One scan through the numerical core: fit → foot points → mesh →
//! operators → diffusion per cut-off → areal parameters, and the fit's
//! transmission at each cut-off. Pure: no I/O.

use crate::areal::{areal_parameters, ArealParameters, Facets, ParameterSettings};
use crate::diffusion::robust::{robust_smooth, RobustReport};
use crate::diffusion::{
    bias_correction, diffuse_corrected, time_for_cutoff, Diffused, Scheme, TimeReport,
};
use crate::mesh::{LatticeMesh, MassKind, Operators};
use crate::scan::Scan;
use crate::surface::nominal::{align_rigid, none_removed, rigid_removed};
use crate::surface::{
    auto_shape, fit_reference, removed_fractions, Align, ControlPoints, Fit, FitError, FitSettings,
    Nominal, NominalError, NormalSource, Probe, Removed, RigidAlignment, SurfaceKind,
};
use std::fmt;
use std::sync::Arc;
use std::time::Instant;

pub mod warning;
pub use warning::{Warning, WarningKind};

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
    /// Nesting index λs of the S-filter (mm): the residual diffused for λs
    /// is the S-filtered surface, and roughness is the S-L band, S-filtered
    /// minus L-filtered (ISO 25178-3). `None`: roughness is residual minus
    /// L-filtered, as without an S-filter.
    pub s_filter_mm: Option<f64>,
    /// The robust L-filter ([`crate::diffusion::robust`]): Tukey-reweighted
    /// diffusion, so spikes do not smear over λc.
    pub robust: bool,
    /// Diffuse with `exp(−t(A + sA²))`, `s` from
    /// [`crate::diffusion::bias_correction`], which cancels most of the
    /// discrete Laplacian's `(h/λ)²` transmission error.
    pub bias_correction: bool,
}

impl Default for FilterSettings {
    fn default() -> Self {
        FilterSettings {
            cutoffs_mm: vec![0.25, 0.8, 2.5],
            laplacian: MassKind::Meyer,
            scheme: Scheme::default(),
            margin_cutoffs: 0.5,
            s_filter_mm: None,
            robust: false,
            bias_correction: true,
        }
    }
}

/// The reference surface the residual is measured from (the F-operator).
#[derive(Clone, Debug, Default, PartialEq)]
pub enum Reference {
    /// The least-squares B-spline of `fit` ([`crate::surface::fit`]).
    #[default]
    Fit,
    /// A nominal lattice of the scan's nodes ([`crate::surface::nominal`]).
    Nominal(NominalReference),
}

/// A nominal reference: the lattice, where it came from, and what is
/// fitted on top of it.
#[derive(Clone, Debug, PartialEq)]
pub struct NominalReference {
    pub lattice: Arc<Nominal>,
    /// The file it was read from, as result.json names it.
    pub file: String,
    pub align: Align,
}

/// Everything the pipeline needs besides the scan.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ProcessSettings {
    pub fit: FitSettings,
    /// The B-spline fit (default) or a nominal surface.
    pub reference: Reference,
    pub filter: FilterSettings,
    /// Where the material ratio parameters are read (`[parameters]`).
    pub parameters: ParameterSettings,
}

/// Results of one cut-off.
#[derive(Clone, Debug)]
pub struct FilterOutcome {
    pub cutoff_mm: f64,
    /// λs of the S-filter the roughness is band-limited by, if any.
    pub s_filter_mm: Option<f64>,
    /// The robust filter's iterations and down-weighted nodes, if robust.
    pub robust: Option<RobustReport>,
    /// `s` (mm²) of the bias correction this cut-off was diffused with.
    pub correction_mm2: f64,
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
    pub warnings: Vec<Warning>,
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
    /// The fit's transmission of the probe sinusoids, which runs beside
    /// operators, diffusion and parameters (its time overlaps theirs).
    pub transmission: f64,
    /// The robust filter's reweighting iterations (all cut-offs).
    pub robust: f64,
    /// The areal parameters of every cut-off and component.
    pub parameters: f64,
}

/// Multiples of each cut-off at which the fit's transmission is measured.
pub const TRANSMISSION_MULTIPLES: [f64; 3] = [1.0, 2.0, 4.0];

/// Above this fraction of a sinusoid of the longest cut-off removed by the
/// fit (in either direction), the result carries a warning: the F-operator
/// is eating the band the L-filter separates.
pub const TRANSMISSION_WARNING: f64 = 0.10;

/// The fit's transmission at one cut-off: the fraction of a sinusoid of
/// wavelength λc, 2 λc and 4 λc ([`TRANSMISSION_MULTIPLES`]) it removes,
/// over the nodes that cut-off evaluates.
#[derive(Clone, Debug, PartialEq)]
pub struct CutoffTransmission {
    pub cutoff_mm: f64,
    pub removed: Vec<Removed>,
}

/// What a nominal reference did: which file, whose normals, and the rigid
/// alignment if one was asked for.
#[derive(Clone, Debug)]
pub struct NominalOutcome {
    pub file: String,
    pub normals: NormalSource,
    pub alignment: Option<RigidAlignment>,
}

/// The processed scan.
#[derive(Clone, Debug)]
pub struct Processed {
    /// `(i, j)` of each measured node, in `(i, j)` order.
    pub nodes: Vec<(usize, usize)>,
    pub points: Vec<[f64; 3]>,
    /// The reference and the feet on it (`fit.surface` is `None` for a
    /// nominal reference).
    pub fit: Fit,
    /// The nominal reference's report; `None`: the B-spline fit.
    pub nominal: Option<NominalOutcome>,
    /// How the control points were chosen (`fit.surface` has the counts).
    pub control_points: ControlPoints,
    /// One per cut-off, in the order of `filters`.
    pub transmission: Vec<CutoffTransmission>,
    pub interior: Vec<bool>,
    pub vertex_area: Vec<f64>,
    /// The residual diffused for λs (the S-F surface) when an S-filter is
    /// set: what every cut-off's rough part is taken from.
    pub s_filtered: Option<Vec<f64>>,
    /// How the S-filter's time was computed.
    pub s_filter_report: Option<TimeReport>,
    pub filters: Vec<FilterOutcome>,
    pub factorizations: usize,
    pub factor_nnz: usize,
    pub median_spacing_mm: f64,
    pub degenerate_triangles: usize,
    pub timings: StageTimings,
}

impl Processed {
    /// The rough part of `filter` at measured node `k` (`None` where the
    /// node is not interior): the S-filtered residual, or the residual
    /// without an S-filter, minus the smooth part.
    pub fn rough_at(&self, filter: &FilterOutcome, k: usize) -> Option<f64> {
        let base = match &self.s_filtered {
            Some(s) => s[k],
            None => self.fit.feet[k].residual,
        };
        filter.smooth[k].map(|s| base - s)
    }
}

/// Why a scan could not be processed.
#[derive(Clone, Debug)]
pub enum ProcessError {
    Settings(String),
    Fit(FitError),
    Nominal(NominalError),
    Mesh(String),
    Diffusion(String),
}

impl fmt::Display for ProcessError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ProcessError::Settings(s) => write!(f, "invalid filter settings: {s}"),
            ProcessError::Fit(e) => e.fmt(f),
            ProcessError::Nominal(e) => e.fmt(f),
            ProcessError::Mesh(s) => write!(f, "the mesh cannot be built: {s}"),
            ProcessError::Diffusion(s) => write!(f, "{s}"),
        }
    }
}

impl std::error::Error for ProcessError {}

/// Runs the numerical pipeline on a scan.
pub fn process(scan: &Scan, settings: &ProcessSettings) -> Result<Processed, ProcessError> {
    let filter = &settings.filter;
    check_filter_settings(filter)?;
    check_scan(scan, &filter.cutoffs_mm)?;
    let (mut fit, nominal) = reference_surface(scan, settings)?;
    let mut timings = StageTimings {
        fit: fit.lsq_ms,
        foot_points: fit.projection_ms,
        ..Default::default()
    };
    let nodes: Vec<(usize, usize)> = scan.iter_measured().map(|(i, j, _)| (i, j)).collect();
    let points: Vec<[f64; 3]> = scan.iter_measured().map(|(_, _, p)| p).collect();

    let t0 = Instant::now();
    let mesh = mesh_of_feet(scan, &nodes, &fit);
    let interior = mesh.interior();
    let dist = mesh.boundary_distance();
    let median_spacing_mm = median_spacing(&mesh);
    let regions = evaluated_regions(&interior, &dist, filter);
    timings.mesh = ms(t0);

    // The fit's transmission needs only the fit and the regions, so it runs
    // beside the filtering, on whatever share of the cores that leaves idle
    // (its time then overlaps the filtering's).
    let (transmission, filtered) = rayon::join(
        || {
            let t0 = Instant::now();
            let t = fit_transmission(scan, &fit, nominal.as_ref(), &points, filter, &regions);
            (t, ms(t0))
        },
        || {
            let stage = FilterStage {
                mesh: &mesh,
                interior: &interior,
                regions: &regions,
                median_spacing_mm,
                settings,
            };
            stage.run(&fit, &mut timings)
        },
    );
    let mut filtered = filtered?;
    // Only the transmission needs the fit's normal equations (the
    // parameters alone are 16 bytes a node).
    fit.normal_equations = None;
    let ((transmission, warning), transmission_ms) = transmission;
    timings.transmission = transmission_ms;
    // One filter per cut-off, so `k` is always there.
    if let Some((k, w)) = warning {
        if let Some(f) = filtered.filters.get_mut(k) {
            f.warnings.push(w);
        }
    }
    Ok(Processed {
        nodes,
        points,
        fit,
        nominal,
        control_points: settings.fit.control_points,
        transmission,
        interior,
        vertex_area: filtered.vertex_area,
        s_filtered: filtered.s_filtered,
        s_filter_report: filtered.s_filter_report,
        filters: filtered.filters,
        factorizations: filtered.factorizations,
        factor_nnz: filtered.factor_nnz,
        median_spacing_mm,
        degenerate_triangles: filtered.degenerate_triangles,
        timings,
    })
}

/// Which measured nodes each cut-off evaluates: interior ones at least
/// `margin_cutoffs × λc` along the mesh from the boundary.
fn evaluated_regions(interior: &[bool], dist: &[f64], filter: &FilterSettings) -> Vec<Vec<bool>> {
    filter
        .cutoffs_mm
        .iter()
        .map(|&cutoff| {
            let margin_mm = filter.margin_cutoffs * cutoff;
            interior
                .iter()
                .zip(dist)
                .map(|(&inside, &d)| inside && d >= margin_mm)
                .collect()
        })
        .collect()
}

/// The filtering of the residual on the mesh: operators, diffusion to every
/// cut-off (and λs), the robust reweighting if asked, and the parameters.
struct FilterStage<'a> {
    mesh: &'a LatticeMesh,
    interior: &'a [bool],
    regions: &'a [Vec<bool>],
    median_spacing_mm: f64,
    settings: &'a ProcessSettings,
}

/// What [`FilterStage::run`] hands back to [`Processed`].
struct Filtered {
    vertex_area: Vec<f64>,
    s_filtered: Option<Vec<f64>>,
    s_filter_report: Option<TimeReport>,
    filters: Vec<FilterOutcome>,
    factorizations: usize,
    factor_nnz: usize,
    degenerate_triangles: usize,
}

impl FilterStage<'_> {
    fn run(&self, fit: &Fit, timings: &mut StageTimings) -> Result<Filtered, ProcessError> {
        let (mesh, filter) = (self.mesh, &self.settings.filter);
        let t0 = Instant::now();
        let ops = mesh.operators(filter.laplacian);
        timings.operators = ms(t0);
        if ops.mass.iter().all(|&m| m == 0.0) {
            return Err(ProcessError::Mesh(
                "no lattice quad has three measured corners, so there is no triangle to diffuse \
                 on"
                .into(),
            ));
        }
        let residual: Vec<f64> = fit.feet.iter().map(|f| f.residual).collect();
        let correction = match filter.bias_correction {
            true => bias_correction(mesh),
            false => 0.0,
        };
        let triangles = triangles(mesh);
        let mut out = Filtered {
            vertex_area: Vec::new(),
            s_filtered: None,
            s_filter_report: None,
            filters: Vec::new(),
            factorizations: 0,
            factor_nnz: 0,
            degenerate_triangles: ops.degenerate_triangles,
        };
        if let Some(mut d) = diffuse_residual(&ops, &residual, filter, correction)? {
            timings.factorisation = d.factor_ms;
            timings.solves = d.solve_ms;
            timings.polynomial = d.matvec_ms;
            out.factorizations = d.factorizations;
            out.factor_nnz = d.factor_nnz;
            // The S-filter's time is the last one diffused.
            if filter.s_filter_mm.is_some() {
                out.s_filtered = d.values.pop();
                out.s_filter_report = d.reports.pop();
            }
            let evaluation = Evaluation {
                residual: out.s_filtered.as_deref().unwrap_or(&residual),
                s_filter_mm: filter.s_filter_mm,
                interior: self.interior,
                mass: &ops.mass,
                median_spacing_mm: self.median_spacing_mm,
                margin_cutoffs: filter.margin_cutoffs,
                facets: Facets {
                    positions: &mesh.positions,
                    triangles: &triangles,
                },
                parameters: &self.settings.parameters,
            };
            let cutoffs = filter.cutoffs_mm.iter().zip(self.regions);
            for ((&cutoff, region), (plain, report)) in
                cutoffs.zip(d.values.into_iter().zip(&d.reports))
            {
                let t0 = Instant::now();
                let (smooth, robust) = match filter.robust {
                    true => robust_smooth(
                        &ops,
                        &residual,
                        report.time,
                        filter.scheme,
                        correction,
                        &plain,
                    )
                    .map(|(s, r)| (s, Some(r)))
                    .map_err(|e| ProcessError::Diffusion(e.to_string()))?,
                    false => (plain, None),
                };
                timings.robust += ms(t0);
                let t0 = Instant::now();
                let mut outcome = evaluation.outcome(cutoff, region, &smooth, report);
                timings.parameters += ms(t0);
                outcome.robust = robust;
                out.filters.push(outcome);
            }
        }
        out.vertex_area = ops.mass;
        Ok(out)
    }
}

/// The reference surface and the feet on it: the B-spline fit, or the
/// nominal (aligned if asked).
fn reference_surface(
    scan: &Scan,
    settings: &ProcessSettings,
) -> Result<(Fit, Option<NominalOutcome>), ProcessError> {
    match &settings.reference {
        Reference::Fit => fit_reference(scan, &resolved_fit(scan, settings))
            .map(|fit| (fit, None))
            .map_err(ProcessError::Fit),
        Reference::Nominal(n) => nominal_reference(scan, n).map(|(f, o)| (f, Some(o))),
    }
}

/// The nominal's feet of the measured nodes, with the rigid alignment if
/// asked, as a [`Fit`] without a spline (its iterations and RMS history are
/// the alignment's).
fn nominal_reference(
    scan: &Scan,
    n: &NominalReference,
) -> Result<(Fit, NominalOutcome), ProcessError> {
    let t0 = Instant::now();
    let mut feet = n.lattice.feet(scan).map_err(ProcessError::Nominal)?;
    let alignment = match n.align {
        Align::None => None,
        Align::Rigid => {
            let points: Vec<[f64; 3]> = scan.iter_measured().map(|(_, _, p)| p).collect();
            Some(align_rigid(&points, &mut feet))
        }
    };
    let rms = (feet.iter().map(|f| f.residual * f.residual).sum::<f64>()
        / feet.len().max(1) as f64)
        .sqrt();
    let fit = Fit {
        kind: SurfaceKind::Nominal,
        surface: None,
        rms_history: alignment
            .as_ref()
            .map_or(vec![rms], |a| a.rms_history.clone()),
        rms,
        max_abs: feet.iter().map(|f| f.residual.abs()).fold(0.0, f64::max),
        iterations: alignment.as_ref().map_or(0, |a| a.iterations),
        converged: alignment.as_ref().is_none_or(|a| a.converged),
        feet,
        lsq_ms: ms(t0),
        projection_ms: 0.0,
        normal_equations: None,
    };
    let outcome = NominalOutcome {
        file: n.file.clone(),
        normals: n.lattice.normals,
        alignment,
    };
    Ok((fit, outcome))
}

/// The fit settings with `ControlPoints::Auto` replaced by the degree and
/// counts the longest cut-off calls for (`surface::auto`).
fn resolved_fit(scan: &Scan, settings: &ProcessSettings) -> FitSettings {
    let fit = &settings.fit;
    let longest = settings.filter.cutoffs_mm.iter().copied().reduce(f64::max);
    let (degree, (ncu, ncv)) = match fit.control_points {
        ControlPoints::Explicit(a, b) => (fit.degree, (a, b)),
        ControlPoints::Plane => return fit.clone(),
        ControlPoints::Auto => {
            let shape = auto_shape(scan, fit.degree, longest);
            (shape.degree, shape.control_points)
        }
    };
    // A line in both directions is the plane, not a bilinear patch (whose
    // twist would take part of any diagonal waviness).
    let control_points = match (degree, ncu, ncv) {
        ((1, 1), 2, 2) if fit.control_points == ControlPoints::Auto => ControlPoints::Plane,
        _ => ControlPoints::Explicit(ncu, ncv),
    };
    FitSettings {
        degree,
        control_points,
        ..fit.clone()
    }
}

/// The fit's transmission at every cut-off, over the nodes each evaluates
/// (all measured nodes where it evaluates none), and the warning of
/// [`TRANSMISSION_WARNING`] with the index of the longest cut-off it
/// belongs to. A failure to compute it (the fit's own normal equations
/// were solvable, so this does not happen in practice) is a warning, not a
/// lost result.
fn fit_transmission(
    scan: &Scan,
    fit: &Fit,
    nominal: Option<&NominalOutcome>,
    points: &[[f64; 3]],
    filter: &FilterSettings,
    regions: &[Vec<bool>],
) -> (Vec<CutoffTransmission>, Option<(usize, Warning)>) {
    let cutoffs = &filter.cutoffs_mm;
    let longest = (0..cutoffs.len()).max_by(|&a, &b| cutoffs[a].total_cmp(&cutoffs[b]));
    let Some(longest) = longest else {
        return (Vec::new(), None);
    };
    let everywhere = vec![true; fit.feet.len()];
    let probes: Vec<Probe> = cutoffs
        .iter()
        .zip(regions)
        .flat_map(|(&cutoff, region)| {
            let nodes = match region.contains(&true) {
                true => &region[..],
                false => &everywhere[..],
            };
            TRANSMISSION_MULTIPLES.map(|m| Probe {
                wavelength_mm: m * cutoff,
                nodes,
            })
        })
        .collect();
    let removed = match nominal {
        None => removed_fractions(scan, fit, &probes),
        Some(n) => Ok(match &n.alignment {
            None => none_removed(&probes),
            Some(a) => rigid_removed(scan, points, &fit.feet, a, &probes),
        }),
    };
    let removed = match removed {
        Ok(r) => r,
        Err(e) => {
            let warning = Warning::new(
                WarningKind::TransmissionUnknown,
                cutoffs.last().copied(),
                format!("the fit's transmission could not be computed: {e}"),
            );
            return (Vec::new(), Some((cutoffs.len() - 1, warning)));
        }
    };
    let per_cutoff = TRANSMISSION_MULTIPLES.len();
    let transmission: Vec<CutoffTransmission> = cutoffs
        .iter()
        .zip(removed.chunks(per_cutoff))
        .map(|(&cutoff_mm, r)| CutoffTransmission {
            cutoff_mm,
            removed: r.to_vec(),
        })
        .collect();
    let hint = match (nominal, fit.kind) {
        (None, SurfaceKind::Plane) => {
            "even the least-squares plane does: the patch is shorter than about twice that \
             cut-off; use a shorter cut-off, a larger patch or a nominal surface"
        }
        (None, _) => "fit with fewer control points (control_points = \"auto\")",
        (Some(_), _) => "the patch is too small for the alignment to leave that wavelength alone",
    };
    let warning = transmission_warning(&transmission[longest].removed[0], hint);
    (transmission, warning.map(|w| (longest, w)))
}

/// The warning when the fit removes more than [`TRANSMISSION_WARNING`] of a
/// sinusoid of the longest cut-off along u or v.
fn transmission_warning(at_cutoff: &Removed, hint: &str) -> Option<Warning> {
    let worst = [('u', at_cutoff.u), ('v', at_cutoff.v)]
        .into_iter()
        .filter_map(|(d, r)| r.map(|r| (d, r)))
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    (worst.1 > TRANSMISSION_WARNING).then(|| {
        let message = format!(
            "the reference surface removes {:.0} % of a sinusoid of wavelength {} mm (the longest \
             cut-off) along {}: roughness and waviness near that cut-off are lost before \
             filtering; {hint}",
            worst.1 * 100.0,
            at_cutoff.wavelength_mm,
            worst.0
        );
        Warning::new(
            WarningKind::FitRemovesCutoff,
            Some(at_cutoff.wavelength_mm),
            message,
        )
    })
}

/// Refuses filter settings that cannot give a meaningful result: cut-offs
/// that are not positive lengths or are listed twice, a negative margin, a
/// degree or step count above its bound.
fn check_filter_settings(filter: &FilterSettings) -> Result<(), ProcessError> {
    let cutoffs = &filter.cutoffs_mm;
    if let Some(c) = cutoffs.iter().find(|c| !(c.is_finite() && **c > 0.0)) {
        return Err(ProcessError::Settings(format!(
            "cut-off {c} mm is not a positive length"
        )));
    }
    if let Some(c) = (1..cutoffs.len()).find_map(|k| {
        let c = cutoffs[k];
        cutoffs[..k].contains(&c).then_some(c)
    }) {
        let list: Vec<String> = cutoffs.iter().map(|c| c.to_string()).collect();
        return Err(ProcessError::Settings(format!(
            "cut-off {c} mm is listed twice (cut-offs {} mm); each gives one filter",
            list.join(", ")
        )));
    }
    if !(filter.margin_cutoffs.is_finite() && filter.margin_cutoffs >= 0.0) {
        return Err(ProcessError::Settings(
            "margin must be a non-negative number".into(),
        ));
    }
    if let Some(message) = s_filter_problem(filter.s_filter_mm, cutoffs) {
        return Err(ProcessError::Settings(message));
    }
    filter.scheme.check().map_err(ProcessError::Settings)
}

/// Why λs cannot nest inside the cut-offs, if it cannot: it must be a
/// positive length shorter than every cut-off (the S-L band is empty
/// otherwise).
pub fn s_filter_problem(s_filter_mm: Option<f64>, cutoffs_mm: &[f64]) -> Option<String> {
    let s = s_filter_mm?;
    if !(s.is_finite() && s > 0.0) {
        return Some(format!("the S-filter's λs {s} mm is not a positive length"));
    }
    let shortest = cutoffs_mm.iter().copied().reduce(f64::min)?;
    (s >= shortest).then(|| {
        format!(
            "the S-filter's λs {s} mm is not shorter than the cut-off {shortest} mm: the S-L band \
             between them would be empty"
        )
    })
}

/// Refuses a scan with too few points, and cut-offs longer than the scan.
fn check_scan(scan: &Scan, cutoffs_mm: &[f64]) -> Result<(), ProcessError> {
    if scan.measured() < 3 {
        return Err(ProcessError::Fit(FitError::RankDeficient(format!(
            "only {} point(s) measured; a surface needs many more",
            scan.measured()
        ))));
    }
    let longest = cutoffs_mm.iter().copied().fold(0.0, f64::max);
    if longest > 0.0 {
        let (extent, direction) = scan_extent(scan);
        if longest > extent {
            return Err(ProcessError::Settings(format!(
                "cut-off {longest} mm is longer than the scan: its longest lattice direction \
                 ({direction}) measures {} mm along the points",
                four_digits(extent)
            )));
        }
    }
    Ok(())
}

/// The scan's extent: the longest polyline through the measured points of
/// one lattice line (gaps bridged), over both lattice directions, and which
/// direction it is.
pub fn scan_extent(scan: &Scan) -> (f64, char) {
    let line_length = |n: usize, get: &dyn Fn(usize) -> Option<[f64; 3]>| {
        let mut length = 0.0;
        let mut last: Option<[f64; 3]> = None;
        for k in 0..n {
            if let Some(p) = get(k) {
                if let Some(q) = last {
                    let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                    length += (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                }
                last = Some(p);
            }
        }
        length
    };
    let along_i = (0..scan.nv)
        .map(|j| line_length(scan.nu, &|i| scan.get(i, j)))
        .fold(0.0, f64::max);
    let along_j = (0..scan.nu)
        .map(|i| line_length(scan.nv, &|j| scan.get(i, j)))
        .fold(0.0, f64::max);
    if along_i >= along_j {
        (along_i, 'i')
    } else {
        (along_j, 'j')
    }
}

/// `x` with four significant digits, trailing zeros dropped.
fn four_digits(x: f64) -> String {
    if !(x > 0.0 && x.is_finite()) {
        return format!("{x}");
    }
    let decimals = (3 - x.log10().floor() as i64).clamp(0, 20) as usize;
    let s = format!("{x:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// The lattice mesh on the foot points of the measured nodes.
fn mesh_of_feet(scan: &Scan, nodes: &[(usize, usize)], fit: &Fit) -> LatticeMesh {
    let mut feet_by_node = vec![None; scan.nu * scan.nv];
    for (&(i, j), foot) in nodes.iter().zip(&fit.feet) {
        feet_by_node[i * scan.nv + j] = Some(foot.point);
    }
    LatticeMesh::new(scan.nu, scan.nv, &feet_by_node)
}

/// Every triangle of the mesh (the slopes' facets).
fn triangles(mesh: &LatticeMesh) -> Vec<[u32; 3]> {
    let mut triangles = Vec::new();
    mesh.for_each_triangle(|t| triangles.push(t.map(|v| v as u32)));
    triangles
}

/// The residual diffused to the time of every cut-off (`None` without
/// cut-offs).
fn diffuse_residual(
    ops: &Operators,
    residual: &[f64],
    filter: &FilterSettings,
    correction: f64,
) -> Result<Option<Diffused>, ProcessError> {
    let times: Vec<f64> = filter
        .cutoffs_mm
        .iter()
        .chain(&filter.s_filter_mm)
        .map(|&c| time_for_cutoff(c))
        .collect();
    if filter.cutoffs_mm.is_empty() {
        return Ok(None);
    }
    diffuse_corrected(ops, residual, &times, filter.scheme, correction)
        .map(Some)
        .map_err(|e| ProcessError::Diffusion(e.to_string()))
}

/// What the areal parameters of every cut-off are evaluated on.
struct Evaluation<'a> {
    /// The surface the rough part is taken from: the residual, or the
    /// S-filtered residual with an S-filter.
    residual: &'a [f64],
    s_filter_mm: Option<f64>,
    interior: &'a [bool],
    mass: &'a [f64],
    median_spacing_mm: f64,
    margin_cutoffs: f64,
    facets: Facets<'a>,
    parameters: &'a ParameterSettings,
}

impl Evaluation<'_> {
    /// Roughness and waviness of one cut-off from its smooth part.
    fn outcome(
        &self,
        cutoff: f64,
        region: &[bool],
        smooth_all: &[f64],
        report: &TimeReport,
    ) -> FilterOutcome {
        let interior = self.interior;
        let margin_mm = self.margin_cutoffs * cutoff;
        let evaluated = |v: usize| region[v];
        let evaluated_points = region.iter().filter(|&&e| e).count();
        let rough: Vec<f64> = self
            .residual
            .iter()
            .zip(smooth_all)
            .map(|(r, s)| r - s)
            .collect();
        // The two components' parameters are independent: one per core.
        let parameters = |heights: &[f64]| {
            areal_parameters(heights, self.mass, evaluated, &self.facets, self.parameters)
        };
        let (roughness, waviness) = rayon::join(|| parameters(&rough), || parameters(smooth_all));
        FilterOutcome {
            cutoff_mm: cutoff,
            s_filter_mm: self.s_filter_mm,
            robust: None,
            correction_mm2: report.correction_mm2,
            time: report.time,
            steps: report.steps,
            time_error_bound: report.time_error_bound,
            scheme: report.scheme,
            pole: report.pole,
            spectral_bound: report.spectral_bound,
            margin_mm,
            evaluated_points,
            evaluated: region.to_vec(),
            smooth: smooth_all
                .iter()
                .enumerate()
                .map(|(v, &s)| interior[v].then_some(s))
                .collect(),
            roughness,
            waviness,
            warnings: self.warnings(cutoff, margin_mm, evaluated_points),
        }
    }

    fn warnings(&self, cutoff: f64, margin_mm: f64, evaluated_points: usize) -> Vec<Warning> {
        let mut warnings: Vec<Warning> = Warning::of_spacings(cutoff, self.median_spacing_mm)
            .into_iter()
            .collect();
        if evaluated_points == 0 {
            warnings.push(Warning::new(
                WarningKind::NoEvaluatedNodes,
                Some(cutoff),
                format!(
                    "no interior node lies {margin_mm} mm or more from the boundary; areal \
                     parameters are not evaluated for this cut-off"
                ),
            ));
        }
        warnings
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_extent_is_the_longest_lattice_line_along_its_points() {
        let mut s = Scan::flat(11, 6, 0.5);
        assert_eq!(scan_extent(&s), (5.0, 'i'));
        // A hole is bridged by the chord; a lone node adds nothing.
        s.nodes[5 * 6 + 2] = None;
        assert_eq!(scan_extent(&s), (5.0, 'i'));
        let t = Scan::flat(3, 9, 1.0);
        assert_eq!(scan_extent(&t), (8.0, 'j'));
        assert_eq!(four_digits(1.904_87), "1.905");
        assert_eq!(four_digits(5.0), "5");
        assert_eq!(four_digits(1234.6), "1235");
        assert_eq!(four_digits(0.012_345), "0.01235");
    }

    fn settings(cutoffs: &[f64]) -> ProcessSettings {
        ProcessSettings {
            fit: FitSettings {
                control_points: ControlPoints::Explicit(5, 5),
                ..FitSettings::default()
            },
            filter: FilterSettings {
                cutoffs_mm: cutoffs.to_vec(),
                ..FilterSettings::default()
            },
            ..ProcessSettings::default()
        }
    }

    #[test]
    fn cutoffs_longer_than_the_scan_or_listed_twice_are_refused() {
        let s = Scan::flat(11, 6, 0.5);
        let e = process(&s, &settings(&[0.8, 6.0])).unwrap_err().to_string();
        assert!(
            e.contains("cut-off 6 mm is longer than the scan") && e.contains("(i) measures 5 mm"),
            "{e}"
        );
        let e = process(&s, &settings(&[0.8, 2.5, 0.8]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cut-off 0.8 mm is listed twice"), "{e}");
        let mut st = settings(&[0.8]);
        st.filter.scheme = Scheme::BackwardEuler { steps: 20_000 };
        let e = process(&s, &st).unwrap_err().to_string();
        assert!(e.contains("at most 10000 steps"), "{e}");
        assert!(process(&s, &settings(&[0.8, 5.0])).is_ok());
    }
}
