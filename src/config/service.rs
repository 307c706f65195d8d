//! The service's own tables: `[scan]`, `[output]`, `[state]`,
//! `[simulated]`, `[plots]` and `[log]`.

use super::Problem;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// DejaVu Sans as Debian's fonts-dejavu-core installs it.
pub const DEFAULT_FONT: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

/// `[scan]`: when a grid is complete, stalled or refused.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ScanConfig {
    /// No point for this long during a grid: stalled (journal kept).
    #[serde(default = "default_stall")]
    pub(crate) stall_timeout_s: f64,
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
    2_000_000
}

/// The most points a grid may have whatever the configuration says.
pub(crate) const MAX_POINTS_LIMIT: usize = 16_000_000;

/// Memory the daemon needs per lattice point while processing: the
/// daemon's peak RSS over a whole simulated grid, 677 016 KiB for 10⁶
/// points and 1 252 464 KiB for 2 × 10⁶ (three cut-offs, 40 × 40 control
/// points, λf on the coarse lattice; docs/limits.md), so 700 bytes covers
/// both with the fixed part included. It was 1 342 while λf took the
/// resolvent's factor.
pub(crate) const BYTES_PER_POINT: u64 = 700;

/// The memory limit of this process's cgroup (`MemoryMax=` of the unit),
/// if there is one.
pub(crate) fn cgroup_memory_limit() -> Option<u64> {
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
    unit_state_directory()
        .unwrap_or_else(|| PathBuf::from(SERVICE_ROOT))
        .join(leaf)
}

/// The parent of every instance's `StateDirectory=freeformd/%i`.
const SERVICE_ROOT: &str = "/var/lib/freeformd";

/// The directory of the unit's instance configurations
/// (`ExecStart=… --config /etc/freeformd/%i.toml`).
const UNIT_CONFIG_DIR: &str = "/etc/freeformd";

/// `$STATE_DIRECTORY` (its first entry), when systemd set it.
fn unit_state_directory() -> Option<PathBuf> {
    std::env::var_os("STATE_DIRECTORY")
        .and_then(|v| {
            v.to_str()
                .and_then(|s| s.split(':').next())
                .map(PathBuf::from)
        })
        .filter(|p| p.is_absolute())
}

/// The directory the unit `freeformd@<instance>.service` gives the
/// instance configured in `/etc/freeformd/<instance>.toml`:
/// `/var/lib/freeformd/<instance>` (its `StateDirectory=freeformd/%i`).
/// `None` for a file anywhere else: its defaults stay as they are.
pub(crate) fn instance_home(config: &Path) -> Option<PathBuf> {
    let abs = std::path::absolute(config).ok()?;
    let in_unit_dir = abs.parent() == Some(Path::new(UNIT_CONFIG_DIR));
    let instance = abs.file_stem()?.to_str()?;
    (in_unit_dir && abs.extension()? == "toml" && !instance.is_empty())
        .then(|| Path::new(SERVICE_ROOT).join(instance))
}

/// What an administrator's shell resolves for the defaults of the file
/// at `origin` (`doc`, its table): the unit's layout. The unit sets
/// `$STATE_DIRECTORY`, so the defaults are already its directories there;
/// a root shell does not, and without this `status`, `history` and
/// `check-config` of `/etc/freeformd/x.toml` looked under
/// `/var/lib/freeformd/state` instead of `/var/lib/freeformd/x/state`. A
/// `dir` the file sets is kept.
pub(crate) fn instance_defaults(
    state: &mut StateConfig,
    output: &mut OutputConfig,
    doc: &toml::Table,
    origin: &Path,
) {
    if unit_state_directory().is_some() {
        return;
    }
    let Some(home) = instance_home(origin) else {
        return;
    };
    let set = |table: &str| doc.get(table).and_then(|t| t.get("dir")).is_some();
    if !set("state") {
        state.dir = home.join("state");
    }
    if !set("output") {
        output.dir = home.join("results");
    }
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
    pub(crate) sync_points: usize,
    /// ...or this long after the first unsynced one.
    #[serde(default = "default_sync_ms")]
    pub(crate) sync_ms: u64,
    /// Finished grids waiting for processing; at this many, acquisition
    /// pauses (the device holds its data) until the worker catches up.
    #[serde(default = "default_max_pending")]
    pub(crate) max_pending: usize,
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

/// The parts the built-in instrument can play, by name (`[simulated]
/// surface`, and `cmm-sim --surface`). A name, not the part: the daemon
/// maps it to the simulator's `sim::Surface` (with the radius it uses), so
/// the configuration does not depend on the simulator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SurfaceName {
    Paper,
    Knee,
    Plane,
    Sphere,
    Cylinder,
}

