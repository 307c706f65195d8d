//! `[modbus]`: the register map of docs/modbus-map.md polled over TCP
//! (`transport = "modbus-tcp"`) or over a serial line (`"modbus-rtu"`).
//!
//! As in `line.rs`, every key is optional in the schema and defaulted by
//! the resolution; a key of the other Modbus transport is refused where it
//! is written.

use super::transport::{
    host_port, positive_baud, positive_ms, Finding, ModbusOptions, Resolver, Table, Transport,
    TRANSPORT_KEY,
};
use super::{
    Config, Parity, StopBits, WordOrderSetting, DEFAULT_POLL_INTERVAL_MS, DEFAULT_TIMEOUT_MS,
    DEFAULT_UNIT_ID,
};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::Duration;

/// `[modbus]`.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ModbusConfig {
    /// modbus-tcp: the device's host:port. Required there.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub address: Option<String>,
    /// modbus-rtu: the serial device. Required there.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub path: Option<PathBuf>,
    /// modbus-rtu: default 115200.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baud: Option<u32>,
    /// modbus-rtu: default even (8E1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub parity: Option<Parity>,
    /// modbus-rtu: 1 (default) or 2.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stop_bits: Option<StopBits>,
    /// Default 1.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unit_id: Option<u8>,
    /// A fixed float word order checked against ENDIAN_PROBE, or "auto".
    #[serde(skip_serializing_if = "Option::is_none")]
    pub word_order: Option<WordOrderSetting>,
    /// Default 20.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) poll_interval_ms: Option<u64>,
    /// Every request runs under it; default 1000.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub timeout_ms: Option<u64>,
}

/// `transport = "modbus-tcp"`.
pub(super) fn tcp(r: &mut Resolver, cfg: &Config) -> Result<Transport, Finding> {
    let none = ModbusConfig::default();
    let m = cfg.modbus.as_ref().unwrap_or(&none);
    let t = r.table("modbus", cfg.modbus.is_some());
    for (key, written) in [
        ("path", m.path.is_some()),
        ("baud", m.baud.is_some()),
        ("parity", m.parity.is_some()),
        ("stop_bits", m.stop_bits.is_some()),
    ] {
        r.refuse(t, key, written, || {
            "is a key of transport \"modbus-rtu\" (a serial line); transport \"modbus-tcp\" \
             reaches the device at address"
                .into()
        })?;
    }
    let flat = r.flat;
    let address = r.pick(t, "address", &m.address, &flat.address)?;
    let polling = Polling::pick(r, t, m)?;
    let address = r.require(t, "address", address, TRANSPORT_KEY, || {
        "transport \"modbus-tcp\" needs the device's host:port, e.g. address = \"192.168.0.20:502\""
            .into()
    })?;
    let address = host_port(r, t, "address", address, "192.168.0.20:502")?;
    let modbus = polling.check(r, t)?;
    Ok(Transport::ModbusTcp { address, modbus })
}

/// `transport = "modbus-rtu"`.
pub(super) fn rtu(r: &mut Resolver, cfg: &Config) -> Result<Transport, Finding> {
    let none = ModbusConfig::default();
    let m = cfg.modbus.as_ref().unwrap_or(&none);
    let t = r.table("modbus", cfg.modbus.is_some());
    r.refuse(t, "address", m.address.is_some(), || {
        "is a key of transport \"modbus-tcp\"; transport \"modbus-rtu\" opens the serial \
         device at path"
            .into()
    })?;
    let flat = r.flat;
    let path = r.pick(t, "path", &m.path, &flat.path)?;
    let baud = r.pick(t, "baud", &m.baud, &flat.baud)?;
    let parity = r.pick(t, "parity", &m.parity, &flat.parity)?;
    let stop_bits = r.pick(t, "stop_bits", &m.stop_bits, &flat.stop_bits)?;
    let polling = Polling::pick(r, t, m)?;
    let path = r.require(t, "path", path, TRANSPORT_KEY, || {
        "transport \"modbus-rtu\" needs the serial device, e.g. path = \"/dev/ttyUSB0\"".into()
    })?;
    let baud = positive_baud(r, t, baud)?;
    let modbus = polling.check(r, t)?;
    Ok(Transport::ModbusRtu {
        path,
        baud,
        parity: parity.unwrap_or(Parity::Even),
        stop_bits: stop_bits.unwrap_or(StopBits::One),
        modbus,
    })
}

/// The keys both Modbus transports poll with, as written.
struct Polling {
    unit_id: Option<u8>,
    word_order: Option<WordOrderSetting>,
    poll_interval_ms: Option<u64>,
    timeout_ms: Option<u64>,
}

impl Polling {
    fn pick(r: &mut Resolver, t: Table, m: &ModbusConfig) -> Result<Polling, Finding> {
        let f = r.flat;
        Ok(Polling {
            unit_id: r.pick(t, "unit_id", &m.unit_id, &f.unit_id)?,
            word_order: r.pick(t, "word_order", &m.word_order, &f.word_order)?,
            poll_interval_ms: r.pick(
                t,
                "poll_interval_ms",
                &m.poll_interval_ms,
                &f.poll_interval_ms,
            )?,
            timeout_ms: r.pick(t, "timeout_ms", &m.timeout_ms, &f.timeout_ms)?,
        })
    }

    fn check(self, r: &Resolver, t: Table) -> Result<ModbusOptions, Finding> {
        let poll = self.poll_interval_ms.unwrap_or(DEFAULT_POLL_INTERVAL_MS);
        Ok(ModbusOptions {
            unit_id: self.unit_id.unwrap_or(DEFAULT_UNIT_ID),
            word_order: self.word_order.unwrap_or(WordOrderSetting::ABCD),
            poll: Duration::from_millis(poll),
            timeout: positive_ms(r, t, "timeout_ms", self.timeout_ms, DEFAULT_TIMEOUT_MS)?,
        })
    }
}
