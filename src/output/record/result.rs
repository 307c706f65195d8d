//! `result.json`: [`ResultRecord`] and its parts, built from a processed
//! scan by [`ResultRecord::new`].

use super::{GridInfo, InputInfo};
use crate::areal::{ArealParameters, Parameter, Unit};
use crate::config::Config;
use crate::diffusion::robust::RobustReport;
use crate::mesh::MassKind;
use crate::pipeline::Processed;
use crate::protocol::part::PartId;
use crate::surface::{Align, ControlPoints, SurfaceKind};
use crate::verdict::Verdict;
use serde::{Deserialize, Serialize};

/// `software`: who wrote the file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Software {
    pub name: String,
    pub version: String,
}

/// How the fit's control points were chosen.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ControlPointsRule {
    /// From the longest cut-off and the patch size.
    Auto,
    /// Given in the configuration or on the command line (every result
    /// written before `auto` existed).
    #[default]
    Explicit,
    /// `control_points = "plane"`: the least-squares plane.
    Plane,
}

/// `fit.surface`: what the reference surface is.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SurfaceRecord {
    /// A least-squares B-spline (every result written before the plane).
    #[default]
    BSpline,
    /// The total least-squares plane, written as a degree-(1, 1) surface
    /// whose control points form a parallelogram.
    Plane,
    /// A nominal lattice (`reference` says which): nothing fitted.
    Nominal,
}

/// One entry of `fit.transmission`: the fraction of a sinusoid of each
/// probe wavelength (λc, 2 λc, 4 λc) the reference surface removes along u
/// and v, over the nodes the cut-off evaluates (`null`: no node).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransmissionRecord {
    pub cutoff_mm: f64,
    pub removed: Vec<RemovedRecord>,
}

/// The removed fraction at one wavelength.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RemovedRecord {
    pub wavelength_mm: f64,
    pub u: Option<f64>,
    pub v: Option<f64>,
}

/// `fit`: the reference surface. The spline's fields (degree, control
/// points, rule, knots) are absent with a nominal reference (`reference`
/// says which): nothing was fitted; then `rms`, `max_abs` are of the
/// residual from the nominal, `iterations`, `converged` and `rms_history`
/// the rigid alignment's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitRecord {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub degree: Option<[usize; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_points: Option<[usize; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_points_rule: Option<ControlPointsRule>,
    #[serde(default)]
    pub surface: SurfaceRecord,
    pub rms: f64,
    pub max_abs: f64,
    pub iterations: usize,
    pub converged: bool,
    pub rms_history: Vec<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub knots_u: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub knots_v: Option<Vec<f64>>,
    /// Per cut-off (absent from results written before it existed).
    #[serde(default)]
    pub transmission: Vec<TransmissionRecord>,
}

/// `reference`: the nominal surface the residual is measured from, by
/// its `kind`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum ReferenceRecord {
    /// A nominal lattice file.
    Nominal(NominalRecord),
    /// A face of a CAD model.
    Cad(Box<CadRecord>),
}

impl ReferenceRecord {
    /// What was fitted on top of the nominal.
    pub fn alignment(&self) -> &AlignmentRecord {
        match self {
            ReferenceRecord::Nominal(n) => &n.alignment,
            ReferenceRecord::Cad(c) => &c.alignment,
        }
    }
}

/// `reference` of a nominal lattice.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NominalRecord {
    /// The nominal file (the `[ipp] plan`, `[reference] nominal` or
    /// `--nominal`).
    pub nominal_file: String,
    pub normals: NormalsFrom,
    pub alignment: AlignmentRecord,
}

/// `reference` of a CAD face.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CadRecord {
    /// The CAD file (`[reference] cad` or `--cad`).
    pub file: String,
    /// `step` or `stl`.
    pub format: String,
    /// The file's length unit as read (STL: mm).
    pub unit: String,
    /// The face, 1-based among the file's ADVANCED_FACEs in file order.
    pub face: usize,
    /// How many faces the file has.
    pub faces: usize,
    /// `given` (face = N, --face N) or `nearest` (the face with the
    /// smallest median distance from the scan).
    pub face_chosen: String,
    /// The ADVANCED_FACE instance `#n` and its line (absent for an STL).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub entity: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub line: Option<usize>,
    /// The face's surface entity.
    pub surface: String,
    /// `none` or `rigid`.
    pub align: Align,
    pub alignment: AlignmentRecord,
    /// The scan's median distance from the face before any alignment (mm).
    pub(crate) median_distance_mm: f64,
    /// Points whose foot lay off the face by more than `spacing_mm` (the
    /// scan's median lattice spacing): left out of the result.
    pub left_out_points: usize,
    pub(crate) spacing_mm: f64,
    /// Rounds of new closest points the alignment took (0 without one).
    pub(crate) alignment_rounds: usize,
    /// The residual of the points kept from the face, after any alignment.
    pub deviation: DeviationRecord,
}

