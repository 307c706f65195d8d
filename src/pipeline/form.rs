//! What the reference leaves in the waviness band (issue 24, item 2): the
//! part of the residual far above λf is form the reference did not take,
//! and the band λc … λf passes a little of it. That leak is estimated from
//! the same diffusion and compared with the waviness it is added to
//! (docs/metrology.md, "Form the reference leaves in the band").
//!
//! The form is the residual diffused to the time of [`FORM_WAVELENGTHS`]
//! λf, `F = D(3 λf) r`: a sinusoid of λf or shorter keeps
//! `exp(−9 ln 2) = 1/512` of itself there, so `F` holds no waviness. Its
//! band-pass `E = D(λc) F − D(λf) F` is, the heat semigroup being exact for
//! the discrete operator, `D(t_c + T) r − D(t_f + T) r`: one more time per
//! cut-off and one for λf, in the same diffusion call as the cut-offs'.
//!
//! `E` has the shape of the leak but not its size: `D(3 λf)` keeps only a
//! few % of a form 1.5 λf long, which is where a quadratic on a short patch
//! leaves most. So `E` is the leak's template, and the leak is the part of
//! the measured waviness `w` along it, `⟨w, E⟩ / ‖E‖` (area-weighted, about
//! the means, over the evaluated nodes), less what `E`'s own share of the
//! band (at most `2^(−9)` of anything at or below λf) can put there. The
//! waviness the band's truth would give is then `√(Sq² − leak²)`. What lies
//! between λf and about 2 λf is not called form: it may as well be
//! waviness above the band, whose band-pass the truth holds too.

use super::*;

/// The form is the residual smoothed at this many λf.
pub(crate) const FORM_WAVELENGTHS: f64 = 3.0;

/// Above this share of the waviness band's Sq the leak of the form can move
/// the waviness parameters by more than the 3 %.
pub(crate) const FORM_LEAK_WARNING: f64 = 0.03;

/// The least mean transmission through `D(3 λf)`, `‖E‖ / leak`, of what
/// the template holds for it to be called form: a single wavelength λ gives
/// `2^(−(3 λf / λ)²)`, so 1/4 is λ = 3 λf / √2 ≈ 2.1 λf.
pub(crate) const FORM_MIN_TRANSMISSION: f64 = 0.25;

/// A leak below this (mm) is rounding, whatever the waviness (a field of
/// zeros has both zero).
const FORM_LEAK_FLOOR_MM: f64 = 1e-7;

/// Whether the check runs: on a fitted reference (a nominal or CAD face
/// leaves only the part's own deviation, which the band passes as ISO's
/// Gaussian does), when the fit's knot span along i or j is longer than λf.
/// A fit whose spans are all at most λf follows the form above 3 λf (a
/// cubic spline removes more than 99 % of a sinusoid three spans long), so
/// what it leaves lies below 3 λf, where `D(3 λf)` sees less than half of
/// it; such a fit takes part of λf itself, which `waviness_band_not_kept`
/// reports. So the rich fits, and every patch shorter than λf, skip it.
pub(super) fn form_check_applies(scan: &Scan, fit: &Fit, waviness_max_mm: Option<f64>) -> bool {
    let (Some(top), Some(surface)) = (waviness_max_mm, fit.surface.as_ref()) else {
        return false;
    };
    if fit.kind == SurfaceKind::Nominal {
        return false;
    }
    let (along_i, along_j) = scan_extents(scan);
    let span = |extent: f64, knots: &crate::surface::KnotVector| {
        extent / knots.n_ctrl().saturating_sub(knots.degree()).max(1) as f64
    };
    span(along_i, &surface.knots_u) > top || span(along_j, &surface.knots_v) > top
}

/// The check's diffusion times: each cut-off's, then λf's, each plus the
/// time of [`FORM_WAVELENGTHS`] λf (none without a band).
pub(super) fn form_times(filter: &FilterSettings) -> Vec<f64> {
    let Some(top) = filter.waviness_max() else {
        return Vec::new();
    };
    let form = time_for_cutoff(FORM_WAVELENGTHS * top);
    filter
        .cutoffs_mm
        .iter()
        .copied()
        .chain([top])
        .map(|c| time_for_cutoff(c) + form)
        .collect()
}

