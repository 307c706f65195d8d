//! The reference surface of a scan and the feet on it: the B-spline fit
//! (its knots resolved from the cut-offs, its transmission at each), the
//! nominal lattice or the CAD face, with the rigid alignment if asked.

use super::*;

/// The reference surface and the feet on it: the B-spline fit, or the
/// nominal (aligned if asked).
pub(super) fn reference_surface(
    scan: &Scan,
    settings: &ProcessSettings,
) -> Result<(Fit, Option<NominalOutcome>, Option<Scan>), ProcessError> {
    match &settings.reference {
        Reference::Fit => fit_reference(scan, &resolved_fit(scan, settings))
            .map(|fit| (fit, None, None))
            .map_err(ProcessError::Fit),
        Reference::Nominal(n) => nominal_reference(scan, n).map(|(f, o)| (f, Some(o), None)),
        Reference::Cad(c) => cad_reference(scan, c).map(|(f, o, kept)| (f, Some(o), Some(kept))),
    }
}

/// The feet of the measured nodes on the CAD face (the nearest, unless
/// one is named), with the rigid alignment if asked, as a [`Fit`] without
/// a spline; the scan without the nodes off the face.
pub(super) fn cad_reference(
    scan: &Scan,
    c: &CadReference,
) -> Result<(Fit, NominalOutcome, Scan), ProcessError> {
    let t0 = Instant::now();
    let points: Vec<[f64; 3]> = scan.iter_measured().map(|(_, _, p)| p).collect();
    let choice = choose_face(&c.model, c.face, &points).map_err(ProcessError::Cad)?;
    let face = choice.face;
    if !(choice.median_distance_mm <= MAX_MEDIAN_DISTANCE_MM) {
        return Err(ProcessError::Cad(CadError::new(format!(
            "the scan lies a median {:.4} mm from face {} of the CAD model ({}{}), more than the \
             {MAX_MEDIAN_DISTANCE_MM} mm a CAD reference allows: the wrong face or file, or the \
             scan is not in the CAD model's coordinates",
            choice.median_distance_mm,
            face.number,
            face.surface_name(),
            match choice.chosen {
                Chosen::Nearest => ", the nearest",
                Chosen::Given => "",
            }
        ))));
    }
    let rigid = c.align == Align::Rigid;
    let on_face = cad_feet(scan, face, rigid).map_err(ProcessError::Cad)?;
    let mut kept_scan = Scan::new(scan.nu, scan.nv);
    let mut feet = Vec::with_capacity(points.len());
    let surface_parameters = matches!(face.geometry, crate::cad::Geometry::Surface(_));
    let scale = |k: usize, n: usize| k as f64 / (n.max(2) - 1) as f64;
    for (k, (i, j, p)) in scan.iter_measured().enumerate() {
        if !on_face.kept(k) {
            continue;
        }
        kept_scan.set(i, j, p);
        let f = on_face.feet[k];
        let (u, v) = match surface_parameters {
            true => (f.u, f.v),
            false => (scale(i, scan.nu), scale(j, scan.nv)),
        };
        feet.push(FootPoint {
            u,
            v,
            point: f.point,
            normal: f.normal,
            residual: f.residual,
        });
    }
    let left_out = points.len() - feet.len();
    if kept_scan.measured() < 3 {
        return Err(ProcessError::Cad(CadError::new(format!(
            "only {} of the {} measured points lie on face {} (within one lattice spacing, {:.4} \
             mm, of its edges): the scan is not on that face",
            kept_scan.measured(),
            points.len(),
            face.number,
            on_face.spacing_mm
        ))));
    }
    let deviation = deviation(&feet);
    let alignment = on_face.alignment;
    let fit = Fit {
        kind: SurfaceKind::Nominal,
        surface: None,
        rms_history: alignment
            .as_ref()
            .map_or(vec![deviation.rms_mm], |a| a.rms_history.clone()),
        rms: deviation.rms_mm,
        max_abs: deviation.max_mm.abs().max(deviation.min_mm.abs()),
        iterations: alignment.as_ref().map_or(0, |a| a.iterations),
        converged: on_face.converged && alignment.as_ref().is_none_or(|a| a.converged),
        feet,
        lsq_ms: 0.0,
        projection_ms: ms(t0),
        normal_equations: None,
    };
    let (format, unit) = match &c.model.format {
        crate::cad::CadFormat::Step { unit, .. } => ("step", unit.clone()),
        crate::cad::CadFormat::Stl { .. } => ("stl", "mm".to_string()),
    };
    let outcome = NominalOutcome {
        file: c.file.clone(),
        normals: NormalSource::File,
        alignment,
        cad: Some(CadOutcome {
            face: face.number,
            chosen: choice.chosen,
            face_id: face.id,
            face_line: face.line,
            surface: face.surface_name(),
            format,
            unit,
            faces: c.model.face_count(),
            median_distance_mm: choice.median_distance_mm,
            spacing_mm: on_face.spacing_mm,
            left_out,
            rounds: on_face.rounds,
            deviation,
        }),
    };
    Ok((fit, outcome, kept_scan))
}