/// The nominal deviation statistics (mm).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DeviationRecord {
    pub(crate) mean_mm: f64,
    pub rms_mm: f64,
    pub(crate) min_mm: f64,
    pub(crate) max_mm: f64,
}

/// Where the nominal normals came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormalsFrom {
    /// `nx,ny,nz` of the file.
    File,
    /// Central differences on the nominal lattice.
    Lattice,
}

/// What was fitted on top of the nominal.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum AlignmentRecord {
    None,
    Rigid(Box<RigidRecord>),
}

/// The rigid motion `p' = R p + t` that took the measured points onto the
/// nominal (part coordinates).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RigidRecord {
    pub translation_mm: [f64; 3],
    /// `R` as a rotation vector: axis times angle, radians.
    pub(crate) rotation_vector_rad: [f64; 3],
    /// The rotation angle, degrees.
    pub rotation_deg: f64,
    /// `R`, row by row.
    pub(crate) rotation_matrix: [[f64; 3]; 3],
    pub iterations: usize,
    pub converged: bool,
    /// The rigid modes the nominal does not determine, held at zero.
    pub held_fixed: HeldFixedRecord,
}

/// Undetermined rigid modes: translation directions, and beyond them
/// rotations (axis, the axis point nearest the nominal's centroid, pitch in
/// mm per rad: 0 for a plain rotation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeldFixedRecord {
    pub translations: Vec<[f64; 3]>,
    pub rotations: Vec<HeldRotationRecord>,
}

/// One undetermined rotation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeldRotationRecord {
    pub axis: [f64; 3],
    pub point_mm: [f64; 3],
    pub pitch_mm: f64,
}

impl ReferenceRecord {
    fn of(n: &crate::pipeline::NominalOutcome) -> ReferenceRecord {
        use crate::surface::NormalSource;
        let alignment = n.alignment.as_ref().map_or(AlignmentRecord::None, |a| {
            AlignmentRecord::Rigid(Box::new(rigid(a)))
        });
        let Some(c) = &n.cad else {
            return ReferenceRecord::Nominal(NominalRecord {
                nominal_file: n.file.clone(),
                normals: match n.normals {
                    NormalSource::File => NormalsFrom::File,
                    NormalSource::Lattice => NormalsFrom::Lattice,
                },
                alignment,
            });
        };
        let step = c.format == "step";
        let d = c.deviation;
        ReferenceRecord::Cad(Box::new(CadRecord {
            file: n.file.clone(),
            format: c.format.into(),
            unit: c.unit.clone(),
            face: c.face,
            faces: c.faces,
            face_chosen: match c.chosen {
                crate::cad::reference::Chosen::Given => "given".into(),
                crate::cad::reference::Chosen::Nearest => "nearest".into(),
            },
            entity: step.then(|| format!("#{}", c.face_id)),
            line: step.then_some(c.face_line),
            surface: c.surface.into(),
            align: match n.alignment {
                Some(_) => Align::Rigid,
                None => Align::None,
            },
            alignment,
            median_distance_mm: c.median_distance_mm,
            left_out_points: c.left_out,
            spacing_mm: c.spacing_mm,
            alignment_rounds: c.rounds,
            deviation: DeviationRecord {
                mean_mm: d.mean_mm,
                rms_mm: d.rms_mm,
                min_mm: d.min_mm,
                max_mm: d.max_mm,
            },
        }))
    }
}

