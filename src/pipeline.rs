//! One scan through the numerical core: fit → foot points → mesh →
//! operators → diffusion per cut-off → areal parameters, and the fit's
//! transmission at each cut-off. Pure: no I/O.

use crate::areal::{areal_parameters, ArealParameters, Facets, ParameterSettings};
use crate::cad::reference::{cad_feet, choose_face, Chosen, MAX_MEDIAN_DISTANCE_MM};
use crate::cad::{CadError, CadModel};
use crate::diffusion::robust::{robust_smooth, RobustReport};
use crate::diffusion::{
    bias_correction, diffuse_corrected, time_for_cutoff, Diffused, Scheme, TimeReport,
};
use crate::mesh::{LatticeMesh, MassKind, Operators};
use crate::scan::Scan;
use crate::surface::nominal::{align_rigid, none_removed, rigid_removed};
use crate::surface::{
    auto_shape, fit_reference, Align, ControlPoints, Fit, FitError, FitSettings, FootPoint,
    Nominal, NominalError, NormalSource, Probe, Removed, RigidAlignment, SplineProbes, SurfaceKind,
};
use std::fmt;
use std::sync::Arc;
use std::time::Instant;

mod checks;
mod evaluation;
mod form;
mod reference;
pub mod warning;

use checks::{check_filter_settings, check_scan, scan_extents};
pub use checks::{s_filter_problem, scan_extent, waviness_max_problem};
use evaluation::{
    coarse_long_step, diffuse_residual, long_on_coarse_lattice, median_spacing, mesh_of_feet, ms,
    triangles, Evaluation,
};
use form::{form_check_applies, form_times, form_warning};
use reference::{fit_transmission, reference_surface};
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
    /// λf (mm), the top of the waviness band: waviness is the smooth part
    /// at λc less the smooth part at λf, and what lies above λf is the
    /// long-wave remainder. `None`: [`DEFAULT_WAVINESS_MAX_CUTOFFS`] × the
    /// longest cut-off ([`FilterSettings::waviness_max`]).
    pub waviness_max_mm: Option<f64>,
}

/// λf by default, in units of the longest cut-off: a band of a factor 5
/// holds the waviness a cut-off of the next ISO step up (0.8 → 2.5 → 8 mm
/// are factors of about 3.2) would call form, so a 3 mm waviness under
/// λc 0.8 is in it (λf 4 mm).
pub const DEFAULT_WAVINESS_MAX_CUTOFFS: f64 = 5.0;

impl FilterSettings {
    /// λf: `waviness_max_mm`, or [`DEFAULT_WAVINESS_MAX_CUTOFFS`] × the
    /// longest cut-off; `None` without cut-offs.
    pub fn waviness_max(&self) -> Option<f64> {
        let longest = self.cutoffs_mm.iter().copied().reduce(f64::max)?;
        Some(
            self.waviness_max_mm
                .unwrap_or(DEFAULT_WAVINESS_MAX_CUTOFFS * longest),
        )
    }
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
            waviness_max_mm: None,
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
    /// A face of the part's CAD model ([`crate::cad`]).
    Cad(CadReference),
}

/// A CAD reference: the parsed file, its name, the face (`None`: the
/// nearest to the scan) and what is fitted on top of it.
#[derive(Clone, Debug)]
pub struct CadReference {
    pub model: Arc<CadModel>,
    /// The file it was read from, as result.json names it.
    pub file: String,
    pub face: Option<usize>,
    pub align: Align,
}

