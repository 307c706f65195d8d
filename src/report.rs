//! Result files: `result.json`, `points.csv`, and the human summary.
//!
//! Numbers are written with Rust's shortest round-trip formatting, so every
//! f64 in a file parses back to the same bits. Files are written atomically
//! (temporary file, fsync, rename, fsync of the directory): a reader never
//! sees half a result, and a crash leaves either the old or the new file.

use crate::config::Config;
use crate::pipeline::Processed;
use serde_json::{json, Value};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

/// Column label of a cut-off: the shortest decimal that round-trips
/// (`0.8` → `0.8`, `8.0` → `8`).
pub fn cutoff_label(c: f64) -> String {
    format!("{c}")
}

/// `points.csv`: one row per measured node in `(i, j)` order, as the header
/// and then chunks of rows formatted in parallel; the file is their
/// concatenation ([`write_atomic_parts`] writes them without joining: at
/// 10⁶ nodes that saves copying 300 MB).
pub fn points_csv(p: &Processed) -> Vec<String> {
    use rayon::prelude::*;
    let mut header = String::from("i,j,x,y,z,u,v,foot_x,foot_y,foot_z,residual,interior");
    for f in &p.filters {
        let l = cutoff_label(f.cutoff_mm);
        let _ = write!(header, ",smooth_{l},rough_{l}");
    }
    header.push('\n');
    const CHUNK: usize = 8192;
    let chunks: Vec<String> = (0..p.nodes.len())
        .collect::<Vec<_>>()
        .par_chunks(CHUNK)
        .map(|ks| {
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
                    match f.smooth[k] {
                        Some(s) => {
                            num(&mut out, s);
                            num(&mut out, foot.residual - s);
                        }
                        None => out.push_str(",,"),
                    }
                }
                out.push('\n');
            }
            out
        })
        .collect();
    let mut parts = Vec::with_capacity(chunks.len() + 1);
    parts.push(header);
    parts.extend(chunks);
    parts
}

/// Where the input came from, for the result's provenance.
#[derive(Clone, Debug)]
pub struct InputInfo {
    pub path: String,
    pub bytes: usize,
    pub sha256: String,
}

impl InputInfo {
    pub fn of(path: &Path, content: &[u8]) -> InputInfo {
        use sha2::{Digest, Sha256};
        let digest = Sha256::digest(content);
        let mut hex = String::with_capacity(64);
        for b in digest {
            let _ = write!(hex, "{b:02x}");
        }
        InputInfo {
            path: path.display().to_string(),
            bytes: content.len(),
            sha256: hex,
        }
    }
}

