//! TOML configuration. Every table denies unknown keys; errors name the
//! file, line, column and key. `config/reference.toml` documents every key
//! with its default.

use crate::diffusion::Scheme;
use crate::mesh::MassKind;
use crate::pipeline::{FilterSettings, ProcessSettings};
use crate::surface::FitSettings;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::{Path, PathBuf};

/// The whole configuration file.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default)]
    pub fit: FitConfig,
    #[serde(default)]
    pub filter: FilterConfig,
    #[serde(default)]
    pub instrument: InstrumentConfig,
    #[serde(default)]
    pub scan: ScanConfig,
    #[serde(default)]
    pub output: OutputConfig,
    #[serde(default)]
    pub state: StateConfig,
    #[serde(default)]
    pub simulated: SimulatedConfig,
    #[serde(default)]
    pub log: LogConfig,
    #[serde(default, skip_serializing_if = "crate::verdict::Tolerance::is_empty")]
    pub tolerance: crate::verdict::Tolerance,
    #[serde(default)]
    pub plots: PlotsConfig,
    /// Modbus TCP registers for a PLC; present = enabled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plc: Option<crate::daemon::plc::PlcConfig>,
    /// MQTT result/status/progress topics; present = enabled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mqtt: Option<crate::sinks::mqtt::MqttConfig>,
    /// A QIF 3.0 Results document with every result; present = enabled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qif: Option<crate::sinks::qif::QifConfig>,
}

/// `transport = ...`
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum TransportKind {
    Serial,
    ModbusTcp,
    ModbusRtu,
    Simulated,
}

/// `ack = "none" | "cumulative"` (serial).
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum AckMode {
    None,
    Cumulative,
}

/// `[instrument]`: which device and how to talk to it.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InstrumentConfig {
    /// Used in result paths, logs and topics.
    #[serde(default = "default_name")]
    pub name: String,
    #[serde(default = "default_transport")]
    pub transport: TransportKind,
    /// Serial device (serial, modbus-rtu).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path: Option<PathBuf>,
    #[serde(default = "default_baud")]
    pub baud: u32,
    #[serde(default = "default_ack")]
    pub ack: AckMode,
    /// host:port (modbus-tcp).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub address: Option<String>,
    #[serde(default = "default_unit_id")]
    pub unit_id: u8,
    #[serde(default = "default_word_order")]
    pub word_order: String,
    #[serde(default = "default_poll_interval")]
    pub poll_interval_ms: u64,
    #[serde(default = "default_timeout")]
    pub timeout_ms: u64,
    /// Serial line protocol: "cmml" (CMML/1) or "xyz" (plain point lists).
    #[serde(default = "default_protocol")]
    pub protocol: LineProtocol,
    /// xyz: field separator, "auto" (commas, semicolons or whitespace) or
    /// a single character.
    #[serde(default = "default_separator")]
    pub separator: String,
    /// xyz: lines to skip at the start of every grid (a controller's header).
    #[serde(default)]
    pub skip_header: usize,
    /// xyz: lattice size; a grid ends after nu * nv points.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lattice: Option<[u32; 2]>,
    /// xyz: "raster" or "serpentine" order of the points in the lattice.
    #[serde(default = "default_order")]
    pub order: OrderName,
    /// xyz: a gap this long ends the grid early (incomplete).
    #[serde(default = "default_idle_gap")]
    pub idle_gap_ms: u64,
}

/// `protocol = "cmml" | "xyz"`.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum LineProtocol {
    Cmml,
    Xyz,
}

/// `order = "raster" | "serpentine"`.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum OrderName {
    Raster,
    Serpentine,
}

fn default_protocol() -> LineProtocol {
    LineProtocol::Cmml
}
fn default_separator() -> String {
    "auto".into()
}
fn default_order() -> OrderName {
    OrderName::Raster
}
fn default_idle_gap() -> u64 {
    2000
}

fn default_name() -> String {
    "cmm-01".into()
}
fn default_transport() -> TransportKind {
    TransportKind::Serial
}
fn default_baud() -> u32 {
    115_200
}
fn default_ack() -> AckMode {
    AckMode::None
}
fn default_unit_id() -> u8 {
    1
}
fn default_word_order() -> String {
    "ABCD".into()
}
fn default_poll_interval() -> u64 {
    20
}
fn default_timeout() -> u64 {
    1000
}

