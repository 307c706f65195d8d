//! The summary every sink sends ([`Summary`], `freeformd.result/2`) and
//! its [`Files`], the list of a result directory's files by format.

use super::{FilterRecord, Record, RemainderRecord};
use crate::areal::{ArealParameters, Parameter, Unit};
use crate::config::{is_figure_name, Config, OutputFormat};
use crate::verdict::Verdict;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// `fit` of a summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitSummary {
    pub rms: f64,
    pub max_abs: f64,
    /// The spline's; absent with a nominal reference.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub degree: Option<[usize; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_points: Option<[usize; 2]>,
    pub converged: bool,
}

/// One entry of a summary's `filters`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FilterSummary {
    pub cutoff_mm: f64,
    pub evaluated_points: usize,
    /// `[λc, λf]`, the band of the waviness parameters.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waviness_band_mm: Option<[f64; 2]>,
    /// The longest wavelength the reference keeps to 97 % when shorter
    /// than λf: the band is not whole (result.json's warning says more).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waviness_kept_mm: Option<f64>,
    pub roughness: Option<ArealParameters>,
    pub waviness: Option<ArealParameters>,
    /// The long-wave remainder above λf (not waviness).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub remainder: Option<RemainderRecord>,
}

/// `files` of a summary: the result directory and the files in it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Files {
    pub dir: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failure: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub points: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scan: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qif: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aqdef: Option<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub plots: Vec<String>,
}

impl Files {
    /// What of `cfg`'s formats is in `dir`: a field per format (the grid's
    /// own `grid.json` is no file for consumers), the PNG figures sorted by
    /// name (the SVGs are their print versions).
    pub fn of(dir: &Path, cfg: &Config) -> Files {
        let mut files = Files {
            dir: dir.display().to_string(),
            ..Files::default()
        };
        for format in OutputFormat::ALL {
            let slot = match format {
                OutputFormat::ResultJson => &mut files.result,
                OutputFormat::FailureJson => &mut files.failure,
                OutputFormat::PointsCsv => &mut files.points,
                OutputFormat::ScanCsv => &mut files.scan,
                OutputFormat::Qif => &mut files.qif,
                OutputFormat::Dfq => &mut files.aqdef,
                OutputFormat::Figures => {
                    files.plots = png_figures(dir);
                    continue;
                }
                OutputFormat::GridJson => continue,
            };
            *slot = format
                .one_name(cfg)
                .filter(|name| dir.join(name).exists())
                .map(str::to_string);
        }
        files
    }

    /// The name of every file listed (not `dir`).
    pub fn names(&self) -> impl Iterator<Item = &str> {
        // No `..`: a new field is a compile error here.
        let Files {
            dir: _,
            result,
            failure,
            points,
            scan,
            qif,
            aqdef,
            plots,
        } = self;
        [result, failure, points, scan, qif, aqdef]
            .into_iter()
            .flatten()
            .chain(plots)
            .map(String::as_str)
    }
}

/// The PNG figures in `dir`, by name (visible_entries lists sorted).
fn png_figures(dir: &Path) -> Vec<String> {
    crate::util::fs::visible_entries(dir)
        .unwrap_or_default()
        .iter()
        .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .filter(|n| n.ends_with(".png") && is_figure_name(n))
        .collect()
}

/// The summary every sink sends (`freeformd.result/2`): identity, verdict,
/// fit and the areal parameters per cut-off (lengths in mm), and where the
/// files are. Small enough for one MQTT message (no per-point data). A
/// failure gives the same shape with `failure` set and no `fit`/`filters`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub schema: String,
    pub key: String,
    pub instrument: Option<String>,
    pub grid_id: Option<u32>,
    pub device_id: Option<String>,
    /// The part (result.json's `part`), absent when unknown.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part: Option<crate::protocol::part::PartId>,
    pub started: Option<String>,
    pub ended: Option<String>,
    pub coverage: Option<f64>,
    pub points: Option<usize>,
    pub verdict: Verdict,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit: Option<FitSummary>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub filters: Option<Vec<FilterSummary>>,
    /// The unit of every areal parameter by name ([`Parameter::unit`]),
    /// so a consumer scales and labels `filters` without a table of its
    /// own (a result's; a failure has no parameters).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub units: BTreeMap<String, Unit>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failure: Option<String>,
    pub files: Files,
    pub input_sha256: String,
    /// Sent again by `freeformd replay`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replayed: Option<bool>,
}