/// `result.json` as a JSON value. `read_ms`/`write_ms` are the I/O stages
/// measured by the caller (the write time is necessarily that of the
/// previous stage's estimate: the file cannot contain its own write time).
pub fn result_json(
    p: &Processed,
    cfg: &Config,
    input: &InputInfo,
    verdict: &crate::verdict::Verdict,
    read_ms: f64,
    total_ms: f64,
) -> Value {
    let settings = cfg.process_settings();
    let filters: Vec<Value> = p
        .filters
        .iter()
        .map(|f| {
            json!({
                "cutoff_mm": f.cutoff_mm,
                "time": f.time,
                "steps": f.steps,
                "scheme": f.scheme,
                "laplacian": settings.filter.laplacian.name(),
                "time_error_bound": f.time_error_bound,
                "pole_mm2": f.pole,
                "spectral_bound_per_mm2": f.spectral_bound,
                "margin_mm": f.margin_mm,
                "evaluated_points": f.evaluated_points,
                "roughness": f.roughness,
                "waviness": f.waviness,
                "warnings": f.warnings,
            })
        })
        .collect();
    let fit = &p.fit;
    let t = &p.timings;
    let mut warnings: Vec<String> = p.filters.iter().flat_map(|f| f.warnings.clone()).collect();
    if !fit.converged {
        warnings.push(format!(
            "parameter correction stopped after {} passes without reaching the tolerance",
            fit.iterations
        ));
    }
    if p.degenerate_triangles > 0 {
        warnings.push(format!(
            "{} triangles with (nearly) coincident foot points were left out of the operator",
            p.degenerate_triangles
        ));
    }
    let (nu, nv) = fit_lattice(p);
    json!({
        "software": { "name": "freeformd", "version": env!("CARGO_PKG_VERSION") },
        "input": { "path": input.path, "bytes": input.bytes, "sha256": input.sha256 },
        "points": p.nodes.len(),
        "lattice": [nu, nv],
        "interior_points": p.interior.iter().filter(|&&b| b).count(),
        "median_spacing_mm": p.median_spacing_mm,
        "fit": {
            "degree": [fit.surface.knots_u.degree(), fit.surface.knots_v.degree()],
            "control_points": [fit.surface.ncu(), fit.surface.ncv()],
            "rms": fit.rms,
            "max_abs": fit.max_abs,
            "iterations": fit.iterations,
            "converged": fit.converged,
            "rms_history": fit.rms_history,
            "knots_u": fit.surface.knots_u.knots(),
            "knots_v": fit.surface.knots_v.knots(),
        },
        "filters": filters,
        "factorizations": p.factorizations,
        "factor_nnz": p.factor_nnz,
        "timings_ms": {
            "read": read_ms,
            "fit": t.fit,
            "foot_points": t.foot_points,
            "mesh": t.mesh,
            "operators": t.operators,
            "factorisation": t.factorisation,
            "solves": t.solves,
            "polynomial": t.polynomial,
            "total": total_ms,
        },
        "verdict": verdict,
        "warnings": warnings,
        "config": cfg,
    })
}

fn fit_lattice(p: &Processed) -> (usize, usize) {
    let nu = p.nodes.iter().map(|n| n.0).max().map_or(0, |m| m + 1);
    let nv = p.nodes.iter().map(|n| n.1).max().map_or(0, |m| m + 1);
    (nu, nv)
}

/// A few lines for a person at a terminal.
pub fn summary(p: &Processed, verdict: &crate::verdict::Verdict) -> String {
    let mut s = String::new();
    let fit = &p.fit;
    let _ = writeln!(
        s,
        "{} points ({} interior), fit {}x{} degree ({}, {}): RMS {:.3} µm, max |r| {:.3} µm, {} correction passes{}",
        p.nodes.len(),
        p.interior.iter().filter(|&&b| b).count(),
        fit.surface.ncu(),
        fit.surface.ncv(),
        fit.surface.knots_u.degree(),
        fit.surface.knots_v.degree(),
        fit.rms * 1e3,
        fit.max_abs * 1e3,
        fit.iterations,
        if fit.converged { "" } else { " (not converged)" }
    );
    for f in &p.filters {
        match (f.roughness, f.waviness) {
            (Some(r), Some(w)) => {
                let _ = writeln!(
                    s,
                    "λc {} mm (t = {:.6} mm², {} pts): roughness Sa {:.3} Sq {:.3} Sz {:.3} µm; waviness Sq {:.3} µm",
                    cutoff_label(f.cutoff_mm),
                    f.time,
                    f.evaluated_points,
                    r.Sa * 1e3,
                    r.Sq * 1e3,
                    r.Sz * 1e3,
                    w.Sq * 1e3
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
    let status = verdict.status.as_str();
    match (&verdict.reason, verdict.violated.is_empty()) {
        (Some(r), _) => {
            let _ = writeln!(s, "verdict: {status} ({r})");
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
            for c in &verdict.violated {
                let _ = writeln!(
                    s,
                    "  {}: {:.4} µm > limit {:.4} µm",
                    c.name,
                    c.measured * 1e3,
                    c.limit * 1e3
                );
            }
        }
    }
    s
}

/// Writes `bytes` to `path` atomically and durably.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_parts(path, &[bytes])
}

/// Writes the concatenation of `parts` to `path` atomically and durably.
pub fn write_atomic_parts(path: &Path, parts: &[impl AsRef<[u8]>]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp)?;
        for part in parts {
            f.write_all(part.as_ref())?;
        }
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    std::fs::File::open(dir)?.sync_all()
}
