//! Layer 2: the configuration as data. Every TOML table's schema, its
//! defaults, its validation and located errors, one file per group of
//! tables; nothing here imports above the pure domain (layer 1).
//!
//! Every table denies unknown keys; errors name the file, line, column and
//! key. `config/reference.toml` documents every key with its default.

mod bounds;
mod credentials;
mod environment;
mod error;
mod folder;
mod http;
mod instrument;
mod ipp;
mod line;
pub mod manual;
mod modbus;
mod output;
mod processing;
mod reference;
mod report;
mod service;
mod sinks;
mod transport;
mod wording;

pub use bounds::{Bound, Range, BOUNDS};
pub use credentials::CREDENTIALS_VAR;
pub use environment::environment_problems;
pub use error::ConfigError;
pub use folder::{FolderConfig, FolderFormat};
pub use http::HttpConfig;
pub use instrument::{
    AckMode, Decimal, InstrumentConfig, LineProtocol, Parity, Separator, StopBits, TransportKind,
    WordOrderSetting,
};
use instrument::{
    DEFAULT_BAUD, DEFAULT_IDLE_GAP_MS, DEFAULT_POLL_INTERVAL_MS, DEFAULT_SCALE, DEFAULT_TIMEOUT_MS,
    DEFAULT_UNIT_ID,
};
pub use ipp::{IppConfig, Method, Plan, PlanPoint, Trigger};
pub use line::{SerialConfig, TcpConfig, XyzConfig};
pub use modbus::ModbusConfig;
pub use output::{
    aqdef_text_problem, is_figure_name, AqdefCharacteristic, AqdefConfig, FileName, OutputFormat,
    QifConfig, Writer, FAILURE_JSON, GRID_JSON, POINTS_CSV, RESULT_JSON, SCAN_CSV,
};
pub use processing::{ControlPointsChoice, FilterConfig, FitConfig, ParametersConfig, SchemeName};
pub use reference::{
    cad_reference, nominal_reference, read_nominal, ReferenceConfig, SurfaceChoice,
};
pub use service::{
    LogConfig, LogFormat, OutputConfig, PlotsConfig, RetentionConfig, ScanConfig, SimulatedConfig,
    SimulatedWaviness, StateConfig, SurfaceName, DEFAULT_FONT,
};
pub use sinks::{AqdefSinkConfig, MqttConfig, PlcConfig};
pub use transport::{Line, ModbusOptions, Origins, Transport, Xyz};

use crate::pipeline::ProcessSettings;
use crate::verdict::Tolerance;
use error::{read_config_text, Locator};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Largest configuration file read (1 MiB; a full one is a few KB). The
/// TOML parser keeps some 50 bytes per byte of a long array, so a 48 MB
/// file would cost gigabytes before its error: a larger regular file is
/// refused from its size, unread, and a stream once it passes the bound.
/// The parser bounds nesting itself (80 levels, a sentence at the line).
pub(crate) const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// `a/b/../c/./d` as `a/c/d`, without touching the file system (so a
/// path that does not exist yet reads cleanly in logs and messages).
fn lexically_normal(p: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir
                if matches!(out.components().next_back(), Some(Component::Normal(_))) =>
            {
                out.pop();
            }
            other => out.push(other),
        }
    }
    out
}

/// The directory relative paths in the file at `path` are taken from (the
/// working directory's absolute form for a bare file name).
fn base_dir(path: &Path) -> PathBuf {
    let dir = path.parent().unwrap_or(Path::new(""));
    if dir.is_absolute() {
        return dir.to_path_buf();
    }
    std::env::current_dir()
        .map(|cwd| cwd.join(dir))
        .unwrap_or_else(|_| dir.to_path_buf())
}

