//! CMML/1, the CMM line protocol (device → host ASCII lines, optional
//! host → device acknowledgements). One codec, used by the daemon and by the
//! simulator, so the two cannot drift apart. Wire format: docs/protocol-serial.md.
//!
//! Frame: `$BODY*CRC\r\n`; BODY is comma-separated printable ASCII, CRC is
//! CRC-16/CCITT-FALSE of BODY as 4 uppercase hex digits. Lines are at most
//! [`MAX_LINE`] bytes including `\r\n`. Numbers are plain decimals.

use std::fmt;
use std::fmt::Write as _;

/// Longest valid line, including `$`, `*CRC` and `\r\n`.
pub const MAX_LINE: usize = 200;

/// Protocol version carried in HELLO.
pub const PROTO_VERSION: u32 = 1;

/// CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no xor-out.
pub(crate) fn crc16_ccitt_false(data: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in data {
        crc ^= (b as u16) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// Scan order announced in GRID (and `order = "raster" | "serpentine"` of
/// the xyz point lists).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScanOrder {
    /// `RM`: row-major raster, j fastest, every row in increasing j.
    Raster,
    /// `SN`: serpentine, odd rows run in decreasing j.
    Serpentine,
}

impl ScanOrder {
    pub fn code(self) -> &'static str {
        match self {
            ScanOrder::Raster => "RM",
            ScanOrder::Serpentine => "SN",
        }
    }

    /// Lattice node of the `k`-th point of an `nu × nv` scan.
    pub fn node(self, k: usize, nv: usize) -> (usize, usize) {
        let (i, j) = (k / nv, k % nv);
        match self {
            ScanOrder::Serpentine if i % 2 == 1 => (i, nv - 1 - j),
            _ => (i, j),
        }
    }
}

/// Device state in a heartbeat.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceState {
    Idle,
    Measuring,
    Fault,
}

impl DeviceState {
    fn code(self) -> &'static str {
        match self {
            DeviceState::Idle => "IDLE",
            DeviceState::Measuring => "MEAS",
            DeviceState::Fault => "FAULT",
        }
    }
}

/// The length unit a HELLO declares for the coordinates of its session.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Units {
    Millimetre,
    Inch,
}

impl Units {
    /// The spellings accepted in HELLO, for messages.
    pub(crate) const ACCEPTED: &'static str = "mm, in, inch (any letter case)";

    /// `mm`, `in` or `inch`, in any letter case; anything else is `None`
    /// (the session is refused, never guessed).
    pub fn parse(s: &str) -> Option<Units> {
        if s.eq_ignore_ascii_case("mm") {
            Some(Units::Millimetre)
        } else if s.eq_ignore_ascii_case("in") || s.eq_ignore_ascii_case("inch") {
            Some(Units::Inch)
        } else {
            None
        }
    }

    /// Millimetres per unit (exactly 25.4 for the inch).
    pub fn mm_per_unit(self) -> f64 {
        match self {
            Units::Millimetre => 1.0,
            Units::Inch => 25.4,
        }
    }
}

/// A device → host message. Every message carries `seq`.
#[derive(Clone, Debug, PartialEq)]
pub enum Message {
    Hello {
        seq: u32,
        proto: u32,
        device_id: String,
        units: String,
        resume_grid: Option<u32>,
    },
    /// `serial`: the part's serial, an optional 7th field (printable
    /// ASCII without spaces or `,` `*` `$`, at most 32 characters).
    Grid {
        seq: u32,
        grid_id: u32,
        nu: u32,
        nv: u32,
        order: ScanOrder,
        serial: Option<String>,
    },
    Point {
        seq: u32,
        grid_id: u32,
        i: u32,
        j: u32,
        xyz: [f64; 3],
        probe_dir: Option<[f64; 3]>,
    },
    End {
        seq: u32,
        grid_id: u32,
        n_points: u32,
    },
    Abort {
        seq: u32,
        grid_id: u32,
        code: String,
    },
    Heartbeat {
        seq: u32,
        state: DeviceState,
    },
    Error {
        seq: u32,
        severity: u8,
        code: String,
        text: String,
    },
}

/// A host → device acknowledgement.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HostMessage {
    /// Everything up to and including `seq` is safely stored.
    Ack(u32),
    /// Resend from `seq`.
    Nak(u32),
}

