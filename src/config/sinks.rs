//! The sink tables: `[mqtt]`, `[plc]`, `[qif]` and `[aqdef]`. A table's
//! presence enables its sink.

use super::Problem;
use crate::protocol::modbus_map::WordOrder;
use crate::verdict::{CheckKey, Tolerance};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// `[mqtt]`: present = enabled.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MqttConfig {
    #[serde(default = "default_host")]
    pub host: String,
    /// 1883, or 8883 with `tls`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub port: Option<u16>,
    /// Default `freeformd-<instrument>`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub client_id: Option<String>,
    #[serde(default = "default_prefix")]
    pub topic_prefix: String,
    #[serde(default = "default_keep_alive")]
    pub keep_alive_s: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub username: Option<String>,
    /// Never echoed into result.json; prefer `password_file`.
    #[serde(default, skip_serializing)]
    pub password: Option<String>,
    /// A file holding the password (trailing newline ignored).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub password_file: Option<PathBuf>,
    #[serde(default)]
    pub tls: bool,
    /// PEM CA bundle that signs the broker's certificate; default the
    /// system bundle.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ca_file: Option<PathBuf>,
    /// PEM client certificate and key, for brokers that require them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub client_cert: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub client_key: Option<PathBuf>,
    #[serde(default = "default_backoff_min")]
    pub backoff_min_ms: u64,
    #[serde(default = "default_backoff_max")]
    pub backoff_max_ms: u64,
    /// A result without PUBACK for this long: the session is dropped and
    /// the result sent again on the next one.
    #[serde(default = "default_ack_timeout")]
    pub ack_timeout_ms: u64,
    #[serde(default = "default_progress_interval")]
    pub progress_interval_ms: u64,
}

fn default_host() -> String {
    "127.0.0.1".into()
}
fn default_prefix() -> String {
    "freeformd".into()
}
fn default_keep_alive() -> u64 {
    30
}
fn default_backoff_min() -> u64 {
    500
}
fn default_backoff_max() -> u64 {
    30_000
}
fn default_ack_timeout() -> u64 {
    10_000
}
fn default_progress_interval() -> u64 {
    1000
}

impl MqttConfig {
    pub fn port(&self) -> u16 {
        self.port.unwrap_or(if self.tls { 8883 } else { 1883 })
    }

    /// `host:port`, for logs and messages.
    pub fn broker(&self) -> String {
        format!("{}:{}", self.host, self.port())
    }

    pub fn topic(&self, instrument: &str, leaf: &str) -> String {
        format!("{}/{instrument}/{leaf}", self.topic_prefix)
    }

    /// What makes this configuration unusable, as (key, message).
    pub fn problem(&self) -> Option<(&'static str, String)> {
        let bad_topic = |s: &str| s.is_empty() || s.contains(['+', '#', '\0']);
        if bad_topic(&self.topic_prefix) {
            return Some((
                "topic_prefix",
                "must be non-empty without the wildcards + and #".into(),
            ));
        }
        if self.host.is_empty() {
            return Some(("host", "must name the broker".into()));
        }
        if self.keep_alive_s == 0 || self.keep_alive_s > 65_535 {
            return Some(("keep_alive_s", "must be between 1 and 65535 s".into()));
        }
        if self.backoff_min_ms == 0 || self.backoff_max_ms < self.backoff_min_ms {
            return Some((
                "backoff_max_ms",
                "needs 0 < backoff_min_ms <= backoff_max_ms".into(),
            ));
        }
        if self.ack_timeout_ms == 0 {
            return Some(("ack_timeout_ms", "must be positive".into()));
        }
        if self.password.is_some() && self.password_file.is_some() {
            return Some((
                "password_file",
                "give either password or password_file, not both".into(),
            ));
        }
        if self.username.is_none() {
            if self.password.is_some() {
                return Some(("password", "a password needs a username".into()));
            }
            if self.password_file.is_some() {
                return Some(("password_file", "a password needs a username".into()));
            }
        }
        if self.client_cert.is_some() != self.client_key.is_some() {
            return Some((
                "client_key",
                "client_cert and client_key go together".into(),
            ));
        }
        if !self.tls {
            if self.ca_file.is_some() {
                return Some(("ca_file", "certificates need tls = true".into()));
            }
            if self.client_cert.is_some() {
                return Some(("client_cert", "certificates need tls = true".into()));
            }
        }
        None
    }
}

/// `[plc]`: present = enabled.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlcConfig {
    /// Listen address; loopback by default (put a gateway in front for a
    /// plant network).
    #[serde(default = "default_listen")]
    pub listen: String,
    #[serde(default)]
    pub word_order: WordOrder,
    /// Connections served at once; more are accepted and closed at once.
    #[serde(default = "default_plc_connections")]
    pub max_connections: usize,
    /// A connection that sends no request for this long is closed.
    #[serde(default = "default_plc_idle")]
    pub idle_timeout_s: u64,
}