/// The whole configuration file.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default)]
    pub fit: FitConfig,
    #[serde(default)]
    pub filter: FilterConfig,
    #[serde(default)]
    pub parameters: ParametersConfig,
    /// The reference surface: the fit (default, not echoed) or a nominal.
    #[serde(default, skip_serializing_if = "ReferenceConfig::is_default")]
    pub reference: ReferenceConfig,
    #[serde(default)]
    pub instrument: InstrumentConfig,
    /// `transport = "serial"`: the port and its line protocol.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub serial: Option<SerialConfig>,
    /// `transport = "tcp"` or `"tcp-listen"`: a serial device server.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tcp: Option<TcpConfig>,
    /// `transport = "modbus-tcp"` or `"modbus-rtu"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub modbus: Option<ModbusConfig>,
    /// `protocol = "xyz"` on a serial or TCP line: the point lists.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub xyz: Option<XyzConfig>,
    #[serde(default)]
    pub scan: ScanConfig,
    #[serde(default)]
    pub output: OutputConfig,
    #[serde(default)]
    pub state: StateConfig,
    /// How long result directories are kept; absent = all are kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retention: Option<RetentionConfig>,
    #[serde(default)]
    pub simulated: SimulatedConfig,
    #[serde(default)]
    pub log: LogConfig,
    #[serde(default, skip_serializing_if = "Tolerance::is_empty")]
    pub tolerance: Tolerance,
    #[serde(default)]
    pub plots: PlotsConfig,
    /// Modbus TCP registers for a PLC; present = enabled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plc: Option<PlcConfig>,
    /// MQTT result/status/progress topics; present = enabled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mqtt: Option<MqttConfig>,
    /// A QIF 3.0 Results document with every result; present = enabled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qif: Option<QifConfig>,
    /// A Q-DAS AQDEF (DFQ) file with every result, and with `dir` its
    /// delivery into an import folder (the aqdef sink); present = enabled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aqdef: Option<AqdefConfig>,
    /// What to measure on an I++ DME server (`transport = "ipp"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ipp: Option<IppConfig>,
    /// The operator's web page, JSON API and /metrics; present = served.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub http: Option<HttpConfig>,
    /// The watched export folder (`transport = "folder"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub folder: Option<FolderConfig>,
}

/// What is wrong with a table: (table, key, sentence).
pub(crate) type Problem = Option<(&'static str, &'static str, String)>;

/// A configuration the daemon can run: checked whole, its transport
/// resolved once into the typed value the source is given.
#[derive(Clone, Debug, PartialEq)]
pub struct DaemonConfig {
    pub config: Config,
    pub transport: Transport,
    /// The table each transport key was read from (`instrument` for a
    /// deprecated flat one), for what is located at a key later.
    pub(crate) origins: Origins,
    /// Deprecated or unused keys and tables, located, in file order:
    /// `check-config` prints them and `run` logs them.
    pub warnings: Vec<ConfigError>,
}

impl DaemonConfig {
    /// Reads, checks and resolves the file at `path`; relative paths in it
    /// are taken from its directory.
    pub fn load(path: &Path) -> Result<DaemonConfig, ConfigError> {
        let text = read_config_text(path)?;
        DaemonConfig::load_text(&text, path)
    }

    /// [`DaemonConfig::load`] of `text`, the contents of the file `path`.
    fn load_text(text: &str, path: &Path) -> Result<DaemonConfig, ConfigError> {
        let mut cfg = Config::parse(text, path)?;
        cfg.resolve_paths(&base_dir(path));
        let at = Locator { text, origin: path };
        let resolved = cfg.resolve_transport().map_err(|f| f.locate(&at))?;
        if let Some((table, key, message)) = cfg.daemon_problem() {
            return Err(at.error(table, key, message));
        }
        if let Transport::Ipp { ipp, .. } = &resolved.transport {
            // A plan that cannot be opened is named at the key that names
            // it; what is wrong inside one, at its own file and line.
            if let Err(e) = std::fs::File::open(&ipp.plan) {
                let message = format!("the plan {} cannot be read: {e}", ipp.plan.display());
                return Err(at.error("ipp", "plan", message));
            }
            Plan::read(&ipp.plan)?;
        }
        if let Some(path) = &cfg.reference.nominal {
            if let Err(e) = std::fs::File::open(path) {
                let message = format!("the nominal {} cannot be read: {e}", path.display());
                return Err(at.error("reference", "nominal", message));
            }
        }
        if let Some(path) = &cfg.reference.cad {
            if let Err(e) = std::fs::File::open(path) {
                let message = format!("the CAD file {} cannot be read: {e}", path.display());
                return Err(at.error("reference", "cad", message));
            }
        }
        cfg.process_settings()?;
        let mut warnings: Vec<ConfigError> =
            resolved.warnings.iter().map(|w| w.locate(&at)).collect();
        warnings.sort_by_key(|w| w.line);
        Ok(DaemonConfig {
            config: cfg,
            transport: resolved.transport,
            origins: resolved.origins,
            warnings,
        })
    }
}