impl Message {
    pub fn seq(&self) -> u32 {
        match self {
            Message::Hello { seq, .. }
            | Message::Grid { seq, .. }
            | Message::Point { seq, .. }
            | Message::End { seq, .. }
            | Message::Abort { seq, .. }
            | Message::Heartbeat { seq, .. }
            | Message::Error { seq, .. } => *seq,
        }
    }

    /// The frame body (between `$` and `*`).
    pub fn body(&self) -> String {
        let mut b = String::with_capacity(64);
        match self {
            Message::Hello {
                seq,
                proto,
                device_id,
                units,
                resume_grid,
            } => {
                let _ = write!(b, "HELLO,{seq},{proto},{device_id},{units},");
                match resume_grid {
                    Some(g) => {
                        let _ = write!(b, "{g}");
                    }
                    None => b.push('-'),
                }
            }
            Message::Grid {
                seq,
                grid_id,
                nu,
                nv,
                order,
                serial,
            } => {
                let _ = write!(b, "GRID,{seq},{grid_id},{nu},{nv},{}", order.code());
                if let Some(s) = serial {
                    let _ = write!(b, ",{s}");
                }
            }
            Message::Point {
                seq,
                grid_id,
                i,
                j,
                xyz,
                probe_dir,
            } => {
                let _ = write!(b, "PT,{seq},{grid_id},{i},{j}");
                for &x in xyz {
                    b.push(',');
                    push_decimal(&mut b, x);
                }
                if let Some(d) = probe_dir {
                    for &x in d {
                        b.push(',');
                        push_decimal(&mut b, x);
                    }
                }
            }
            Message::End {
                seq,
                grid_id,
                n_points,
            } => {
                let _ = write!(b, "END,{seq},{grid_id},{n_points}");
            }
            Message::Abort { seq, grid_id, code } => {
                let _ = write!(b, "ABORT,{seq},{grid_id},{code}");
            }
            Message::Heartbeat { seq, state } => {
                let _ = write!(b, "HB,{seq},{}", state.code());
            }
            Message::Error {
                seq,
                severity,
                code,
                text,
            } => {
                let _ = write!(b, "ERR,{seq},{severity},{code},{text}");
            }
        }
        b
    }

    /// The complete line, `$BODY*CRC\r\n`.
    pub fn encode(&self) -> String {
        frame(&self.body())
    }
}

impl HostMessage {
    pub fn encode(&self) -> String {
        match self {
            HostMessage::Ack(s) => frame(&format!("ACK,{s}")),
            HostMessage::Nak(s) => frame(&format!("NAK,{s}")),
        }
    }
}

/// Wraps a body into a frame.
pub fn frame(body: &str) -> String {
    format!("${body}*{:04X}\r\n", crc16_ccitt_false(body.as_bytes()))
}

/// Writes `x` as a plain decimal (no exponent) that parses back to `x`.
fn push_decimal(out: &mut String, x: f64) {
    // `Display` never uses an exponent for f64 and prints the shortest
    // representation that round-trips.
    let _ = write!(out, "{x}");
}

/// Why a line was rejected.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum LineError {
    TooLong(usize),
    NoStart,
    NoChecksum,
    BadChecksumField,
    ChecksumMismatch {
        expected: u16,
        found: u16,
    },
    NonPrintable,
    UnknownType(String),
    FieldCount {
        kind: &'static str,
        found: usize,
    },
    BadField {
        kind: &'static str,
        field: &'static str,
    },
}

impl fmt::Display for LineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LineError::TooLong(n) => write!(f, "line of {n} bytes exceeds {MAX_LINE}"),
            LineError::NoStart => write!(f, "line does not start with '$'"),
            LineError::NoChecksum => write!(f, "line has no '*CRC' trailer (truncated?)"),
            LineError::BadChecksumField => write!(f, "checksum is not 4 hex digits"),
            LineError::ChecksumMismatch { expected, found } => {
                write!(
                    f,
                    "checksum {found:04X} does not match the body ({expected:04X})"
                )
            }
            LineError::NonPrintable => write!(f, "body contains non-printable bytes"),
            LineError::UnknownType(t) => write!(f, "unknown message type {t:?}"),
            LineError::FieldCount { kind, found } => {
                write!(f, "{kind} message with {found} fields")
            }
            LineError::BadField { kind, field } => {
                write!(f, "{kind} message has an invalid {field}")
            }
        }
    }
}