fn rigid(a: &crate::surface::RigidAlignment) -> RigidRecord {
    let r = a.rotation_rad;
    RigidRecord {
        translation_mm: a.translation_mm,
        rotation_vector_rad: r,
        rotation_deg: (r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
            .sqrt()
            .to_degrees(),
        rotation_matrix: a.rotation,
        iterations: a.iterations,
        converged: a.converged,
        held_fixed: HeldFixedRecord {
            translations: a.held_fixed.translations.clone(),
            rotations: a
                .held_fixed
                .rotations
                .iter()
                .map(|r| HeldRotationRecord {
                    axis: r.axis,
                    point_mm: r.point_mm,
                    pitch_mm: r.pitch_mm,
                })
                .collect(),
        },
    }
}

/// One entry of `filters`: a cut-off, how it was integrated, and the areal
/// parameters of its two components (`None` = no evaluated node).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FilterRecord {
    pub cutoff_mm: f64,
    /// λs of the S-filter: roughness is the S-L band (absent: no S-filter).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub s_filter_mm: Option<f64>,
    /// The robust filter's iterations and down-weighted nodes (absent: the
    /// plain filter).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robust: Option<RobustReport>,
    /// `s` (mm²) of the discretisation-bias correction `exp(−t(A + sA²))`,
    /// 0 for none (absent from older results).
    #[serde(default)]
    pub bias_correction_mm2: f64,
    pub time: f64,
    pub steps: usize,
    pub scheme: String,
    pub laplacian: MassKind,
    pub time_error_bound: Option<f64>,
    pub(crate) pole_mm2: Option<f64>,
    pub(crate) spectral_bound_per_mm2: Option<f64>,
    pub(crate) margin_mm: f64,
    pub evaluated_points: usize,
    /// `[λc, λf]`: the waviness parameters are of this band (absent from
    /// results written before it existed, whose waviness was everything
    /// above λc).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waviness_band_mm: Option<[f64; 2]>,
    /// The longest wavelength the reference surface keeps to 97 %, when it
    /// is shorter than λf: the band is not whole (absent: it is).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waviness_kept_mm: Option<f64>,
    /// The Sq (mm) of the form the reference left that the band passes:
    /// the residual above 3 λf, band-passed (absent: the check was skipped,
    /// for a nominal or CAD reference or a fit whose spans are at most λf).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub form_leak_mm: Option<f64>,
    pub roughness: Option<ArealParameters>,
    pub waviness: Option<ArealParameters>,
    /// What lies above λf on the same nodes: the long-wave remainder, not
    /// waviness (absent: no evaluated node, or an older result).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub remainder: Option<RemainderRecord>,
    pub warnings: Vec<String>,
}

/// `remainder` of a filter: the residual diffused to λf's time over the
/// evaluated nodes, about its area-weighted mean (mm).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[allow(non_snake_case)]
pub struct RemainderRecord {
    /// λf: the remainder is what lies above it.
    pub above_mm: f64,
    pub Sq: f64,
    /// The largest distance from the mean.
    pub max: f64,
}

/// The level heights and material ratios are taken about.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HeightReference {
    /// The area-weighted mean of each component over its evaluated region.
    EvaluatedRegionMean,
}

/// `parameters.units`: the unit of each kind of areal parameter.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParameterUnits {
    /// Sa Sq Sp Sv Sz Sk Spk Svk Sxp, Smc(p).
    pub heights: String,
    /// Ssk Sku Sdq.
    pub(crate) dimensionless: Vec<String>,
    /// Sdr (developed area over reference area, minus one).
    pub(crate) area_ratio: String,
    /// Smr1 Smr2, Smr(c).
    pub(crate) material_ratios: String,
    /// Vmp Vmc Vvc Vvv.
    pub(crate) volumes: String,
}

/// `parameters`: how the areal parameters of every filter are defined and
/// where the material ratio curve is read.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParametersRecord {
    pub reference: HeightReference,
    pub units: ParameterUnits,
    /// p and q of Sxp = Smc(p) − Smc(q), %.
    pub sxp_percent: [f64; 2],
    /// p and q of Vmp = Vm(p), Vmc = Vm(q) − Vm(p), Vvc = Vv(p) − Vv(q),
    /// Vvv = Vv(q), %.
    pub volume_percent: [f64; 2],
    /// The heights of `Smr(c)`, mm above the reference.
    pub smr_heights_mm: Vec<f64>,
    /// The material ratios of `Smc(p)`, %.
    pub smc_ratios_percent: Vec<f64>,
    /// How Sk, Spk, Svk, Smr1 and Smr2 are found.
    pub(crate) core_method: String,
    /// What Sdq and Sdr are taken on.
    pub slopes: String,
}