/// The summary's schema and version (`schemas/summary.schema.json`): 2
/// added `files.aqdef`.
pub const SUMMARY_SCHEMA: &str = "freeformd.result/2";

impl Summary {
    /// The summary of `record`, stored in `dir` under the name `key`.
    pub fn new(record: &Record, key: &str, files: Files) -> Summary {
        let g = record.grid();
        let mut s = Summary {
            schema: SUMMARY_SCHEMA.into(),
            key: key.into(),
            instrument: g.map(|g| g.instrument.clone()),
            grid_id: g.map(|g| g.grid_id),
            device_id: g.map(|g| g.device_id.clone()),
            part: record.part().cloned(),
            started: g.map(|g| g.started.clone()),
            ended: g.map(|g| g.ended.clone()),
            coverage: g.map(|g| g.coverage),
            points: None,
            verdict: record.verdict().clone(),
            fit: None,
            filters: None,
            units: BTreeMap::new(),
            failure: None,
            files,
            input_sha256: String::new(),
            replayed: None,
        };
        match record {
            Record::Result(r) => {
                s.points = Some(r.points);
                s.fit = Some(FitSummary {
                    rms: r.fit.rms,
                    max_abs: r.fit.max_abs,
                    degree: r.fit.degree,
                    control_points: r.fit.control_points,
                    converged: r.fit.converged,
                });
                s.filters = Some(r.filters.iter().map(FilterSummary::of).collect());
                s.units = Parameter::ALL
                    .into_iter()
                    .map(|p| (p.as_str().to_string(), p.unit()))
                    .collect();
                s.input_sha256 = r.input.sha256.clone();
            }
            Record::Failure(f) => {
                s.failure = Some(f.failure.clone());
                s.input_sha256 = f.input.sha256.clone();
            }
        }
        s
    }
}

