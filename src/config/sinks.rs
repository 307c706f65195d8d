//! The sink tables: `[mqtt]` and `[plc]`, and the aqdef sink's key of
//! `[aqdef]` (`dir`; the DFQ format's keys are in `output.rs`). A table's
//! presence enables its sink.

use super::Problem;
use crate::protocol::modbus_map::WordOrder;
use serde::{Deserialize, Serialize};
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
    pub(crate) client_id: Option<String>,
    #[serde(default = "default_prefix")]
    pub(crate) topic_prefix: String,
    #[serde(default = "default_keep_alive")]
    pub(crate) keep_alive_s: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) username: Option<String>,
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
    pub(crate) ca_file: Option<PathBuf>,
    /// PEM client certificate and key, for brokers that require them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) client_cert: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) client_key: Option<PathBuf>,
    #[serde(default = "default_backoff_min")]
    pub(crate) backoff_min_ms: u64,
    #[serde(default = "default_backoff_max")]
    pub(crate) backoff_max_ms: u64,
    /// A result without PUBACK for this long: the session is dropped and
    /// the result sent again on the next one.
    #[serde(default = "default_ack_timeout")]
    pub(crate) ack_timeout_ms: u64,
    #[serde(default = "default_progress_interval")]
    pub(crate) progress_interval_ms: u64,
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
pub(crate) const MAX_PLC_CONNECTIONS: usize = 256;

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

/// The aqdef sink's part of `[aqdef]`, its `dir`: the folder (a Q-DAS
/// import folder) each result's DFQ is copied into from the sink's outbox,
/// atomically and at least once. The rest of the table describes the DFQ
/// file itself (`output.rs`).
#[derive(Clone, Debug, PartialEq)]
pub struct AqdefSinkConfig {
    pub dir: PathBuf,
}

impl AqdefSinkConfig {
    pub(super) fn problem(&self) -> Problem {
        if self.dir.as_os_str().is_empty() {
            return Some(("aqdef", "dir", "must name a folder".into()));
        }
        None
    }
}
