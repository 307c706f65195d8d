//! Tolerances and the verdict of a result: PASS, FAIL or NOT_EVALUATED, with
//! every checked limit listed as measured value beside limit, and every
//! warning of the result. Pure.
//!
//! A warning is part of the verdict: one whose kind says the filter is
//! invalid at the lattice ([`WarningKind::invalidates_filter`]: fewer than
//! 4 node spacings per cut-off) makes the result NOT_EVALUATED when a limit
//! is on that cut-off, unless `[tolerance] on_warning = "pass"`; with
//! `on_warning = "not_evaluated"` every warning does (a cut-off's on the
//! limits of that cut-off, the fit's on every limit).

use crate::areal::{Parameter, Unit};
use crate::pipeline::{Processed, Warning, WarningKind};
use serde::{Deserialize, Serialize};

/// Upper limits on the areal parameters of one texture component, each key
/// named with its unit (heights mm, Sdr and material ratios %, volumes
/// mm³/mm² spelt `mm3_per_mm2`, Sdq dimensionless).
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
#[allow(non_snake_case)]
pub struct ArealLimits {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Sa_max_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Sq_max_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Sz_max_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Sp_max_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Sv_max_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Sdq_max: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Sdr_max_percent: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Sk_max_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Spk_max_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Svk_max_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Smr1_max_percent: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Smr2_max_percent: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Sxp_max_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Vmp_max_mm3_per_mm2: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Vmc_max_mm3_per_mm2: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Vvc_max_mm3_per_mm2: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Vvv_max_mm3_per_mm2: Option<f64>,
}

impl ArealLimits {
    /// Every limit by parameter, in the order the checks are listed.
    pub fn limits(&self) -> [(Parameter, Option<f64>); 17] {
        [
            (Parameter::Sa, self.Sa_max_mm),
            (Parameter::Sq, self.Sq_max_mm),
            (Parameter::Sz, self.Sz_max_mm),
            (Parameter::Sp, self.Sp_max_mm),
            (Parameter::Sv, self.Sv_max_mm),
            (Parameter::Sdq, self.Sdq_max),
            (Parameter::Sdr, self.Sdr_max_percent),
            (Parameter::Sk, self.Sk_max_mm),
            (Parameter::Spk, self.Spk_max_mm),
            (Parameter::Svk, self.Svk_max_mm),
            (Parameter::Smr1, self.Smr1_max_percent),
            (Parameter::Smr2, self.Smr2_max_percent),
            (Parameter::Sxp, self.Sxp_max_mm),
            (Parameter::Vmp, self.Vmp_max_mm3_per_mm2),
            (Parameter::Vmc, self.Vmc_max_mm3_per_mm2),
            (Parameter::Vvc, self.Vvc_max_mm3_per_mm2),
            (Parameter::Vvv, self.Vvv_max_mm3_per_mm2),
        ]
    }

    pub fn is_empty(&self) -> bool {
        self.limits().iter().all(|l| l.1.is_none())
    }
}

/// Limits for one cut-off.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FilterLimits {
    pub cutoff_mm: f64,
    #[serde(default)]
    pub roughness: ArealLimits,
    #[serde(default)]
    pub waviness: ArealLimits,
}

impl FilterLimits {
    /// Every limit of both components.
    pub fn limits(&self) -> Vec<(Component, Parameter, Option<f64>)> {
        let r = self
            .roughness
            .limits()
            .map(|(p, l)| (Component::Roughness, p, l));
        let w = self
            .waviness
            .limits()
            .map(|(p, l)| (Component::Waviness, p, l));
        r.into_iter().chain(w).collect()
    }
}

/// The two parts the filter separates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Component {
    /// The residual minus its smooth part.
    Roughness,
    /// The smooth part.
    Waviness,
}

impl Component {
    pub fn as_str(self) -> &'static str {
        match self {
            Component::Roughness => "roughness",
            Component::Waviness => "waviness",
        }
    }
}

/// What a check measures: the program's key for it (the display name is
/// derived from it, never the other way round).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CheckKey {
    /// Largest |residual| from the reference surface.
    FormMaxAbs,
    /// RMS of the residuals.
    FitRms,
    Areal {
        component: Component,
        parameter: Parameter,
        cutoff_mm: f64,
    },
}

impl CheckKey {
    /// Every number a result reports, in the order the exports list them:
    /// form, fit RMS, then per cut-off roughness and waviness, each with
    /// every parameter.
    pub fn all(cutoffs: &[f64]) -> Vec<CheckKey> {
        let mut keys = vec![CheckKey::FormMaxAbs, CheckKey::FitRms];
        for &cutoff_mm in cutoffs {
            for component in [Component::Roughness, Component::Waviness] {
                for parameter in Parameter::ALL {
                    keys.push(CheckKey::Areal {
                        component,
                        parameter,
                        cutoff_mm,
                    });
                }
            }
        }
        keys
    }

