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
}

fn default_http_listen() -> String {
    "127.0.0.1:8080".into()
}
fn default_trend_parts() -> usize {
    100
}

impl Default for HttpConfig {
    fn default() -> Self {
        HttpConfig {
            listen: default_http_listen(),
            token: None,
            token_file: None,
            trend_parts: default_trend_parts(),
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
        None
    }

    /// The token, from `token` or the first line of `token_file`.
    pub fn read_token(&self) -> Result<Option<String>, String> {
        if let Some(t) = &self.token {
            return Ok(Some(t.clone()));
        }
        let Some(path) = &self.token_file else {
            return Ok(None);
        };
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("http.token_file {}: {e}", path.display()))?;
        match text.lines().next().map(str::trim) {
            Some(t) if !t.is_empty() => Ok(Some(t.to_string())),
            _ => Err(format!("http.token_file {} is empty", path.display())),
        }
    }
}