impl Default for InstrumentConfig {
    fn default() -> Self {
        InstrumentConfig {
            name: default_name(),
            transport: default_transport(),
            path: None,
            baud: default_baud(),
            ack: default_ack(),
            address: None,
            unit_id: default_unit_id(),
            word_order: default_word_order(),
            poll_interval_ms: default_poll_interval(),
            timeout_ms: default_timeout(),
            protocol: default_protocol(),
            separator: default_separator(),
            skip_header: 0,
            lattice: None,
            order: default_order(),
            idle_gap_ms: default_idle_gap(),
        }
    }
}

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
    4_000_000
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
    PathBuf::from("/var/lib/freeformd/results")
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
    PathBuf::from("/var/lib/freeformd/state")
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
    pub surface: String,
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

fn default_sim_surface() -> String {
    "knee".into()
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
    PathBuf::from(crate::plots::DEFAULT_FONT)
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
}

fn default_log_level() -> String {
    "info".into()
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig {
            level: default_log_level(),
        }
    }
}

/// `[fit]`: the reference surface.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FitConfig {
    /// Degree in u (lattice index i) and v (index j).
    #[serde(default = "default_degree")]
    pub degree: [usize; 2],
    #[serde(default = "default_control_points")]
    pub control_points: [usize; 2],
    /// Parameter-correction passes (0 disables correction).
    #[serde(default = "default_max_corrections")]
    pub max_corrections: usize,
    /// Stop correcting when a pass lowers the RMS by less than this fraction
    /// of the uncorrected RMS.
    #[serde(default = "default_correction_tolerance")]
    pub correction_tolerance: f64,
}

fn default_degree() -> [usize; 2] {
    [3, 3]
}
fn default_control_points() -> [usize; 2] {
    [14, 17]
}
fn default_max_corrections() -> usize {
    FitSettings::default().max_corrections
}
fn default_correction_tolerance() -> f64 {
    FitSettings::default().tolerance
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig {
            degree: default_degree(),
            control_points: default_control_points(),
            max_corrections: default_max_corrections(),
            correction_tolerance: default_correction_tolerance(),
        }
    }
}

/// `laplacian = "meyer" | "desbrun"`.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Laplacian {
    Meyer,
    Desbrun,
}

/// `scheme = "auto" | "polynomial" | "chebyshev" | "backward-euler"`.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum SchemeName {
    Auto,
    Polynomial,
    Chebyshev,
    BackwardEuler,
}

/// `[filter]`: the diffusion filter.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FilterConfig {
    #[serde(default = "default_cutoffs")]
    pub cutoffs_mm: Vec<f64>,
    #[serde(default = "default_laplacian")]
    pub laplacian: Laplacian,
    #[serde(default = "default_scheme")]
    pub scheme: SchemeName,
    /// Chebyshev: degree (solves shared by all cut-offs), 0 = automatic from
    /// `tolerance`. Backward Euler: steps per cut-off (default 50).
    #[serde(default)]
    pub steps: usize,
    /// Chebyshev: bound on the transmission error of every mode.
    #[serde(default = "default_scheme_tolerance")]
    pub tolerance: f64,
    /// Areal parameters only at nodes this many cut-offs from the boundary.
    #[serde(default = "default_margin")]
    pub margin_cutoffs: f64,
}

fn default_cutoffs() -> Vec<f64> {
    vec![0.25, 0.8, 2.5]
}
fn default_laplacian() -> Laplacian {
    Laplacian::Meyer
}
fn default_scheme() -> SchemeName {
    SchemeName::Auto
}
fn default_scheme_tolerance() -> f64 {
    1e-4
}
fn default_margin() -> f64 {
    0.5
}

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig {
            cutoffs_mm: default_cutoffs(),
            laplacian: default_laplacian(),
            scheme: default_scheme(),
            steps: 0,
            tolerance: default_scheme_tolerance(),
            margin_cutoffs: default_margin(),
        }
    }
}

