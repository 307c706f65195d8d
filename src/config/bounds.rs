//! Every number of the configuration has a range, in one table
//! ([`BOUNDS`]), checked on the parsed TOML before the typed tables are
//! read: `check-config`, `run`, `status`, `replay`, `process --config` and
//! every SIGHUP reload read a file through [`super::Config::parse`], so they
//! refuse the same values at the same `file:line: key table.key`.
//!
//! Why a table and not a check per field: a value that passes the types
//! but not the code that uses it (`stall_timeout_s = 1e20` made a
//! `Duration` conversion panic in `run`) is refused by one rule, and
//! `tests/config_bounds.rs` walks every numeric key of
//! `config/reference.toml` against it, so a new key without a range fails
//! a test. The table's finer rules (a cut-off with limits in `[filter]`,
//! `backoff_min_ms <= backoff_max_ms`) stay with their tables.
//!
//! Every range is finite at both ends, so no value a range admits can
//! overflow a `Duration`, a `u32` or a product with another key's bound.

use super::error::Locator;
use super::ConfigError;

/// The values a key takes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Range {
    /// A whole number `min..=max`.
    Whole { min: i64, max: i64 },
    /// A finite number in `min..=max`; `above_min`: `min` itself excluded.
    Real { min: f64, max: f64, above_min: bool },
}

/// The range of one key in the tables that take it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bound {
    /// The tables (`tolerance.filter` for an array of tables) holding it.
    pub tables: &'static [&'static str],
    /// The key; `a.b` a key of an inline table `a`, `a.*` any key of it.
    pub key: &'static str,
    pub range: Range,
    /// The unit the message names (`ms`, `s`, `mm`, `%`), or "".
    pub unit: &'static str,
}

const fn whole(
    tables: &'static [&'static str],
    key: &'static str,
    min: i64,
    max: i64,
    unit: &'static str,
) -> Bound {
    Bound {
        tables,
        key,
        range: Range::Whole { min, max },
        unit,
    }
}

const fn real(
    tables: &'static [&'static str],
    key: &'static str,
    min: f64,
    max: f64,
    unit: &'static str,
) -> Bound {
    Bound {
        tables,
        key,
        range: Range::Real {
            min,
            max,
            above_min: false,
        },
        unit,
    }
}

/// `real` with `min` itself excluded: a positive quantity.
const fn positive(
    tables: &'static [&'static str],
    key: &'static str,
    max: f64,
    unit: &'static str,
) -> Bound {
    Bound {
        tables,
        key,
        range: Range::Real {
            min: 0.0,
            max,
            above_min: true,
        },
        unit,
    }
}

/// An hour in milliseconds: the longest wait any `_ms` key asks for.
const HOUR_MS: i64 = 3_600_000;
/// The largest length in mm (10 m): no CMM measures farther.
const MAX_MM: f64 = 10_000.0;
/// The most nodes along one lattice direction (`[scan] max_points`' cap).
const MAX_NODES: i64 = super::service::MAX_POINTS_LIMIT as i64;

const LINE: &[&str] = &["instrument", "serial", "modbus"];
const TIMEOUT: &[&str] = &["instrument", "tcp", "modbus", "ipp"];
const MODBUS: &[&str] = &["instrument", "modbus"];
const XYZ: &[&str] = &["instrument", "xyz"];

