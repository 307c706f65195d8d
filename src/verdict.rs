//! Tolerances and the verdict of a result: PASS, FAIL or NOT_EVALUATED, with
//! every checked limit listed as measured value beside limit. Pure.

use crate::areal::Parameter;
use crate::pipeline::Processed;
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

/// The verdict: status, the violated limits, every check, and why a result
/// was not evaluated.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Verdict {
    pub status: Status,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    pub violated: Vec<Check>,
    pub checks: Vec<Check>,
}

impl Verdict {
    pub(crate) fn not_evaluated(reason: impl Into<String>) -> Verdict {
        Verdict {
            status: Status::NotEvaluated,
            reason: Some(reason.into()),
            violated: Vec::new(),
            checks: Vec::new(),
        }
    }
}

/// Judges a processed scan of the given coverage against the tolerances.
pub fn judge(p: &Processed, coverage: f64, tol: &Tolerance) -> Verdict {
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
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::{process, ProcessSettings};
    use crate::scan::Scan;
    use crate::surface::FitSettings;

    fn processed() -> Processed {
        let mut s = Scan::new(30, 30);
        for i in 0..30 {
            for j in 0..30 {
                let (x, y) = (i as f64 * 0.1, j as f64 * 0.1);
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
}
