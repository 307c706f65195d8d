//! `[serial]`, `[tcp]` and `[xyz]`: the line transports (a serial port,
//! or TCP to a serial device server) and the plain point lists one of them
//! may carry instead of CMML/1.
//!
//! Every key is optional in the table's schema, so that the resolution
//! knows what was written (a key given here and flat in `[instrument]` is
//! an error, see `transport.rs`); the defaults are applied there, once.

use super::transport::{
    host_port, positive_baud, positive_ms, Finding, Line, Resolver, Table, Transport, Xyz,
    TRANSPORT_KEY,
};
use super::{
    AckMode, Config, Decimal, LineProtocol, Separator, DEFAULT_IDLE_GAP_MS, DEFAULT_SCALE,
    DEFAULT_TIMEOUT_MS,
};
use crate::protocol::cmml::ScanOrder;
use crate::protocol::xyz_format::{Numbers, PointFormat, Template};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::Duration;

/// `[serial]` (`transport = "serial"`): a serial port, 8N1.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SerialConfig {
    /// The serial device, e.g. `/dev/ttyUSB0`. Required.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub path: Option<PathBuf>,
    /// Default 115200.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baud: Option<u32>,
    /// "cmml" (CMML/1, the default) or "xyz" (plain point lists, `[xyz]`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub protocol: Option<LineProtocol>,
    /// CMML/1 only: "none" (default) or "cumulative".
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ack: Option<AckMode>,
}

/// `[tcp]` (`transport = "tcp"` or `"tcp-listen"`): the line protocols
/// over TCP to a serial device server.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct TcpConfig {
    /// `tcp`: the device server's host:port. Required there.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub address: Option<String>,
    /// `tcp-listen`: where to accept its connection. Required there.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub listen: Option<String>,
    /// No byte for this long while a grid is open drops the connection.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub timeout_ms: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub protocol: Option<LineProtocol>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ack: Option<AckMode>,
}

/// `[xyz]`: the point lists of `protocol = "xyz"` on either link.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct XyzConfig {
    /// "auto" (commas, semicolons or whitespace) or one character.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub separator: Option<Separator>,
    /// "x,y,z", "x,y,z,w" or a template such as "X{x},Y{y},Z{z}".
    #[serde(skip_serializing_if = "Option::is_none")]
    pub format: Option<Template>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub decimal: Option<Decimal>,
    /// mm per unit read (0.001 for integer micrometres).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scale: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) skip_header: Option<usize>,
    /// `[nu, nv]`: a grid ends after nu * nv points. Required.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lattice: Option<[u32; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub order: Option<ScanOrder>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) idle_gap_ms: Option<u64>,
}

/// `transport = "serial"`.
pub(super) fn serial(r: &mut Resolver, cfg: &Config) -> Result<Transport, Finding> {
    let none = SerialConfig::default();
    let s = cfg.serial.as_ref().unwrap_or(&none);
    let t = r.table("serial", cfg.serial.is_some());
    let flat = r.flat;
    let path = r.pick(t, "path", &s.path, &flat.path)?;
    let baud = r.pick(t, "baud", &s.baud, &flat.baud)?;
    let choice = choice(r, t, &s.protocol, &s.ack)?;
    let path = r.require(t, "path", path, TRANSPORT_KEY, || {
        "transport \"serial\" needs the serial device, e.g. path = \"/dev/ttyUSB0\"".into()
    })?;
    let baud = positive_baud(r, t, baud)?;
    let line = line(r, cfg, t, choice)?;
    Ok(Transport::Serial { path, baud, line })
}

/// `transport = "tcp"` (`listen` false) or `"tcp-listen"`.
pub(super) fn tcp(r: &mut Resolver, cfg: &Config, listen: bool) -> Result<Transport, Finding> {
    let none = TcpConfig::default();
    let s = cfg.tcp.as_ref().unwrap_or(&none);
    let t = r.table("tcp", cfg.tcp.is_some());
    let flat = r.flat;
    let kind = r.kind();
    let (key, written, given, example) = match listen {
        false => ("address", &s.address, &flat.address, "192.168.0.30:4001"),
        true => ("listen", &s.listen, &flat.listen, "0.0.0.0:4001"),
    };
    match listen {
        false => r.refuse(t, "listen", s.listen.is_some(), || {
            "is where transport \"tcp-listen\" accepts a device server; transport \"tcp\" \
             connects to address"
                .into()
        })?,
        true => r.refuse(t, "address", s.address.is_some(), || {
            "is the device server transport \"tcp\" connects to; transport \"tcp-listen\" \
             accepts one on listen"
                .into()
        })?,
    }
    let value = r.pick(t, key, written, given)?;
    let timeout = r.pick(t, "timeout_ms", &s.timeout_ms, &flat.timeout_ms)?;
    let choice = choice(r, t, &s.protocol, &s.ack)?;
    let value = r.require(t, key, value, TRANSPORT_KEY, || {
        format!("transport \"{kind}\" needs the device's host:port, e.g. {key} = \"{example}\"")
    })?;
    let value = host_port(r, t, key, value, example)?;
    let idle_timeout = positive_ms(r, t, "timeout_ms", timeout, DEFAULT_TIMEOUT_MS)?;
    let line = line(r, cfg, t, choice)?;
    Ok(match listen {
        false => Transport::Tcp {
            address: value,
            idle_timeout,
            line,
        },
        true => Transport::TcpListen {
            listen: value,
            idle_timeout,
            line,
        },
    })
}