impl Config {
    /// Settings for the numerical pipeline.
    pub fn process_settings(&self) -> ProcessSettings {
        let f = &self.fit;
        let g = &self.filter;
        ProcessSettings {
            fit: FitSettings {
                degree: (f.degree[0], f.degree[1]),
                control_points: (f.control_points[0], f.control_points[1]),
                max_corrections: f.max_corrections,
                tolerance: f.correction_tolerance,
            },
            filter: FilterSettings {
                cutoffs_mm: g.cutoffs_mm.clone(),
                laplacian: match g.laplacian {
                    Laplacian::Meyer => MassKind::Meyer,
                    Laplacian::Desbrun => MassKind::Desbrun,
                },
                scheme: match g.scheme {
                    SchemeName::Auto => Scheme::Auto {
                        tolerance: g.tolerance,
                    },
                    SchemeName::Polynomial => Scheme::Polynomial {
                        tolerance: g.tolerance,
                    },
                    SchemeName::Chebyshev => Scheme::Chebyshev {
                        tolerance: g.tolerance,
                        degree: (g.steps > 0).then_some(g.steps),
                    },
                    SchemeName::BackwardEuler => Scheme::BackwardEuler {
                        steps: if g.steps == 0 { 50 } else { g.steps },
                    },
                },
                margin_cutoffs: g.margin_cutoffs,
            },
        }
    }

    /// Parses configuration text; `origin` names the file in errors.
    pub fn parse(text: &str, origin: &Path) -> Result<Config, ConfigError> {
        let cfg: Config =
            toml::from_str(text).map_err(|e| ConfigError::from_toml(&e, text, origin))?;
        cfg.validate(text, origin)?;
        Ok(cfg)
    }