impl PartialEq for CadReference {
    /// The same parsed file (one parse per file version), face and
    /// alignment.
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.model, &other.model)
            && (&self.file, self.face, self.align) == (&other.file, other.face, other.align)
    }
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
    pub(crate) correction_mm2: f64,
    pub time: f64,
    pub steps: usize,
    pub time_error_bound: f64,
    /// The scheme used for this cut-off (`Scheme::name`).
    pub scheme: &'static str,
    pub pole: Option<f64>,
    pub(crate) spectral_bound: Option<f64>,
    pub(crate) margin_mm: f64,
    pub evaluated_points: usize,
    /// `[λc, λf]`: the band the waviness parameters are of.
    pub waviness_band_mm: [f64; 2],
    /// The long-wave remainder above λf over the evaluated nodes.
    pub remainder: Option<Remainder>,
    /// The longest wavelength the reference surface keeps to 97 % when that
    /// is shorter than λf (the band is then not whole); `None`: it keeps λf.
    pub waviness_kept_mm: Option<f64>,
    /// The Sq (mm) of the form the band λc … λf passes: the residual above
    /// 3 λf, band-passed, over the evaluated nodes ([`form`]); `None` where
    /// the check is skipped (a nominal or CAD reference, a fit whose spans
    /// are at most λf).
    pub form_leak_mm: Option<f64>,
    /// Smooth (long-wave) part per measured node; `None` where not interior.
    pub smooth: Vec<Option<f64>>,
    /// Nodes the areal parameters use (interior and beyond the margin).
    pub evaluated: Vec<bool>,
    pub roughness: Option<ArealParameters>,
    pub waviness: Option<ArealParameters>,
    pub warnings: Vec<Warning>,
}

/// What lies above λf on a cut-off's evaluated nodes: the residual diffused
/// to λf's time, about its area-weighted mean (mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Remainder {
    pub sq: f64,
    /// The largest distance from the mean.
    pub max: f64,
}

/// Wall time per stage (ms).
#[derive(Clone, Debug, Default)]
pub struct StageTimings {
    pub fit: f64,
    pub foot_points: f64,
    pub mesh: f64,
    pub operators: f64,
    pub(crate) factorisation: f64,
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

/// Multiples of each cut-off at which the fit's transmission is measured
/// (and λf besides, [`CutoffTransmission`]).
pub(crate) const TRANSMISSION_MULTIPLES: [f64; 3] = [1.0, 2.0, 4.0];

/// Above this fraction of a sinusoid of λf removed by the reference (in
/// either direction, over the longest cut-off's nodes), the waviness band
/// is not whole: the result names the longest wavelength kept to 97 %.
pub(crate) const WAVINESS_KEPT_WARNING: f64 = 0.03;

/// Above this fraction of a sinusoid of the longest cut-off removed by the
/// fit (in either direction), the result carries a warning: the F-operator
/// is eating the band the L-filter separates.
pub(crate) const TRANSMISSION_WARNING: f64 = 0.10;

/// The fit's transmission at one cut-off: the fraction of a sinusoid of
/// wavelength λc, 2 λc and 4 λc ([`TRANSMISSION_MULTIPLES`]) and of λf it
/// removes, over the nodes that cut-off evaluates.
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
    /// The CAD face's report when the nominal is a CAD model (its normals
    /// are then the face's, reported as `File`).
    pub cad: Option<CadOutcome>,
}

/// What a CAD reference did: the face, how it was chosen, the points left
/// off it, and the deviation from it.
#[derive(Clone, Debug, PartialEq)]
pub struct CadOutcome {
    /// 1-based among the file's faces.
    pub face: usize,
    pub(crate) chosen: Chosen,
    /// The ADVANCED_FACE instance and its line (0 for an STL).
    pub(crate) face_id: u64,
    pub(crate) face_line: usize,
    /// The face's surface entity (`B_SPLINE_SURFACE_WITH_KNOTS`, ...).
    pub surface: &'static str,
    /// `step` or `stl`.
    pub format: &'static str,
    /// The file's length unit as read.
    pub unit: String,
    /// How many faces the file has.
    pub faces: usize,
    /// The median distance of the scan from the face before any alignment
    /// (mm).
    pub(crate) median_distance_mm: f64,
    /// The tolerance off the face: the scan's median spacing (mm).
    pub(crate) spacing_mm: f64,
    /// Measured points left out: their feet lie off the face by more than
    /// `spacing_mm`.
    pub left_out: usize,
    /// Rounds of new feet the alignment took (0 without one).
    pub rounds: usize,
    /// The residual of the points kept: mean, RMS, smallest, largest (mm).
    pub deviation: Deviation,
}

