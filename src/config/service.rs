//! The service's own tables: `[scan]`, `[output]`, `[state]`,
//! `[simulated]`, `[plots]` and `[log]`.

use super::Problem;
use crate::sim::SurfaceName;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// DejaVu Sans as Debian's fonts-dejavu-core installs it.
pub const DEFAULT_FONT: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

/// `[scan]`: when a grid is complete, stalled or refused.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ScanConfig {
    /// No point for this long during a grid: stalled (journal kept).
    #[serde(default = "default_stall")]
    pub stall_timeout_s: f64,
    /// A GRID larger than this is refused.
    #[serde(default = "default_max_points")]
    pub max_points: usize,
    /// Fraction of nodes needed to process an incomplete grid.
    #[serde(default = "default_min_coverage")]
    pub min_coverage: f64,
}

fn default_stall() -> f64 {
    30.0
}
fn default_max_points() -> usize {
    1_000_000
}

/// The most points a grid may have whatever the configuration says.
pub const MAX_POINTS_LIMIT: usize = 16_000_000;

/// Memory the daemon needs per lattice point while processing, measured on
/// 60 000 to 1 000 000 point lattices (docs/benchmarks.md): about 1.25 GiB
/// per million points.
pub const BYTES_PER_POINT: u64 = 1_342;

/// The memory limit of this process's cgroup (`MemoryMax=` of the unit),
/// if there is one.
pub fn cgroup_memory_limit() -> Option<u64> {
    let cg = std::fs::read_to_string("/proc/self/cgroup").ok()?;
    let rel = cg.lines().find_map(|l| l.strip_prefix("0::"))?;
    let path = std::path::Path::new("/sys/fs/cgroup")
        .join(rel.trim_start_matches('/'))
        .join("memory.max");
    std::fs::read_to_string(path).ok()?.trim().parse().ok()
}
fn default_min_coverage() -> f64 {
    1.0
}

impl Default for ScanConfig {
    fn default() -> Self {
        ScanConfig {
            stall_timeout_s: default_stall(),
            max_points: default_max_points(),
            min_coverage: default_min_coverage(),
        }
    }
}

/// `[output]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OutputConfig {
    /// Results go to `<dir>/<instrument>/<grid>/`.
    #[serde(default = "default_output_dir")]
    pub dir: PathBuf,
}

fn default_output_dir() -> PathBuf {
    service_dir("results")
}

/// Where the default `[state]` and `[output]` directories go: under the
/// unit's own `StateDirectory=freeformd/%i` (systemd names it in
/// `$STATE_DIRECTORY`, the only place `ProtectSystem=strict` leaves
/// writable), else under `/var/lib/freeformd`.
fn service_dir(leaf: &str) -> PathBuf {
    let unit_dir = std::env::var_os("STATE_DIRECTORY")
        .and_then(|v| {
            v.to_str()
                .and_then(|s| s.split(':').next())
                .map(PathBuf::from)
        })
        .filter(|p| p.is_absolute());
    unit_dir
        .unwrap_or_else(|| PathBuf::from("/var/lib/freeformd"))
        .join(leaf)
}

impl Default for OutputConfig {
    fn default() -> Self {
        OutputConfig {
            dir: default_output_dir(),
        }
    }
}

/// `[state]`: journals and the pending-grid queue.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StateConfig {
    #[serde(default = "default_state_dir")]
    pub dir: PathBuf,
    /// Sync the journal after this many points...
    #[serde(default = "default_sync_points")]
    pub sync_points: usize,
    /// ...or this long after the first unsynced one.
    #[serde(default = "default_sync_ms")]
    pub sync_ms: u64,
    /// Finished grids waiting for processing; at this many, acquisition
    /// pauses (the device holds its data) until the worker catches up.
    #[serde(default = "default_max_pending")]
    pub max_pending: usize,
}

fn default_max_pending() -> usize {
    16
}

fn default_state_dir() -> PathBuf {
    service_dir("state")
}
fn default_sync_points() -> usize {
    256
}
fn default_sync_ms() -> u64 {
    50
}

impl Default for StateConfig {
    fn default() -> Self {
        StateConfig {
            dir: default_state_dir(),
            sync_points: default_sync_points(),
            sync_ms: default_sync_ms(),
            max_pending: default_max_pending(),
        }
    }
}