pub(super) fn deviation(feet: &[FootPoint]) -> Deviation {
    let n = feet.len().max(1) as f64;
    let r = || feet.iter().map(|f| f.residual);
    Deviation {
        mean_mm: r().sum::<f64>() / n,
        rms_mm: (r().map(|x| x * x).sum::<f64>() / n).sqrt(),
        min_mm: r().fold(f64::INFINITY, f64::min),
        max_mm: r().fold(f64::NEG_INFINITY, f64::max),
    }
}

/// The nominal's feet of the measured nodes, with the rigid alignment if
/// asked, as a [`Fit`] without a spline (its iterations and RMS history are
/// the alignment's).
pub(super) fn nominal_reference(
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
        cad: None,
    };
    Ok((fit, outcome))
}

/// The fit settings with `ControlPoints::Auto` replaced by the degree and
/// counts the waviness band's top λf calls for (`surface::auto`).
pub(super) fn resolved_fit(scan: &Scan, settings: &ProcessSettings) -> FitSettings {
    let fit = &settings.fit;
    let longest = settings.filter.waviness_max();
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

/// What [`fit_transmission`] found: the removed fractions per cut-off,
/// the warnings with the index of the filter each belongs to, and the
/// longest wavelength the reference keeps to 97 % when that is short of
/// λf.
pub(super) struct Transmission {
    pub(super) per_cutoff: Vec<CutoffTransmission>,
    pub(super) warnings: Vec<(usize, Warning)>,
    pub(super) kept_mm: Option<f64>,
}

/// The fit's transmission at every cut-off (λc, 2 λc, 4 λc and λf), over
/// the nodes each evaluates (all measured nodes where it evaluates none);
/// the warning of [`TRANSMISSION_WARNING`] for the longest cut-off, and
/// that of [`WAVINESS_KEPT_WARNING`] when the reference takes more than
/// 3 % of λf, naming the longest wavelength it keeps to 97 %
/// ([`kept_wavelength`]). A failure to compute it (the fit's own normal
/// equations were solvable, so this does not happen in practice) is a
/// warning, not a lost result.
pub(super) fn fit_transmission(
    scan: &Scan,
    fit: &Fit,
    nominal: Option<&NominalOutcome>,
    points: &[[f64; 3]],
    filter: &FilterSettings,
    regions: &[Vec<bool>],
    explicit: bool,
) -> Transmission {
    let cutoffs = &filter.cutoffs_mm;
    let mut out = Transmission {
        per_cutoff: Vec::new(),
        warnings: Vec::new(),
        kept_mm: None,
    };
    let longest = super::evaluation::longest_index(cutoffs);
    let (Some(longest), Some(waviness_max)) = (longest, filter.waviness_max()) else {
        return out;
    };
    let everywhere = vec![true; fit.feet.len()];
    let nodes_of = |region: &'_ [bool]| -> bool { region.contains(&true) };
    let probes: Vec<Probe> = cutoffs
        .iter()
        .zip(regions)
        .flat_map(|(&cutoff, region)| {
            let nodes = match nodes_of(region) {
                true => &region[..],
                false => &everywhere[..],
            };
            TRANSMISSION_MULTIPLES
                .iter()
                .map(move |m| m * cutoff)
                .chain([waviness_max])
                .map(move |wavelength_mm| Probe {
                    wavelength_mm,
                    nodes,
                })
        })
        .collect();
    let spline = match nominal {
        None => match SplineProbes::new(scan, fit) {
            Ok(s) => Some(s),
            Err(e) => {
                let warning = Warning::new(
                    WarningKind::TransmissionUnknown,
                    cutoffs.last().copied(),
                    format!("the fit's transmission could not be computed: {e}"),
                );
                out.warnings.push((cutoffs.len() - 1, warning));
                return out;
            }
        },
        Some(_) => None,
    };
    let removed_of = |probes: &[Probe]| match (&spline, nominal.and_then(|n| n.alignment.as_ref()))
    {
        (Some(s), _) => s.removed(probes),
        (None, None) => none_removed(probes),
        (None, Some(a)) => rigid_removed(scan, points, &fit.feet, a, probes),
    };
    let removed = removed_of(&probes);
    let per_cutoff = TRANSMISSION_MULTIPLES.len() + 1;
    out.per_cutoff = cutoffs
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
    let at_longest = &out.per_cutoff[longest].removed;
    if let Some(w) = transmission_warning(&at_longest[0], hint) {
        out.warnings.push((longest, w));
    }
    let at_top = worst(&at_longest[per_cutoff - 1]);
    if at_top.is_some_and(|r| r > WAVINESS_KEPT_WARNING) {
        let region = match nodes_of(&regions[longest]) {
            true => &regions[longest][..],
            false => &everywhere[..],
        };
        let kept = kept_wavelength(waviness_max, at_top, region, removed_of);
        out.kept_mm = Some(kept);
        let why = kept_hint(nominal.is_some(), explicit);
        out.warnings.push((
            longest,
            Warning::new(
                WarningKind::WavinessBandNotKept,
                Some(cutoffs[longest]),
                format!(
                "the reference surface removes {:.1} % of a sinusoid of λf = {waviness_max} mm, the \
                 top of the waviness band: it keeps 97 % only up to {} mm, so the waviness \
                 parameters are low for wavelengths between that and λf ({why}); a shorter \
                 waviness_max_mm narrows the band to what the reference keeps",
                at_top.unwrap_or(0.0) * 100.0,
                    super::checks::four_digits(kept),
                ),
            ),
        ));
    }
    out
}

/// Why the reference takes part of λf, and what removes the limit.
fn kept_hint(nominal: bool, explicit: bool) -> &'static str {
    match (nominal, explicit) {
        (true, _) => "the patch is too small for the rigid alignment to leave λf alone",
        (false, true) => {
            "the explicit control points follow it: control_points = \"auto\" keeps λf where \
             the patch allows, a CAD reference (--cad, [reference] surface = \"cad\") everywhere"
        }
        (false, false) => {
            "the patch is too small for the form and λf together, and the form the fit leaves \
             can raise them as well; a CAD reference (--cad, [reference] surface = \"cad\") \
             removes the limit"
        }
    }
}

