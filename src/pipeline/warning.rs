//! What the pipeline warns about, as a closed set: each warning has a
//! [`WarningKind`], the cut-off it concerns (none for the fit's) and the
//! sentence people read. The verdict decides from the kind, never from the
//! sentence, whether a warning makes a result NOT_EVALUATED
//! ([`WarningKind::invalidates_filter`], `[tolerance] on_warning`).

use super::Processed;
use serde::{Deserialize, Serialize};

/// Below this many node spacings per cut-off the discrete operator is no
/// Gaussian filter at all: the cut-off wavelength is within a factor 2 of
/// the lattice's Nyquist wavelength (2 spacings), where the five-point
/// Laplacian's symbol is off by more than half (docs/metrology.md,
/// "Discretisation bias"). The filter is invalid at that lattice.
pub const INVALID_BELOW_SPACINGS: f64 = 4.0;

/// Below this many node spacings per cut-off (and from
/// [`INVALID_BELOW_SPACINGS`] up) the filter follows the Gaussian only
/// roughly: the `(kh)²` expansion the bias correction rests on no longer
/// holds, but the transmission still falls through one half near λc.
pub const COARSE_BELOW_SPACINGS: f64 = 8.0;

/// What a warning is about. A kind a newer version writes reads back as
/// [`WarningKind::Other`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WarningKind {
    /// Fewer than [`INVALID_BELOW_SPACINGS`] node spacings per cut-off:
    /// the filter is invalid at this lattice.
    FilterUnresolved,
    /// Fewer than [`COARSE_BELOW_SPACINGS`] spacings per cut-off: the
    /// filter only roughly follows the Gaussian.
    FilterCoarse,
    /// No interior node beyond the margin: the cut-off's parameters are
    /// absent (a limit on them is NOT_EVALUATED by its own rule).
    NoEvaluatedNodes,
    /// The reference surface removes more than 10 % of a sinusoid of the
    /// longest cut-off (`pipeline::TRANSMISSION_WARNING`).
    FitRemovesCutoff,
    /// The reference surface removes more than 3 % of a sinusoid of λf,
    /// the top of the waviness band (`pipeline::WAVINESS_KEPT_WARNING`):
    /// the warning names the longest wavelength it keeps to 97 %.
    WavinessBandNotKept,
    /// The reference surface leaves form the band λc … λf passes: the part
    /// of the residual above 3 λf, band-passed, can move the waviness Sq by
    /// more than 3 % (`pipeline::FORM_LEAK_WARNING`).
    FormInWavinessBand,
    /// The fit's transmission could not be computed.
    TransmissionUnknown,
    /// Parameter correction or the rigid alignment stopped unconverged.
    FitNotConverged,
    /// Triangles with (nearly) coincident foot points left out.
    DegenerateTriangles,
    /// Measured points left out of a CAD reference: their closest points
    /// lie off the chosen face.
    CadPointsLeftOut,
    /// A kind this version does not know (a result of a newer version).
    #[serde(other)]
    Other,
}

impl WarningKind {
    /// The name result.json gives the kind.
    pub fn as_str(self) -> &'static str {
        match self {
            WarningKind::FilterUnresolved => "filter_unresolved",
            WarningKind::FilterCoarse => "filter_coarse",
            WarningKind::NoEvaluatedNodes => "no_evaluated_nodes",
            WarningKind::FitRemovesCutoff => "fit_removes_cutoff",
            WarningKind::WavinessBandNotKept => "waviness_band_not_kept",
            WarningKind::FormInWavinessBand => "form_in_waviness_band",
            WarningKind::TransmissionUnknown => "transmission_unknown",
            WarningKind::FitNotConverged => "fit_not_converged",
            WarningKind::DegenerateTriangles => "degenerate_triangles",
            WarningKind::CadPointsLeftOut => "cad_points_left_out",
            WarningKind::Other => "other",
        }
    }

    /// Whether a warning of this kind says the filter is not valid at the
    /// lattice, so the parameters it gives cannot be judged: by default
    /// (`[tolerance] on_warning` unset) such a warning makes the checks of
    /// its cut-off NOT_EVALUATED. Only [`WarningKind::FilterUnresolved`] is
    /// of that kind: the coarse filter and the fit's warnings leave numbers
    /// that are biased but still what the filter computes. Form in the
    /// waviness band biases the waviness only, not the roughness of its
    /// cut-off, so it does not either (`on_warning = "not_evaluated"` makes
    /// it count).
    pub fn invalidates_filter(self) -> bool {
        match self {
            WarningKind::FilterUnresolved => true,
            WarningKind::FilterCoarse
            | WarningKind::NoEvaluatedNodes
            | WarningKind::FitRemovesCutoff
            | WarningKind::WavinessBandNotKept
            | WarningKind::FormInWavinessBand
            | WarningKind::TransmissionUnknown
            | WarningKind::FitNotConverged
            | WarningKind::DegenerateTriangles
            | WarningKind::CadPointsLeftOut
            | WarningKind::Other => false,
        }
    }
}

