//! `[fit]`, `[filter]` and `[parameters]`: the numerical pipeline's settings.

use super::Problem;
use crate::areal::ParameterSettings;
use crate::diffusion::Scheme;
use crate::mesh::MassKind;
use crate::pipeline::FilterSettings;
use crate::surface::{ControlPoints, FitSettings};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;

/// `[fit]`: the reference surface.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FitConfig {
    /// Degree in u (lattice index i) and v (index j).
    #[serde(default = "default_degree")]
    pub degree: [usize; 2],
    /// `"auto"` (from the longest cut-off and the patch), `"plane"` (the
    /// least-squares plane) or `[nu, nv]`.
    #[serde(default)]
    pub control_points: ControlPointsChoice,
    /// Parameter-correction passes (0 disables correction).
    #[serde(default = "default_max_corrections")]
    pub max_corrections: usize,
    /// Stop correcting when a pass lowers the RMS by less than this fraction
    /// of the uncorrected RMS.
    #[serde(default = "default_correction_tolerance")]
    pub(crate) correction_tolerance: f64,
}

fn default_degree() -> [usize; 2] {
    [3, 3]
}
fn default_max_corrections() -> usize {
    FitSettings::default().max_corrections
}
fn default_correction_tolerance() -> f64 {
    FitSettings::default().tolerance
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig {
            degree: default_degree(),
            control_points: ControlPointsChoice::Auto,
            max_corrections: default_max_corrections(),
            correction_tolerance: default_correction_tolerance(),
        }
    }
}

/// `[fit] control_points`: `"auto"`, `"plane"` or two counts `[nu, nv]`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ControlPointsChoice {
    #[default]
    Auto,
    Plane,
    Counts([usize; 2]),
}

impl Serialize for ControlPointsChoice {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            ControlPointsChoice::Auto => s.serialize_str("auto"),
            ControlPointsChoice::Plane => s.serialize_str("plane"),
            ControlPointsChoice::Counts(c) => c.serialize(s),
        }
    }
}

impl<'de> Deserialize<'de> for ControlPointsChoice {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(ChoiceVisitor)
    }
}

struct ChoiceVisitor;

impl<'de> serde::de::Visitor<'de> for ChoiceVisitor {
    type Value = ControlPointsChoice;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("\"auto\", \"plane\" or two whole numbers like [14, 17]")
    }

    fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Self::Value, E> {
        match v {
            "auto" => Ok(ControlPointsChoice::Auto),
            "plane" => Ok(ControlPointsChoice::Plane),
            _ => Err(E::custom(format!(
                "{v:?} is not \"auto\", \"plane\" or two whole numbers like [14, 17]"
            ))),
        }
    }

    fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let wrong = || {
            <A::Error as serde::de::Error>::custom(
                "control points are \"auto\", \"plane\" or two whole numbers like [14, 17]",
            )
        };
        let a: usize = seq.next_element()?.ok_or_else(wrong)?;
        let b: usize = seq.next_element()?.ok_or_else(wrong)?;
        if seq.next_element::<usize>()?.is_some() {
            return Err(wrong());
        }
        Ok(ControlPointsChoice::Counts([a, b]))
    }
}

impl ControlPointsChoice {
    /// `auto`, `plane` or `nu,nv` (one number: the same in both
    /// directions), the command line's spelling.
    pub fn parse(s: &str) -> Result<ControlPointsChoice, String> {
        let s = s.trim();
        match s {
            "auto" => return Ok(ControlPointsChoice::Auto),
            "plane" => return Ok(ControlPointsChoice::Plane),
            _ => {}
        }
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        let counts: Option<Vec<usize>> = parts.iter().map(|p| p.parse().ok()).collect();
        match counts.as_deref() {
            Some([a, b]) => Ok(ControlPointsChoice::Counts([*a, *b])),
            Some([a]) => Ok(ControlPointsChoice::Counts([*a, *a])),
            _ => Err(format!(
                "{s:?} is not \"auto\", \"plane\" or two whole numbers like 14,17"
            )),
        }
    }