    /// A short code without spaces (`FORM`, `FIT-RMS`, `R-Sa-0.8`,
    /// `W-Sq-2.5`): the default AQDEF characteristic number.
    pub fn code(self) -> String {
        match self {
            CheckKey::FormMaxAbs => "FORM".into(),
            CheckKey::FitRms => "FIT-RMS".into(),
            CheckKey::Areal {
                component,
                parameter,
                cutoff_mm,
            } => {
                let c = match component {
                    Component::Roughness => 'R',
                    Component::Waviness => 'W',
                };
                format!("{c}-{}-{cutoff_mm}", parameter.as_str())
            }
        }
    }

    /// The unit of the measured value and of the limit.
    pub fn unit(self) -> Unit {
        match self {
            CheckKey::FormMaxAbs | CheckKey::FitRms => Unit::Millimetre,
            CheckKey::Areal { parameter, .. } => parameter.unit(),
        }
    }

    /// The key whose [`CheckKey::display`] is `name`, among those of
    /// `cutoffs` (a check read back from result.json).
    pub fn named(name: &str, cutoffs: &[f64]) -> Option<CheckKey> {
        CheckKey::all(cutoffs)
            .into_iter()
            .find(|k| k.display() == name)
    }

    /// The name people read (result.json `checks[].name`).
    pub fn display(self) -> String {
        match self {
            CheckKey::FormMaxAbs => "form max |residual|".into(),
            CheckKey::FitRms => "fit RMS".into(),
            CheckKey::Areal {
                component,
                parameter,
                cutoff_mm,
            } => format!(
                "{} {} at {cutoff_mm} mm",
                component.as_str(),
                parameter.as_str()
            ),
        }
    }
}

/// `[tolerance] on_warning`: what a warning does to the verdict.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum OnWarning {
    /// The checks decide; the warnings are listed beside them.
    Pass,
    /// The result is NOT_EVALUATED, naming the warning.
    NotEvaluated,
}

impl OnWarning {
    /// What `setting` (unset: by kind) does with a warning of `kind`.
    pub fn for_kind(setting: Option<OnWarning>, kind: WarningKind) -> OnWarning {
        setting.unwrap_or(match kind.invalidates_filter() {
            true => OnWarning::NotEvaluated,
            false => OnWarning::Pass,
        })
    }
}

/// `[tolerance]`: every limit optional.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Tolerance {
    /// Largest allowed |residual| (form deviation from the reference), mm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub form_max_abs_mm: Option<f64>,
    /// Largest allowed fit RMS, mm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit_rms_max_mm: Option<f64>,
    /// Coverage below this is NOT_EVALUATED.
    #[serde(default = "default_coverage")]
    pub min_coverage: f64,
    /// What a warning does to the verdict; unset: NOT_EVALUATED for a
    /// warning that says the filter is invalid at the lattice, nothing for
    /// the others.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub on_warning: Option<OnWarning>,
    #[serde(default, rename = "filter", skip_serializing_if = "Vec::is_empty")]
    pub filters: Vec<FilterLimits>,
}

fn default_coverage() -> f64 {
    1.0
}

impl Default for Tolerance {
    fn default() -> Self {
        Tolerance {
            form_max_abs_mm: None,
            fit_rms_max_mm: None,
            min_coverage: default_coverage(),
            on_warning: None,
            filters: Vec::new(),
        }
    }
}

impl Tolerance {
    /// The configured limit on what `key` measures, if any (the exports
    /// take their limits from here, so a characteristic keeps its limit
    /// whether or not the verdict could judge it).
    pub fn limit(&self, key: CheckKey) -> Option<f64> {
        match key {
            CheckKey::FormMaxAbs => self.form_max_abs_mm,
            CheckKey::FitRms => self.fit_rms_max_mm,
            CheckKey::Areal {
                component,
                parameter,
                cutoff_mm,
            } => self
                .filters
                .iter()
                .filter(|f| f.cutoff_mm == cutoff_mm)
                .flat_map(|f| f.limits())
                .find(|(c, p, _)| *c == component && *p == parameter)
                .and_then(|(_, _, l)| l),
        }
    }

    /// Whether any limit is on the cut-off `cutoff_mm`.
    fn limits_cutoff(&self, cutoff_mm: f64) -> bool {
        self.filters
            .iter()
            .filter(|f| f.cutoff_mm == cutoff_mm)
            .any(|f| !(f.roughness.is_empty() && f.waviness.is_empty()))
    }