fn default_listen() -> String {
    "127.0.0.1:1503".into()
}
fn default_plc_connections() -> usize {
    16
}
fn default_plc_idle() -> u64 {
    60
}

/// The most PLC connections a configuration may ask for (each costs a
/// descriptor; the unit allows 1024).
pub const MAX_PLC_CONNECTIONS: usize = 256;

impl PlcConfig {
    pub(super) fn problem(&self) -> Problem {
        if self.max_connections == 0 || self.max_connections > MAX_PLC_CONNECTIONS {
            return Some((
                "plc",
                "max_connections",
                format!("must be between 1 and {MAX_PLC_CONNECTIONS}"),
            ));
        }
        if self.idle_timeout_s == 0 || self.idle_timeout_s > 86_400 {
            return Some((
                "plc",
                "idle_timeout_s",
                "must be between 1 and 86400 s".into(),
            ));
        }
        if self.listen.parse::<std::net::SocketAddr>().is_err() {
            return Some((
                "plc",
                "listen",
                format!("{:?} is not an address like 127.0.0.1:1503", self.listen),
            ));
        }
        None
    }
}

/// `[qif]`: present = a QIF document is written with every result.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct QifConfig {
    /// File name inside the result directory.
    #[serde(default = "default_file")]
    pub file: String,
}

fn default_file() -> String {
    "result.qif".into()
}

/// File names freeformd writes itself into a result directory: a
/// configured file may not take one of them.
pub const RESERVED_FILE_NAMES: [&str; 6] = [
    "result.json",
    "failure.json",
    "points.csv",
    "scan.csv",
    "grid.json",
    "lock",
];

/// Whether `name` is one of the figures written with every result
/// (`residual`, `smooth_<λc>`, `rough_<λc>` as PNG and SVG).
pub fn is_figure_name(name: &str) -> bool {
    [".png", ".svg"].iter().any(|x| name.ends_with(x))
        && ["residual", "smooth_", "rough_", "surface_3d"]
            .iter()
            .any(|p| name.starts_with(p))
}

/// Why `name` cannot be a file inside a result directory, if it cannot: it
/// must be a plain name (no separator, not `.` or `..`, no NUL), at most
/// 255 bytes, and not one of the files freeformd writes (the figures
/// included).
pub fn plain_file_name_problem(name: &str) -> Option<String> {
    if name.is_empty() || name == "." || name == ".." {
        return Some(format!("{name:?} is not a file name"));
    }
    if name.contains(['/', '\\', '\0']) {
        return Some(format!(
            "{name:?} must be a plain file name inside the result directory (no path separators)"
        ));
    }
    if name.len() > 255 {
        return Some("a file name is at most 255 bytes".into());
    }
    if RESERVED_FILE_NAMES.contains(&name) || is_figure_name(name) || name.starts_with('.') {
        return Some(format!(
            "{name:?} is a file freeformd writes itself (or a hidden temporary); choose another name"
        ));
    }
    None
}

impl QifConfig {
    pub(super) fn problem(&self) -> Problem {
        plain_file_name_problem(&self.file).map(|m| ("qif", "file", m))
    }
}

/// `[aqdef]`: present = a Q-DAS AQDEF file (DFQ) is written with every
/// result; with `dir` it is also delivered into that folder (a Q-DAS import
/// folder) from its outbox.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AqdefConfig {
    /// File name inside the result directory.
    #[serde(default = "default_dfq_file")]
    pub file: String,
    /// K1001, the part number.
    #[serde(default = "default_part_number")]
    pub part_number: String,
    /// K1002, the part description.
    #[serde(default = "default_part_description")]
    pub part_description: String,
    /// Put before every default characteristic number (K2001).
    #[serde(default)]
    pub number_prefix: String,
    /// Every reported parameter is a characteristic, not only the limited
    /// ones.
    #[serde(default)]
    pub all_parameters: bool,
    /// Number (K2001) and description (K2002) per characteristic, keyed by
    /// its name as result.json's checks spell it ("fit RMS",
    /// "roughness Sa at 0.8 mm").
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub characteristics: BTreeMap<String, AqdefCharacteristic>,
    /// A folder each result's DFQ is copied into (atomically, at least
    /// once): the queued `aqdef` sink.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dir: Option<PathBuf>,
}

/// `[aqdef.characteristics."<name>"]`.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AqdefCharacteristic {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub number: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

fn default_dfq_file() -> String {
    "result.dfq".into()
}
fn default_part_number() -> String {
    "FREEFORM".into()
}
fn default_part_description() -> String {
    "freeform surface".into()
}

/// Longest K1001 (part number).
pub const AQDEF_PART_NUMBER_MAX: usize = 30;
/// Longest K1002 (part description) and K2002 (characteristic description).
pub const AQDEF_DESCRIPTION_MAX: usize = 80;
/// Longest K2001 (characteristic number).
pub const AQDEF_NUMBER_MAX: usize = 20;