/// `[simulated]`: the built-in instrument of `transport = "simulated"`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SimulatedConfig {
    /// paper | knee | plane | sphere | cylinder
    #[serde(default = "default_sim_surface")]
    pub surface: SurfaceName,
    /// Points per second.
    #[serde(default = "default_sim_rate")]
    pub rate: f64,
    /// Scans to play (0 = forever).
    #[serde(default)]
    pub scans: usize,
    #[serde(default = "default_sim_idle")]
    pub idle_ms: u64,
    /// Random texture Sq (mm).
    #[serde(default = "default_sim_sq")]
    pub sq_mm: f64,
    #[serde(default = "default_sim_seed")]
    pub seed: u64,
}

fn default_sim_surface() -> SurfaceName {
    SurfaceName::Knee
}
fn default_sim_rate() -> f64 {
    5000.0
}
fn default_sim_idle() -> u64 {
    1000
}
fn default_sim_sq() -> f64 {
    0.001
}
fn default_sim_seed() -> u64 {
    1
}

impl Default for SimulatedConfig {
    fn default() -> Self {
        SimulatedConfig {
            surface: default_sim_surface(),
            rate: default_sim_rate(),
            scans: 0,
            idle_ms: default_sim_idle(),
            sq_mm: default_sim_sq(),
            seed: default_sim_seed(),
        }
    }
}

/// `[plots]`: PNG and SVG figures with every result.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlotsConfig {
    #[serde(default = "default_true")]
    pub enabled: bool,
    /// TrueType font for the labels (Debian: fonts-dejavu-core).
    #[serde(default = "default_font")]
    pub font: PathBuf,
}

fn default_true() -> bool {
    true
}
fn default_font() -> PathBuf {
    PathBuf::from(DEFAULT_FONT)
}

impl Default for PlotsConfig {
    fn default() -> Self {
        PlotsConfig {
            enabled: true,
            font: default_font(),
        }
    }
}

/// `[log]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LogConfig {
    /// tracing filter, e.g. "info" or "freeformd=debug"; RUST_LOG wins.
    #[serde(default = "default_log_level")]
    pub level: String,
    /// How log lines are written to stderr.
    #[serde(default)]
    pub format: LogFormat,
}

/// `[log] format`.
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// journald when stderr is the journal (`$JOURNAL_STREAM`), else text.
    #[default]
    Auto,
    /// Timestamped lines; colour only on a terminal without `NO_COLOR`.
    Text,
    /// One JSON object per line, for log shippers.
    Json,
    /// `<N>`-prefixed lines (syslog priority), no timestamp: journald
    /// files each at its level.
    Journald,
}

fn default_log_level() -> String {
    "info".into()
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig {
            level: default_log_level(),
            format: LogFormat::Auto,
        }
    }
}

impl ScanConfig {
    /// `max_points` against the hard limit and the memory this process may
    /// use (`limit`, bytes).
    pub(super) fn memory_problem(&self, limit: Option<u64>) -> Problem {
        if self.max_points == 0 || self.max_points > MAX_POINTS_LIMIT {
            return Some((
                "scan",
                "max_points",
                format!("must be between 1 and {MAX_POINTS_LIMIT}"),
            ));
        }
        let need = self.max_points as u64 * BYTES_PER_POINT;
        match limit {
            Some(limit) if need > limit => Some((
                "scan",
                "max_points",
                format!(
                    "{} points need about {} MiB to process, but this process may use {} MiB (its cgroup's memory.max): lower max_points to {} or raise MemoryMax",
                    self.max_points,
                    need >> 20,
                    limit >> 20,
                    limit / BYTES_PER_POINT
                ),
            )),
            _ => None,
        }
    }

    pub(super) fn problem(&self) -> Problem {
        if !(self.min_coverage > 0.0 && self.min_coverage <= 1.0) {
            return Some(("scan", "min_coverage", "must be in (0, 1]".into()));
        }
        if !(self.stall_timeout_s > 0.0 && self.stall_timeout_s.is_finite()) {
            return Some((
                "scan",
                "stall_timeout_s",
                "must be a positive number of seconds".into(),
            ));
        }
        None
    }
}

impl StateConfig {
    pub(super) fn problem(&self) -> Problem {
        if self.max_pending == 0 {
            return Some(("state", "max_pending", "must be at least 1".into()));
        }
        if self.sync_points == 0 {
            return Some(("state", "sync_points", "must be at least 1".into()));
        }
        None
    }
}