/// The leak (mm) of the form into the measured waviness `band` over the
/// region: its component along the template `e` ([`form_times`]' band-pass),
/// less the most the template's own share of the band can contribute
/// (twice the bound, for the region's edges); 0 when the template holds
/// mostly wavelengths below about 2 λf ([`FORM_MIN_TRANSMISSION`]); `None`:
/// no evaluated node.
pub(super) fn form_leak(band: &[f64], e: &[f64], mass: &[f64], region: &[bool]) -> Option<f64> {
    let nodes = || {
        band.iter()
            .zip(e)
            .zip(mass)
            .zip(region)
            .filter(|(_, &r)| r)
            .map(|(((&w, &e), &m), _)| (w, e, m))
    };
    let area: f64 = nodes().map(|(_, _, m)| m).sum();
    if !(area > 0.0) {
        return None;
    }
    let mean_w = nodes().map(|(w, _, m)| w * m).sum::<f64>() / area;
    let mean_e = nodes().map(|(_, e, m)| e * m).sum::<f64>() / area;
    let moment = |f: &dyn Fn(f64, f64) -> f64| {
        nodes()
            .map(|(w, e, m)| m * f(w - mean_w, e - mean_e))
            .sum::<f64>()
            / area
    };
    let (ww, ee, we) = (
        moment(&|w, _| w * w),
        moment(&|_, e| e * e),
        moment(&|w, e| w * e),
    );
    if !(ee > 0.0) {
        return Some(0.0);
    }
    let (norm_e, along) = (ee.sqrt(), we / ee.sqrt());
    // Mostly between λf and about 2 λf: waviness above the band as well as
    // form, and the band's truth holds its band-pass too.
    if !(norm_e >= FORM_MIN_TRANSMISSION * along) {
        return Some(0.0);
    }
    let own_share = 2.0 * 2f64.powf(-FORM_WAVELENGTHS * FORM_WAVELENGTHS) * ww / norm_e;
    Some((along - own_share).max(0.0))
}

/// The warning of a cut-off whose form leak moves its waviness Sq by more
/// than [`FORM_LEAK_WARNING`]: without the leak the waviness Sq would be
/// `√(Sq² − leak²)` (the leak is the measured waviness' component along the
/// template, so the rest is orthogonal to it).
pub(super) fn form_warning(f: &FilterOutcome) -> Option<Warning> {
    let leak = f.form_leak_mm?;
    let waviness = f.waviness.as_ref()?.Sq;
    let rest = (waviness * waviness - leak * leak).max(0.0).sqrt();
    if !(leak > FORM_LEAK_FLOOR_MM && waviness > (1.0 + FORM_LEAK_WARNING) * rest) {
        return None;
    }
    let [cutoff, top] = f.waviness_band_mm;
    let four = super::checks::four_digits;
    let sq = four(waviness * 1e3);
    let moved = match rest > 0.0 {
        true => format!(
            "raises its waviness Sq of {sq} µm by {:.0} % or more",
            (waviness / rest - 1.0) * 100.0
        ),
        false => format!("is all of its waviness Sq of {sq} µm"),
    };
    Some(Warning::new(
        WarningKind::FormInWavinessBand,
        Some(f.cutoff_mm),
        format!(
            "the reference surface leaves form in the waviness band: the form it leaves (longer \
             than about {} mm, 2 λf) puts Sq {} µm into the band {cutoff}–{top} mm and {moved} \
             (the fit cannot follow the part's form on this patch and keep λf); a CAD reference \
             (--cad, [reference] surface = \"cad\") removes the form, more control points ([fit] \
             control_points) follow it at the cost of λf, a shorter waviness_max_mm narrows the \
             band",
            four(2.0 * top),
            four(leak * 1e3),
        ),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two fields orthogonal and of zero mean under the weights `mass`
    /// over all nodes: `e` a cosine, `g` the next one.
    fn fields(n: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let x = |k: usize| (k as f64 + 0.5) / n as f64;
        let e = (0..n)
            .map(|k| (std::f64::consts::PI * x(k)).cos())
            .collect();
        let g = (0..n)
            .map(|k| (2.0 * std::f64::consts::PI * x(k)).cos())
            .collect();
        (e, g, vec![1.0; n])
    }

    #[test]
    fn the_leak_is_the_waviness_component_along_the_template_less_its_own_share() {
        let (e, g, mass) = (fields(64).0, fields(64).1, fields(64).2);
        let region = vec![true; 64];
        let (a, b, scale) = (0.3, 2.0, 0.5);
        let w: Vec<f64> = e.iter().zip(&g).map(|(e, g)| a * e + b * g).collect();
        let template: Vec<f64> = e.iter().map(|e| scale * e).collect();
        // ‖e‖ = 1/√2 over the midpoints, so the component along it is a/√2
        // whatever the template's scale; ‖w‖² = (a² + b²)/2.
        let norm_e = scale / 2f64.sqrt();
        let own = 2.0 * 2f64.powi(-9) * (a * a + b * b) / 2.0 / norm_e;
        let leak = form_leak(&w, &template, &mass, &region).unwrap();
        assert!((leak - (a / 2f64.sqrt() - own)).abs() < 1e-12, "{leak}");
        // A waviness orthogonal to the template leaks nothing.
        assert_eq!(form_leak(&g, &template, &mass, &region), Some(0.0));
        // No evaluated node: no leak at all; no template: none either.
        assert_eq!(form_leak(&w, &template, &mass, &[false; 64]), None);
        assert_eq!(form_leak(&w, &[0.0; 64], &mass, &region), Some(0.0));
    }

    #[test]
    fn a_template_passing_less_than_a_quarter_of_what_it_holds_is_not_called_form() {
        let (e, _, mass) = fields(64);
        let region = vec![true; 64];
        // The waviness along the template is 1/√2; the template's norm is
        // its scale / √2, so r = scale.
        for (scale, form) in [(0.26, true), (0.24, false)] {
            let template: Vec<f64> = e.iter().map(|e| scale * e).collect();
            let leak = form_leak(&e, &template, &mass, &region).unwrap();
            assert_eq!(leak > 0.0, form, "r = {scale}: {leak}");
        }
    }
}