    fn settings(self) -> ControlPoints {
        match self {
            ControlPointsChoice::Auto => ControlPoints::Auto,
            ControlPointsChoice::Plane => ControlPoints::Plane,
            ControlPointsChoice::Counts([a, b]) => ControlPoints::Explicit(a, b),
        }
    }
}

/// The longest cut-off accepted: a bound on nonsense such as `1e308`
/// (the scan's own extent is checked when a scan is processed).
pub(crate) const MAX_CUTOFF_MM: f64 = 10_000.0;

/// `scheme = "auto" | "polynomial" | "chebyshev" | "backward-euler"`.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum SchemeName {
    Auto,
    Polynomial,
    Chebyshev,
    BackwardEuler,
}

/// `[filter]`: the diffusion filter.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FilterConfig {
    #[serde(default = "default_cutoffs")]
    pub cutoffs_mm: Vec<f64>,
    #[serde(default = "default_laplacian")]
    pub laplacian: MassKind,
    #[serde(default = "default_scheme")]
    pub scheme: SchemeName,
    /// Chebyshev: degree (solves shared by all cut-offs), 0 = automatic from
    /// `tolerance`. Backward Euler: steps per cut-off (default 50).
    #[serde(default)]
    pub steps: usize,
    /// Chebyshev: bound on the transmission error of every mode.
    #[serde(default = "default_scheme_tolerance")]
    pub tolerance: f64,
    /// Areal parameters only at nodes this many cut-offs from the boundary.
    #[serde(default = "default_margin")]
    pub margin_cutoffs: f64,
    /// λs (mm) of the S-filter; roughness is then the S-L band. Absent: no
    /// S-filter.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub s_filter_mm: Option<f64>,
    /// The robust (Tukey-reweighted) L-filter.
    #[serde(default)]
    pub robust: bool,
    /// The discretisation-bias correction `exp(−t(A + sA²))`.
    #[serde(default = "default_bias_correction")]
    pub bias_correction: bool,
}

fn default_bias_correction() -> bool {
    true
}

fn default_cutoffs() -> Vec<f64> {
    vec![0.25, 0.8, 2.5]
}
fn default_laplacian() -> MassKind {
    MassKind::Meyer
}
fn default_scheme() -> SchemeName {
    SchemeName::Auto
}
fn default_scheme_tolerance() -> f64 {
    1e-4
}
fn default_margin() -> f64 {
    0.5
}

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig {
            cutoffs_mm: default_cutoffs(),
            laplacian: default_laplacian(),
            scheme: default_scheme(),
            steps: 0,
            tolerance: default_scheme_tolerance(),
            margin_cutoffs: default_margin(),
            s_filter_mm: None,
            robust: false,
            bias_correction: default_bias_correction(),
        }
    }
}

impl FitConfig {
    pub fn settings(&self) -> FitSettings {
        FitSettings {
            degree: (self.degree[0], self.degree[1]),
            control_points: self.control_points.settings(),
            max_corrections: self.max_corrections,
            tolerance: self.correction_tolerance,
        }
    }

    pub(super) fn problem(&self) -> Problem {
        let max = crate::surface::bspline::MAX_DEGREE;
        for (k, d) in self.degree.iter().enumerate() {
            if *d == 0 || *d > max {
                return Some((
                    "fit",
                    "degree",
                    format!("degree {d} (entry {k}) must be between 1 and {max}"),
                ));
            }
        }
        if let ControlPointsChoice::Counts(counts) = self.control_points {
            if counts[0] <= self.degree[0] || counts[1] <= self.degree[1] {
                return Some((
                    "fit",
                    "control_points",
                    format!(
                        "a degree {:?} surface needs more than {:?} control points in each direction",
                        self.degree, self.degree
                    ),
                ));
            }
        }
        if !(self.correction_tolerance >= 0.0) {
            return Some(("fit", "correction_tolerance", "must be >= 0".into()));
        }
        None
    }
}

impl FilterConfig {
    pub fn settings(&self) -> FilterSettings {
        FilterSettings {
            cutoffs_mm: self.cutoffs_mm.clone(),
            laplacian: self.laplacian,
            scheme: self.scheme(),
            margin_cutoffs: self.margin_cutoffs,
            s_filter_mm: self.s_filter_mm,
            robust: self.robust,
            bias_correction: self.bias_correction,
        }
    }

