//! `[instrument]`: which instrument, which transport, and the enums of
//! the transport keys (the tables that hold them are in `line.rs`,
//! `modbus.rs`, `ipp.rs` and `folder.rs`; `transport.rs` resolves them).

use super::Problem;
use crate::protocol::cmml::ScanOrder;
use crate::protocol::modbus_map::WordOrder;
use crate::protocol::xyz_format::Template;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// `transport = ...`: the name; [`super::Transport`] is the resolved value
/// with the transport's options.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum TransportKind {
    /// A serial port (`[serial]`).
    Serial,
    /// Modbus TCP (`[modbus]`).
    ModbusTcp,
    /// Modbus RTU on a serial line (`[modbus]`).
    ModbusRtu,
    Simulated,
    /// A line protocol over TCP, connecting to a serial device server (`[tcp]`).
    Tcp,
    /// A line protocol over TCP, accepting one device server at a time (`[tcp]`).
    TcpListen,
    /// An I++ DME server; `[ipp]` says where and what to measure.
    Ipp,
    /// Result files a measuring program writes into a folder; `[folder]` says which.
    Folder,
}

impl TransportKind {
    /// The name the configuration uses.
    pub fn as_str(self) -> &'static str {
        match self {
            TransportKind::Serial => "serial",
            TransportKind::ModbusTcp => "modbus-tcp",
            TransportKind::ModbusRtu => "modbus-rtu",
            TransportKind::Simulated => "simulated",
            TransportKind::Tcp => "tcp",
            TransportKind::TcpListen => "tcp-listen",
            TransportKind::Ipp => "ipp",
            TransportKind::Folder => "folder",
        }
    }
}

impl std::fmt::Display for TransportKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// `ack = "none" | "cumulative"` (serial).
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum AckMode {
    None,
    Cumulative,
}

/// `word_order = "auto" | "ABCD" | "CDAB" | "BADC" | "DCBA"` of a Modbus
/// instrument: a fixed order is checked against ENDIAN_PROBE on connect (a
/// mismatch refuses the device's data); `auto` takes the one order in which
/// the probe decodes (the four give four different register images).
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
pub enum WordOrderSetting {
    #[serde(rename = "auto")]
    Auto,
    #[default]
    ABCD,
    CDAB,
    BADC,
    DCBA,
}

impl WordOrderSetting {
    /// The fixed order, or `None` for `auto`.
    pub fn fixed(self) -> Option<WordOrder> {
        match self {
            WordOrderSetting::Auto => None,
            WordOrderSetting::ABCD => Some(WordOrder::ABCD),
            WordOrderSetting::CDAB => Some(WordOrder::CDAB),
            WordOrderSetting::BADC => Some(WordOrder::BADC),
            WordOrderSetting::DCBA => Some(WordOrder::DCBA),
        }
    }
}

/// `parity = "none" | "even" | "odd"` of a Modbus RTU line. Even is the
/// default because the MODBUS over Serial Line Specification and
/// Implementation Guide V1.02, section 2.5.1 (RTU transmission mode, bits
/// per byte), makes it so: 1 start bit, 8 data bits, 1 parity bit, 1 stop
/// bit, "even parity is required, other modes (odd parity, no parity) may
/// also be used" (and no parity calls for 2 stop bits there, though many
/// devices run 8N1).
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Parity {
    None,
    #[default]
    Even,
    Odd,
}

/// `stop_bits = 1 | 2` of a Modbus RTU line (1 by default: 8E1, section
/// 2.5.1 of the serial line specification, see [`Parity`]).
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(try_from = "u8", into = "u8")]
pub enum StopBits {
    #[default]
    One,
    Two,
}

impl TryFrom<u8> for StopBits {
    type Error = String;
    fn try_from(n: u8) -> Result<StopBits, String> {
        match n {
            1 => Ok(StopBits::One),
            2 => Ok(StopBits::Two),
            n => Err(format!(
                "{n} stop bits: a serial character has 1 or 2 stop bits"
            )),
        }
    }
}

impl From<StopBits> for u8 {
    fn from(s: StopBits) -> u8 {
        match s {
            StopBits::One => 1,
            StopBits::Two => 2,
        }
    }
}

