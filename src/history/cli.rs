//! `freeformd history` and `freeformd reindex`: the index read and rebuilt
//! from the command line, without a running daemon (SQLite's write-ahead
//! log lets both run beside one).

use super::stats::{capability, Capability};
use super::{Entry, History, SeriesKey};
use crate::areal::Unit;
use crate::config::Config;
use crate::verdict::CheckKey;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// What `freeformd history` was asked for.
#[derive(Clone, Debug)]
pub struct HistoryQuery {
    pub last: usize,
    /// Only the results of this part serial.
    pub part: Option<String>,
    /// A parameter's series and its statistics.
    pub series: Option<SeriesKey>,
}

/// The database and result directories of the instance `cfg` configures.
pub(crate) fn locations(cfg: &Config) -> (PathBuf, PathBuf) {
    let name = &cfg.instrument.name;
    (
        super::path(&cfg.state.dir.join(name)),
        cfg.output.dir.join(name),
    )
}

/// Opens the instance's history and brings it up to date with the result
/// directories (so it always agrees with the files).
pub(crate) fn open_current(cfg: &Config) -> Result<History, String> {
    let (db, results) = locations(cfg);
    if let Some(dir) = db.parent() {
        std::fs::create_dir_all(dir)
            .map_err(|e| format!("cannot create the state directory {}: {e}", dir.display()))?;
    }
    let mut h = History::open(&db)?;
    let done = h.catch_up(&results)?;
    for e in &done.unreadable {
        eprintln!("freeformd: warning: not in the history: {e}");
    }
    Ok(h)
}

fn load(config_path: &Path) -> Result<Config, ExitCode> {
    Config::load_daemon(config_path).map_err(|e| {
        eprintln!("freeformd: {e}");
        ExitCode::from(2)
    })
}

/// `freeformd history`: exit 0, 1 when the history cannot be read, 2 on
/// a bad configuration.
pub fn history(config_path: &Path, q: &HistoryQuery) -> ExitCode {
    let cfg = match load(config_path) {
        Ok(c) => c,
        Err(code) => return code,
    };
    match open_current(&cfg).and_then(|h| report(&h, &cfg, q)) {
        Ok(text) => {
            crate::out!("{text}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("freeformd: {e}");
            ExitCode::FAILURE
        }
    }
}

/// `freeformd reindex`: rebuilds the index from the result directories.
pub fn reindex(config_path: &Path) -> ExitCode {
    let cfg = match load(config_path) {
        Ok(c) => c,
        Err(code) => return code,
    };
    let (db, results) = locations(&cfg);
    let rebuilt = open_current(&cfg).and_then(|mut h| h.reindex(&results));
    match rebuilt {
        Ok(done) => {
            for e in &done.unreadable {
                eprintln!("freeformd: warning: not in the history: {e}");
            }
            crate::outln!(
                "{} results indexed from {} into {}",
                done.added,
                results.display(),
                db.display()
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("freeformd: {e}");
            ExitCode::FAILURE
        }
    }
}

/// The upper limit `[tolerance]` sets on a series, if any.
pub(crate) fn limit_of(cfg: &Config, s: SeriesKey) -> Option<f64> {
    cfg.tolerance.limit(CheckKey::Areal {
        component: s.component,
        parameter: s.parameter,
        cutoff_mm: s.cutoff_mm,
    })
}

/// The table of the last results and, for a series, its statistics.
pub fn report(h: &History, cfg: &Config, q: &HistoryQuery) -> Result<String, String> {
    let entries = match &q.part {
        Some(serial) => h.of_part(serial, q.last)?,
        None => h.last(q.last)?,
    };
    let mut out = String::new();
    let head = q.series.map(|s| {
        format!(
            "  {} {} {} mm{}",
            s.component.as_str(),
            s.parameter.as_str(),
            s.cutoff_mm,
            s.parameter.unit().heading()
        )
    });
    let _ = writeln!(
        out,
        "{:<10} {:>6}  {:<24} {:<13} {:>8} {:>12}{}  part",
        "key",
        "grid",
        "ended",
        "verdict",
        "coverage",
        format!("fit RMS{}", Unit::Millimetre.heading()),
        head.as_deref().unwrap_or("")
    );
    for e in &entries {
        out.push_str(&row(e, q.series));
    }
    let _ = writeln!(out, "{} of {} results", entries.len(), h.count()?);
    let retired = h.retired_count()?;
    if retired > 0 {
        let _ = writeln!(
            out,
            "{retired} retired: [retention] deleted their files; their values still count"
        );
    }
    if let Some(s) = q.series {
        let values: Vec<f64> = h.series(s, q.last)?.into_iter().map(|(_, v)| v).collect();
        out.push_str(&stats_text(s, capability(&values, limit_of(cfg, s))));
    }
    Ok(out)
}

fn row(e: &Entry, series: Option<SeriesKey>) -> String {
    let number = |unit: Unit, v: Option<f64>| unit.number(v.unwrap_or(f64::NAN));
    let value = series.map(|s| {
        let v = e.values.iter().find(|v| {
            v.component == s.component && v.parameter == s.parameter && v.cutoff_mm == s.cutoff_mm
        });
        format!("  {:>12}", number(s.parameter.unit(), v.map(|v| v.value)))
    });
    let part = e.part.as_ref().map_or("-".to_string(), |p| {
        format!("{} ({})", p.serial_str().unwrap_or("-"), p.source.as_str())
    });
    let retired = if e.retired {
        "  retired: files deleted"
    } else {
        ""
    };
    format!(
        "{:<10} {:>6}  {:<24} {:<13} {:>7.1}% {:>12}{}  {part}{retired}\n",
        e.key,
        e.grid_id,
        e.ended,
        e.verdict.as_str(),
        e.coverage * 100.0,
        number(Unit::Millimetre, e.fit_rms),
        value.unwrap_or_default()
    )
}

fn stats_text(s: SeriesKey, c: Option<Capability>) -> String {
    let name = format!(
        "{} {} at {} mm",
        s.component.as_str(),
        s.parameter.as_str(),
        s.cutoff_mm
    );
    let Some(c) = c else {
        return format!("{name}: no values\n");
    };
    let num = |v: Option<f64>, what: &str| v.map_or(format!("- ({what})"), |v| format!("{v:.3}"));
    let unit = s.parameter.unit();
    let mut out = format!(
        "{name}: n = {}, mean = {}, σ = {}\n",
        c.n,
        unit.format(c.mean),
        c.sigma
            .map_or("- (needs two values)".into(), |s| unit.format(s))
    );
    match c.usl {
        Some(usl) => {
            let _ = writeln!(
                out,
                "limits: LSL = 0 (natural), USL = {}; Cp = {}, Cpk = {}",
                unit.format(usl),
                num(c.cp, "σ is 0 or unknown"),
                num(c.cpk, "σ is 0 or unknown")
            );
        }
        None => out.push_str("no limit in [tolerance]: no Cp, Cpk\n"),
    }
    out
}