/// Every numeric key of every table (docs/limits.md, "Configuration
/// numbers", lists them).
pub const BOUNDS: &[Bound] = &[
    // The transports (and their deprecated flat keys in [instrument]).
    whole(LINE, "baud", 50, 4_000_000, "baud"),
    whole(TIMEOUT, "timeout_ms", 1, HOUR_MS, "ms"),
    whole(MODBUS, "poll_interval_ms", 1, HOUR_MS, "ms"),
    whole(MODBUS, "unit_id", 0, 255, ""),
    whole(MODBUS, "stop_bits", 1, 2, ""),
    positive(XYZ, "scale", 1e6, "mm per unit"),
    whole(XYZ, "skip_header", 0, 1_000_000, "lines"),
    whole(
        &["instrument", "xyz", "folder"],
        "lattice",
        1,
        MAX_NODES,
        "nodes",
    ),
    whole(XYZ, "idle_gap_ms", 1, HOUR_MS, "ms"),
    positive(&["ipp"], "clearance_mm", 1_000.0, "mm"),
    positive(&["ipp"], "approach_mm", 1_000.0, "mm"),
    positive(&["ipp"], "search_mm", 1_000.0, "mm"),
    real(&["ipp"], "retract_mm", -1_000.0, 1_000.0, "mm"),
    real(&["ipp"], "part_csy", -1e6, 1e6, "mm or degrees"),
    whole(&["ipp"], "retries", 0, 1_000, "tries"),
    whole(&["folder"], "settle_ms", 100, HOUR_MS, "ms"),
    whole(&["folder"], "rescan_ms", 100, HOUR_MS, "ms"),
    // The service.
    positive(&["scan"], "stall_timeout_s", 604_800.0, "s"),
    whole(&["scan"], "max_points", 1, MAX_NODES, "points"),
    positive(&["scan"], "min_coverage", 1.0, ""),
    whole(&["state"], "sync_points", 1, 1_000_000, "points"),
    whole(&["state"], "sync_ms", 0, 60_000, "ms"),
    whole(&["state"], "max_pending", 1, 10_000, "grids"),
    positive(&["retention"], "keep_days", 36_525.0, "days"),
    whole(&["retention"], "max_bytes", 1, i64::MAX, "bytes"),
    whole(&["simulated"], "lattice", 1, MAX_NODES, "nodes"),
    positive(&["simulated"], "spacing_mm", MAX_MM, "mm"),
    positive(&["simulated"], "rate", 1e7, "points per second"),
    whole(&["simulated"], "scans", 0, i64::MAX, "scans"),
    whole(&["simulated"], "idle_ms", 0, 86_400_000, "ms"),
    real(&["simulated"], "sq_mm", 0.0, 1_000.0, "mm"),
    positive(&["simulated"], "correlation_mm", MAX_MM, "mm"),
    positive(&["simulated"], "waviness.wavelength_mm", MAX_MM, "mm"),
    real(&["simulated"], "waviness.amplitude_mm", 0.0, 1_000.0, "mm"),
    whole(&["simulated"], "seed", 0, i64::MAX, ""),
    // Processing.
    whole(&["fit"], "degree", 1, 7, ""),
    whole(&["fit"], "control_points", 2, MAX_NODES, "control points"),
    whole(&["fit"], "max_corrections", 0, 1_000, "passes"),
    real(&["fit"], "correction_tolerance", 0.0, 1.0, ""),
    whole(&["reference"], "face", 1, 10_000_000, ""),
    positive(&["filter"], "cutoffs_mm", MAX_MM, "mm"),
    whole(&["filter"], "steps", 0, 1_000_000, "steps"),
    Bound {
        tables: &["filter"],
        key: "tolerance",
        range: Range::Real {
            min: 0.0,
            max: 0.5,
            above_min: true,
        },
        unit: "",
    },
    real(&["filter"], "margin_cutoffs", 0.0, 100.0, "cut-offs"),
    positive(&["filter"], "s_filter_mm", MAX_MM, "mm"),
    real(&["parameters"], "smr_heights_mm", -MAX_MM, MAX_MM, "mm"),
    real(&["parameters"], "smc_ratios_percent", 0.0, 100.0, "%"),
    real(&["parameters"], "sxp_percent", 0.0, 100.0, "%"),
    real(&["parameters"], "volume_percent", 0.0, 100.0, "%"),
    positive(&["tolerance"], "form_max_abs_mm", MAX_MM, "mm"),
    positive(&["tolerance"], "fit_rms_max_mm", MAX_MM, "mm"),
    positive(&["tolerance"], "min_coverage", 1.0, ""),
    positive(&["tolerance.filter"], "cutoff_mm", MAX_MM, "mm"),
    positive(
        &["tolerance.filter"],
        "roughness.*",
        1e6,
        "mm, % or mm3/mm2",
    ),
    positive(&["tolerance.filter"], "waviness.*", 1e6, "mm, % or mm3/mm2"),
    // Sinks and the web server.
    whole(&["plc"], "max_connections", 1, 256, "connections"),
    whole(&["plc"], "idle_timeout_s", 1, 86_400, "s"),
    whole(&["mqtt"], "port", 1, 65_535, ""),
    whole(&["mqtt"], "keep_alive_s", 1, 65_535, "s"),
    whole(&["mqtt"], "backoff_min_ms", 1, HOUR_MS, "ms"),
    whole(&["mqtt"], "backoff_max_ms", 1, HOUR_MS, "ms"),
    whole(&["mqtt"], "ack_timeout_ms", 1, HOUR_MS, "ms"),
    whole(&["mqtt"], "progress_interval_ms", 1, HOUR_MS, "ms"),
    whole(&["http"], "trend_parts", 1, 10_000, "parts"),
    whole(&["http"], "max_connections", 1, 4_096, "connections"),
    whole(&["http"], "header_timeout_ms", 100, 600_000, "ms"),
    whole(&["http"], "idle_timeout_ms", 100, 600_000, "ms"),
    whole(&["http"], "max_body_bytes", 0, 1 << 20, "bytes"),
];

impl Bound {
    /// What the key takes, as the end of a sentence.
    pub fn describe(&self) -> String {
        let unit = if self.unit.is_empty() {
            String::new()
        } else {
            format!(" ({})", self.unit)
        };
        match self.range {
            Range::Whole { min, max } => format!("a whole number from {min} to {max}{unit}"),
            Range::Real {
                min,
                max,
                above_min: true,
            } => format!("a number above {min} and at most {max}{unit}"),
            Range::Real { min, max, .. } => format!("a number from {min} to {max}{unit}"),
        }
    }