    /// Reads and parses a configuration file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = read_config_text(path)?;
        Config::parse(&text, path)
    }

    /// Reads a configuration for the daemon: everything `load` checks, plus
    /// the instrument, scan, state and simulated tables.
    pub fn load_daemon(path: &Path) -> Result<Config, ConfigError> {
        let text = read_config_text(path)?;
        let cfg = Config::parse(&text, path)?;
        cfg.validate_daemon(&text, path)?;
        Ok(cfg)
    }

    fn validate_daemon(&self, text: &str, origin: &Path) -> Result<(), ConfigError> {
        let bad = |table: &str, key: &str, message: String| {
            let line = find_key_line(text, table, key).or_else(|| find_table_line(text, table));
            ConfigError {
                file: origin.to_path_buf(),
                line,
                column: line.map(|_| 1),
                key: Some(format!("{table}.{key}")),
                message,
            }
        };
        let ins = &self.instrument;
        match ins.transport {
            TransportKind::Serial | TransportKind::ModbusRtu if ins.path.is_none() => {
                return Err(bad(
                    "instrument",
                    "path",
                    format!("transport {:?} needs the serial device, e.g. path = \"/dev/ttyUSB0\"", ins.transport),
                ))
            }
            TransportKind::ModbusTcp => match &ins.address {
                None => {
                    return Err(bad(
                        "instrument",
                        "address",
                        "transport \"modbus-tcp\" needs the device address, e.g. address = \"192.168.0.20:502\"".into(),
                    ))
                }
                Some(a) if !a.contains(':') => return Err(bad("instrument", "address", format!("{a:?} is not host:port"))),
                _ => {}
            },
            _ => {}
        }
        if ins.protocol == LineProtocol::Xyz {
            if !matches!(ins.transport, TransportKind::Serial) {
                return Err(bad(
                    "instrument",
                    "protocol",
                    "protocol \"xyz\" is a serial line protocol (transport = \"serial\")".into(),
                ));
            }
            match ins.lattice {
                None => {
                    return Err(bad(
                        "instrument",
                        "lattice",
                        "protocol \"xyz\" needs the lattice size, e.g. lattice = [60, 35]".into(),
                    ))
                }
                Some([nu, nv]) if nu < 2 || nv < 2 => {
                    return Err(bad(
                        "instrument",
                        "lattice",
                        format!("lattice [{nu}, {nv}] needs at least 2 nodes per direction"),
                    ))
                }
                _ => {}
            }
            if ins.separator != "auto" && ins.separator.chars().count() != 1 {
                return Err(bad(
                    "instrument",
                    "separator",
                    format!(
                        "{:?} is neither \"auto\" nor a single character",
                        ins.separator
                    ),
                ));
            }
        }
        if crate::protocol::modbus_map::WordOrder::parse(&ins.word_order).is_none() {
            return Err(bad(
                "instrument",
                "word_order",
                format!("{:?} is not one of ABCD, CDAB, BADC, DCBA", ins.word_order),
            ));
        }
        if ins.name.is_empty() || ins.name.contains(['/', '\\']) || ins.name.starts_with('.') {
            return Err(bad(
                "instrument",
                "name",
                format!("{:?} cannot be used as a directory name", ins.name),
            ));
        }
        if ins.baud == 0 {
            return Err(bad("instrument", "baud", "must be positive".into()));
        }
        if ins.timeout_ms == 0 {
            return Err(bad("instrument", "timeout_ms", "must be positive".into()));
        }
        let sc = &self.scan;
        if !(sc.min_coverage > 0.0 && sc.min_coverage <= 1.0) {
            return Err(bad("scan", "min_coverage", "must be in (0, 1]".into()));
        }
        if !(sc.stall_timeout_s > 0.0 && sc.stall_timeout_s.is_finite()) {
            return Err(bad(
                "scan",
                "stall_timeout_s",
                "must be a positive number of seconds".into(),
            ));
        }
        if let Some(plc) = &self.plc {
            if plc.listen.parse::<std::net::SocketAddr>().is_err() {
                return Err(bad(
                    "plc",
                    "listen",
                    format!("{:?} is not an address like 127.0.0.1:1503", plc.listen),
                ));
            }
            if crate::protocol::modbus_map::WordOrder::parse(&plc.word_order).is_none() {
                return Err(bad(
                    "plc",
                    "word_order",
                    format!("{:?} is not one of ABCD, CDAB, BADC, DCBA", plc.word_order),
                ));
            }
        }
        if self.state.max_pending == 0 {
            return Err(bad("state", "max_pending", "must be at least 1".into()));
        }
        if self.state.sync_points == 0 {
            return Err(bad("state", "sync_points", "must be at least 1".into()));
        }
        if !matches!(
            self.simulated.surface.as_str(),
            "paper" | "knee" | "plane" | "sphere" | "cylinder"
        ) {
            return Err(bad(
                "simulated",
                "surface",
                format!(
                    "{:?} is not one of paper, knee, plane, sphere, cylinder",
                    self.simulated.surface
                ),
            ));
        }
        Ok(())
    }

    fn validate(&self, text: &str, origin: &Path) -> Result<(), ConfigError> {
        let bad = |table: &str, key: &str, message: String| {
            // A key left out (a default) is located at its table.
            let line = find_key_line(text, table, key).or_else(|| find_table_line(text, table));
            ConfigError {
                file: origin.to_path_buf(),
                line,
                column: line.map(|_| 1),
                key: Some(format!("{table}.{key}")),
                message,
            }
        };
        let f = &self.fit;
        for (k, d) in f.degree.iter().enumerate() {
            if *d == 0 || *d > crate::surface::bspline::MAX_DEGREE {
                return Err(bad(
                    "fit",
                    "degree",
                    format!(
                        "degree {d} (entry {k}) must be between 1 and {}",
                        crate::surface::bspline::MAX_DEGREE
                    ),
                ));
            }
        }
        if f.control_points[0] <= f.degree[0] || f.control_points[1] <= f.degree[1] {
            return Err(bad(
                "fit",
                "control_points",
                format!(
                    "a degree {:?} surface needs more than {:?} control points in each direction",
                    f.degree, f.degree
                ),
            ));
        }
        if !(f.correction_tolerance >= 0.0) {
            return Err(bad("fit", "correction_tolerance", "must be >= 0".into()));
        }
        let g = &self.filter;
        if let Some(c) = g.cutoffs_mm.iter().find(|c| !(c.is_finite() && **c > 0.0)) {
            return Err(bad(
                "filter",
                "cutoffs_mm",
                format!("cut-off {c} is not a positive length in mm"),
            ));
        }
        if !(g.tolerance > 0.0 && g.tolerance < 1.0) {
            return Err(bad("filter", "tolerance", "must be between 0 and 1".into()));
        }
        let t = &self.tolerance;
        let positive = |v: Option<f64>| v.is_none_or(|x| x > 0.0 && x.is_finite());
        if !positive(t.form_max_abs_mm) {
            return Err(bad(
                "tolerance",
                "form_max_abs_mm",
                "must be a positive length in mm".into(),
            ));
        }
        if !positive(t.fit_rms_max_mm) {
            return Err(bad(
                "tolerance",
                "fit_rms_max_mm",
                "must be a positive length in mm".into(),
            ));
        }
        if !(t.min_coverage > 0.0 && t.min_coverage <= 1.0) {
            return Err(bad("tolerance", "min_coverage", "must be in (0, 1]".into()));
        }
        for fl in &t.filters {
            if !g.cutoffs_mm.contains(&fl.cutoff_mm) {
                return Err(bad(
                    "tolerance.filter",
                    "cutoff_mm",
                    format!(
                        "cut-off {} mm has limits but is not in [filter] cutoffs_mm {:?}",
                        fl.cutoff_mm, g.cutoffs_mm
                    ),
                ));
            }
            let all = [
                fl.roughness.Sa_max_mm,
                fl.roughness.Sq_max_mm,
                fl.roughness.Sz_max_mm,
                fl.roughness.Sp_max_mm,
                fl.roughness.Sv_max_mm,
                fl.waviness.Sa_max_mm,
                fl.waviness.Sq_max_mm,
                fl.waviness.Sz_max_mm,
                fl.waviness.Sp_max_mm,
                fl.waviness.Sv_max_mm,
            ];
            if !all.iter().all(|v| positive(*v)) {
                return Err(bad(
                    "tolerance.filter",
                    "cutoff_mm",
                    format!(
                        "limits at {} mm must be positive lengths in mm",
                        fl.cutoff_mm
                    ),
                ));
            }
        }
        if let Some(m) = &self.mqtt {
            if let Some((key, message)) = m.problem() {
                return Err(bad("mqtt", key, message));
            }
            if self.instrument.name.contains(['/', '+', '#']) {
                return Err(bad(
                    "instrument",
                    "name",
                    "is part of the MQTT topics and must not contain /, + or #".into(),
                ));
            }
        }
        if !(g.margin_cutoffs >= 0.0 && g.margin_cutoffs.is_finite()) {
            return Err(bad(
                "filter",
                "margin_cutoffs",
                "must be a non-negative number".into(),
            ));
        }
        Ok(())
    }
}

