//! `points.csv` and the summary a person reads at a terminal.
//!
//! Numbers are written with Rust's shortest round-trip formatting, so every
//! f64 in a file parses back to the same bits.

use super::record::{
    AlignmentRecord, ControlPointsRule, ReferenceRecord, ResultRecord, SurfaceRecord,
};
use crate::areal::Unit;
use crate::pipeline::Processed;
use crate::verdict::CheckKey;
use std::fmt::Write as _;

/// Column label of a cut-off: the shortest decimal that round-trips
/// (`0.8` → `0.8`, `8.0` → `8`).
pub(crate) fn cutoff_label(c: f64) -> String {
    format!("{c}")
}

/// ` (band 0.8–4 mm)` for a waviness band `[λc, λf]`; empty for a result
/// written before the band existed.
pub(crate) fn band_label(band: Option<[f64; 2]>) -> String {
    match band {
        Some([lc, lf]) => format!(" (band {}–{} mm)", cutoff_label(lc), cutoff_label(lf)),
        None => String::new(),
    }
}

/// `points.csv` into `out`: one row per measured node in `(i, j)` order,
/// the header and then windows of rows, each formatted in parallel chunks
/// and written before the next is made: at 10⁶ nodes the file is 300 MB,
/// of which only a window (about 40 MB) is ever held.
pub(crate) fn write_points_csv(
    p: &Processed,
    out: &mut impl std::io::Write,
) -> std::io::Result<()> {
    use rayon::prelude::*;
    let mut header = String::from("i,j,x,y,z,u,v,foot_x,foot_y,foot_z,residual,interior");
    for f in &p.filters {
        let l = cutoff_label(f.cutoff_mm);
        let _ = write!(header, ",smooth_{l},rough_{l}");
    }
    header.push('\n');
    out.write_all(header.as_bytes())?;
    const CHUNK: usize = 8192;
    const WINDOW: usize = 16 * CHUNK;
    let nodes: Vec<usize> = (0..p.nodes.len()).collect();
    for window in nodes.chunks(WINDOW) {
        let chunks: Vec<String> = window.par_chunks(CHUNK).map(|ks| rows(p, ks)).collect();
        for chunk in chunks {
            out.write_all(chunk.as_bytes())?;
        }
    }
    Ok(())
}

/// The rows of nodes `ks` of points.csv.
fn rows(p: &Processed, ks: &[usize]) -> String {
    let mut out = String::with_capacity(ks.len() * (220 + 50 * p.filters.len()));
    let mut buf = ryu::Buffer::new();
    let mut int = itoa::Buffer::new();
    let mut num = |out: &mut String, x: f64| {
        out.push(',');
        if x.is_finite() {
            out.push_str(buf.format_finite(x));
        }
    };
    for &k in ks {
        let (i, j) = p.nodes[k];
        let pt = p.points[k];
        let foot = &p.fit.feet[k];
        out.push_str(int.format(i));
        out.push(',');
        out.push_str(int.format(j));
        for x in [
            pt[0],
            pt[1],
            pt[2],
            foot.u,
            foot.v,
            foot.point[0],
            foot.point[1],
            foot.point[2],
            foot.residual,
        ] {
            num(&mut out, x);
        }
        out.push_str(if p.interior[k] { ",1" } else { ",0" });
        for f in &p.filters {
            match (f.smooth[k], p.rough_at(f, k)) {
                (Some(s), Some(r)) => {
                    num(&mut out, s);
                    num(&mut out, r);
                }
                _ => out.push_str(",,"),
            }
        }
        out.push('\n');
    }
    out
}

