//! The mesh on the feet, the heat-equation filter of the residual per
//! cut-off and the areal parameters of each band: the stages after the
//! reference.

use super::*;
use crate::diffusion::coarse::{coarse_fits, coarse_step, coarser_spacing, continue_coarse};

/// The lattice mesh on the foot points of the measured nodes.
pub(super) fn mesh_of_feet(scan: &Scan, nodes: &[(usize, usize)], fit: &Fit) -> LatticeMesh {
    let mut feet_by_node = vec![None; scan.nu * scan.nv];
    for (&(i, j), foot) in nodes.iter().zip(&fit.feet) {
        feet_by_node[i * scan.nv + j] = Some(foot.point);
    }
    LatticeMesh::new(scan.nu, scan.nv, &feet_by_node)
}

/// Every triangle of the mesh (the slopes' facets).
pub(super) fn triangles(mesh: &LatticeMesh) -> Vec<[u32; 3]> {
    let mut triangles = Vec::new();
    mesh.for_each_triangle(|t| triangles.push(t.map(|v| v as u32)));
    triangles
}

/// The residual diffused to the time of every cut-off, then λf's (the top
/// of the waviness band, one more time of the same solve), then λs's if
/// there is an S-filter, then the `extra` times (the form check's; `None`
/// without cut-offs).
///
/// With `coarse_long` λf is left out: [`long_on_coarse_lattice`] diffuses it.
pub(super) fn diffuse_residual(
    ops: &Operators,
    residual: &[f64],
    filter: &FilterSettings,
    correction: f64,
    coarse_long: bool,
    extra: &[f64],
) -> Result<Option<Diffused>, ProcessError> {
    let long = filter.waviness_max().filter(|_| !coarse_long);
    let times: Vec<f64> = filter
        .cutoffs_mm
        .iter()
        .copied()
        .chain(long)
        .chain(filter.s_filter_mm)
        .map(time_for_cutoff)
        .chain(extra.iter().copied())
        .collect();
    if filter.cutoffs_mm.is_empty() {
        return Ok(None);
    }
    diffuse_corrected(ops, residual, &times, filter.scheme, correction)
        .map(Some)
        .map_err(|e| ProcessError::Diffusion(e.to_string()))
}

/// The coarse lattice step for λf, when `auto` may continue it there from
/// the longest cut-off (`crate::diffusion::coarse`): a complete lattice,
/// fine enough that the step is at least 2.
pub(super) fn coarse_long_step(mesh: &LatticeMesh, filter: &FilterSettings) -> Option<CoarseLong> {
    let Scheme::Auto { tolerance } = filter.scheme else {
        return None;
    };
    let longest = longest_index(&filter.cutoffs_mm)?;
    let (longest_mm, top_mm) = (filter.cutoffs_mm[longest], filter.waviness_max()?);
    let step = coarse_step(coarser_spacing(mesh), longest_mm, &[top_mm])?;
    coarse_fits(mesh, step).then_some(CoarseLong {
        step,
        tolerance,
        longest,
        longest_mm,
        top_mm,
    })
}

/// How λf is continued on the coarse lattice: its step, the scheme's
/// tolerance, the longest cut-off it continues from (index and mm) and λf.
#[derive(Clone, Copy, Debug)]
pub(super) struct CoarseLong {
    step: usize,
    tolerance: f64,
    pub(super) longest: usize,
    longest_mm: f64,
    top_mm: f64,
}

/// The index of the longest cut-off (`None` when there is none).
pub(super) fn longest_index(cutoffs_mm: &[f64]) -> Option<usize> {
    (0..cutoffs_mm.len()).max_by(|&a, &b| cutoffs_mm[a].total_cmp(&cutoffs_mm[b]))
}

/// λf's smooth part continued on the coarse lattice from the longest
/// cut-off's (`plain`, one value per vertex), and the residual at each of
/// the `extra` times (all longer than λf's: the form check's).
pub(super) fn long_on_coarse_lattice(
    mesh: &LatticeMesh,
    filter: &FilterSettings,
    plain: &[f64],
    coarse: CoarseLong,
    extra: &[f64],
) -> Result<(Vec<f64>, Vec<Vec<f64>>), ProcessError> {
    let times: Vec<f64> = std::iter::once(time_for_cutoff(coarse.top_mm))
        .chain(extra.iter().copied())
        .collect();
    let settings = (coarse.tolerance, filter.bias_correction);
    let mut values = continue_coarse(
        mesh,
        filter.laplacian,
        plain,
        (coarse.longest_mm, &times),
        coarse.step,
        settings,
    )
    .ok_or_else(|| ProcessError::Diffusion("the lattice has no coarse lattice".into()))?
    .map_err(|e| ProcessError::Diffusion(e.to_string()))?;
    if values.is_empty() {
        return Err(ProcessError::Diffusion(
            "the coarse lattice gave no value".into(),
        ));
    }
    let rest = values.split_off(1);
    Ok((values.remove(0), rest))
}