/// One warning of a result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Warning {
    pub kind: WarningKind,
    /// The cut-off it concerns; `None`: the whole result (the fit).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cutoff_mm: Option<f64>,
    /// [`WarningKind::invalidates_filter`] of `kind`, written out for
    /// consumers that do not know the kinds.
    pub invalidates_filter: bool,
    /// The sentence people read.
    pub message: String,
}

impl Warning {
    pub fn new(kind: WarningKind, cutoff_mm: Option<f64>, message: String) -> Warning {
        Warning {
            kind,
            cutoff_mm,
            invalidates_filter: kind.invalidates_filter(),
            message,
        }
    }

    /// The warning of a cut-off of `cutoff_mm / median_spacing_mm` node
    /// spacings, if any. Both kinds keep the one sentence results have
    /// always carried (consumers match on it); the kind says which side of
    /// [`INVALID_BELOW_SPACINGS`] it is.
    pub fn of_spacings(cutoff_mm: f64, median_spacing_mm: f64) -> Option<Warning> {
        let spacings = cutoff_mm / median_spacing_mm;
        let kind = if spacings < INVALID_BELOW_SPACINGS {
            WarningKind::FilterUnresolved
        } else if spacings < COARSE_BELOW_SPACINGS {
            WarningKind::FilterCoarse
        } else {
            return None;
        };
        Some(Warning::new(
            kind,
            Some(cutoff_mm),
            format!(
                "cut-off {cutoff_mm} mm spans only {spacings:.1} node spacings (median spacing \
                 {median_spacing_mm:.4} mm); at fewer than about {COARSE_BELOW_SPACINGS} the \
                 discrete operator no longer follows the Gaussian"
            ),
        ))
    }
}

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl Processed {
    /// Every warning of the result, in the order result.json lists them:
    /// each cut-off's (its filter's, then the fit's transmission at the
    /// longest), then the fit's own.
    pub fn warnings(&self) -> Vec<Warning> {
        let fit = &self.fit;
        let mut warnings: Vec<Warning> = self
            .filters
            .iter()
            .flat_map(|f| f.warnings.clone())
            .collect();
        if !fit.converged {
            let what = match self.nominal {
                None => "parameter correction",
                Some(_) => "the rigid alignment to the nominal",
            };
            warnings.push(Warning::new(
                WarningKind::FitNotConverged,
                None,
                format!(
                    "{what} stopped after {} passes without reaching the tolerance",
                    fit.iterations
                ),
            ));
        }
        if self.degenerate_triangles > 0 {
            warnings.push(Warning::new(
                WarningKind::DegenerateTriangles,
                None,
                format!(
                    "{} triangles with (nearly) coincident foot points were left out of the \
                     operator",
                    self.degenerate_triangles
                ),
            ));
        }
        if let Some(c) = self.nominal.as_ref().and_then(|n| n.cad.as_ref()) {
            if c.left_out > 0 {
                warnings.push(Warning::new(
                    WarningKind::CadPointsLeftOut,
                    None,
                    format!(
                        "{} measured points were left out: their closest points lie off CAD \
                         face {} by more than one lattice spacing ({:.4} mm)",
                        c.left_out, c.face, c.spacing_mm
                    ),
                ));
            }
        }
        warnings
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spacings_per_cutoff_choose_the_kind() {
        let at = |c: f64| Warning::of_spacings(c, 0.1).map(|w| w.kind);
        assert_eq!(at(0.39), Some(WarningKind::FilterUnresolved));
        assert_eq!(at(0.4), Some(WarningKind::FilterCoarse));
        assert_eq!(at(0.79), Some(WarningKind::FilterCoarse));
        assert_eq!(at(0.8), None);
        let w = Warning::of_spacings(0.8, 0.5983).unwrap();
        assert!(w.invalidates_filter && w.cutoff_mm == Some(0.8));
        assert!(w
            .message
            .starts_with("cut-off 0.8 mm spans only 1.3 node spacings"));
    }

    #[test]
    fn a_kind_of_a_newer_version_reads_back_as_other() {
        let w: Warning = serde_json::from_str(
            r#"{"kind":"sun_in_the_lens","invalidates_filter":true,"message":"m"}"#,
        )
        .unwrap();
        assert_eq!((w.kind, w.invalidates_filter), (WarningKind::Other, true));
        let back = serde_json::to_value(Warning::of_spacings(0.8, 0.5).unwrap()).unwrap();
        assert_eq!(back["kind"], "filter_unresolved");
        assert_eq!(back["cutoff_mm"], 0.8);
        for kind in [
            WarningKind::FilterUnresolved,
            WarningKind::FilterCoarse,
            WarningKind::NoEvaluatedNodes,
            WarningKind::FitRemovesCutoff,
            WarningKind::WavinessBandNotKept,
            WarningKind::FormInWavinessBand,
            WarningKind::TransmissionUnknown,
            WarningKind::FitNotConverged,
            WarningKind::DegenerateTriangles,
            WarningKind::CadPointsLeftOut,
        ] {
            assert_eq!(serde_json::to_value(kind).unwrap(), kind.as_str());
        }
    }
}