/// A configuration problem, located.
#[derive(Clone, Debug, PartialEq)]
pub struct ConfigError {
    pub file: PathBuf,
    pub line: Option<usize>,
    pub column: Option<usize>,
    /// `table.key` where known.
    pub key: Option<String>,
    pub message: String,
}

impl ConfigError {
    fn from_toml(e: &toml::de::Error, text: &str, origin: &Path) -> ConfigError {
        let (line, column, key) = match e.span() {
            Some(span) => {
                let (line, column) = line_col(text, span.start);
                (Some(line), Some(column), key_at(text, span.start))
            }
            None => (None, None, None),
        };
        ConfigError {
            file: origin.to_path_buf(),
            line,
            column,
            key,
            message: e.message().trim().to_string(),
        }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(l) = self.line {
            write!(f, ":{l}")?;
            if let Some(c) = self.column {
                write!(f, ":{c}")?;
            }
        }
        if let Some(k) = &self.key {
            write!(f, ": key {k}")?;
        }
        write!(f, ": {}", self.message)
    }
}

impl std::error::Error for ConfigError {}

fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

/// `table.key` of the assignment containing byte `offset`, found from the
/// nearest `[table]` header above it and the text before `=` on its line.
fn key_at(text: &str, offset: usize) -> Option<String> {
    let offset = offset.min(text.len());
    let line_start = text[..offset].rfind('\n').map_or(0, |p| p + 1);
    let line_end = text[offset..].find('\n').map_or(text.len(), |p| offset + p);
    let line = &text[line_start..line_end];
    let table = text[..line_start]
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .map(|l| l.trim_matches(|c| c == '[' || c == ']').trim().to_string());
    let trimmed = line.trim();
    if trimmed.starts_with('[') {
        return Some(
            trimmed
                .trim_matches(|c| c == '[' || c == ']')
                .trim()
                .to_string(),
        );
    }
    let key = line.split('=').next()?.trim();
    if key.is_empty() {
        return table;
    }
    Some(match table {
        Some(t) => format!("{t}.{key}"),
        None => key.to_string(),
    })
}

fn read_config_text(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|e| ConfigError {
        file: path.to_path_buf(),
        line: None,
        column: None,
        key: None,
        message: format!("cannot read the file: {e}"),
    })
}