impl ParametersRecord {
    fn of(cfg: &crate::config::ParametersConfig) -> ParametersRecord {
        let names = |unit: Unit| -> Vec<String> {
            Parameter::ALL
                .into_iter()
                .filter(|p| p.unit() == unit)
                .map(|p| p.as_str().to_string())
                .collect()
        };
        let symbol = |unit: Unit| unit.symbol().unwrap_or_default().to_string();
        ParametersRecord {
            reference: HeightReference::EvaluatedRegionMean,
            units: ParameterUnits {
                heights: symbol(Unit::Millimetre),
                dimensionless: names(Unit::Dimensionless),
                area_ratio: symbol(Unit::Percent),
                material_ratios: symbol(Unit::Percent),
                volumes: symbol(Unit::CubicMillimetrePerSquareMillimetre),
            },
            sxp_percent: cfg.sxp_percent,
            volume_percent: cfg.volume_percent,
            smr_heights_mm: cfg.smr_heights_mm.clone(),
            smc_ratios_percent: cfg.smc_ratios_percent.clone(),
            core_method: "ISO 13565-2 on the areal material ratio curve: the least-squares line \
                          over the 40 % window whose secant has the least gradient"
                .into(),
            slopes: "gradients of the linear height field on the triangles of the reference \
                     surface's mesh, weighted by their areas"
                .into(),
        }
    }
}

/// `timings_ms`: wall time per stage.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    pub read: f64,
    pub fit: f64,
    pub foot_points: f64,
    pub mesh: f64,
    pub operators: f64,
    pub factorization: f64,
    pub solves: f64,
    pub polynomial: f64,
    /// The fit's transmission probes (absent from older results).
    #[serde(default)]
    pub transmission: f64,
    /// The areal parameters (absent from older results).
    #[serde(default)]
    pub parameters: f64,
    pub total: f64,
    /// Writing points.csv (`freeformd process` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub write: Option<f64>,
}

/// result.json's schema and version (`schemas/result-file.schema.json`).
pub const RESULT_FILE_SCHEMA: &str = "freeformd.result-file/1";

/// `result.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResultRecord {
    /// [`RESULT_FILE_SCHEMA`]; empty in a file written before it existed.
    #[serde(default)]
    pub schema: String,
    pub software: Software,
    pub input: InputInfo,
    /// Which part this is: its serial (`null` when none was given) and
    /// where the identity came from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part: Option<PartId>,
    pub points: usize,
    pub lattice: [usize; 2],
    pub interior_points: usize,
    pub median_spacing_mm: f64,
    /// A nominal reference surface; absent: the B-spline fit of `fit`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<ReferenceRecord>,
    pub fit: FitRecord,
    pub filters: Vec<FilterRecord>,
    /// How the areal parameters are defined (absent from results written
    /// before the parameters beyond heights existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parameters: Option<ParametersRecord>,
    pub factorizations: usize,
    pub(crate) factor_nnz: usize,
    pub timings_ms: Timings,
    pub verdict: Verdict,
    pub warnings: Vec<String>,
    /// The effective configuration, for people: an echo the program never
    /// reads back (a result outlives the configuration format).
    pub config: serde_json::Value,
    #[serde(flatten)]
    pub grid: Option<GridInfo>,
}

impl ResultRecord {
    /// The record of `p`, computed from the input `input` with `cfg`.
    pub fn new(
        p: &Processed,
        cfg: &Config,
        input: &InputInfo,
        verdict: &Verdict,
        read_ms: f64,
        total_ms: f64,
    ) -> ResultRecord {
        let (nu, nv) = fit_lattice(p);
        ResultRecord {
            schema: RESULT_FILE_SCHEMA.into(),
            software: Software {
                name: "freeformd".into(),
                version: env!("CARGO_PKG_VERSION").into(),
            },
            input: input.clone(),
            part: None,
            points: p.nodes.len(),
            lattice: [nu, nv],
            interior_points: p.interior.iter().filter(|&&b| b).count(),
            median_spacing_mm: p.median_spacing_mm,
            reference: p.nominal.as_ref().map(ReferenceRecord::of),
            fit: fit_record(p),
            filters: filter_records(p, cfg.filter.laplacian),
            parameters: Some(ParametersRecord::of(&cfg.parameters)),
            factorizations: p.factorizations,
            factor_nnz: p.factor_nnz,
            timings_ms: timings(p, read_ms, total_ms),
            verdict: verdict.clone(),
            warnings: warnings(p),
            config: serde_json::to_value(cfg).unwrap_or(serde_json::Value::Null),
            grid: None,
        }
    }
}