/// The larger of the removed fractions along u and v.
fn worst(r: &Removed) -> Option<f64> {
    [r.u, r.v].into_iter().flatten().reduce(f64::max)
}

/// Ratio of the wavelength ladder [`kept_wavelength`] walks down from λf.
const KEPT_LADDER_RATIO: f64 = 0.9;
/// Rungs of that ladder: down to 0.9⁴⁰ ≈ 1.5 % of λf.
const KEPT_LADDER_RUNGS: usize = 40;
/// Rungs probed in one solve: the ladder stops after the stretch holding
/// the first rung that passes. Each rung costs a pass of sines and sums
/// over every node, so a short stretch wastes fewer rungs below the
/// answer; eight keep the passes few as well.
const KEPT_LADDER_STRETCH: usize = 8;

/// The longest wavelength below λf whose sinusoid the reference removes at
/// most [`WAVINESS_KEPT_WARNING`] of (in both directions, over `region`):
/// a ladder of wavelengths λf·0.9ᵏ probed eight at a time (the first,
/// λf itself, is `at_top`, already measured), the first rung
/// that passes and the one above it interpolated linearly in the removed
/// fraction. The removal falls with the wavelength on every reference
/// freeformd fits, so the first passing rung is the answer to 10 %, the
/// interpolation to about 1 %.
fn kept_wavelength(
    waviness_max: f64,
    at_top: Option<f64>,
    region: &[bool],
    removed_of: impl Fn(&[Probe]) -> Vec<Removed>,
) -> f64 {
    let rung = |k: usize| waviness_max * KEPT_LADDER_RATIO.powi(k as i32);
    // Down the ladder a stretch at a time, stopping at the stretch with the
    // first passing rung: the whole ladder's answer (the removal need not
    // fall monotonically: a spline keeps some wavelengths near its knot
    // spacing worse than longer ones), at the cost of the rungs above it.
    let mut fractions: Vec<f64> = Vec::with_capacity(KEPT_LADDER_RUNGS + 1);
    fractions.extend(at_top);
    while fractions.len() <= KEPT_LADDER_RUNGS
        && !fractions.iter().any(|&r| r <= WAVINESS_KEPT_WARNING)
    {
        let from = fractions.len();
        let to = (from + KEPT_LADDER_STRETCH).min(KEPT_LADDER_RUNGS + 1);
        let probes: Vec<Probe> = (from..to)
            .map(|k| Probe {
                wavelength_mm: rung(k),
                nodes: region,
            })
            .collect();
        let removed = removed_of(&probes);
        fractions.extend(removed.iter().map(|r| worst(r).unwrap_or(0.0)));
    }
    let Some(k) = fractions.iter().position(|&r| r <= WAVINESS_KEPT_WARNING) else {
        return rung(KEPT_LADDER_RUNGS);
    };
    if k == 0 {
        return waviness_max;
    }
    let (above, below) = (fractions[k - 1], fractions[k]);
    let (l_above, l_below) = (rung(k - 1), rung(k));
    let s = ((WAVINESS_KEPT_WARNING - below) / (above - below)).clamp(0.0, 1.0);
    l_below + s * (l_above - l_below)
}