impl std::error::Error for LineError {}

/// Verifies a frame (without `\r\n`, which the caller strips) and returns
/// its body.
pub fn unframe(line: &[u8]) -> Result<&str, LineError> {
    if line.len() + 2 > MAX_LINE {
        return Err(LineError::TooLong(line.len() + 2));
    }
    if line.first() != Some(&b'$') {
        return Err(LineError::NoStart);
    }
    let star = line
        .iter()
        .rposition(|&b| b == b'*')
        .ok_or(LineError::NoChecksum)?;
    let body = &line[1..star];
    let crc = &line[star + 1..];
    if crc.len() != 4
        || !crc
            .iter()
            .all(|b| b.is_ascii_digit() || (b'A'..=b'F').contains(b))
    {
        return Err(LineError::BadChecksumField);
    }
    if !body
        .iter()
        .all(|&b| (0x20..0x7f).contains(&b) && b != b'$' && b != b'*')
    {
        return Err(LineError::NonPrintable);
    }
    let crc_text = std::str::from_utf8(crc).map_err(|_| LineError::BadChecksumField)?;
    let found = u16::from_str_radix(crc_text, 16).map_err(|_| LineError::BadChecksumField)?;
    let expected = crc16_ccitt_false(body);
    if found != expected {
        return Err(LineError::ChecksumMismatch { expected, found });
    }
    // Printable ASCII checked above, so this cannot fail.
    std::str::from_utf8(body).map_err(|_| LineError::NonPrintable)
}

/// Parses a device line (`$...*CRC`, trailing `\r\n` optional).
pub fn parse_line(line: &[u8]) -> Result<Message, LineError> {
    let line = strip_eol(line);
    let body = unframe(line)?;
    parse_body(body)
}

/// Parses a host line (`$ACK,..`/`$NAK,..`).
pub fn parse_host_line(line: &[u8]) -> Result<HostMessage, LineError> {
    let body = unframe(strip_eol(line))?;
    let mut f = body.split(',');
    let kind = f.next().unwrap_or("");
    let seq = f.next().and_then(parse_u32);
    let extra = f.next().is_some();
    match (kind, seq, extra) {
        ("ACK", Some(s), false) => Ok(HostMessage::Ack(s)),
        ("NAK", Some(s), false) => Ok(HostMessage::Nak(s)),
        ("ACK", _, _) => Err(LineError::BadField {
            kind: "ACK",
            field: "seq",
        }),
        ("NAK", _, _) => Err(LineError::BadField {
            kind: "NAK",
            field: "seq",
        }),
        (k, _, _) => Err(LineError::UnknownType(k.to_string())),
    }
}

fn strip_eol(line: &[u8]) -> &[u8] {
    let line = line.strip_suffix(b"\n").unwrap_or(line);
    line.strip_suffix(b"\r").unwrap_or(line)
}

fn parse_u32(s: &str) -> Option<u32> {
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

/// Plain decimal: optional sign, digits, optional `.digits`; no exponent,
/// no `inf`/`nan`.
fn parse_decimal(s: &str) -> Option<f64> {
    let digits = s
        .strip_prefix('-')
        .or_else(|| s.strip_prefix('+'))
        .unwrap_or(s);
    let mut parts = digits.splitn(2, '.');
    let int = parts.next().unwrap_or("");
    let frac = parts.next();
    let ok_int = !int.is_empty() && int.bytes().all(|b| b.is_ascii_digit());
    let ok_frac = frac.is_none_or(|f| !f.is_empty() && f.bytes().all(|b| b.is_ascii_digit()));
    if !(ok_int && ok_frac) {
        return None;
    }
    s.parse().ok().filter(|x: &f64| x.is_finite())
}

/// The fields of one frame body, with the message kind for error reports.
struct Fields<'a> {
    kind: &'static str,
    f: Vec<&'a str>,
}

impl<'a> Fields<'a> {
    fn count(&self, ok: bool) -> Result<(), LineError> {
        if ok {
            Ok(())
        } else {
            Err(LineError::FieldCount {
                kind: self.kind,
                found: self.f.len(),
            })
        }
    }

    fn bad(&self, field: &'static str) -> LineError {
        LineError::BadField {
            kind: self.kind,
            field,
        }
    }