impl FilterSummary {
    fn of(f: &FilterRecord) -> FilterSummary {
        FilterSummary {
            cutoff_mm: f.cutoff_mm,
            evaluated_points: f.evaluated_points,
            waviness_band_mm: f.waviness_band_mm,
            waviness_kept_mm: f.waviness_kept_mm,
            roughness: f.roughness.clone(),
            waviness: f.waviness.clone(),
            remainder: f.remainder,
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::areal::ArealParameters;
    use crate::mesh::MassKind;
    use crate::output::record::{
        ControlPointsRule, Counters, FailureRecord, FilterRecord, FitRecord, GridInfo, InputInfo,
        ResultRecord, Software, SurfaceRecord, Timings, RESULT_FILE_SCHEMA,
    };
    use crate::verdict::{Status, Verdict};

    /// A small summary of a passed grid, for the sinks' tests.
    pub(crate) fn summary(key: &str, grid: u32) -> Summary {
        let record = Record::Result(Box::new(ResultRecord {
            schema: RESULT_FILE_SCHEMA.into(),
            software: Software {
                name: "freeformd".into(),
                version: "0".into(),
            },
            input: InputInfo {
                path: "scan.csv".into(),
                bytes: 1,
                sha256: "ab".into(),
            },
            part: None,
            points: 4,
            lattice: [2, 2],
            interior_points: 0,
            median_spacing_mm: 1.0,
            reference: None,
            fit: FitRecord {
                degree: Some([1, 1]),
                control_points: Some([2, 2]),
                control_points_rule: Some(ControlPointsRule::Explicit),
                surface: SurfaceRecord::BSpline,
                rms: 0.001,
                max_abs: 0.003,
                iterations: 0,
                converged: true,
                rms_history: vec![],
                knots_u: Some(vec![]),
                knots_v: Some(vec![]),
                transmission: vec![],
            },
            filters: vec![FilterRecord {
                cutoff_mm: 0.8,
                s_filter_mm: None,
                robust: None,
                bias_correction_mm2: 0.0,
                time: 0.01,
                steps: 1,
                scheme: "polynomial".into(),
                laplacian: MassKind::Meyer,
                time_error_bound: Some(1e-4),
                pole_mm2: None,
                spectral_bound_per_mm2: None,
                margin_mm: 0.4,
                evaluated_points: 3,
                waviness_band_mm: Some([0.8, 4.0]),
                waviness_kept_mm: None,
                form_leak_mm: None,
                remainder: None,
                roughness: Some(ArealParameters {
                    Sa: 0.0001,
                    Sq: 0.0002,
                    Sp: 0.0,
                    Sv: 0.0,
                    Sz: 0.0,
                    Ssk: 0.0,
                    Sku: 3.0,
                    Sdq: 0.01,
                    Sdr: 0.005,
                    Sk: 0.0005,
                    Spk: 0.0002,
                    Svk: 0.0003,
                    Smr1: 10.0,
                    Smr2: 90.0,
                    Sxp: 0.0004,
                    Vmp: 1e-5,
                    Vmc: 2e-4,
                    Vvc: 3e-4,
                    Vvv: 4e-5,
                    Smr_c: vec![],
                    Smc_p: vec![],
                }),
                waviness: None,
                warnings: vec![],
            }],
            parameters: None,
            factorizations: 0,
            factor_nnz: 0,
            timings_ms: Timings::default(),
            verdict: Verdict {
                status: Status::Pass,
                reason: None,
                violated: vec![],
                checks: vec![],
                warnings: vec![],
            },
            warnings: vec![],
            config: serde_json::Value::Null,
            grid: Some(GridInfo {
                instrument: "cmm-01".into(),
                grid_id: grid,
                device_id: "CMM01".into(),
                started: "2026-12-14T21:10:34.707Z".into(),
                ended: "2026-12-14T21:10:35.128Z".into(),
                coverage: 1.0,
                complete: true,
                reason: None,
                counters: Counters::default(),
                source_file: None,
            }),
        }));
        Summary::new(&record, key, Files::default())
    }

    #[test]
    fn failures_and_results_share_one_shape() {
        let grid = GridInfo {
            instrument: "cmm-01".into(),
            grid_id: 12,
            device_id: "D".into(),
            started: "s".into(),
            ended: "e".into(),
            coverage: 0.4,
            complete: false,
            reason: Some("coverage 40 % < 95 %".into()),
            counters: Counters::default(),
            source_file: None,
        };
        let input = InputInfo {
            path: "scan.csv".into(),
            bytes: 3,
            sha256: "ab".into(),
        };
        let failure = Record::Failure(Box::new(FailureRecord::new(
            grid,
            "coverage 40 % < 95 %".into(),
            &input,
        )));
        let f = serde_json::to_value(Summary::new(&failure, "12.1", Files::default())).unwrap();
        assert_eq!(
            (f["key"].as_str(), f["grid_id"].as_u64()),
            (Some("12.1"), Some(12))
        );
        assert_eq!(f["verdict"]["status"], "NOT_EVALUATED");
        assert_eq!(f["failure"], "coverage 40 % < 95 %");
        assert!(f.get("fit").is_none() && f.get("filters").is_none());
        assert_eq!(
            (f["input_sha256"].as_str(), f["points"].is_null()),
            (Some("ab"), true)
        );

        let r = serde_json::to_value(summary("13", 13)).unwrap();
        assert_eq!(r["fit"]["rms"], 0.001);
        // Per-point and solver detail stay in result.json.
        assert!(r["fit"].get("rms_history").is_none());
        assert!(r["filters"][0].get("time").is_none());
        assert_eq!(r["filters"][0]["roughness"]["Sq"], 0.0002);
        assert!(r.get("failure").is_none() && r.get("replayed").is_none());
        let keys: Vec<&str> = r.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        assert_eq!(
            keys,
            [
                "schema",
                "key",
                "instrument",
                "grid_id",
                "device_id",
                "started",
                "ended",
                "coverage",
                "points",
                "verdict",
                "fit",
                "filters",
                "units",
                "files",
                "input_sha256"
            ]
        );
    }

    #[test]
    fn files_name_each_configured_format_present_and_the_png_figures() {
        let dir = std::env::temp_dir().join(format!("freeformd-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for name in [
            "result.json",
            "grid.json",
            "scan.csv",
            "part.qif",
            "result.dfq",
            "rough_0.8.png",
            "rough_0.8.svg",
            "residual.png",
            "holiday.png",
        ] {
            std::fs::write(dir.join(name), b"x").unwrap();
        }
        let mut cfg = Config::parse("[qif]\nfile = \"part.qif\"\n", Path::new("t.toml")).unwrap();
        let files = Files::of(&dir, &cfg);
        let names: Vec<&str> = files.names().collect();
        // No [aqdef]: its default name is nobody's file; no points.csv here.
        assert_eq!(
            names,
            [
                "result.json",
                "scan.csv",
                "part.qif",
                "residual.png",
                "rough_0.8.png"
            ]
        );
        cfg.qif = None;
        assert_eq!(Files::of(&dir, &cfg).qif, None);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_record_reads_back_as_written() {
        let s = summary("7", 7);
        let text = serde_json::to_string(&s).unwrap();
        assert_eq!(serde_json::from_str::<Summary>(&text).unwrap(), s);
    }
}