/// `[instrument]`: which instrument, and which transport reaches it.
///
/// The transport's own keys are in its table (`[serial]`, `[tcp]`,
/// `[modbus]`, `[ipp]`, `[folder]`, and `[xyz]` for point lists). The
/// optional keys below are how they were written before those tables: they
/// are still read in this release, each with a located deprecation warning
/// (`Config::resolve_transport` decides what each one is worth), and are
/// refused in the next.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct InstrumentConfig {
    /// Used in result paths, logs and topics.
    pub name: String,
    pub transport: TransportKind,
    pub(super) path: Option<PathBuf>,
    pub(super) baud: Option<u32>,
    pub(super) ack: Option<AckMode>,
    pub(super) address: Option<String>,
    pub(super) listen: Option<String>,
    pub(super) unit_id: Option<u8>,
    pub(super) word_order: Option<WordOrderSetting>,
    pub(super) parity: Option<Parity>,
    pub(super) stop_bits: Option<StopBits>,
    pub(super) poll_interval_ms: Option<u64>,
    pub(super) timeout_ms: Option<u64>,
    pub(super) protocol: Option<LineProtocol>,
    pub(super) separator: Option<Separator>,
    pub(super) format: Option<Template>,
    pub(super) decimal: Option<Decimal>,
    pub(super) scale: Option<f64>,
    pub(super) skip_header: Option<usize>,
    pub(super) lattice: Option<[u32; 2]>,
    pub(super) order: Option<ScanOrder>,
    pub(super) idle_gap_ms: Option<u64>,
}

/// `protocol = "cmml" | "xyz"`.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum LineProtocol {
    Cmml,
    Xyz,
}

/// `decimal = "." | ","` of the xyz point lists.
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
pub enum Decimal {
    #[default]
    #[serde(rename = ".")]
    Point,
    #[serde(rename = ",")]
    Comma,
}

impl Decimal {
    pub fn char(self) -> char {
        match self {
            Decimal::Point => '.',
            Decimal::Comma => ',',
        }
    }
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

/// The defaults of the transport keys, in whichever table they are written.
pub(super) const DEFAULT_BAUD: u32 = 115_200;
pub(super) const DEFAULT_UNIT_ID: u8 = 1;
pub(super) const DEFAULT_POLL_INTERVAL_MS: u64 = 20;
pub(super) const DEFAULT_TIMEOUT_MS: u64 = 1000;
pub(super) const DEFAULT_SCALE: f64 = 1.0;
pub(super) const DEFAULT_IDLE_GAP_MS: u64 = 2000;

impl Default for InstrumentConfig {
    fn default() -> Self {
        InstrumentConfig {
            name: "cmm-01".into(),
            transport: TransportKind::Serial,
            path: None,
            baud: None,
            ack: None,
            address: None,
            listen: None,
            unit_id: None,
            word_order: None,
            parity: None,
            stop_bits: None,
            poll_interval_ms: None,
            timeout_ms: None,
            protocol: None,
            separator: None,
            format: None,
            decimal: None,
            scale: None,
            skip_header: None,
            lattice: None,
            order: None,
            idle_gap_ms: None,
        }
    }
}

/// Longest instrument name (it names a directory and MQTT topics).
pub(crate) const MAX_NAME_LEN: usize = 64;

impl InstrumentConfig {
    /// The deprecated transport keys this `[instrument]` gives, in the
    /// order of the file's documentation.
    pub(super) fn flat_keys(&self) -> Vec<&'static str> {
        [
            ("path", self.path.is_some()),
            ("baud", self.baud.is_some()),
            ("ack", self.ack.is_some()),
            ("address", self.address.is_some()),
            ("listen", self.listen.is_some()),
            ("unit_id", self.unit_id.is_some()),
            ("word_order", self.word_order.is_some()),
            ("parity", self.parity.is_some()),
            ("stop_bits", self.stop_bits.is_some()),
            ("poll_interval_ms", self.poll_interval_ms.is_some()),
            ("timeout_ms", self.timeout_ms.is_some()),
            ("protocol", self.protocol.is_some()),
            ("separator", self.separator.is_some()),
            ("format", self.format.is_some()),
            ("decimal", self.decimal.is_some()),
            ("scale", self.scale.is_some()),
            ("skip_header", self.skip_header.is_some()),
            ("lattice", self.lattice.is_some()),
            ("order", self.order.is_some()),
            ("idle_gap_ms", self.idle_gap_ms.is_some()),
        ]
        .into_iter()
        .filter_map(|(key, given)| given.then_some(key))
        .collect()
    }