/// The reference surface in a few words: the spline's size and degree, the
/// least-squares plane, or the nominal file and its alignment.
fn reference_line(r: &ResultRecord) -> String {
    let fit = &r.fit;
    if let Some(n) = &r.reference {
        let align = match n.alignment() {
            AlignmentRecord::None => "not aligned".to_string(),
            AlignmentRecord::Rigid(a) => format!(
                "rigidly aligned by {:.4} mm, {:.4}°",
                norm3(a.translation_mm),
                a.rotation_deg
            ),
        };
        return match n {
            ReferenceRecord::Nominal(n) => format!("nominal {} ({align})", n.nominal_file),
            ReferenceRecord::Cad(c) => format!(
                "cad {} face {}{} {} ({align})",
                c.file,
                c.face,
                match c.face_chosen.as_str() {
                    "nearest" => " (nearest)",
                    _ => "",
                },
                c.surface
            ),
        };
    }
    let [cu, cv] = fit.control_points.unwrap_or_default();
    let [du, dv] = fit.degree.unwrap_or_default();
    let auto = match fit.control_points_rule {
        Some(ControlPointsRule::Auto) => " (auto)",
        _ => "",
    };
    match fit.surface {
        SurfaceRecord::Plane => format!("fit least-squares plane{auto}"),
        _ => format!("fit {cu}x{cv}{auto} degree ({du}, {dv})"),
    }
}

fn norm3(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// A few lines for a person at a terminal.
pub fn summary(r: &ResultRecord) -> String {
    let mut s = String::new();
    let fit = &r.fit;
    let verdict = &r.verdict;
    let _ = writeln!(
        s,
        "{} points ({} interior), {}: RMS {:.3} µm, max |r| {:.3} µm, {} {}{}",
        r.points,
        r.interior_points,
        reference_line(r),
        fit.rms * 1e3,
        fit.max_abs * 1e3,
        fit.iterations,
        match r.reference {
            None => "correction passes",
            Some(_) => "alignment steps",
        },
        if fit.converged {
            ""
        } else {
            " (not converged)"
        }
    );
    for f in &r.filters {
        match (&f.roughness, &f.waviness) {
            (Some(rough), Some(wavy)) => {
                let _ = writeln!(
                    s,
                    "λc {} mm (t = {:.6} mm², {} pts): roughness Sa {:.3} Sq {:.3} Sz {:.3} µm; waviness{} Sq {:.3} µm{}",
                    cutoff_label(f.cutoff_mm),
                    f.time,
                    f.evaluated_points,
                    rough.Sa * 1e3,
                    rough.Sq * 1e3,
                    rough.Sz * 1e3,
                    band_label(f.waviness_band_mm),
                    wavy.Sq * 1e3,
                    match &f.remainder {
                        Some(r) => format!("; above {} mm Sq {:.3} µm", cutoff_label(r.above_mm), r.Sq * 1e3),
                        None => String::new(),
                    }
                );
            }
            _ => {
                let _ = writeln!(
                    s,
                    "λc {} mm: not evaluated (no node beyond the margin)",
                    cutoff_label(f.cutoff_mm)
                );
            }
        }
        for w in &f.warnings {
            let _ = writeln!(s, "  warning: {w}");
        }
    }
    // The verdict's warnings of the whole result (the fit's); those of a
    // cut-off are under its line above.
    for w in verdict.warnings.iter().filter(|w| w.cutoff_mm.is_none()) {
        let _ = writeln!(s, "warning: {}", w.message);
    }
    let status = verdict.status.as_str();
    match (&verdict.reason, verdict.violated.is_empty()) {
        (Some(why), _) => {
            let _ = writeln!(s, "verdict: {status} ({why})");
        }
        (None, true) => {
            let _ = writeln!(
                s,
                "verdict: {status} ({} limits checked)",
                verdict.checks.len()
            );
        }
        (None, false) => {
            let _ = writeln!(s, "verdict: {status}");
            let cutoffs: Vec<f64> = r.filters.iter().map(|f| f.cutoff_mm).collect();
            for c in &verdict.violated {
                let unit =
                    CheckKey::named(&c.name, &cutoffs).map_or(Unit::Millimetre, CheckKey::unit);
                let _ = writeln!(
                    s,
                    "  {}: {} > limit {}",
                    c.name,
                    unit.format(c.measured),
                    unit.format(c.limit)
                );
            }
        }
    }
    s
}