    fn u32(&self, k: usize, field: &'static str) -> Result<u32, LineError> {
        parse_u32(self.f[k]).ok_or_else(|| self.bad(field))
    }

    fn decimal(&self, k: usize, field: &'static str) -> Result<f64, LineError> {
        parse_decimal(self.f[k]).ok_or_else(|| self.bad(field))
    }

    fn text(&self, k: usize, field: &'static str) -> Result<String, LineError> {
        if self.f[k].is_empty() {
            Err(self.bad(field))
        } else {
            Ok(self.f[k].to_string())
        }
    }
}

fn parse_body(body: &str) -> Result<Message, LineError> {
    let f: Vec<&str> = body.split(',').collect();
    let kind = match f[0] {
        "HELLO" => "HELLO",
        "GRID" => "GRID",
        "PT" => "PT",
        "END" => "END",
        "ABORT" => "ABORT",
        "HB" => "HB",
        "ERR" => "ERR",
        other => return Err(LineError::UnknownType(other.to_string())),
    };
    let f = Fields { kind, f };
    match kind {
        "HELLO" => parse_hello(&f),
        "GRID" => parse_grid(&f),
        "PT" => parse_point(&f),
        "END" => parse_end(&f),
        "ABORT" => parse_abort(&f),
        "HB" => parse_heartbeat(&f),
        _ => parse_error(&f),
    }
}

/// `HELLO,seq,proto,device_id,units,resume_grid|-`. The units are kept as
/// sent: whether they are acceptable ([`Units::parse`]) is the receiver's
/// decision, which refuses the session with a reason rather than losing the
/// HELLO as a bad line.
fn parse_hello(f: &Fields) -> Result<Message, LineError> {
    f.count(f.f.len() == 6)?;
    Ok(Message::Hello {
        seq: f.u32(1, "seq")?,
        proto: f.u32(2, "proto")?,
        device_id: f.text(3, "device_id")?,
        units: f.text(4, "units")?,
        resume_grid: if f.f[5] == "-" {
            None
        } else {
            Some(f.u32(5, "resume_grid")?)
        },
    })
}

fn parse_grid(f: &Fields) -> Result<Message, LineError> {
    f.count(f.f.len() == 6 || f.f.len() == 7)?;
    // The serial is checked by the source, which names where it came from.
    let serial = f.f.get(6).map(|s| s.to_string());
    Ok(Message::Grid {
        seq: f.u32(1, "seq")?,
        grid_id: f.u32(2, "grid_id")?,
        nu: f.u32(3, "nu")?,
        nv: f.u32(4, "nv")?,
        order: match f.f[5] {
            "RM" => ScanOrder::Raster,
            "SN" => ScanOrder::Serpentine,
            _ => return Err(f.bad("order")),
        },
        serial,
    })
}

fn parse_point(f: &Fields) -> Result<Message, LineError> {
    f.count(f.f.len() == 8 || f.f.len() == 11)?;
    let probe_dir = if f.f.len() == 11 {
        Some([
            f.decimal(8, "nx")?,
            f.decimal(9, "ny")?,
            f.decimal(10, "nz")?,
        ])
    } else {
        None
    };
    Ok(Message::Point {
        seq: f.u32(1, "seq")?,
        grid_id: f.u32(2, "grid_id")?,
        i: f.u32(3, "i")?,
        j: f.u32(4, "j")?,
        xyz: [f.decimal(5, "x")?, f.decimal(6, "y")?, f.decimal(7, "z")?],
        probe_dir,
    })
}

fn parse_end(f: &Fields) -> Result<Message, LineError> {
    f.count(f.f.len() == 4)?;
    Ok(Message::End {
        seq: f.u32(1, "seq")?,
        grid_id: f.u32(2, "grid_id")?,
        n_points: f.u32(3, "n_points")?,
    })
}

fn parse_abort(f: &Fields) -> Result<Message, LineError> {
    f.count(f.f.len() == 4)?;
    Ok(Message::Abort {
        seq: f.u32(1, "seq")?,
        grid_id: f.u32(2, "grid_id")?,
        code: f.text(3, "code")?,
    })
}