/// Statistics of the residual from a nominal.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Deviation {
    pub(crate) mean_mm: f64,
    pub rms_mm: f64,
    pub(crate) min_mm: f64,
    pub(crate) max_mm: f64,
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
    /// The residual diffused to λf's time per measured node (the smooth
    /// part above the waviness band); `None` without cut-offs.
    pub long_wave: Option<Vec<f64>>,
    pub filters: Vec<FilterOutcome>,
    pub factorizations: usize,
    pub(crate) factor_nnz: usize,
    pub median_spacing_mm: f64,
    pub(crate) degenerate_triangles: usize,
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

    /// The waviness of `filter` at measured node `k` (`None` where the node
    /// is not interior): its smooth part less the smooth part at λf.
    pub fn waviness_at(&self, filter: &FilterOutcome, k: usize) -> Option<f64> {
        let long = self.long_wave.as_ref().map_or(0.0, |l| l[k]);
        filter.smooth[k].map(|s| s - long)
    }
}

/// Why a scan could not be processed.
#[derive(Clone, Debug)]
pub enum ProcessError {
    Settings(String),
    Fit(FitError),
    Nominal(NominalError),
    /// The CAD reference: a sentence naming the face.
    Cad(CadError),
    Mesh(String),
    Diffusion(String),
}

impl fmt::Display for ProcessError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ProcessError::Settings(s) => write!(f, "invalid filter settings: {s}"),
            ProcessError::Fit(e) => e.fmt(f),
            ProcessError::Nominal(e) => e.fmt(f),
            ProcessError::Cad(e) => e.fmt(f),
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
    let (mut fit, nominal, kept) = reference_surface(scan, settings)?;
    // A CAD reference leaves out the points off its face.
    let scan = kept.as_ref().unwrap_or(scan);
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
    let median_spacing_mm = median_spacing(&mesh);
    let regions = evaluated_regions(&mesh, &interior, filter);
    let form_check = form_check_applies(scan, &fit, filter.waviness_max());
    timings.mesh = ms(t0);

    // The fit's transmission needs only the fit and the regions, so it runs
    // beside the filtering, on whatever share of the cores that leaves idle
    // (its time then overlaps the filtering's).
    let (transmission, filtered) = rayon::join(
        || {
            let t0 = Instant::now();
            let explicit = matches!(settings.fit.control_points, ControlPoints::Explicit(..));
            let t = fit_transmission(
                scan,
                &fit,
                nominal.as_ref(),
                &points,
                filter,
                &regions,
                explicit,
            );
            (t, ms(t0))
        },
        || {
            let stage = FilterStage {
                mesh: &mesh,
                interior: &interior,
                regions: &regions,
                median_spacing_mm,
                settings,
                form_check,
            };
            stage.run(&fit, &mut timings)
        },
    );
    let mut filtered = filtered?;
    // Only the transmission needs the fit's normal equations (the
    // parameters alone are 16 bytes a node).
    fit.normal_equations = None;
    let (transmission, transmission_ms) = transmission;
    timings.transmission = transmission_ms;
    // One filter per cut-off, so `k` is always there.
    for (k, w) in transmission.warnings {
        if let Some(f) = filtered.filters.get_mut(k) {
            f.warnings.push(w);
        }
    }
    for f in &mut filtered.filters {
        f.waviness_kept_mm = transmission.kept_mm;
        f.warnings.extend(form_warning(f));
    }
    let transmission = transmission.per_cutoff;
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
        long_wave: filtered.long_wave,
        filters: filtered.filters,
        factorizations: filtered.factorizations,
        factor_nnz: filtered.factor_nnz,
        median_spacing_mm,
        degenerate_triangles: filtered.degenerate_triangles,
        timings,
    })
}