impl Config {
    /// Settings for the numerical pipeline. A nominal reference is read
    /// here, from its file (errors name it, and its line where it has one).
    pub fn process_settings(&self) -> Result<ProcessSettings, ConfigError> {
        let r = &self.reference;
        let reference = match (self.nominal_path(), &r.cad) {
            (_, Some(cad)) if r.surface == SurfaceChoice::Cad => {
                cad_reference(cad, r.face, r.align)?
            }
            (Some(path), _) => nominal_reference(&path, r.align)?,
            _ => crate::pipeline::Reference::Fit,
        };
        Ok(ProcessSettings {
            fit: self.fit.settings(),
            reference,
            filter: self.filter.settings(),
            parameters: self.parameters.settings(),
        })
    }

    /// The nominal file of `surface = "nominal"`: `[reference] nominal`,
    /// or with `transport = "ipp"` the `[ipp] plan`; `None` for the fit.
    pub(crate) fn nominal_path(&self) -> Option<PathBuf> {
        let ipp = (self.instrument.transport == TransportKind::Ipp)
            .then(|| self.ipp.as_ref().map(|i| i.plan.clone()))
            .flatten();
        match self.reference.surface {
            SurfaceChoice::Fit | SurfaceChoice::Cad => None,
            SurfaceChoice::Nominal => self.reference.nominal.clone().or(ipp),
        }
    }

    /// Parses configuration text; `origin` names the file in errors.
    pub fn parse(text: &str, origin: &Path) -> Result<Config, ConfigError> {
        let at = Locator { text, origin };
        // Every number within its range first (`bounds.rs`), then the types.
        let doc: toml::Table =
            toml::from_str(text).map_err(|e| ConfigError::from_toml(&e, text, origin))?;
        if let Some(e) = bounds::problem(&doc, &at) {
            return Err(e);
        }
        let mut cfg: Config =
            toml::from_str(text).map_err(|e| ConfigError::from_toml(&e, text, origin))?;
        service::instance_defaults(&mut cfg.state, &mut cfg.output, &doc, origin);
        if let Some((table, key, message)) = cfg.problem() {
            return Err(at.error(table, key, message));
        }
        Ok(cfg)
    }