fn parse_heartbeat(f: &Fields) -> Result<Message, LineError> {
    f.count(f.f.len() == 3)?;
    Ok(Message::Heartbeat {
        seq: f.u32(1, "seq")?,
        state: match f.f[2] {
            "IDLE" => DeviceState::Idle,
            "MEAS" => DeviceState::Measuring,
            "FAULT" => DeviceState::Fault,
            _ => return Err(f.bad("state")),
        },
    })
}

/// `ERR,seq,severity,code,text`; the free text may itself contain commas.
fn parse_error(f: &Fields) -> Result<Message, LineError> {
    f.count(f.f.len() >= 5)?;
    let severity = f.u32(2, "severity")?;
    if severity > 3 {
        return Err(f.bad("severity"));
    }
    Ok(Message::Error {
        seq: f.u32(1, "seq")?,
        severity: severity as u8,
        code: f.text(3, "code")?,
        text: f.f[4..].join(","),
    })
}

/// Splits a byte stream into candidate lines, resynchronising on `$`:
/// bytes before a `$` are garbage, a line longer than [`MAX_LINE`] is
/// reported and discarded up to its end, and a `$` inside a line starts a new
/// one (the previous was truncated). Memory is bounded by `MAX_LINE`.
///
/// A run of garbage is reported once, when the `$` that ends it arrives,
/// however the bytes were split between reads (a run still open when the
/// stream ends is not reported: it held no line).
#[derive(Debug, Default)]
pub struct LineSplitter {
    buf: Vec<u8>,
    in_line: bool,
    overflow: bool,
    /// Garbage bytes of the run in progress.
    garbage: usize,
}

/// What the splitter found in the stream.
#[derive(Debug, PartialEq, Eq)]
pub enum Chunk<'a> {
    /// A candidate line from `$` up to (excluding) `\r\n` or `\n`.
    Line(&'a [u8]),
    /// `n` garbage bytes outside any line.
    Garbage(usize),
    /// A line exceeded [`MAX_LINE`] and was dropped.
    Overlong,
    /// A line was cut short by a new `$` (its bytes are dropped).
    Truncated,
}

impl LineSplitter {
    pub fn new() -> Self {
        Self::default()
    }

