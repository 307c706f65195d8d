//! `[http]`: the operator's web page, the JSON API and `/metrics`.

use super::Problem;
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::PathBuf;

/// `[http]`: present = served.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct HttpConfig {
    /// Listen address; loopback by default. Any other address needs a
    /// token.
    #[serde(default = "default_http_listen")]
    pub listen: String,
    /// The access token (bearer header, or the cookie `/login?token=` sets).
    /// Never serialised: the configuration echo in every result.json and
    /// `check-config`'s output must not carry it.
    #[serde(default, skip_serializing)]
    pub token: Option<String>,
    /// A file holding the token (first line), instead of `token`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token_file: Option<PathBuf>,
    /// Parts the page's trend charts show.
    #[serde(default = "default_trend_parts")]
    pub trend_parts: usize,
    /// Connections served at once; one more is closed as it is accepted.
    /// Held below the process's descriptor limit whatever it says.
    #[serde(default = "default_max_connections")]
    pub max_connections: usize,
    /// Time a request head has from its first byte to its end.
    #[serde(default = "default_header_timeout_ms")]
    pub header_timeout_ms: u64,
    /// Time a connection may wait for a request without a byte moving
    /// (before the first, between kept-alive ones, a reader that stopped).
    #[serde(default = "default_idle_timeout_ms")]
    pub idle_timeout_ms: u64,
    /// Largest request body (the API only reads; a larger one is 413).
    #[serde(default = "default_max_body_bytes")]
    pub max_body_bytes: u64,
}

/// Most `[http] max_connections` (each is a descriptor and a task).
pub(crate) const MAX_HTTP_CONNECTIONS: usize = 4096;
/// Most `[http] header_timeout_ms` and `idle_timeout_ms` (10 minutes).
pub(crate) const MAX_HTTP_TIMEOUT_MS: u64 = 600_000;
/// Most `[http] max_body_bytes` (1 MiB).
pub(crate) const MAX_HTTP_BODY_BYTES: u64 = 1 << 20;

fn default_http_listen() -> String {
    "127.0.0.1:8080".into()
}
fn default_trend_parts() -> usize {
    100
}
fn default_max_connections() -> usize {
    64
}
fn default_header_timeout_ms() -> u64 {
    5_000
}
fn default_idle_timeout_ms() -> u64 {
    5_000
}
fn default_max_body_bytes() -> u64 {
    64 << 10
}

impl Default for HttpConfig {
    fn default() -> Self {
        HttpConfig {
            listen: default_http_listen(),
            token: None,
            token_file: None,
            trend_parts: default_trend_parts(),
            max_connections: default_max_connections(),
            header_timeout_ms: default_header_timeout_ms(),
            idle_timeout_ms: default_idle_timeout_ms(),
            max_body_bytes: default_max_body_bytes(),
        }
    }
}

impl HttpConfig {
    pub(super) fn problem(&self) -> Problem {
        let Ok(addr) = self.listen.parse::<SocketAddr>() else {
            return Some((
                "http",
                "listen",
                format!("{:?} is not an address like 127.0.0.1:8080", self.listen),
            ));
        };
        if self.token.is_some() && self.token_file.is_some() {
            return Some((
                "http",
                "token_file",
                "set token or token_file, not both".into(),
            ));
        }
        if self.token.as_ref().is_some_and(|t| t.trim().is_empty()) {
            return Some(("http", "token", "must not be empty".into()));
        }
        if let Some(m) = self.token.as_deref().and_then(token_problem) {
            return Some(("http", "token", m));
        }
        if !addr.ip().is_loopback() && self.token.is_none() && self.token_file.is_none() {
            return Some((
                "http",
                "listen",
                format!(
                    "{} is not a loopback address: set token or token_file so that only people with it get in",
                    self.listen
                ),
            ));
        }
        if self.trend_parts == 0 || self.trend_parts > 10_000 {
            return Some(("http", "trend_parts", "must be between 1 and 10000".into()));
        }
        self.limits_problem()
    }

    fn limits_problem(&self) -> Problem {
        let between = |key: &'static str, v: u64, lo: u64, hi: u64| {
            (v < lo || v > hi).then(|| {
                (
                    "http",
                    key,
                    format!("is {v}; it must be between {lo} and {hi}"),
                )
            })
        };
        between(
            "max_connections",
            self.max_connections as u64,
            1,
            MAX_HTTP_CONNECTIONS as u64,
        )
        .or_else(|| {
            between(
                "header_timeout_ms",
                self.header_timeout_ms,
                100,
                MAX_HTTP_TIMEOUT_MS,
            )
        })
        .or_else(|| {
            between(
                "idle_timeout_ms",
                self.idle_timeout_ms,
                100,
                MAX_HTTP_TIMEOUT_MS,
            )
        })
        .or_else(|| {
            between(
                "max_body_bytes",
                self.max_body_bytes,
                0,
                MAX_HTTP_BODY_BYTES,
            )
        })
    }

    /// The token, from `token` or the first line of `token_file`.
    pub(crate) fn read_token(&self) -> Result<Option<String>, String> {
        if let Some(t) = &self.token {
            return Ok(Some(t.clone()));
        }
        let Some(path) = &self.token_file else {
            return Ok(None);
        };
        // The first line is all that is wanted: a huge or endless file
        // is not read past 4 KiB.
        let mut text = String::new();
        std::fs::File::open(path)
            .and_then(|f| {
                std::io::Read::read_to_string(&mut std::io::Read::take(f, 4096), &mut text)
            })
            .map_err(|e| format!("http.token_file {}: {e}", path.display()))?;
        match text.lines().next().map(str::trim) {
            Some(t) if !t.is_empty() => match token_problem(t) {
                None => Ok(Some(t.to_string())),
                Some(m) => Err(format!("http.token_file {}: the token {m}", path.display())),
            },
            _ => Err(format!(
                "http.token_file {} is empty: its first line is the token",
                path.display()
            )),
        }
    }
}

/// A token a client can send: a header value loses white space at its
/// ends (so `"abc "` could never match) and holds no control characters.
fn token_problem(t: &str) -> Option<String> {
    if t.trim() != t {
        return Some("has white space at its start or end, which no client can send".into());
    }
    if t.chars().any(|c| c.is_control() || !c.is_ascii()) {
        return Some("must be printable ASCII (it is sent in an HTTP header)".into());
    }
    None
}