    fn scheme(&self) -> Scheme {
        let tolerance = self.tolerance;
        match self.scheme {
            SchemeName::Auto => Scheme::Auto { tolerance },
            SchemeName::Polynomial => Scheme::Polynomial { tolerance },
            SchemeName::Chebyshev => Scheme::Chebyshev {
                tolerance,
                degree: (self.steps > 0).then_some(self.steps),
            },
            SchemeName::BackwardEuler => Scheme::BackwardEuler {
                steps: if self.steps == 0 { 50 } else { self.steps },
            },
        }
    }

    pub(super) fn problem(&self) -> Problem {
        if let Some(c) = self
            .cutoffs_mm
            .iter()
            .find(|c| !(c.is_finite() && **c > 0.0))
        {
            return Some((
                "filter",
                "cutoffs_mm",
                format!("cut-off {c} is not a positive length in mm"),
            ));
        }
        if let Some(c) = self.cutoffs_mm.iter().find(|c| **c > MAX_CUTOFF_MM) {
            return Some((
                "filter",
                "cutoffs_mm",
                format!(
                    "cut-off {c} mm is longer than any CMM's travel (at most {MAX_CUTOFF_MM} mm)"
                ),
            ));
        }
        for (k, c) in self.cutoffs_mm.iter().enumerate() {
            if self.cutoffs_mm[..k].contains(c) {
                return Some((
                    "filter",
                    "cutoffs_mm",
                    format!("cut-off {c} mm is listed twice"),
                ));
            }
        }
        if self.cutoffs_mm.is_empty() {
            return Some(("filter", "cutoffs_mm", "needs at least one cut-off".into()));
        }
        if !(self.tolerance > 0.0 && self.tolerance < 1.0) {
            return Some(("filter", "tolerance", "must be between 0 and 1".into()));
        }
        if let Err(message) = self.scheme().check() {
            return Some(("filter", "steps", message));
        }
        if !(self.margin_cutoffs >= 0.0 && self.margin_cutoffs.is_finite()) {
            return Some((
                "filter",
                "margin_cutoffs",
                "must be a non-negative number".into(),
            ));
        }
        if let Some(message) = crate::pipeline::s_filter_problem(self.s_filter_mm, &self.cutoffs_mm)
        {
            return Some(("filter", "s_filter_mm", message));
        }
        None
    }
}

/// `[parameters]`: where the areal material ratio curve is read. Every key
/// has the ISO 25178-3 default, so the table is optional.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ParametersConfig {
    /// Heights c (mm above the evaluated region's mean) of Smr(c).
    #[serde(default = "default_smr_heights")]
    pub smr_heights_mm: Vec<f64>,
    /// Material ratios p (%) of Smc(p).
    #[serde(default = "default_smc_ratios")]
    pub smc_ratios_percent: Vec<f64>,
    /// p and q (%) of Sxp = Smc(p) − Smc(q).
    #[serde(default = "default_sxp")]
    pub sxp_percent: [f64; 2],
    /// p and q (%) of Vmp = Vm(p), Vmc = Vm(q) − Vm(p), Vvc = Vv(p) − Vv(q),
    /// Vvv = Vv(q).
    #[serde(default = "default_volume")]
    pub volume_percent: [f64; 2],
}

/// At most this many Smr(c) or Smc(p) points (each is a number per
/// component and cut-off in every result).
pub(crate) const MAX_MATERIAL_POINTS: usize = 16;

fn default_smr_heights() -> Vec<f64> {
    ParameterSettings::default().smr_heights_mm
}
fn default_smc_ratios() -> Vec<f64> {
    ParameterSettings::default().smc_ratios_percent
}
fn default_sxp() -> [f64; 2] {
    ParameterSettings::default().sxp_percent
}
fn default_volume() -> [f64; 2] {
    ParameterSettings::default().volume_percent
}

impl Default for ParametersConfig {
    fn default() -> Self {
        ParametersConfig {
            smr_heights_mm: default_smr_heights(),
            smc_ratios_percent: default_smc_ratios(),
            sxp_percent: default_sxp(),
            volume_percent: default_volume(),
        }
    }
}