    /// Feeds bytes; `sink` receives every chunk found, in order.
    pub fn feed(&mut self, data: &[u8], mut sink: impl FnMut(Chunk<'_>)) {
        for &b in data {
            if b == b'$' {
                if self.garbage > 0 {
                    sink(Chunk::Garbage(self.garbage));
                    self.garbage = 0;
                }
                if self.in_line && !self.overflow {
                    sink(Chunk::Truncated);
                }
                self.buf.clear();
                self.buf.push(b);
                self.in_line = true;
                self.overflow = false;
                continue;
            }
            if !self.in_line {
                if b != b'\r' && b != b'\n' {
                    self.garbage += 1;
                }
                continue;
            }
            if b == b'\n' {
                if self.overflow {
                    sink(Chunk::Overlong);
                } else {
                    let line = self.buf.strip_suffix(b"\r").unwrap_or(&self.buf);
                    sink(Chunk::Line(line));
                }
                self.buf.clear();
                self.in_line = false;
                self.overflow = false;
                continue;
            }
            if self.overflow {
                continue;
            }
            if self.buf.len() + 1 > MAX_LINE {
                self.overflow = true;
                self.buf.clear();
                continue;
            }
            self.buf.push(b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_check_value_and_the_documented_example_lines() {
        assert_eq!(crc16_ccitt_false(b"123456789"), 0x29B1);
        let examples = [
            "$HELLO,1,1,CMM01,mm,-*EE6D",
            "$GRID,2,7,100,100,RM*F10E",
            "$PT,42,7,3,5,12.3456,-7.8900,40.0012*5806",
            "$END,10003,7,10000*4F33",
        ];
        for e in examples {
            let m = parse_line(format!("{e}\r\n").as_bytes())
                .unwrap_or_else(|err| panic!("{e}: {err}"));
            // Re-encoding reproduces the line except for the number format
            // of the PT example ("-7.8900" is written "-7.89").
            if !e.starts_with("$PT") {
                assert_eq!(m.encode(), format!("{e}\r\n"));
            }
        }
        assert_eq!(
            parse_line(b"$PT,42,7,3,5,12.3456,-7.8900,40.0012*5806").unwrap(),
            Message::Point {
                seq: 42,
                grid_id: 7,
                i: 3,
                j: 5,
                xyz: [12.3456, -7.89, 40.0012],
                probe_dir: None
            }
        );
    }

    fn all_messages() -> Vec<Message> {
        vec![
            Message::Hello {
                seq: 1,
                proto: 1,
                device_id: "CMM01".into(),
                units: "mm".into(),
                resume_grid: Some(7),
            },
            Message::Grid {
                seq: 2,
                grid_id: 7,
                nu: 60,
                nv: 35,
                order: ScanOrder::Serpentine,
                serial: None,
            },
            Message::Grid {
                seq: 3,
                grid_id: 8,
                nu: 2,
                nv: 2,
                order: ScanOrder::Raster,
                serial: Some("SN-123".into()),
            },
            Message::Point {
                seq: 3,
                grid_id: 7,
                i: 0,
                j: 34,
                xyz: [1.0 / 3.0, -123.456789012345, 1e-9],
                probe_dir: Some([0.0, -0.6, 0.8]),
            },
            Message::End {
                seq: 4,
                grid_id: 7,
                n_points: 2100,
            },
            Message::Abort {
                seq: 5,
                grid_id: 7,
                code: "E_PROBE".into(),
            },
            Message::Heartbeat {
                seq: 6,
                state: DeviceState::Fault,
            },
            Message::Error {
                seq: 7,
                severity: 2,
                code: "T17".into(),
                text: "probe crash, axis Z".into(),
            },
        ]
    }

    #[test]
    fn every_message_type_round_trips() {
        for m in all_messages() {
            let line = m.encode();
            assert!(line.len() <= MAX_LINE);
            if matches!(m, Message::Point { .. }) {
                assert!(!line[1..line.len() - 2].contains('e'), "exponent in {line}");
            }
            assert_eq!(parse_line(line.as_bytes()).unwrap(), m, "{line}");
        }
        for h in [HostMessage::Ack(12), HostMessage::Nak(4096)] {
            assert_eq!(parse_host_line(h.encode().as_bytes()).unwrap(), h);
        }
    }

    #[test]
    fn malformed_lines_are_rejected_with_a_reason() {
        let good = "$GRID,2,7,100,100,RM*F10E";
        type Check = fn(&LineError) -> bool;
        let cases: Vec<(String, Check)> = vec![
            ("GRID,2,7,100,100,RM*F10E".into(), |e| {
                *e == LineError::NoStart
            }),
            ("$GRID,2,7,100,100,RM".into(), |e| {
                *e == LineError::NoChecksum
            }),
            ("$GRID,2,7,100,100,RM*F10".into(), |e| {
                *e == LineError::BadChecksumField
            }),
            ("$GRID,2,7,100,100,RM*f10e".into(), |e| {
                *e == LineError::BadChecksumField
            }),
            ("$GRID,2,7,100,101,RM*F10E".into(), |e| {
                matches!(e, LineError::ChecksumMismatch { .. })
            }),
            (frame("GRID,2,7,100,RM").trim_end().into(), |e| {
                matches!(e, LineError::FieldCount { .. })
            }),
            (frame("GRID,2,7,100,100,XX").trim_end().into(), |e| {
                matches!(e, LineError::BadField { field: "order", .. })
            }),
            (frame("PT,1,7,3,5,1e3,2,3").trim_end().into(), |e| {
                matches!(e, LineError::BadField { field: "x", .. })
            }),
            (frame("PT,1,7,3,5,nan,2,3").trim_end().into(), |e| {
                matches!(e, LineError::BadField { .. })
            }),
            (frame("PT,1,7,-3,5,1,2,3").trim_end().into(), |e| {
                matches!(e, LineError::BadField { field: "i", .. })
            }),
            (frame("PT,1,7,3,5,1.,2,3").trim_end().into(), |e| {
                matches!(e, LineError::BadField { .. })
            }),
            (frame("PT,99999999999,7,3,5,1,2,3").trim_end().into(), |e| {
                matches!(e, LineError::BadField { field: "seq", .. })
            }),
            (frame("HB,1,SLEEP").trim_end().into(), |e| {
                matches!(e, LineError::BadField { .. })
            }),
            (frame("ERR,1,4,X,text").trim_end().into(), |e| {
                matches!(
                    e,
                    LineError::BadField {
                        field: "severity",
                        ..
                    }
                )
            }),
            (frame("FOO,1").trim_end().into(), |e| {
                matches!(e, LineError::UnknownType(_))
            }),
            (format!("${}*0000", "A".repeat(300)), |e| {
                matches!(e, LineError::TooLong(_))
            }),
        ];
        assert!(parse_line(good.as_bytes()).is_ok());
        for (line, check) in cases {
            let e = parse_line(line.as_bytes()).expect_err(&line);
            assert!(check(&e), "{line}: {e:?}");
            assert!(!e.to_string().is_empty());
        }
        assert!(parse_line(b"$GRID,2,7,\x01,100,RM*F10E").is_err());
    }

    #[test]
    fn hello_units_are_parsed_in_their_accepted_spellings_only() {
        for (s, u) in [
            ("mm", Some(Units::Millimetre)),
            ("MM", Some(Units::Millimetre)),
            ("in", Some(Units::Inch)),
            ("inch", Some(Units::Inch)),
            ("Inch", Some(Units::Inch)),
            ("cm", None),
            ("inches", None),
            ("", None),
        ] {
            assert_eq!(Units::parse(s), u, "{s:?}");
        }
        assert_eq!(Units::Inch.mm_per_unit(), 25.4);
        // The HELLO keeps what the device sent; the receiver decides.
        match parse_line(frame("HELLO,1,1,CMM01,furlong,-").as_bytes()).unwrap() {
            Message::Hello { units, .. } => assert_eq!(units, "furlong"),
            m => panic!("{m:?}"),
        }
        assert!(matches!(
            parse_line(frame("HELLO,1,1,CMM01,,-").as_bytes()),
            Err(LineError::BadField { field: "units", .. })
        ));
    }

    #[test]
    fn splitter_resynchronises_on_dollar_and_bounds_memory() {
        let mut s = LineSplitter::new();
        let mut got = Vec::new();
        let hb = Message::Heartbeat {
            seq: 1,
            state: DeviceState::Idle,
        }
        .encode();
        let end = Message::End {
            seq: 2,
            grid_id: 7,
            n_points: 0,
        }
        .encode();
        let stream = format!("junk{hb}$PT,1,7,3,{end}${}\n", "9".repeat(400));
        // Feed byte by byte to exercise state across calls.
        for b in stream.as_bytes() {
            s.feed(std::slice::from_ref(b), |c| {
                got.push(match c {
                    Chunk::Line(l) => format!("L:{}", String::from_utf8_lossy(l)),
                    Chunk::Garbage(n) => format!("G{n}"),
                    Chunk::Overlong => "O".into(),
                    Chunk::Truncated => "T".into(),
                })
            });
        }
        // Four bytes fed one at a time are still one run.
        let garbage: Vec<&String> = got.iter().filter(|g| g.starts_with('G')).collect();
        assert_eq!(garbage, ["G4"], "{got:?}");
        let rest: Vec<&String> = got.iter().filter(|g| !g.starts_with('G')).collect();
        assert_eq!(rest.len(), 4, "{got:?}");
        assert!(rest[0].starts_with("L:$HB,1,IDLE*"));
        assert_eq!(rest[1], "T");
        assert!(rest[2].starts_with("L:$END,2,7,0*"));
        assert_eq!(rest[3], "O");
        assert!(s.buf.capacity() <= 2 * MAX_LINE + 16);
    }

    #[test]
    fn random_bytes_never_panic_the_parser_or_splitter() {
        // A deterministic fuzz pass: mutated valid lines and raw noise.
        let mut seed: u64 = 0x1234_5678_9abc_def1;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let valid: Vec<String> = all_messages().iter().map(|m| m.encode()).collect();
        let mut splitter = LineSplitter::new();
        for round in 0..20_000 {
            let mut bytes = valid[round % valid.len()].clone().into_bytes();
            for _ in 0..(next() % 4) {
                let k = (next() as usize) % bytes.len();
                bytes[k] = (next() & 0xff) as u8;
            }
            if next() % 5 == 0 {
                bytes.truncate((next() as usize) % bytes.len());
            }
            let _ = parse_line(&bytes);
            let _ = parse_host_line(&bytes);
            splitter.feed(&bytes, |c| {
                if let Chunk::Line(l) = c {
                    let _ = parse_line(l);
                }
            });
        }
    }
}
