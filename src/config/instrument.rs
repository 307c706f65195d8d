//! `[instrument]`: which device and how to talk to it.

use super::Problem;
use crate::protocol::cmml::ScanOrder;
use crate::protocol::modbus_map::WordOrder;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// `transport = ...`
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum TransportKind {
    Serial,
    ModbusTcp,
    ModbusRtu,
    Simulated,
    /// An I++ DME server (`address`, port 1294 by default); `[ipp]` says what to measure.
    Ipp,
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
    #[serde(default)]
    pub word_order: WordOrder,
    #[serde(default = "default_poll_interval")]
    pub poll_interval_ms: u64,
    #[serde(default = "default_timeout")]
    pub timeout_ms: u64,
    /// Serial line protocol: "cmml" (CMML/1) or "xyz" (plain point lists).
    #[serde(default = "default_protocol")]
    pub protocol: LineProtocol,
    /// xyz: field separator, "auto" (commas, semicolons or whitespace) or
    /// a single character.
    #[serde(default)]
    pub separator: Separator,
    /// xyz: lines to skip at the start of every grid (a controller's header).
    #[serde(default)]
    pub skip_header: usize,
    /// xyz: lattice size; a grid ends after nu * nv points.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lattice: Option<[u32; 2]>,
    /// xyz: "raster" or "serpentine" order of the points in the lattice.
    #[serde(default = "default_order")]
    pub order: ScanOrder,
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

/// `separator = "auto" | "<one character>"` of the xyz point lists.
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(try_from = "String", into = "String")]
pub enum Separator {
    /// Commas, semicolons or whitespace.
    #[default]
    Auto,
    Char(char),
}

impl Separator {
    /// The one character, or `None` for auto.
    pub fn char(self) -> Option<char> {
        match self {
            Separator::Auto => None,
            Separator::Char(c) => Some(c),
        }
    }
}

impl TryFrom<String> for Separator {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        let mut chars = s.chars();
        match (s.as_str(), chars.next(), chars.next()) {
            ("auto", _, _) => Ok(Separator::Auto),
            (_, Some(c), None) => Ok(Separator::Char(c)),
            _ => Err(format!("{s:?} is neither \"auto\" nor a single character")),
        }
    }
}

impl From<Separator> for String {
    fn from(s: Separator) -> String {
        match s {
            Separator::Auto => "auto".into(),
            Separator::Char(c) => c.to_string(),
        }
    }
}

fn default_protocol() -> LineProtocol {
    LineProtocol::Cmml
}
fn default_order() -> ScanOrder {
    ScanOrder::Raster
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
            word_order: WordOrder::default(),
            poll_interval_ms: default_poll_interval(),
            timeout_ms: default_timeout(),
            protocol: default_protocol(),
            separator: Separator::Auto,
            skip_header: 0,
            lattice: None,
            order: default_order(),
            idle_gap_ms: default_idle_gap(),
        }
    }
}

/// Longest instrument name (it names a directory and MQTT topics).
pub const MAX_NAME_LEN: usize = 64;

impl InstrumentConfig {
    pub(super) fn problem(&self) -> Problem {
        self.link_problem()
            .or_else(|| self.xyz_problem())
            .or_else(|| self.name_problem())
            .or_else(|| {
                if self.baud == 0 {
                    Some(("instrument", "baud", "must be positive".into()))
                } else if self.timeout_ms == 0 {
                    Some(("instrument", "timeout_ms", "must be positive".into()))
                } else {
                    None
                }
            })
    }

    /// The device each transport needs.
    fn link_problem(&self) -> Problem {
        match self.transport {
            TransportKind::Serial | TransportKind::ModbusRtu if self.path.is_none() => Some((
                "instrument",
                "path",
                format!(
                    "transport {:?} needs the serial device, e.g. path = \"/dev/ttyUSB0\"",
                    self.transport
                ),
            )),
            TransportKind::Ipp => match &self.address {
                None => Some((
                    "instrument",
                    "address",
                    "transport \"ipp\" needs the I++ server, e.g. address = \"192.168.0.30:1294\"".into(),
                )),
                _ => None,
            },
            TransportKind::ModbusTcp => match &self.address {
                None => Some((
                    "instrument",
                    "address",
                    "transport \"modbus-tcp\" needs the device address, e.g. address = \"192.168.0.20:502\"".into(),
                )),
                Some(a) if !a.contains(':') => {
                    Some(("instrument", "address", format!("{a:?} is not host:port")))
                }
                _ => None,
            },
            _ => None,
        }
    }

    fn xyz_problem(&self) -> Problem {
        if self.protocol != LineProtocol::Xyz {
            return None;
        }
        if !matches!(self.transport, TransportKind::Serial) {
            return Some((
                "instrument",
                "protocol",
                "protocol \"xyz\" is a serial line protocol (transport = \"serial\")".into(),
            ));
        }
        match self.lattice {
            None => Some((
                "instrument",
                "lattice",
                "protocol \"xyz\" needs the lattice size, e.g. lattice = [60, 35]".into(),
            )),
            Some([nu, nv]) if nu < 2 || nv < 2 => Some((
                "instrument",
                "lattice",
                format!("lattice [{nu}, {nv}] needs at least 2 nodes per direction"),
            )),
            _ => None,
        }
    }

    /// The name is a directory, part of MQTT topics and of log lines: a
    /// safe character set and length.
    fn name_problem(&self) -> Problem {
        let n = &self.name;
        let safe = |c: char| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.');
        let message = if n.is_empty() {
            "must not be empty".to_string()
        } else if n.len() > MAX_NAME_LEN {
            format!(
                "is {} characters long; at most {MAX_NAME_LEN} are allowed",
                n.len()
            )
        } else if let Some(c) = n.chars().find(|c| !safe(*c)) {
            format!("{n:?} contains {c:?}: use letters, digits, '-', '_' and '.' only")
        } else if n.starts_with('.') {
            format!("{n:?} cannot start with '.' (it names a directory)")
        } else {
            return None;
        };
        Some(("instrument", "name", message))
    }
}