impl SurfaceName {
    pub const ALL: [SurfaceName; 5] = [
        SurfaceName::Paper,
        SurfaceName::Knee,
        SurfaceName::Plane,
        SurfaceName::Sphere,
        SurfaceName::Cylinder,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            SurfaceName::Paper => "paper",
            SurfaceName::Knee => "knee",
            SurfaceName::Plane => "plane",
            SurfaceName::Sphere => "sphere",
            SurfaceName::Cylinder => "cylinder",
        }
    }
}

impl std::str::FromStr for SurfaceName {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        SurfaceName::ALL
            .into_iter()
            .find(|n| n.as_str() == s)
            .ok_or_else(|| format!("unknown surface {s:?} (paper, knee, plane, sphere, cylinder)"))
    }
}

/// `[simulated]`: the built-in instrument of `transport = "simulated"`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SimulatedConfig {
    /// paper | knee | plane | sphere | cylinder
    #[serde(default = "default_sim_surface")]
    pub surface: SurfaceName,
    /// Nodes along the two lattice directions; the surface's own lattice
    /// (the paper's) when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lattice: Option<[usize; 2]>,
    /// Node spacing on the instrument grid (mm); the surface's own when
    /// absent. Ignored by `paper`, whose lattice is in parameter space.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) spacing_mm: Option<f64>,
    /// Points per second.
    #[serde(default = "default_sim_rate")]
    pub rate: f64,
    /// Scans to play (0 = forever).
    #[serde(default)]
    pub scans: usize,
    #[serde(default = "default_sim_idle")]
    pub idle_ms: u64,
    /// Random texture Sq (mm): one number, or one per part, cycled (a
    /// worn tool: `[0.0008, 0.0015]` makes every second part rougher).
    #[serde(
        default = "default_sim_sq",
        deserialize_with = "one_or_many",
        serialize_with = "one_or_many_out"
    )]
    pub(crate) sq_mm: Vec<f64>,
    /// Correlation length of the random texture (mm).
    #[serde(default = "default_sim_correlation")]
    pub(crate) correlation_mm: f64,
    /// A sinusoidal waviness along the first lattice direction; none when
    /// absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waviness: Option<SimulatedWaviness>,
    #[serde(default = "default_sim_seed")]
    pub seed: u64,
}

/// `[simulated.waviness]`: `amplitude_mm * cos(2 pi s / wavelength_mm)`
/// along the normal, s the arc length along the first lattice direction.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SimulatedWaviness {
    pub wavelength_mm: f64,
    pub(crate) amplitude_mm: f64,
}

/// A number or an array of numbers (at least one).
fn one_or_many<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrMany {
        One(f64),
        Many(Vec<f64>),
    }
    match OneOrMany::deserialize(d) {
        Ok(OneOrMany::One(x)) => Ok(vec![x]),
        Ok(OneOrMany::Many(v)) if !v.is_empty() => Ok(v),
        Ok(OneOrMany::Many(_)) => Err(serde::de::Error::custom("must hold at least one number")),
        Err(_) => Err(serde::de::Error::custom(
            "must be a number of mm or an array of them, one per part",
        )),
    }
}

/// One number as a number, more as an array (the way they were written).
fn one_or_many_out<S: serde::Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
    match v {
        [one] => s.serialize_f64(*one),
        many => many.serialize(s),
    }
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
fn default_sim_sq() -> Vec<f64> {
    vec![0.001]
}
fn default_sim_correlation() -> f64 {
    0.1
}
fn default_sim_seed() -> u64 {
    1
}

impl Default for SimulatedConfig {
    fn default() -> Self {
        SimulatedConfig {
            surface: default_sim_surface(),
            lattice: None,
            spacing_mm: None,
            rate: default_sim_rate(),
            scans: 0,
            idle_ms: default_sim_idle(),
            sq_mm: default_sim_sq(),
            correlation_mm: default_sim_correlation(),
            waviness: None,
            seed: default_sim_seed(),
        }
    }
}

impl SimulatedConfig {
    /// Texture Sq of the `k`-th part (0-based), cycling through `sq_mm`.
    pub(crate) fn sq_of_part(&self, k: usize) -> f64 {
        self.sq_mm[k % self.sq_mm.len()]
    }