fn fit_record(p: &Processed) -> FitRecord {
    let fit = &p.fit;
    let spline = fit.surface.as_ref();
    FitRecord {
        degree: spline.map(|s| [s.knots_u.degree(), s.knots_v.degree()]),
        control_points: spline.map(|s| [s.ncu(), s.ncv()]),
        control_points_rule: spline.map(|_| match p.control_points {
            ControlPoints::Auto => ControlPointsRule::Auto,
            ControlPoints::Explicit(..) => ControlPointsRule::Explicit,
            ControlPoints::Plane => ControlPointsRule::Plane,
        }),
        surface: match fit.kind {
            SurfaceKind::BSpline => SurfaceRecord::BSpline,
            SurfaceKind::Plane => SurfaceRecord::Plane,
            SurfaceKind::Nominal => SurfaceRecord::Nominal,
        },
        rms: fit.rms,
        max_abs: fit.max_abs,
        iterations: fit.iterations,
        converged: fit.converged,
        rms_history: fit.rms_history.clone(),
        knots_u: spline.map(|s| s.knots_u.knots().to_vec()),
        knots_v: spline.map(|s| s.knots_v.knots().to_vec()),
        transmission: p
            .transmission
            .iter()
            .map(|t| TransmissionRecord {
                cutoff_mm: t.cutoff_mm,
                removed: t
                    .removed
                    .iter()
                    .map(|r| RemovedRecord {
                        wavelength_mm: r.wavelength_mm,
                        u: r.u.and_then(finite),
                        v: r.v.and_then(finite),
                    })
                    .collect(),
            })
            .collect(),
    }
}

fn filter_records(p: &Processed, laplacian: MassKind) -> Vec<FilterRecord> {
    p.filters
        .iter()
        .map(|f| FilterRecord {
            cutoff_mm: f.cutoff_mm,
            s_filter_mm: f.s_filter_mm,
            robust: f.robust,
            bias_correction_mm2: f.correction_mm2,
            time: f.time,
            steps: f.steps,
            scheme: f.scheme.to_string(),
            laplacian,
            time_error_bound: finite(f.time_error_bound),
            pole_mm2: f.pole,
            spectral_bound_per_mm2: f.spectral_bound,
            margin_mm: f.margin_mm,
            evaluated_points: f.evaluated_points,
            waviness_band_mm: Some(f.waviness_band_mm),
            waviness_kept_mm: f.waviness_kept_mm,
            form_leak_mm: f.form_leak_mm.and_then(finite),
            roughness: f.roughness.clone(),
            waviness: f.waviness.clone(),
            remainder: f.remainder.map(|r| RemainderRecord {
                above_mm: f.waviness_band_mm[1],
                Sq: r.sq,
                max: r.max,
            }),
            warnings: f.warnings.iter().map(|w| w.message.clone()).collect(),
        })
        .collect()
}

/// JSON has no infinity: a non-finite number is written as `null`.
fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

fn timings(p: &Processed, read_ms: f64, total_ms: f64) -> Timings {
    let t = &p.timings;
    Timings {
        read: read_ms,
        fit: t.fit,
        foot_points: t.foot_points,
        mesh: t.mesh,
        operators: t.operators,
        factorization: t.factorisation,
        solves: t.solves,
        polynomial: t.polynomial,
        transmission: t.transmission,
        parameters: t.parameters,
        total: total_ms,
        write: None,
    }
}

/// The sentences of [`Processed::warnings`] (the typed warnings are the
/// verdict's).
fn warnings(p: &Processed) -> Vec<String> {
    p.warnings().into_iter().map(|w| w.message).collect()
}

fn fit_lattice(p: &Processed) -> (usize, usize) {
    let nu = p.nodes.iter().map(|n| n.0).max().map_or(0, |m| m + 1);
    let nv = p.nodes.iter().map(|n| n.1).max().map_or(0, |m| m + 1);
    (nu, nv)
}