    /// Why `v` is not in the range, if it is not; other types are the
    /// typed tables' to refuse.
    fn refuses(&self, v: &toml::Value) -> Option<String> {
        let shown = match (self.range, v) {
            (Range::Whole { min, max }, toml::Value::Integer(n)) => {
                (*n < min || *n > max).then(|| n.to_string())
            }
            (Range::Whole { .. }, toml::Value::Float(x)) => Some(format!("{x:?}")),
            (Range::Real { .. }, toml::Value::Integer(n)) => {
                self.refuses_real(*n as f64).then(|| n.to_string())
            }
            (Range::Real { .. }, toml::Value::Float(x)) => {
                self.refuses_real(*x).then(|| format!("{x:?}"))
            }
            _ => None,
        }?;
        Some(format!(
            "{shown} is out of range: it must be {}",
            self.describe()
        ))
    }

    fn refuses_real(&self, x: f64) -> bool {
        let Range::Real {
            min,
            max,
            above_min,
        } = self.range
        else {
            return false;
        };
        let low = if above_min { x > min } else { x >= min };
        !(low && x <= max)
    }
}

/// The first value of `doc` outside its key's range, located; `at` finds
/// the line (the key's, else its inline table's, else its table's).
pub(super) fn problem(doc: &toml::Table, at: &Locator) -> Option<ConfigError> {
    for b in BOUNDS {
        for table in b.tables {
            for t in tables_at(doc, table) {
                if let Some((key, message)) = key_problem(b, t) {
                    return Some(at.error(table, &key, message));
                }
            }
        }
    }
    None
}

/// The tables at a dotted path: one for `[a.b]`, each for `[[a.b]]`.
fn tables_at<'a>(doc: &'a toml::Table, path: &str) -> Vec<&'a toml::Table> {
    let mut here = vec![doc];
    for part in path.split('.') {
        here = here
            .into_iter()
            .filter_map(|t| t.get(part))
            .flat_map(|v| match v {
                toml::Value::Table(t) => vec![t],
                toml::Value::Array(a) => a.iter().filter_map(toml::Value::as_table).collect(),
                _ => Vec::new(),
            })
            .collect();
    }
    here
}

/// The key (as written) and message of the first refused value of `b` in
/// table `t`: a number, each number of an array, each key of `a.*`.
fn key_problem(b: &Bound, t: &toml::Table) -> Option<(String, String)> {
    let (head, leaf) = match b.key.split_once('.') {
        Some((head, leaf)) => (head, Some(leaf)),
        None => (b.key, None),
    };
    let value = t.get(head)?;
    let named: Vec<(String, &toml::Value)> = match (leaf, value) {
        (None, v) => vec![(head.to_string(), v)],
        (Some("*"), toml::Value::Table(inner)) => inner
            .iter()
            .map(|(k, v)| (format!("{head}.{k}"), v))
            .collect(),
        (Some(leaf), toml::Value::Table(inner)) => inner
            .get(leaf)
            .map(|v| vec![(format!("{head}.{leaf}"), v)])
            .unwrap_or_default(),
        _ => Vec::new(),
    };
    named.into_iter().find_map(|(key, v)| {
        let refused = match v {
            toml::Value::Array(items) => items.iter().find_map(|i| b.refuses(i)),
            v => b.refuses(v),
        };
        refused.map(|m| (key, m))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn first(text: &str) -> Option<ConfigError> {
        let doc: toml::Table = toml::from_str(text).unwrap();
        let at = Locator {
            text,
            origin: Path::new("c.toml"),
        };
        problem(&doc, &at)
    }

    #[test]
    fn a_value_beyond_its_range_is_named_at_its_line_and_key() {
        let e = first("[scan]\nmax_points = 10\n\nstall_timeout_s = 1e20\n").unwrap();
        assert_eq!(
            (e.line, e.key.as_deref()),
            (Some(4), Some("scan.stall_timeout_s"))
        );
        assert!(e.message.contains("1e20 is out of range"), "{}", e.message);
        assert!(first("[scan]\nstall_timeout_s = 30\n").is_none());
    }

    #[test]
    fn arrays_inline_tables_and_arrays_of_tables_are_walked() {
        let e = first("[fit]\ndegree = [3, 9]\n").unwrap();
        assert_eq!(e.key.as_deref(), Some("fit.degree"));
        let e =
            first("[simulated]\nwaviness = { wavelength_mm = nan, amplitude_mm = 1 }\n").unwrap();
        assert_eq!(
            (e.line, e.key.as_deref()),
            (Some(2), Some("simulated.waviness.wavelength_mm"))
        );
        let e = first(
            "[[tolerance.filter]]\ncutoff_mm = 0.8\n[[tolerance.filter]]\ncutoff_mm = 2.5\nroughness = { Sq_max_mm = -1 }\n",
        )
        .unwrap();
        assert_eq!(
            e.key.as_deref(),
            Some("tolerance.filter.roughness.Sq_max_mm")
        );
        assert!(first("[fit]\ncontrol_points = \"auto\"\n").is_none());
    }

    #[test]
    fn a_fraction_where_a_whole_number_belongs_is_refused() {
        let e = first("[mqtt]\nport = 1883.5\n").unwrap();
        assert!(e.message.contains("whole number from 1 to 65535"), "{e}");
        let e = first("[mqtt]\nport = 0\n").unwrap();
        assert_eq!(e.key.as_deref(), Some("mqtt.port"));
    }
}