    /// The first of `warnings` that makes a result NOT_EVALUATED under
    /// these limits: one `on_warning` turns into NOT_EVALUATED whose
    /// cut-off has a limit (the fit's: any limit).
    pub fn blocking<'w>(&self, warnings: &'w [Warning]) -> Option<&'w Warning> {
        warnings.iter().find(|w| {
            OnWarning::for_kind(self.on_warning, w.kind) == OnWarning::NotEvaluated
                && match w.cutoff_mm {
                    Some(c) => self.limits_cutoff(c),
                    None => !self.is_empty(),
                }
        })
    }

    pub fn is_empty(&self) -> bool {
        self.form_max_abs_mm.is_none()
            && self.fit_rms_max_mm.is_none()
            && self
                .filters
                .iter()
                .all(|f| f.roughness.is_empty() && f.waviness.is_empty())
    }
}

/// One checked limit.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Check {
    /// What was checked; not in the files (they carry `name`), so `None`
    /// for a check read back from a result.json.
    #[serde(skip)]
    pub key: Option<CheckKey>,
    pub name: String,
    pub measured: f64,
    pub limit: f64,
    pub pass: bool,
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Status {
    Pass,
    Fail,
    NotEvaluated,
}

impl Status {
    /// The name written to result.json and shown to people.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Pass => "PASS",
            Status::Fail => "FAIL",
            Status::NotEvaluated => "NOT_EVALUATED",
        }
    }
}

/// The verdict: status, the violated limits, every check, why a result
/// was not evaluated, and every warning of the result (the filters' and
/// the fit's; absent from results written before it existed).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Verdict {
    pub status: Status,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    pub violated: Vec<Check>,
    pub checks: Vec<Check>,
    #[serde(default)]
    pub warnings: Vec<Warning>,
}

impl Verdict {
    pub(crate) fn not_evaluated(reason: impl Into<String>) -> Verdict {
        Verdict {
            status: Status::NotEvaluated,
            reason: Some(reason.into()),
            violated: Vec::new(),
            checks: Vec::new(),
            warnings: Vec::new(),
        }
    }

    /// The cut-offs whose values the verdict could not judge because of a
    /// warning: a NOT_EVALUATED verdict's warnings that
    /// `tol` makes block (the exports mark their values invalid).
    pub fn unjudged_cutoffs(&self, tol: &Tolerance) -> Vec<f64> {
        if self.status != Status::NotEvaluated {
            return Vec::new();
        }
        self.warnings
            .iter()
            .filter(|w| OnWarning::for_kind(tol.on_warning, w.kind) == OnWarning::NotEvaluated)
            .filter_map(|w| w.cutoff_mm)
            .collect()
    }
}

/// Judges a processed scan of the given coverage against the tolerances;
/// the verdict lists every warning of `p`.
pub fn judge(p: &Processed, coverage: f64, tol: &Tolerance) -> Verdict {
    let warnings = p.warnings();
    let mut v = judge_checks(p, coverage, tol, &warnings);
    v.warnings = warnings;
    v
}

fn judge_checks(p: &Processed, coverage: f64, tol: &Tolerance, warnings: &[Warning]) -> Verdict {
    if tol.is_empty() {
        return Verdict::not_evaluated("no tolerance is configured");
    }
    if coverage < tol.min_coverage {
        return Verdict::not_evaluated(format!(
            "coverage {:.1} % is below the tolerance's min_coverage {:.1} %",
            coverage * 100.0,
            tol.min_coverage * 100.0
        ));
    }
    if let Some(w) = tol.blocking(warnings) {
        return Verdict::not_evaluated(format!("{}{}", blocking_head(w, tol), w.message));
    }
    let mut checks = Vec::new();
    let mut check = |key: CheckKey, measured: f64, limit: f64| {
        checks.push(Check {
            key: Some(key),
            name: key.display(),
            measured,
            limit,
            pass: measured <= limit,
        })
    };
    if let Some(l) = tol.form_max_abs_mm {
        check(CheckKey::FormMaxAbs, p.fit.max_abs, l);
    }
    if let Some(l) = tol.fit_rms_max_mm {
        check(CheckKey::FitRms, p.fit.rms, l);
    }
    for fl in &tol.filters {
        let Some(f) = p.filters.iter().find(|f| f.cutoff_mm == fl.cutoff_mm) else {
            return Verdict::not_evaluated(format!(
                "no filter with cut-off {} mm was computed",
                fl.cutoff_mm
            ));
        };
        for (component, parameter, limit) in fl.limits() {
            let Some(limit) = limit else { continue };
            let params = match component {
                Component::Roughness => &f.roughness,
                Component::Waviness => &f.waviness,
            };
            let Some(params) = params else {
                return Verdict::not_evaluated(format!(
                    "{} at {} mm has no evaluated points (no node beyond the margin)",
                    component.as_str(),
                    fl.cutoff_mm
                ));
            };
            let key = CheckKey::Areal {
                component,
                parameter,
                cutoff_mm: fl.cutoff_mm,
            };
            check(key, params.get(parameter), limit);
        }
    }
    let violated: Vec<Check> = checks.iter().filter(|c| !c.pass).cloned().collect();
    Verdict {
        status: if violated.is_empty() {
            Status::Pass
        } else {
            Status::Fail
        },
        reason: None,
        violated,
        checks,
        warnings: Vec::new(),
    }
}