/// What the areal parameters of every cut-off are evaluated on.
pub(super) struct Evaluation<'a> {
    /// The surface the rough part is taken from: the residual, or the
    /// S-filtered residual with an S-filter.
    pub(super) residual: &'a [f64],
    /// The residual diffused to λf: what the waviness band stops at.
    pub(super) long: &'a [f64],
    /// The form check's diffusions ([`super::form`]): per cut-off
    /// `D(t_c + T) r`, then `D(t_f + T) r` (empty: the check is skipped).
    pub(super) form: &'a [Vec<f64>],
    pub(super) waviness_max_mm: f64,
    pub(super) s_filter_mm: Option<f64>,
    pub(super) interior: &'a [bool],
    pub(super) mass: &'a [f64],
    pub(super) median_spacing_mm: f64,
    pub(super) margin_cutoffs: f64,
    pub(super) facets: Facets<'a>,
    pub(super) parameters: &'a ParameterSettings,
}

impl Evaluation<'_> {
    /// Roughness and waviness (the band λc … λf: the smooth part less the
    /// smooth part at λf) of one cut-off (the `index`-th) from its smooth
    /// part, the long-wave remainder above λf and the form's leak into the
    /// band on the same nodes.
    pub(super) fn outcome(
        &self,
        index: usize,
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
        let band: Vec<f64> = smooth_all
            .iter()
            .zip(self.long)
            .map(|(s, l)| s - l)
            .collect();
        // The two components' parameters are independent: one per core.
        let parameters = |heights: &[f64]| {
            areal_parameters(heights, self.mass, evaluated, &self.facets, self.parameters)
        };
        let (roughness, waviness) = rayon::join(|| parameters(&rough), || parameters(&band));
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
            waviness_band_mm: [cutoff, self.waviness_max_mm],
            remainder: remainder(self.long, self.mass, region),
            waviness_kept_mm: None,
            form_leak_mm: self.form_leak(index, region, &band),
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

    /// The form's leak into the waviness `band` over the region, along the
    /// template `D(t_c + T) r − D(t_f + T) r` ([`super::form`]); `None`
    /// where the check is skipped.
    fn form_leak(&self, index: usize, region: &[bool], band: &[f64]) -> Option<f64> {
        let (at_cutoff, at_top) = (self.form.get(index)?, self.form.last()?);
        let template: Vec<f64> = at_cutoff.iter().zip(at_top).map(|(a, b)| a - b).collect();
        super::form::form_leak(band, &template, self.mass, region)
    }

    pub(super) fn warnings(
        &self,
        cutoff: f64,
        margin_mm: f64,
        evaluated_points: usize,
    ) -> Vec<Warning> {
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

/// The area-weighted RMS of `long` about its mean over the region, and its
/// largest distance from that mean (`None`: no evaluated node with area).
fn remainder(long: &[f64], mass: &[f64], region: &[bool]) -> Option<Remainder> {
    let nodes = || {
        long.iter()
            .zip(mass)
            .zip(region)
            .filter(|(_, &e)| e)
            .map(|((&h, &m), _)| (h, m))
    };
    let area: f64 = nodes().map(|(_, m)| m).sum();
    if !(area > 0.0) {
        return None;
    }
    let mean = nodes().map(|(h, m)| h * m).sum::<f64>() / area;
    let sq = (nodes().map(|(h, m)| m * (h - mean).powi(2)).sum::<f64>() / area).sqrt();
    let max = nodes().map(|(h, _)| (h - mean).abs()).fold(0.0, f64::max);
    Some(Remainder { sq, max })
}

pub(super) fn ms(t0: Instant) -> f64 {
    t0.elapsed().as_secs_f64() * 1e3
}

/// Median length of the lattice-axis edges between measured neighbours.
pub(super) fn median_spacing(mesh: &LatticeMesh) -> f64 {
    let [mut lengths, along_j] = mesh.axis_edge_lengths();
    lengths.extend(along_j);
    crate::mesh::median(lengths)
}