impl ParametersConfig {
    pub fn settings(&self) -> ParameterSettings {
        ParameterSettings {
            smr_heights_mm: self.smr_heights_mm.clone(),
            smc_ratios_percent: self.smc_ratios_percent.clone(),
            sxp_percent: self.sxp_percent,
            volume_percent: self.volume_percent,
        }
    }

    pub(super) fn problem(&self) -> Problem {
        let table = "parameters";
        if let Some(c) = self.smr_heights_mm.iter().find(|c| !c.is_finite()) {
            return Some((
                table,
                "smr_heights_mm",
                format!("{c} is not a height in mm"),
            ));
        }
        for (key, list) in [
            ("smr_heights_mm", &self.smr_heights_mm),
            ("smc_ratios_percent", &self.smc_ratios_percent),
        ] {
            if list.len() > MAX_MATERIAL_POINTS {
                return Some((
                    table,
                    key,
                    format!(
                        "{} points are more than the {MAX_MATERIAL_POINTS} a result reports",
                        list.len()
                    ),
                ));
            }
        }
        if let Some(p) = self.smc_ratios_percent.iter().find(|p| !is_percent(**p)) {
            return Some((
                table,
                "smc_ratios_percent",
                format!("{p} is not a material ratio between 0 and 100 %"),
            ));
        }
        for (key, [p, q]) in [
            ("sxp_percent", self.sxp_percent),
            ("volume_percent", self.volume_percent),
        ] {
            if !(is_percent(p) && is_percent(q) && p < q) {
                return Some((
                    table,
                    key,
                    format!("[{p}, {q}] must be two material ratios p < q between 0 and 100 %"),
                ));
            }
        }
        None
    }
}