/// What `protocol` (and, for CMML/1, `ack`) of a link's table chose.
enum Choice {
    Cmml { acks: bool },
    Xyz,
}

fn choice(
    r: &mut Resolver,
    t: Table,
    protocol: &Option<LineProtocol>,
    ack: &Option<AckMode>,
) -> Result<Choice, Finding> {
    let flat = r.flat;
    match r.pick(t, "protocol", protocol, &flat.protocol)? {
        None | Some(LineProtocol::Cmml) => {
            let ack = r.pick(t, "ack", ack, &flat.ack)?;
            Ok(Choice::Cmml {
                acks: ack == Some(AckMode::Cumulative),
            })
        }
        Some(LineProtocol::Xyz) => {
            r.refuse(t, "ack", ack.is_some(), || {
                "xyz point lists are never acknowledged (ack is a CMML/1 key): remove it".into()
            })?;
            Ok(Choice::Xyz)
        }
    }
}

fn line(r: &mut Resolver, cfg: &Config, link: Table, choice: Choice) -> Result<Line, Finding> {
    match choice {
        Choice::Cmml { acks } => Ok(Line::Cmml { acks }),
        Choice::Xyz => {
            let asked_by = (r.origin("protocol", link), "protocol");
            xyz(r, cfg, asked_by).map(Line::Xyz)
        }
    }
}

/// `protocol = "xyz"`: `[xyz]`, the format checked and the lattice given.
fn xyz(
    r: &mut Resolver,
    cfg: &Config,
    asked_by: (&'static str, &'static str),
) -> Result<Xyz, Finding> {
    let none = XyzConfig::default();
    let x = cfg.xyz.as_ref().unwrap_or(&none);
    let t = r.table("xyz", cfg.xyz.is_some());
    let f = r.flat;
    let separator = r.pick(t, "separator", &x.separator, &f.separator)?;
    let template = r.pick(t, "format", &x.format, &f.format)?;
    let decimal = r.pick(t, "decimal", &x.decimal, &f.decimal)?;
    let scale = r.pick(t, "scale", &x.scale, &f.scale)?;
    let skip_header = r.pick(t, "skip_header", &x.skip_header, &f.skip_header)?;
    let lattice = r.pick(t, "lattice", &x.lattice, &f.lattice)?;
    let order = r.pick(t, "order", &x.order, &f.order)?;
    let idle_gap_ms = r.pick(t, "idle_gap_ms", &x.idle_gap_ms, &f.idle_gap_ms)?;
    let [nu, nv] = r.require(t, "lattice", lattice, asked_by, || {
        "protocol \"xyz\" needs the lattice size, e.g. lattice = [60, 35]".into()
    })?;
    if nu < 2 || nv < 2 {
        let message = format!("lattice [{nu}, {nv}] needs at least 2 nodes per direction");
        return Err(r.at(t, "lattice", message));
    }
    let scale = scale.unwrap_or(DEFAULT_SCALE);
    if !(scale.is_finite() && scale > 0.0) {
        let message = format!("{scale} is not a positive number of mm per unit");
        return Err(r.at(t, "scale", message));
    }
    let separator = separator.unwrap_or(Separator::Auto);
    let decimal = decimal.unwrap_or(Decimal::Point);
    if decimal == Decimal::Comma && separator == Separator::Char(',') {
        let message =
            "\",\" cannot be both the separator and the decimal mark (decimal = \",\")".into();
        return Err(r.at(t, "separator", message));
    }
    Ok(Xyz {
        format: PointFormat {
            template: template.unwrap_or(Template::Split { fourth: false }),
            separator: separator.char(),
            numbers: Numbers {
                decimal: decimal.char(),
                scale,
            },
        },
        skip_header: skip_header.unwrap_or(0),
        lattice: [nu, nv],
        order: order.unwrap_or(ScanOrder::Raster),
        idle_gap: Duration::from_millis(idle_gap_ms.unwrap_or(DEFAULT_IDLE_GAP_MS)),
    })
}