    pub(super) fn problem(&self, max_points: usize) -> Problem {
        let positive = |x: f64| x > 0.0 && x.is_finite();
        let bad = |key, msg: &str| Some(("simulated", key, msg.to_string()));
        if !positive(self.rate) {
            return bad("rate", "must be a positive number of points per second");
        }
        if let Some([nu, nv]) = self.lattice {
            if nu < 4 || nv < 4 {
                return bad("lattice", "needs at least 4 nodes in each direction");
            }
            if nu.saturating_mul(nv) > max_points {
                return Some((
                    "simulated",
                    "lattice",
                    format!(
                        "has {} nodes, more than [scan] max_points = {max_points}",
                        nu.saturating_mul(nv)
                    ),
                ));
            }
        }
        if self.spacing_mm.is_some_and(|h| !positive(h)) {
            return bad("spacing_mm", "must be a positive length in mm");
        }
        if self.sq_mm.iter().any(|&q| !(q >= 0.0 && q.is_finite())) {
            return bad("sq_mm", "must be zero or a positive length in mm");
        }
        if !positive(self.correlation_mm) {
            return bad("correlation_mm", "must be a positive length in mm");
        }
        if let Some(w) = self.waviness {
            if !positive(w.wavelength_mm) {
                return bad("waviness", "wavelength_mm must be a positive length in mm");
            }
            if !(w.amplitude_mm >= 0.0 && w.amplitude_mm.is_finite()) {
                return bad(
                    "waviness",
                    "amplitude_mm must be zero or a positive length in mm",
                );
            }
        }
        None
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
    /// An SVG beside every PNG: `true`, `false`, or absent for "up to
    /// 10 000 nodes" (an SVG is about 85 bytes a node per figure: the
    /// demo's 250 × 150 lattice made 3.2 MB SVGs, 59 MB for two parts).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub svg: Option<bool>,
}

impl PlotsConfig {
    /// Nodes above which SVG figures are off unless `svg = true`.
    pub(crate) const SVG_AUTO_MAX_NODES: usize = 10_000;

    /// Whether a lattice of `nodes` gets SVG figures.
    pub(crate) fn svg_for(&self, nodes: usize) -> bool {
        self.svg.unwrap_or(nodes <= Self::SVG_AUTO_MAX_NODES)
    }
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
            svg: None,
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

/// `[retention]`: how long result directories are kept. Both limits are
/// optional; without either nothing is deleted. What is still queued for a
/// sink, not yet in the history, or the newest result is always kept
/// (`daemon/retention.rs`).
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RetentionConfig {
    /// Results whose record is older than this many days are deleted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keep_days: Option<f64>,
    /// The result directories of the instrument together stay below this
    /// many bytes, oldest deleted first.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_bytes: Option<u64>,
}

/// A hundred years: a longer `keep_days` is a typo, not a policy.
const MAX_KEEP_DAYS: f64 = 36_525.0;

impl RetentionConfig {
    pub(super) fn problem(&self) -> Problem {
        if let Some(d) = self.keep_days {
            if !(d > 0.0 && d <= MAX_KEEP_DAYS) {
                return Some((
                    "retention",
                    "keep_days",
                    format!("must be a number of days above 0 and at most {MAX_KEEP_DAYS} (leave it out to keep results by age forever)"),
                ));
            }
        }
        if self.max_bytes == Some(0) {
            return Some((
                "retention",
                "max_bytes",
                "must be at least 1 byte (leave it out for no size limit)".into(),
            ));
        }
        None
    }

    /// `keep_days` as a duration.
    pub fn keep(&self) -> Option<std::time::Duration> {
        self.keep_days
            .map(|d| std::time::Duration::try_from_secs_f64(d * 86_400.0).unwrap_or_default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_instance_of_the_unit_lives_where_the_unit_puts_it() {
        assert_eq!(
            instance_home(Path::new("/etc/freeformd/cmm-01.toml")),
            Some(PathBuf::from("/var/lib/freeformd/cmm-01"))
        );
        assert_eq!(instance_home(Path::new("/etc/freeformd/cmm-01.conf")), None);
        assert_eq!(
            instance_home(Path::new("/etc/freeformd/sub/cmm-01.toml")),
            None
        );
        assert_eq!(instance_home(Path::new("/home/me/cmm-01.toml")), None);
    }
}
