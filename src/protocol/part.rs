//! A part's identity: [`PartId`], the serial number a result is traced by
//! on the shop floor and where it came from. It crosses every layer (a
//! wire field, a trigger, the journal, the pending queue, result.json, the
//! DFQ, the QIF, the history), so it is one typed value, checked once
//! where it enters: a [`Serial`] that exists is valid.

use serde::{Deserialize, Serialize};
use std::fmt;

/// Longest serial, in characters (the PLC's 16 registers hold 32).
pub const MAX_SERIAL: usize = 32;

/// A part serial: 1 to [`MAX_SERIAL`] printable ASCII characters without
/// spaces (`!` to `~`), so it fits a CMML/1 field after escaping, a file
/// name, a DFQ line and 16 PLC registers without loss.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Serial(String);

impl Serial {
    /// `text` as a serial, or a sentence naming `from` (where it came
    /// from: "the trigger", "the PLC registers 101-116", ...).
    pub fn parse(text: &str, from: &str) -> Result<Serial, String> {
        let n = text.chars().count();
        if n == 0 {
            return Err(format!("the part serial from {from} is empty"));
        }
        if n > MAX_SERIAL {
            return Err(format!(
                "the part serial from {from} has {n} characters; at most {MAX_SERIAL} are allowed"
            ));
        }
        if let Some(c) = text.chars().find(|c| !matches!(c, '!'..='~')) {
            return Err(format!(
                "the part serial from {from} holds {}, which is not a printable ASCII character (! to ~, no spaces)",
                c.escape_default()
            ));
        }
        Ok(Serial(text.to_string()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for Serial {
    type Error = String;
    fn try_from(s: String) -> Result<Serial, String> {
        Serial::parse(&s, "the file")
    }
}

impl From<Serial> for String {
    fn from(s: Serial) -> String {
        s.0
    }
}

impl fmt::Display for Serial {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// Where a part's identity came from (result.json `part.source`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PartSource {
    /// `freeformd trigger` (the state directory's socket).
    Command,
    /// `POST /api/measure`.
    Http,
    /// The PLC's trigger registers.
    Plc,
    /// The instrument itself (a CMML/1 GRID field, the Modbus serial
    /// block), or no trigger at all (`trigger = "continuous"`).
    Device,
    /// A file's name (`[folder] part_pattern`) or `freeformd process`.
    File,
}

impl PartSource {
    pub const ALL: [PartSource; 5] = [
        PartSource::Command,
        PartSource::Http,
        PartSource::Plc,
        PartSource::Device,
        PartSource::File,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            PartSource::Command => "command",
            PartSource::Http => "http",
            PartSource::Plc => "plc",
            PartSource::Device => "device",
            PartSource::File => "file",
        }
    }

    /// The journal's byte for it (never renumbered).
    pub fn code(self) -> u8 {
        match self {
            PartSource::Command => 1,
            PartSource::Http => 2,
            PartSource::Plc => 3,
            PartSource::Device => 4,
            PartSource::File => 5,
        }
    }

    pub fn from_code(c: u8) -> Option<PartSource> {
        PartSource::ALL.into_iter().find(|s| s.code() == c)
    }
}

/// Which part a grid measured: its serial when one was given, and the
/// source that said so (`serial: null` when none was given).
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct PartId {
    pub serial: Option<Serial>,
    pub source: PartSource,
}

impl PartId {
    pub fn new(serial: Option<Serial>, source: PartSource) -> PartId {
        PartId { serial, source }
    }

    /// No serial, from the device (the identity of a grid nobody named).
    pub fn device() -> PartId {
        PartId::new(None, PartSource::Device)
    }

    pub fn serial_str(&self) -> Option<&str> {
        self.serial.as_ref().map(Serial::as_str)
    }

    /// The journal's bytes: the source's code, then the serial (none: empty).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = vec![self.source.code()];
        if let Some(s) = &self.serial {
            b.extend_from_slice(s.as_str().as_bytes());
        }
        b
    }

    /// Reads [`PartId::to_bytes`]; `None` for bytes it never writes.
    pub fn from_bytes(b: &[u8]) -> Option<PartId> {
        let (&code, rest) = b.split_first()?;
        let source = PartSource::from_code(code)?;
        let serial = if rest.is_empty() {
            None
        } else {
            Some(Serial::parse(std::str::from_utf8(rest).ok()?, "the journal").ok()?)
        };
        Some(PartId { serial, source })
    }
}

/// The 16 registers of a serial: 32 ASCII characters, two per register,
/// high byte first, NUL-padded (the PLC map and the Modbus map).
pub fn serial_registers(serial: Option<&Serial>) -> [u16; 16] {
    let mut bytes = [0u8; 2 * 16];
    if let Some(s) = serial {
        for (k, b) in s.as_str().bytes().take(32).enumerate() {
            bytes[k] = b;
        }
    }
    std::array::from_fn(|k| u16::from_be_bytes([bytes[2 * k], bytes[2 * k + 1]]))
}

/// A serial from 16 registers as [`serial_registers`] writes them: `None`
/// when they are all NUL, an error naming `from` when the text is no serial
/// (a NUL before a character, a byte out of range).
pub fn serial_from_registers(regs: &[u16], from: &str) -> Result<Option<Serial>, String> {
    let bytes: Vec<u8> = regs.iter().flat_map(|r| r.to_be_bytes()).collect();
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    if bytes[end..].iter().any(|&b| b != 0) {
        return Err(format!(
            "the part serial from {from} has a character after its NUL padding"
        ));
    }
    if end == 0 {
        return Ok(None);
    }
    match std::str::from_utf8(&bytes[..end]) {
        Ok(t) => Serial::parse(t, from).map(Some),
        Err(_) => Err(format!(
            "the part serial from {from} holds a byte that is not ASCII"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_serial_of_printable_ascii_up_to_32_characters_is_taken() {
        let s = Serial::parse("SN-1/A~x!", "the test").unwrap();
        assert_eq!(s.as_str(), "SN-1/A~x!");
        assert!(Serial::parse(&"9".repeat(32), "x").is_ok());
    }

    #[test]
    fn a_serial_that_is_too_long_empty_or_not_printable_is_refused_naming_its_origin() {
        let long = Serial::parse(&"9".repeat(33), "the PLC").unwrap_err();
        assert!(
            long.contains("the PLC") && long.contains("33 characters"),
            "{long}"
        );
        for bad in ["SN 1", "SN\u{7f}", "SNé", "a\nb"] {
            let e = Serial::parse(bad, "the trigger").unwrap_err();
            assert!(e.contains("the trigger") && e.contains("printable"), "{e}");
        }
        assert!(Serial::parse("", "x").unwrap_err().contains("empty"));
    }

    #[test]
    fn a_part_id_reads_back_from_its_journal_bytes_and_json() {
        for p in [
            PartId::new(Some(Serial::parse("SN-7", "t").unwrap()), PartSource::Plc),
            PartId::device(),
        ] {
            assert_eq!(PartId::from_bytes(&p.to_bytes()), Some(p.clone()));
            let j = serde_json::to_string(&p).unwrap();
            assert_eq!(serde_json::from_str::<PartId>(&j).unwrap(), p);
        }
        assert_eq!(
            serde_json::to_string(&PartId::device()).unwrap(),
            r#"{"serial":null,"source":"device"}"#
        );
        assert!(serde_json::from_str::<PartId>(r#"{"serial":"a b","source":"http"}"#).is_err());
        assert_eq!(PartId::from_bytes(&[9]), None);
    }

    #[test]
    fn a_serial_fills_16_registers_high_byte_first_and_reads_back() {
        let s = Serial::parse("SN-123", "t").unwrap();
        let r = serial_registers(Some(&s));
        assert_eq!(&r[..4], &[0x534E, 0x2D31, 0x3233, 0]);
        assert_eq!(serial_from_registers(&r, "t").unwrap(), Some(s));
        assert_eq!(serial_from_registers(&[0; 16], "t").unwrap(), None);
        let mut gap = [0u16; 16];
        gap[1] = 0x4142;
        assert!(serial_from_registers(&gap, "the PLC")
            .unwrap_err()
            .contains("after its NUL"));
    }
}
