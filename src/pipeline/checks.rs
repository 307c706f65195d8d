//! What is refused before any numerics run: filter settings, the
//! S-filter against the cut-offs, a scan too small for its cut-offs (with
//! its extent stated in four digits).

use super::*;

/// Refuses filter settings that cannot give a meaningful result: cut-offs
/// that are not positive lengths or are listed twice, a negative margin, a
/// degree or step count above its bound.
pub(super) fn check_filter_settings(filter: &FilterSettings) -> Result<(), ProcessError> {
    let cutoffs = &filter.cutoffs_mm;
    if let Some(c) = cutoffs.iter().find(|c| !(c.is_finite() && **c > 0.0)) {
        return Err(ProcessError::Settings(format!(
            "cut-off {c} mm is not a positive length"
        )));
    }
    if let Some(c) = (1..cutoffs.len()).find_map(|k| {
        let c = cutoffs[k];
        cutoffs[..k].contains(&c).then_some(c)
    }) {
        let list: Vec<String> = cutoffs.iter().map(|c| c.to_string()).collect();
        return Err(ProcessError::Settings(format!(
            "cut-off {c} mm is listed twice (cut-offs {} mm); each gives one filter",
            list.join(", ")
        )));
    }
    if !(filter.margin_cutoffs.is_finite() && filter.margin_cutoffs >= 0.0) {
        return Err(ProcessError::Settings(
            "margin must be a non-negative number".into(),
        ));
    }
    if let Some(message) = s_filter_problem(filter.s_filter_mm, cutoffs) {
        return Err(ProcessError::Settings(message));
    }
    if let Some(message) = waviness_max_problem(filter.waviness_max_mm, cutoffs) {
        return Err(ProcessError::Settings(message));
    }
    filter.scheme.check().map_err(ProcessError::Settings)
}

/// Why λs cannot nest inside the cut-offs, if it cannot: it must be a
/// positive length shorter than every cut-off (the S-L band is empty
/// otherwise).
pub fn s_filter_problem(s_filter_mm: Option<f64>, cutoffs_mm: &[f64]) -> Option<String> {
    let s = s_filter_mm?;
    if !(s.is_finite() && s > 0.0) {
        return Some(format!("the S-filter's λs {s} mm is not a positive length"));
    }
    let shortest = cutoffs_mm.iter().copied().reduce(f64::min)?;
    (s >= shortest).then(|| {
        format!(
            "the S-filter's λs {s} mm is not shorter than the cut-off {shortest} mm: the S-L band \
             between them would be empty"
        )
    })
}

/// Why λf cannot top the waviness band, if it cannot: it must be a
/// positive length longer than every cut-off (the band λc … λf is empty
/// otherwise).
pub fn waviness_max_problem(waviness_max_mm: Option<f64>, cutoffs_mm: &[f64]) -> Option<String> {
    let f = waviness_max_mm?;
    if !(f.is_finite() && f > 0.0) {
        return Some(format!(
            "the waviness band's top λf {f} mm is not a positive length"
        ));
    }
    let longest = cutoffs_mm.iter().copied().reduce(f64::max)?;
    (f <= longest).then(|| {
        format!(
            "the waviness band's top λf {f} mm is not longer than the cut-off {longest} mm: the \
             band λc … λf between them would be empty"
        )
    })
}

/// Refuses a scan with too few points, and cut-offs longer than the scan.
pub(super) fn check_scan(scan: &Scan, cutoffs_mm: &[f64]) -> Result<(), ProcessError> {
    if scan.measured() < 3 {
        return Err(ProcessError::Fit(FitError::RankDeficient(format!(
            "only {} point(s) measured; a surface needs many more",
            scan.measured()
        ))));
    }
    let longest = cutoffs_mm.iter().copied().fold(0.0, f64::max);
    if longest > 0.0 {
        let (extent, direction) = scan_extent(scan);
        if longest > extent {
            return Err(ProcessError::Settings(format!(
                "cut-off {longest} mm is longer than the scan: its longest lattice direction \
                 ({direction}) measures {} mm along the points",
                four_digits(extent)
            )));
        }
    }
    Ok(())
}

/// The scan's extent: the longest polyline through the measured points of
/// one lattice line (gaps bridged), over both lattice directions, and which
/// direction it is.
pub fn scan_extent(scan: &Scan) -> (f64, char) {
    let (along_i, along_j) = scan_extents(scan);
    if along_i >= along_j {
        (along_i, 'i')
    } else {
        (along_j, 'j')
    }
}

/// The longest polyline through the measured points of one lattice line
/// along i, and along j (gaps bridged).
pub(super) fn scan_extents(scan: &Scan) -> (f64, f64) {
    let line_length = |n: usize, get: &dyn Fn(usize) -> Option<[f64; 3]>| {
        let mut length = 0.0;
        let mut last: Option<[f64; 3]> = None;
        for k in 0..n {
            if let Some(p) = get(k) {
                if let Some(q) = last {
                    let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                    length += (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                }
                last = Some(p);
            }
        }
        length
    };
    let along_i = (0..scan.nv)
        .map(|j| line_length(scan.nu, &|i| scan.get(i, j)))
        .fold(0.0, f64::max);
    let along_j = (0..scan.nu)
        .map(|i| line_length(scan.nv, &|j| scan.get(i, j)))
        .fold(0.0, f64::max);
    (along_i, along_j)
}

/// `x` with four significant digits, trailing zeros dropped.
pub(super) fn four_digits(x: f64) -> String {
    if !(x > 0.0 && x.is_finite()) {
        return format!("{x}");
    }
    let decimals = (3 - x.log10().floor() as i64).clamp(0, 20) as usize;
    let s = format!("{x:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}