/// Why `text` cannot be an AQDEF text field of at most `max` characters:
/// the file is ISO 8859-1 and one field per line, so only printable Latin-1
/// characters (no control characters, which include the value separators
/// 0x0F and 0x14).
pub fn aqdef_text_problem(text: &str, max: usize) -> Option<String> {
    if let Some(c) = text.chars().find(|&c| c as u32 > 0xFF) {
        return Some(format!(
            "{text:?}: {c:?} is not in ISO 8859-1, the character set of AQDEF files"
        ));
    }
    if text.chars().any(|c| c.is_control()) {
        return Some(format!("{text:?} holds a control character"));
    }
    if text.chars().count() > max {
        return Some(format!("{text:?} is longer than {max} characters"));
    }
    None
}

impl AqdefConfig {
    /// The characteristics of every DFQ, in file order: each check
    /// `tolerance` can make (a limit), or with `all_parameters` every
    /// reported number, over the cut-offs `cutoffs`. The set depends on the
    /// configuration only, so a characteristic keeps its number (K2001)
    /// from part to part.
    pub fn keys(&self, tolerance: &Tolerance, cutoffs: &[f64]) -> Vec<CheckKey> {
        CheckKey::all(cutoffs)
            .into_iter()
            .filter(|k| self.all_parameters || tolerance.limit(*k).is_some())
            .collect()
    }

    /// K2001 of `key`: the configured number, or the prefix and the key's
    /// code (`FIT-RMS`, `R-Sa-0.8`).
    pub fn number(&self, key: CheckKey) -> String {
        self.characteristics
            .get(&key.display())
            .and_then(|c| c.number.clone())
            .unwrap_or_else(|| format!("{}{}", self.number_prefix, key.code()))
    }

    /// K2002 of `key`: the configured description, or the check's name.
    pub fn description(&self, key: CheckKey) -> String {
        self.characteristics
            .get(&key.display())
            .and_then(|c| c.description.clone())
            .unwrap_or_else(|| key.display())
    }

    /// Problems that need the cut-offs and limits: names that are no
    /// characteristic, numbers too long or given twice.
    pub(super) fn characteristics_problem(
        &self,
        tolerance: &Tolerance,
        cutoffs: &[f64],
    ) -> Problem {
        let possible: Vec<String> = CheckKey::all(cutoffs).iter().map(|k| k.display()).collect();
        if let Some(name) = self.characteristics.keys().find(|n| !possible.contains(n)) {
            return Some((
                "aqdef",
                "characteristics",
                format!(
                    "{name:?} is not a characteristic: the names are those of result.json's checks, \"form max |residual|\", \"fit RMS\", \"roughness Sa at {} mm\", ... over [filter] cutoffs_mm",
                    cutoffs.first().copied().unwrap_or(0.8)
                ),
            ));
        }
        let mut seen = BTreeMap::new();
        for k in self.keys(tolerance, cutoffs) {
            let n = self.number(k);
            if let Some(m) = aqdef_text_problem(&n, AQDEF_NUMBER_MAX) {
                return Some(("aqdef", "number_prefix", m));
            }
            if let Some(other) = seen.insert(n.clone(), k.display()) {
                return Some((
                    "aqdef",
                    "characteristics",
                    format!("{:?} and {other:?} have the same number {n:?}", k.display()),
                ));
            }
        }
        None
    }

    /// Problems of the table on its own (the characteristic names are
    /// checked with the cut-offs, in `Config`).
    pub(super) fn problem(&self) -> Problem {
        if let Some(m) = plain_file_name_problem(&self.file) {
            return Some(("aqdef", "file", m));
        }
        if self.part_number.is_empty() {
            return Some(("aqdef", "part_number", "must not be empty".into()));
        }
        if let Some(m) = aqdef_text_problem(&self.part_number, AQDEF_PART_NUMBER_MAX) {
            return Some(("aqdef", "part_number", m));
        }
        if let Some(m) = aqdef_text_problem(&self.part_description, AQDEF_DESCRIPTION_MAX) {
            return Some(("aqdef", "part_description", m));
        }
        if let Some(m) = aqdef_text_problem(&self.number_prefix, AQDEF_NUMBER_MAX) {
            return Some(("aqdef", "number_prefix", m));
        }
        for c in self.characteristics.values() {
            if let Some(n) = &c.number {
                let m = if n.is_empty() {
                    Some("a characteristic number must not be empty".into())
                } else {
                    aqdef_text_problem(n, AQDEF_NUMBER_MAX)
                };
                if let Some(m) = m {
                    return Some(("aqdef", "characteristics", m));
                }
            }
            if let Some(d) = &c.description {
                if let Some(m) = aqdef_text_problem(d, AQDEF_DESCRIPTION_MAX) {
                    return Some(("aqdef", "characteristics", m));
                }
            }
        }
        if self.dir.as_ref().is_some_and(|d| d.as_os_str().is_empty()) {
            return Some(("aqdef", "dir", "must name a folder".into()));
        }
        None
    }
}