fn find_table_line(text: &str, table: &str) -> Option<usize> {
    text.lines()
        .position(|l| {
            l.trim().starts_with('[')
                && l.trim().trim_matches(|c| c == '[' || c == ']').trim() == table
        })
        .map(|n| n + 1)
}

fn find_key_line(text: &str, table: &str, key: &str) -> Option<usize> {
    let mut current = String::new();
    for (n, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.starts_with('[') {
            current = t.trim_matches(|c| c == '[' || c == ']').trim().to_string();
        } else if current == table && t.split('=').next().map(str::trim) == Some(key) {
            return Some(n + 1);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Config, ConfigError> {
        Config::parse(
            &format!("[instrument]\ntransport = \"simulated\"\n{text}"),
            Path::new("part.toml"),
        )
        .map_err(|mut e| {
            e.line = e.line.map(|l| l - 2);
            e
        })
    }

    #[test]
    fn empty_file_gives_documented_defaults() {
        let c = parse("").unwrap();
        assert_eq!(c.fit.degree, [3, 3]);
        assert_eq!(c.fit.control_points, [14, 17]);
        assert_eq!(c.filter.cutoffs_mm, vec![0.25, 0.8, 2.5]);
        assert_eq!(c.filter.laplacian, Laplacian::Meyer);
    }

    #[test]
    fn errors_name_file_line_column_and_key() {
        let e = parse("[fit]\ndegree = [3, 3]\ncontrol_pionts = [5, 5]\n").unwrap_err();
        let s = e.to_string();
        assert!(
            s.starts_with("part.toml:3:1: key fit.control_pionts"),
            "{s}"
        );
        assert!(s.contains("unknown field"), "{s}");

        let e = parse("[filter]\nlaplacian = \"cotan\"\n").unwrap_err();
        assert_eq!(
            (e.line, e.key.as_deref()),
            (Some(2), Some("filter.laplacian")),
            "{e}"
        );

        let e = parse("[fit]\ndegree = \"three\"\n").unwrap_err();
        assert_eq!(
            (e.line, e.key.as_deref()),
            (Some(2), Some("fit.degree")),
            "{e}"
        );

        let e = parse("[fit\ndegree = 3\n").unwrap_err();
        assert_eq!(e.line, Some(1), "{e}");

        let e = parse("[filter]\ncutoffs_mm = [0.8, -1.0]\n").unwrap_err();
        assert_eq!(
            (e.line, e.key.as_deref()),
            (Some(2), Some("filter.cutoffs_mm")),
            "{e}"
        );
    }

    #[test]
    fn sink_tables_are_checked_and_located() {
        let c = parse("[mqtt]\nhost = \"broker.plant\"\n[qif]\n").unwrap();
        let m = c.mqtt.unwrap();
        assert_eq!(
            (m.port(), m.topic("cmm-01", "result").as_str()),
            (1883, "freeformd/cmm-01/result")
        );
        assert_eq!(c.qif.unwrap().file, "result.qif");
        let e = parse("[mqtt]\nport = 8883\npassword = \"x\"\n").unwrap_err();
        assert_eq!(
            (e.line, e.key.as_deref()),
            (Some(3), Some("mqtt.password")),
            "{e}"
        );
        let e = parse("[mqtt]\ntopic_prefix = \"plant/#\"\n").unwrap_err();
        assert_eq!(
            (e.line, e.key.as_deref()),
            (Some(2), Some("mqtt.topic_prefix")),
            "{e}"
        );
        let e = parse("[mqtt]\nbrokr = \"x\"\n").unwrap_err();
        assert_eq!(
            (e.line, e.key.as_deref()),
            (Some(2), Some("mqtt.brokr")),
            "{e}"
        );
        let e = parse("[mqtt]\nca_file = \"/etc/ca.pem\"\n").unwrap_err();
        assert_eq!(
            (e.line, e.key.as_deref()),
            (Some(2), Some("mqtt.ca_file")),
            "{e}"
        );
        // The password never reaches result.json's config echo.
        let c = parse("[mqtt]\nusername = \"u\"\npassword = \"hunter2\"\n").unwrap();
        assert!(!serde_json::to_string(&c).unwrap().contains("hunter2"));
    }
}