/// The warning when the fit removes more than [`TRANSMISSION_WARNING`] of a
/// sinusoid of the longest cut-off along u or v.
pub(super) fn transmission_warning(at_cutoff: &Removed, hint: &str) -> Option<Warning> {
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The whole ladder as one pass walks it: the first rung removing at
    /// most 3 %, interpolated with the one above.
    fn whole_ladder(waviness_max: f64, removed: impl Fn(f64) -> f64) -> f64 {
        let rung = |k: usize| waviness_max * KEPT_LADDER_RATIO.powi(k as i32);
        let fractions: Vec<f64> = (0..=KEPT_LADDER_RUNGS).map(|k| removed(rung(k))).collect();
        let Some(k) = fractions.iter().position(|&r| r <= WAVINESS_KEPT_WARNING) else {
            return rung(KEPT_LADDER_RUNGS);
        };
        if k == 0 {
            return waviness_max;
        }
        let s = ((WAVINESS_KEPT_WARNING - fractions[k]) / (fractions[k - 1] - fractions[k]))
            .clamp(0.0, 1.0);
        rung(k) + s * (rung(k - 1) - rung(k))
    }

    #[test]
    fn the_ladder_in_stretches_finds_what_the_whole_ladder_finds() {
        let region = [true];
        // Removal rising with the wavelength past λ0, as a fit's does, with
        // a bump near the knot spacing below it (not monotone: a spline
        // keeps some short wavelengths worse than longer ones).
        for lambda0 in [0.2, 1.0, 3.3, 7.9, 11.0, 40.0] {
            let removed = |l: f64| {
                let bump = 0.2 * (-((l - 0.3 * lambda0) / (0.05 * lambda0)).powi(2)).exp();
                1.0 - (-(l / lambda0).powi(4)).exp() + bump
            };
            let probe = |probes: &[Probe]| {
                probes
                    .iter()
                    .map(|p| Removed {
                        wavelength_mm: p.wavelength_mm,
                        u: Some(removed(p.wavelength_mm)),
                        v: Some(0.5 * removed(p.wavelength_mm)),
                    })
                    .collect()
            };
            let whole = whole_ladder(12.5, removed);
            let stretches = kept_wavelength(12.5, None, &region, probe);
            assert_eq!(stretches, whole, "λ0 = {lambda0} mm");
            let top = Some(removed(12.5));
            assert_eq!(
                kept_wavelength(12.5, top, &region, probe),
                whole,
                "λ0 = {lambda0} mm"
            );
        }
    }
}