fn is_percent(p: f64) -> bool {
    (0.0..=100.0).contains(&p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use std::path::Path;

    fn fit_table(line: &str) -> Result<Config, crate::config::ConfigError> {
        Config::parse(
            &format!("[instrument]\ntransport = \"simulated\"\n[fit]\n{line}\n"),
            Path::new("part.toml"),
        )
    }

    #[test]
    fn control_points_are_auto_by_default_or_two_counts() {
        let c = fit_table("").unwrap();
        assert_eq!(c.fit.control_points, ControlPointsChoice::Auto);
        assert_eq!(c.fit.settings().control_points, ControlPoints::Auto);
        let c = fit_table("control_points = \"auto\"").unwrap();
        assert_eq!(c.fit.control_points, ControlPointsChoice::Auto);
        let c = fit_table("control_points = \"plane\"").unwrap();
        assert_eq!(c.fit.settings().control_points, ControlPoints::Plane);
        assert!(toml::to_string(&c.fit)
            .unwrap()
            .contains("control_points = \"plane\""));
        let c = fit_table("control_points = [8, 7]").unwrap();
        assert_eq!(c.fit.control_points, ControlPointsChoice::Counts([8, 7]));
        assert_eq!(
            c.fit.settings().control_points,
            ControlPoints::Explicit(8, 7)
        );
        // The effective configuration prints back as it reads.
        let text = toml::to_string(&c.fit).unwrap();
        assert!(text.contains("control_points = [8, 7]"), "{text}");
        let text = toml::to_string(&FitConfig::default()).unwrap();
        assert!(text.contains("control_points = \"auto\""), "{text}");
    }

    #[test]
    fn a_wrong_control_point_value_is_named_with_its_line_and_key() {
        for (line, says) in [
            ("control_points = \"eight\"", "\"eight\" is not \"auto\""),
            ("control_points = [8]", "two whole numbers like [14, 17]"),
            (
                "control_points = [8, 8, 8]",
                "two whole numbers like [14, 17]",
            ),
            ("control_points = 8", "two whole numbers like [14, 17]"),
            (
                "control_points = [3, 8]",
                "needs more than [3, 3] control points",
            ),
        ] {
            let e = fit_table(line).unwrap_err();
            let s = e.to_string();
            assert_eq!(
                (e.line, e.key.as_deref()),
                (Some(4), Some("fit.control_points")),
                "{line}: {s}"
            );
            assert!(s.contains(says), "{line}: {s}");
        }
    }

    #[test]
    fn filter_keys_of_the_s_filter_robust_and_bias_correction_read_and_are_located() {
        let filter = |lines: &str| {
            Config::parse(
                &format!("[instrument]\ntransport = \"simulated\"\n[filter]\n{lines}\n"),
                Path::new("part.toml"),
            )
        };
        let c = filter("").unwrap();
        let d = c.filter.settings();
        assert_eq!(
            (d.s_filter_mm, d.robust, d.bias_correction),
            (None, false, true)
        );
        let c = filter("s_filter_mm = 0.08\nrobust = true\nbias_correction = false").unwrap();
        let d = c.filter.settings();
        assert_eq!(
            (d.s_filter_mm, d.robust, d.bias_correction),
            (Some(0.08), true, false)
        );
        let e = filter("cutoffs_mm = [0.8, 2.5]\ns_filter_mm = 0.8").unwrap_err();
        assert_eq!(e.key.as_deref(), Some("filter.s_filter_mm"), "{e}");
        assert!(
            e.to_string()
                .contains("not shorter than the cut-off 0.8 mm"),
            "{e}"
        );
    }

    #[test]
    fn the_command_line_spells_auto_or_counts() {
        assert_eq!(
            ControlPointsChoice::parse("auto"),
            Ok(ControlPointsChoice::Auto)
        );
        assert_eq!(
            ControlPointsChoice::parse("14,17"),
            Ok(ControlPointsChoice::Counts([14, 17]))
        );
        assert_eq!(
            ControlPointsChoice::parse("9"),
            Ok(ControlPointsChoice::Counts([9, 9]))
        );
        assert_eq!(
            ControlPointsChoice::parse("plane"),
            Ok(ControlPointsChoice::Plane)
        );
        let e = ControlPointsChoice::parse("lots").unwrap_err();
        assert!(e.contains("\"lots\" is not \"auto\""), "{e}");
    }

    fn parameters_table(lines: &str) -> Result<Config, crate::config::ConfigError> {
        Config::parse(
            &format!("[instrument]\ntransport = \"simulated\"\n[parameters]\n{lines}\n"),
            Path::new("part.toml"),
        )
    }

    #[test]
    fn the_parameters_table_has_the_iso_defaults_and_reaches_the_pipeline() {
        let c = parameters_table("").unwrap();
        assert_eq!(c.parameters, ParametersConfig::default());
        assert_eq!(
            c.process_settings().unwrap().parameters,
            ParameterSettings::default()
        );
        let c =
            parameters_table("smr_heights_mm = [0.001, -0.002]\nvolume_percent = [5, 90]").unwrap();
        let s = c.process_settings().unwrap().parameters;
        assert_eq!(s.smr_heights_mm, vec![0.001, -0.002]);
        assert_eq!(s.volume_percent, [5.0, 90.0]);
        assert_eq!(s.sxp_percent, [2.5, 50.0]);
    }

    #[test]
    fn a_wrong_threshold_is_named_with_its_line_and_key() {
        for (lines, line, key, says) in [
            ("smc_ratios_percent = [10, 120]", 4, "smc_ratios_percent", "120 is out of range"),
            ("sxp_percent = [50, 2.5]", 4, "sxp_percent", "two material ratios p < q"),
            ("\nvolume_percent = [10, 101]", 5, "volume_percent", "from 0 to 100 (%)"),
            ("smr_heights_mm = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]", 4, "smr_heights_mm", "more than the 16"),
            ("sxp_percent = [2.5]", 4, "sxp_percent", ""),
            ("smr_height_mm = [0.0]", 4, "smr_height_mm", ""),
        ] {
            let e = parameters_table(lines).unwrap_err();
            let s = e.to_string();
            let full = format!("parameters.{key}");
            assert_eq!(e.line, Some(line), "{lines}: {s}");
            assert!(e.key.as_deref() == Some(full.as_str()) || s.contains(key), "{lines}: {s}");
            assert!(s.contains(says), "{lines}: {s}");
        }
    }
}