    /// Reads and parses a configuration file; relative paths in it are
    /// taken relative to the file's own directory.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = read_config_text(path)?;
        let mut cfg = Config::parse(&text, path)?;
        cfg.resolve_paths(&base_dir(path));
        Ok(cfg)
    }

    /// Reads a configuration for the daemon: everything `load` checks, plus
    /// the instrument, scan, state and simulated tables (the transport
    /// resolved and dropped: [`DaemonConfig::load`] keeps it).
    pub fn load_daemon(path: &Path) -> Result<Config, ConfigError> {
        DaemonConfig::load(path).map(|d| d.config)
    }

    /// `[instrument]` and its transport's tables equal `other`'s: the
    /// running source took them at start.
    pub(crate) fn same_instrument(&self, other: &Config) -> bool {
        self.instrument == other.instrument
            && self.serial == other.serial
            && self.tcp == other.tcp
            && self.modbus == other.modbus
            && self.xyz == other.xyz
            && self.ipp == other.ipp
            && self.folder == other.folder
    }

    /// Takes `[instrument]` and the transport tables from `old` (a reload
    /// keeps what the running source uses).
    pub(crate) fn keep_instrument_of(&mut self, old: &Config) {
        self.instrument = old.instrument.clone();
        self.serial = old.serial.clone();
        self.tcp = old.tcp.clone();
        self.modbus = old.modbus.clone();
        self.xyz = old.xyz.clone();
        self.ipp = old.ipp.clone();
        self.folder = old.folder.clone();
    }

    /// Makes every relative path absolute against `base` (the config
    /// file's directory), so the daemon, `status` and `replay` find the
    /// same directories wherever they are started from.
    pub(crate) fn resolve_paths(&mut self, base: &Path) {
        self.resolve_paths_with(base, credentials::directory().as_deref());
    }

    /// `resolve_paths` with the credentials directory given: secret files
    /// (the MQTT password, CA, client certificate and key) are read from
    /// it where it is set (`credentials.rs` says which names).
    fn resolve_paths_with(&mut self, base: &Path, creds: Option<&Path>) {
        let abs = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = lexically_normal(&base.join(&*p));
            }
        };
        abs(&mut self.output.dir);
        abs(&mut self.state.dir);
        abs(&mut self.plots.font);
        if let Some(i) = &mut self.ipp {
            abs(&mut i.plan);
        }
        if let Some(n) = &mut self.reference.nominal {
            abs(n);
        }
        if let Some(c) = &mut self.reference.cad {
            abs(c);
        }
        if let Some(f) = &mut self.folder {
            f.resolve_paths(abs);
        }
        if let Some(s) = self.aqdef.as_mut().and_then(|a| a.sink.as_mut()) {
            abs(&mut s.dir);
        }
        if let Some(t) = self.http.as_mut().and_then(|h| h.token_file.as_mut()) {
            abs(t);
        }
        if let Some(m) = &mut self.mqtt {
            for p in [
                &mut m.password_file,
                &mut m.ca_file,
                &mut m.client_cert,
                &mut m.client_key,
            ]
            .into_iter()
            .flatten()
            {
                *p = credentials::resolve(p, base, creds);
            }
        }
    }

    /// Checks a configuration changed after loading (command-line
    /// overrides): the same rules as the file, named by `table.key`.
    pub fn check(&self) -> Result<(), String> {
        match self.problem() {
            Some((table, key, message)) => Err(format!("{table}.{key}: {message}")),
            None => Ok(()),
        }
    }

    /// The first problem of the tables every command uses.
    fn problem(&self) -> Problem {
        self.fit
            .problem()
            .or_else(|| self.filter.problem())
            .or_else(|| self.parameters.problem())
            .or_else(|| self.reference.problem(self.instrument.transport))
            .or_else(|| self.tolerance_problem())
            .or_else(|| self.mqtt.as_ref().and_then(|m| self.mqtt_problem(m)))
            .or_else(|| self.qif.as_ref().and_then(QifConfig::problem))
            .or_else(|| self.aqdef.as_ref().and_then(|a| self.aqdef_problem(a)))
            .or_else(|| self.retention.as_ref().and_then(RetentionConfig::problem))
    }

    fn aqdef_problem(&self, a: &AqdefConfig) -> Problem {
        if let Some(p) = a.problem() {
            return Some(p);
        }
        if self.qif.as_ref().is_some_and(|q| q.file == a.file) {
            return Some((
                "aqdef",
                "file",
                format!("{:?} is the [qif] file too; choose another name", a.file),
            ));
        }
        a.characteristics_problem(&self.tolerance, &self.filter.cutoffs_mm)
    }

    /// The first problem of the tables only the daemon uses.
    fn daemon_problem(&self) -> Problem {
        self.instrument
            .problem()
            .or_else(|| self.scan.problem())
            .or_else(|| self.scan.memory_problem(service::cgroup_memory_limit()))
            .or_else(|| self.plc.as_ref().and_then(PlcConfig::problem))
            .or_else(|| self.http.as_ref().and_then(HttpConfig::problem))
            .or_else(|| self.state.problem())
            .or_else(|| self.simulated.problem(self.scan.max_points))
            .or_else(|| self.ipp_problem())
            .or_else(|| self.folder_problem())
    }

    /// `[folder]`'s keys, checked whether or not the transport reads it.
    fn folder_problem(&self) -> Problem {
        self.folder.as_ref().and_then(FolderConfig::problem)
    }

    /// `[ipp]`'s keys, checked whether or not the transport reads it.
    fn ipp_problem(&self) -> Problem {
        self.ipp.as_ref().and_then(IppConfig::problem)
    }

    fn mqtt_problem(&self, m: &MqttConfig) -> Problem {
        if let Some((key, message)) = m.problem() {
            return Some(("mqtt", key, message));
        }
        if self.instrument.name.contains(['/', '+', '#']) {
            return Some((
                "instrument",
                "name",
                "is part of the MQTT topics and must not contain /, + or #".into(),
            ));
        }
        None
    }

    fn tolerance_problem(&self) -> Problem {
        let t = &self.tolerance;
        let positive = |v: Option<f64>| v.is_none_or(|x| x > 0.0 && x.is_finite());
        let length = "must be a positive length in mm";
        if !positive(t.form_max_abs_mm) {
            return Some(("tolerance", "form_max_abs_mm", length.into()));
        }
        if !positive(t.fit_rms_max_mm) {
            return Some(("tolerance", "fit_rms_max_mm", length.into()));
        }
        if !(t.min_coverage > 0.0 && t.min_coverage <= 1.0) {
            return Some(("tolerance", "min_coverage", "must be in (0, 1]".into()));
        }
        let cutoffs = &self.filter.cutoffs_mm;
        for fl in &t.filters {
            if !cutoffs.contains(&fl.cutoff_mm) {
                return Some((
                    "tolerance.filter",
                    "cutoff_mm",
                    format!(
                        "cut-off {} mm has limits but is not in [filter] cutoffs_mm {cutoffs:?}",
                        fl.cutoff_mm
                    ),
                ));
            }
            if !fl.limits().iter().all(|(_, _, v)| positive(*v)) {
                return Some((
                    "tolerance.filter",
                    "cutoff_mm",
                    format!(
                        "limits at {} mm must be positive numbers in the units their keys name (mm, %, mm3_per_mm2)",
                        fl.cutoff_mm
                    ),
                ));
            }
        }
        None
    }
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
        assert_eq!(c.fit.control_points, ControlPointsChoice::Auto);
        assert_eq!(c.filter.cutoffs_mm, vec![0.25, 0.8, 2.5]);
        assert_eq!(c.filter.laplacian, crate::mesh::MassKind::Meyer);
    }

    #[test]
    fn errors_name_file_line_column_and_key() {
        let e = parse("[fit]\ndegree = [3, 3]\ncontrol_pionts = [5, 5]\n").unwrap_err();
        let s = e.to_string();
        assert!(
            s.starts_with("part.toml:3:1: key fit.control_pionts"),
            "{s}"
        );
        assert!(
            s.contains("unknown key `control_pionts`: did you mean `control_points`?"),
            "{s}"
        );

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

    fn located(text: &str) -> (Option<usize>, String, String) {
        let e = parse(text).unwrap_err();
        (e.line, e.key.clone().unwrap_or_default(), e.message)
    }

    #[test]
    fn a_qif_file_must_be_a_plain_name_freeformd_does_not_write_itself() {
        for bad in [
            "/abs/x.qif",
            "../../../x.qif",
            "sub/x.qif",
            "result.json",
            "points.csv",
            "rough_0.8.png",
            ".hidden",
            "",
        ] {
            let (line, key, message) = located(&format!("[qif]\nfile = {bad:?}\n"));
            assert_eq!(
                (line, key.as_str()),
                (Some(2), "qif.file"),
                "{bad}: {message}"
            );
        }
        assert_eq!(
            parse("[qif]\nfile = \"part-7.qif\"\n")
                .unwrap()
                .qif
                .unwrap()
                .file,
            "part-7.qif"
        );
    }

    #[test]
    fn the_aqdef_table_is_checked_and_located() {
        let c = parse("[aqdef]\n").unwrap().aqdef.unwrap();
        assert_eq!(
            (c.file.as_str(), c.part_number.as_str(), c.sink.is_none()),
            ("result.dfq", "FREEFORM", true)
        );
        let tol = "[tolerance]\nfit_rms_max_mm = 0.1\n";
        for (text, line, key) in [
            ("[aqdef]\nfile = \"../x.dfq\"\n", 2, "aqdef.file"),
            ("[aqdef]\nfile = \"points.csv\"\n", 2, "aqdef.file"),
            (
                "[qif]\nfile = \"r.x\"\n[aqdef]\nfile = \"r.x\"\n",
                4,
                "aqdef.file",
            ),
            ("[aqdef]\npart_number = \"\"\n", 2, "aqdef.part_number"),
            ("[aqdef]\npart_number = \"零件\"\n", 2, "aqdef.part_number"),
            (
                "[aqdef]\npart_description = \"a\\u0014b\"\n",
                2,
                "aqdef.part_description",
            ),
            ("[aqdef]\ndir = \"\"\n", 2, "aqdef.dir"),
            ("[aqdef]\nfiel = \"x\"\n", 2, "aqdef.fiel"),
            (
                "[aqdef]\n[aqdef.characteristics.\"fit rms\"]\nnumber = \"1\"\n",
                1,
                "aqdef.characteristics",
            ),
            (
                "[aqdef]\n[aqdef.characteristics.\"roughness Sa at 0.3 mm\"]\nnumber = \"1\"\n",
                1,
                "aqdef.characteristics",
            ),
        ] {
            let (l, k, m) = located(&format!("{tol}{text}"));
            assert_eq!((l, k.as_str()), (Some(line + 2), key), "{text}: {m}");
        }
        // Two characteristics with one number.
        let (_, k, m) = located(&format!(
            "{tol}form_max_abs_mm = 1\n[aqdef]\n[aqdef.characteristics.\"fit RMS\"]\nnumber = \"FORM\"\n"
        ));
        assert_eq!(k, "aqdef.characteristics");
        assert!(m.contains("the same number"), "{m}");
        // A prefix that makes a default number longer than K2001 allows.
        let (_, k, _) = located(&format!(
            "{tol}[aqdef]\nnumber_prefix = \"0123456789abcd\"\n"
        ));
        assert_eq!(k, "aqdef.number_prefix");
        let c = parse(&format!(
            "{tol}[aqdef]\nall_parameters = true\ndir = \"/srv/qdas\"\n[aqdef.characteristics.\"roughness Sa at 0.8 mm\"]\ndescription = \"Rauheit Sa\"\n"
        ))
        .unwrap();
        let a = c.aqdef.as_ref().unwrap();
        let keys = a.keys(&c.tolerance, &c.filter.cutoffs_mm);
        assert_eq!(keys.len(), 2 + 3 * 2 * crate::areal::Parameter::ALL.len());
        let sa = crate::verdict::CheckKey::Areal {
            component: crate::verdict::Component::Roughness,
            parameter: crate::areal::Parameter::Sa,
            cutoff_mm: 0.8,
        };
        assert_eq!(
            (a.number(sa), a.description(sa)),
            ("R-Sa-0.8".into(), "Rauheit Sa".into())
        );
    }

    #[test]
    fn an_instrument_name_is_short_and_made_of_safe_characters() {
        let long = "a".repeat(300);
        for bad in ["cmm\u{0}01", long.as_str(), "cmm 01", "../x", ".cmm", "ü"] {
            let mut cfg = parse("").unwrap();
            cfg.instrument.name = bad.into();
            // The name is checked by the daemon's validation (load_daemon).
            let p = cfg.daemon_problem().unwrap();
            assert_eq!((p.0, p.1), ("instrument", "name"), "{bad:?}: {}", p.2);
        }
    }

    #[test]
    fn retention_limits_are_optional_and_checked_at_their_line() {
        assert_eq!(parse("").unwrap().retention, None);
        let r = parse("[retention]\n").unwrap().retention.unwrap();
        assert_eq!((r.keep_days, r.max_bytes, r.keep()), (None, None, None));
        let r = parse("[retention]\nkeep_days = 1.5\nmax_bytes = 20_000_000_000\n")
            .unwrap()
            .retention
            .unwrap();
        assert_eq!(r.max_bytes, Some(20_000_000_000));
        assert_eq!(r.keep(), Some(std::time::Duration::from_secs(129_600)));
        for (text, line, key) in [
            ("[retention]\nkeep_days = 0\n", 2, "retention.keep_days"),
            ("[retention]\nkeep_days = -3\n", 2, "retention.keep_days"),
            ("[retention]\nkeep_days = nan\n", 2, "retention.keep_days"),
            ("[retention]\nkeep_days = 1e9\n", 2, "retention.keep_days"),
            ("[retention]\n\nmax_bytes = 0\n", 3, "retention.max_bytes"),
            ("[retention]\nmax_bytes = -1\n", 2, "retention.max_bytes"),
            (
                "[retention]\nmax_bytes = \"20 GB\"\n",
                2,
                "retention.max_bytes",
            ),
            ("[retention]\nkeep = 3\n", 2, "retention.keep"),
        ] {
            let (l, k, m) = located(text);
            assert_eq!((l, k.as_str()), (Some(line), key), "{text}: {m}");
        }
        let (_, _, m) = located("[retention]\nkeep_days = 0\n");
        assert!(m.contains("above 0 and at most 36525 (days)"), "{m}");
    }

    #[test]
    fn cutoffs_must_be_sane_and_distinct() {
        let (_, key, message) = located("[filter]\ncutoffs_mm = [1e308]\n");
        assert_eq!(key, "filter.cutoffs_mm", "{message}");
        let (_, key, message) = located("[filter]\ncutoffs_mm = [0.8, 2.5, 0.8]\n");
        assert_eq!(key, "filter.cutoffs_mm");
        assert!(message.contains("0.8 mm is listed twice"), "{message}");
        let (_, key, _) = located("[filter]\ncutoffs_mm = []\n");
        assert_eq!(key, "filter.cutoffs_mm");
    }

    #[test]
    fn steps_beyond_what_a_scheme_takes_are_refused_by_check_config() {
        let (line, key, message) = located("[filter]\nscheme = \"chebyshev\"\nsteps = 100000\n");
        assert_eq!((line, key.as_str()), (Some(3), "filter.steps"), "{message}");
        let (_, key, _) = located("[filter]\nscheme = \"backward-euler\"\nsteps = 100000000\n");
        assert_eq!(key, "filter.steps");
        assert!(parse("[filter]\nscheme = \"backward-euler\"\nsteps = 200\n").is_ok());
    }

    #[test]
    fn max_points_is_capped_and_checked_against_the_memory_limit() {
        let (_, key, message) = located("[scan]\nmax_points = 100_000_000_000\n");
        assert_eq!(key, "scan.max_points", "{message}");
        let cfg = parse("[scan]\nmax_points = 4_000_000\n").unwrap();
        assert!(cfg.scan.memory_problem(None).is_none());
        let p = cfg.scan.memory_problem(Some(2 << 30)).unwrap();
        assert!(p.2.contains("lower max_points to 3067833"), "{}", p.2);
        // The default fits a 2 GiB unit.
        assert!(Config::default()
            .scan
            .memory_problem(Some(2 << 30))
            .is_none());
    }

    #[test]
    fn relative_paths_are_taken_from_the_config_files_directory() {
        let dir = std::env::temp_dir().join(format!("freeformd-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("cmm.toml");
        std::fs::write(
            &file,
            "[instrument]\ntransport = \"simulated\"\n[output]\ndir = \"out\"\n[state]\ndir = \"/abs/state\"\n",
        )
        .unwrap();
        let cfg = Config::load_daemon(&file).unwrap();
        assert_eq!(cfg.output.dir, dir.join("out"));
        assert_eq!(cfg.state.dir, Path::new("/abs/state"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
    #[test]
    fn mqtt_secrets_are_read_from_the_credentials_directory_under_systemd() {
        let text = "[instrument]\ntransport = \"simulated\"\n[mqtt]\nusername = \"u\"\npassword_file = \"mqtt.pass\"\ntls = true\nca_file = \"/etc/ssl/plant-ca.pem\"\nclient_cert = \"/run/credentials/freeformd@cmm-01.service/cert.pem\"\nclient_key = \"key.pem\"\n";
        let mut cfg = Config::parse(text, Path::new("cmm-02.toml")).unwrap();
        let creds = Path::new("/run/credentials/freeformd@cmm-02.service");
        cfg.resolve_paths_with(Path::new("/etc/freeformd"), Some(creds));
        let m = cfg.mqtt.unwrap();
        assert_eq!(m.password_file.unwrap(), creds.join("mqtt.pass"));
        assert_eq!(m.ca_file.unwrap(), Path::new("/etc/ssl/plant-ca.pem"));
        assert_eq!(m.client_cert.unwrap(), creds.join("cert.pem"));
        assert_eq!(m.client_key.unwrap(), creds.join("key.pem"));
    }
}