    pub(super) fn problem(&self) -> Problem {
        self.name_problem()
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

/// `[instrument]` as result.json and `check-config` echo it: written in the
/// old flat shape, every transport key with its effective default (what
/// this echo always was); otherwise the name and the transport, the
/// transport's keys being echoed in their own table.
#[derive(Serialize)]
struct Echo<'a> {
    name: &'a str,
    transport: TransportKind,
    #[serde(skip_serializing_if = "Option::is_none")]
    path: Option<&'a PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    baud: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    ack: Option<AckMode>,
    #[serde(skip_serializing_if = "Option::is_none")]
    address: Option<&'a str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    listen: Option<&'a str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    unit_id: Option<u8>,
    #[serde(skip_serializing_if = "Option::is_none")]
    word_order: Option<WordOrderSetting>,
    #[serde(skip_serializing_if = "Option::is_none")]
    parity: Option<Parity>,
    #[serde(skip_serializing_if = "Option::is_none")]
    stop_bits: Option<StopBits>,
    #[serde(skip_serializing_if = "Option::is_none")]
    poll_interval_ms: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    timeout_ms: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    protocol: Option<LineProtocol>,
    #[serde(skip_serializing_if = "Option::is_none")]
    separator: Option<Separator>,
    #[serde(skip_serializing_if = "Option::is_none")]
    format: Option<Template>,
    #[serde(skip_serializing_if = "Option::is_none")]
    decimal: Option<Decimal>,
    #[serde(skip_serializing_if = "Option::is_none")]
    scale: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    skip_header: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    lattice: Option<[u32; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    order: Option<ScanOrder>,
    #[serde(skip_serializing_if = "Option::is_none")]
    idle_gap_ms: Option<u64>,
}

impl Serialize for InstrumentConfig {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let i = self;
        let flat = !i.flat_keys().is_empty();
        let echo = Echo {
            name: &i.name,
            transport: i.transport,
            path: i.path.as_ref(),
            baud: flat.then(|| i.baud.unwrap_or(DEFAULT_BAUD)),
            ack: flat.then(|| i.ack.unwrap_or(AckMode::None)),
            address: i.address.as_deref(),
            listen: i.listen.as_deref(),
            unit_id: flat.then(|| i.unit_id.unwrap_or(DEFAULT_UNIT_ID)),
            word_order: flat.then(|| i.word_order.unwrap_or(WordOrderSetting::ABCD)),
            parity: flat.then(|| i.parity.unwrap_or(Parity::Even)),
            stop_bits: flat.then(|| i.stop_bits.unwrap_or(StopBits::One)),
            poll_interval_ms: flat.then(|| i.poll_interval_ms.unwrap_or(DEFAULT_POLL_INTERVAL_MS)),
            timeout_ms: flat.then(|| i.timeout_ms.unwrap_or(DEFAULT_TIMEOUT_MS)),
            protocol: flat.then(|| i.protocol.unwrap_or(LineProtocol::Cmml)),
            separator: flat.then(|| i.separator.unwrap_or(Separator::Auto)),
            format: flat.then(|| {
                i.format
                    .clone()
                    .unwrap_or(Template::Split { fourth: false })
            }),
            decimal: flat.then(|| i.decimal.unwrap_or(Decimal::Point)),
            scale: flat.then(|| i.scale.unwrap_or(DEFAULT_SCALE)),
            skip_header: flat.then(|| i.skip_header.unwrap_or(0)),
            lattice: i.lattice,
            order: flat.then(|| i.order.unwrap_or(ScanOrder::Raster)),
            idle_gap_ms: flat.then(|| i.idle_gap_ms.unwrap_or(DEFAULT_IDLE_GAP_MS)),
        };
        echo.serialize(s)
    }
}