/// How the reason of a verdict a warning blocked begins: why that warning
/// counts.
fn blocking_head(w: &Warning, tol: &Tolerance) -> String {
    let what = match w.cutoff_mm {
        Some(c) => format!("the limits at {c} mm cannot be judged"),
        None => "the limits cannot be judged".to_string(),
    };
    let why = match tol.on_warning {
        Some(_) => "[tolerance] on_warning = \"not_evaluated\"",
        None => "the filter is invalid at this lattice (on_warning = \"pass\" judges anyway)",
    };
    format!("{what}: {why}: ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::{process, ProcessSettings};
    use crate::scan::Scan;
    use crate::surface::FitSettings;

    fn processed() -> Processed {
        processed_at(0.1)
    }

    /// 30 × 30 nodes `h` apart, one cut-off of 0.8 mm.
    fn processed_at(h: f64) -> Processed {
        let mut s = Scan::new(30, 30);
        for i in 0..30 {
            for j in 0..30 {
                let (x, y) = (i as f64 * h, j as f64 * h);
                s.set(i, j, [x, y, 0.001 * (7.0 * x).sin() * (5.0 * y).cos()]);
            }
        }
        let mut settings = ProcessSettings {
            fit: FitSettings {
                control_points: crate::surface::ControlPoints::Explicit(5, 5),
                ..FitSettings::default()
            },
            ..ProcessSettings::default()
        };
        settings.filter.cutoffs_mm = vec![0.8];
        // A band the 5 × 5 fit keeps, so that these tests see only the
        // warnings they are about (the default λf, 4 mm, is longer than
        // the patch at 0.1 mm spacing).
        settings.filter.waviness_max_mm = Some(1.0);
        process(&s, &settings).unwrap()
    }

    #[test]
    fn pass_fail_and_not_evaluated() {
        let p = processed();
        let rms = p.fit.rms;
        let r = p.filters[0].roughness.clone().unwrap();
        let limits = |sq: f64| Tolerance {
            fit_rms_max_mm: Some(2.0 * rms),
            filters: vec![FilterLimits {
                cutoff_mm: 0.8,
                roughness: ArealLimits {
                    Sq_max_mm: Some(sq),
                    ..ArealLimits::default()
                },
                waviness: ArealLimits::default(),
            }],
            ..Tolerance::default()
        };
        let pass = judge(&p, 1.0, &limits(2.0 * r.Sq));
        assert_eq!(pass.status, Status::Pass);
        assert_eq!(pass.checks.len(), 2);
        let fail = judge(&p, 1.0, &limits(0.5 * r.Sq));
        assert_eq!(fail.status, Status::Fail);
        assert_eq!(fail.violated.len(), 1);
        assert_eq!(fail.violated[0].name, "roughness Sq at 0.8 mm");
        assert_eq!(
            (fail.violated[0].measured, fail.violated[0].limit),
            (r.Sq, 0.5 * r.Sq)
        );
        let low = judge(&p, 0.9, &limits(2.0 * r.Sq));
        assert_eq!(low.status, Status::NotEvaluated);
        assert!(low.reason.unwrap().contains("coverage 90.0 %"));
        assert_eq!(
            judge(&p, 1.0, &Tolerance::default()).status,
            Status::NotEvaluated
        );
        let json = serde_json::to_value(&fail).unwrap();
        assert_eq!(json["status"], "FAIL");
    }

    #[test]
    fn limits_on_the_parameters_beyond_heights_are_checked_in_their_units() {
        let p = processed();
        let r = p.filters[0].roughness.clone().unwrap();
        let w = p.filters[0].waviness.clone().unwrap();
        let tol = Tolerance {
            filters: vec![FilterLimits {
                cutoff_mm: 0.8,
                roughness: ArealLimits {
                    Sdr_max_percent: Some(0.5 * r.Sdr),
                    Vvv_max_mm3_per_mm2: Some(2.0 * r.Vvv),
                    ..ArealLimits::default()
                },
                waviness: ArealLimits {
                    Smr2_max_percent: Some(100.0),
                    ..ArealLimits::default()
                },
            }],
            ..Tolerance::default()
        };
        let v = judge(&p, 1.0, &tol);
        assert_eq!(v.status, Status::Fail);
        let names: Vec<&str> = v.checks.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "roughness Sdr at 0.8 mm",
                "roughness Vvv at 0.8 mm",
                "waviness Smr2 at 0.8 mm"
            ]
        );
        assert_eq!(v.violated.len(), 1);
        assert_eq!(v.violated[0].measured, r.Sdr);
        assert_eq!(v.checks[2].measured, w.Smr2);
        assert!(r.Sdr > 0.0 && r.Vvv > 0.0 && w.Smr2 > 50.0);
        // The keys read from TOML as written in config/reference.toml.
        let limits: ArealLimits =
            toml::from_str("Sdq_max = 0.1\nSk_max_mm = 0.002\nVmc_max_mm3_per_mm2 = 0.001\n")
                .unwrap();
        assert_eq!(limits.limits().iter().filter(|l| l.1.is_some()).count(), 3);
    }

    #[test]
    fn a_filter_invalid_at_the_lattice_is_not_evaluated_unless_on_warning_is_pass() {
        // 0.3 mm spacing: 2.7 spacings per 0.8 mm cut-off.
        let p = processed_at(0.3);
        let r = p.filters[0].roughness.clone().unwrap();
        let mut tol = Tolerance {
            filters: vec![FilterLimits {
                cutoff_mm: 0.8,
                roughness: ArealLimits {
                    Sq_max_mm: Some(2.0 * r.Sq),
                    ..ArealLimits::default()
                },
                waviness: ArealLimits::default(),
            }],
            ..Tolerance::default()
        };
        let v = judge(&p, 1.0, &tol);
        assert_eq!(v.status, Status::NotEvaluated);
        assert_eq!(v.warnings.len(), 1, "{:?}", v.warnings);
        assert_eq!(v.warnings[0].kind, WarningKind::FilterUnresolved);
        let reason = v.reason.clone().unwrap();
        assert!(
            reason.contains("the limits at 0.8 mm cannot be judged"),
            "{reason}"
        );
        assert!(reason.contains("2.7 node spacings"), "{reason}");
        assert_eq!(v.unjudged_cutoffs(&tol), [0.8]);
        tol.on_warning = Some(OnWarning::Pass);
        let v = judge(&p, 1.0, &tol);
        assert_eq!(v.status, Status::Pass);
        assert_eq!(v.warnings.len(), 1);
        assert!(v.unjudged_cutoffs(&tol).is_empty());
        // A limit elsewhere (form only) is judged despite the warning.
        let form = Tolerance {
            form_max_abs_mm: Some(1.0),
            ..Tolerance::default()
        };
        assert_eq!(judge(&p, 1.0, &form).status, Status::Pass);
        // A well-resolved filter has no warning; "not_evaluated" then
        // changes nothing, and the key reads from TOML.
        let tol: Tolerance = toml::from_str(
            "on_warning = \"not_evaluated\"\n[[filter]]\ncutoff_mm = 0.8\nroughness = { Sq_max_mm = 1.0 }\n",
        )
        .unwrap();
        let fine = judge(&processed(), 1.0, &tol);
        assert_eq!((fine.status, fine.warnings.len()), (Status::Pass, 0));
        assert!(toml::from_str::<Tolerance>("on_warning = \"maybe\"").is_err());
    }

    #[test]
    fn on_warning_not_evaluated_makes_every_warning_count() {
        // A well-resolved filter whose fit stopped unconverged: a warning
        // of the fit, not of a cut-off.
        let mut p = processed();
        p.fit.converged = false;
        let w = p.warnings();
        assert_eq!(w.len(), 1);
        assert_eq!(
            (w[0].kind, w[0].cutoff_mm),
            (WarningKind::FitNotConverged, None)
        );
        let mut tol = Tolerance {
            form_max_abs_mm: Some(1.0),
            ..Tolerance::default()
        };
        assert_eq!(judge(&p, 1.0, &tol).status, Status::Pass);
        tol.on_warning = Some(OnWarning::NotEvaluated);
        let v = judge(&p, 1.0, &tol);
        assert_eq!(v.status, Status::NotEvaluated);
        assert!(v.reason.unwrap().contains("on_warning = \"not_evaluated\""));
    }
}