/// Which measured nodes each cut-off evaluates: interior ones at least
/// `margin_cutoffs × λc` along the mesh from the boundary. Only
/// `distance ≥ margin` is asked, so the distance is searched only as far
/// as the widest of these margins.
fn evaluated_regions(
    mesh: &LatticeMesh,
    interior: &[bool],
    filter: &FilterSettings,
) -> Vec<Vec<bool>> {
    let margins: Vec<f64> = filter
        .cutoffs_mm
        .iter()
        .map(|&cutoff| filter.margin_cutoffs * cutoff)
        .collect();
    let dist = mesh.boundary_distance_within(margins.iter().copied().fold(0.0, f64::max));
    margins
        .iter()
        .map(|&margin_mm| {
            interior
                .iter()
                .zip(&dist)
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
    /// Whether the form left in the band is estimated ([`form`]).
    form_check: bool,
}

/// What [`FilterStage::run`] hands back to [`Processed`].
struct Filtered {
    vertex_area: Vec<f64>,
    s_filtered: Option<Vec<f64>>,
    s_filter_report: Option<TimeReport>,
    long_wave: Option<Vec<f64>>,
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
            long_wave: None,
            filters: Vec::new(),
            factorizations: 0,
            factor_nnz: 0,
            degenerate_triangles: ops.degenerate_triangles,
        };
        let coarse = coarse_long_step(mesh, filter);
        // The form check's times are all longer than λf's: on the coarse
        // lattice with it where λf goes there.
        let extra = match self.form_check {
            true => form_times(filter),
            false => Vec::new(),
        };
        let extra_fine = if coarse.is_some() {
            &[][..]
        } else {
            &extra[..]
        };
        if let Some(mut d) = diffuse_residual(
            &ops,
            &residual,
            filter,
            correction,
            coarse.is_some(),
            extra_fine,
        )? {
            timings.factorisation = d.factor_ms;
            timings.solves = d.solve_ms;
            timings.polynomial = d.matvec_ms;
            out.factorizations = d.factorizations;
            out.factor_nnz = d.factor_nnz;
            // The form check's times are the last ones diffused.
            let kept = d.values.len().saturating_sub(extra_fine.len());
            let mut form = d.values.split_off(kept);
            d.reports.truncate(kept);
            // The S-filter's time is the last one before them.
            if filter.s_filter_mm.is_some() {
                out.s_filtered = d.values.pop();
                out.s_filter_report = d.reports.pop();
            }
            // λf's time comes before λs's, after the cut-offs', unless the
            // coarse lattice continues it from the longest cut-off's.
            let long = match coarse {
                Some(c) => {
                    let t0 = Instant::now();
                    let plain = &d.values[c.longest];
                    let (long, coarse_form) =
                        long_on_coarse_lattice(mesh, filter, plain, c, &extra)?;
                    form = coarse_form;
                    timings.polynomial += ms(t0);
                    long
                }
                None => {
                    d.reports.pop();
                    d.values.pop().unwrap_or_default()
                }
            };
            let evaluation = Evaluation {
                residual: out.s_filtered.as_deref().unwrap_or(&residual),
                long: &long,
                form: &form,
                waviness_max_mm: filter.waviness_max().unwrap_or(f64::INFINITY),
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
            for (index, ((&cutoff, region), (plain, report))) in cutoffs
                .zip(d.values.into_iter().zip(&d.reports))
                .enumerate()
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
                let mut outcome = evaluation.outcome(index, cutoff, region, &smooth, report);
                timings.parameters += ms(t0);
                outcome.robust = robust;
                out.filters.push(outcome);
            }
            out.long_wave = Some(long);
        }
        out.vertex_area = ops.mass;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::checks::four_digits;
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
