//! The CMM Modbus register map (device = server, host = client), shared by
//! the daemon and the simulator. Addresses are 0-based PDU addresses. The
//! integrator's view: docs/modbus-map.md.

/// Input registers (function code 04).
pub mod input {
    pub const MAGIC: u16 = 0;
    pub const PROTO: u16 = 1;
    pub const DEVICE_ID: u16 = 2;
    pub const ENDIAN_PROBE: u16 = 4;
    pub const STATUS: u16 = 8;
    pub const FAULT_CODE: u16 = 9;
    pub const HEARTBEAT: u16 = 10;
    pub const GRID_ID: u16 = 12;
    pub const NU: u16 = 14;
    pub const NV: u16 = 15;
    pub const PRODUCED: u16 = 16;
    pub const ACKED: u16 = 18;
    pub const AVAILABLE: u16 = 20;
    /// Registers 0..=20 form the status block.
    pub const STATUS_BLOCK_LEN: u16 = 21;
    /// Registers 24..=39: the current grid's part serial (32 ASCII
    /// characters, two per register, high byte first, NUL-padded; all NUL:
    /// none). Read once per grid; a device without the block answers
    /// ILLEGAL DATA ADDRESS and its grids have no serial.
    pub const PART_SERIAL: u16 = 24;
    pub const PART_SERIAL_LEN: u16 = 16;
    pub const FIRST_SEQ: u16 = 100;
    pub const COUNT: u16 = 102;
    pub const WIN_CRC: u16 = 103;
    pub const RECORDS: u16 = 104;
    /// Registers 100..=215 form the window, read in one request.
    pub const WINDOW: u16 = 100;
    pub const WINDOW_LEN: u16 = 116;
}

/// Holding registers (function codes 03, 06, 16).
pub mod holding {
    pub const ACK_SEQ: u16 = 0;
    pub const COMMAND: u16 = 2;
    pub const COMMAND_TOKEN: u16 = 3;
    pub const LEN: u16 = 4;
}

pub const MAGIC: u16 = 0x434D;
pub const PROTO: u16 = 1;
pub const ENDIAN_PROBE_VALUE: f64 = 1234.5678;
/// Records per window and registers per record.
pub const RECORDS_PER_WINDOW: usize = 7;
pub(crate) const RECORD_LEN: usize = 16;

/// STATUS bits.
pub mod status {
    pub const ONLINE: u16 = 1 << 0;
    pub const GRID_ACTIVE: u16 = 1 << 1;
    pub const GRID_DONE: u16 = 1 << 2;
    pub const ABORTED: u16 = 1 << 3;
    pub const FAULT: u16 = 1 << 4;
    pub const OVERRUN: u16 = 1 << 5;
}

/// COMMAND values.
pub mod command {
    pub const ARM: u16 = 1;
    pub const ABORT: u16 = 2;
    pub const CLEAR_FAULT: u16 = 3;
}

/// Order of the four 16-bit words of an f64. `A` is the most significant
/// byte: `ABCD` sends the big-endian bytes as they are, `CDAB` swaps the
/// word pairs, `BADC` swaps bytes within each word, `DCBA` reverses all.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum WordOrder {
    #[default]
    ABCD,
    CDAB,
    BADC,
    DCBA,
}

impl WordOrder {
    pub const ALL: [WordOrder; 4] = [
        WordOrder::ABCD,
        WordOrder::CDAB,
        WordOrder::BADC,
        WordOrder::DCBA,
    ];

    pub fn parse(s: &str) -> Option<WordOrder> {
        match s {
            "ABCD" => Some(WordOrder::ABCD),
            "CDAB" => Some(WordOrder::CDAB),
            "BADC" => Some(WordOrder::BADC),
            "DCBA" => Some(WordOrder::DCBA),
            _ => None,
        }
    }

    /// Four registers carrying `x`.
    pub fn encode_f64(self, x: f64) -> [u16; 4] {
        let b = x.to_be_bytes();
        let w = [
            u16::from_be_bytes([b[0], b[1]]),
            u16::from_be_bytes([b[2], b[3]]),
            u16::from_be_bytes([b[4], b[5]]),
            u16::from_be_bytes([b[6], b[7]]),
        ];
        match self {
            WordOrder::ABCD => w,
            WordOrder::CDAB => [w[2], w[3], w[0], w[1]],
            WordOrder::BADC => w.map(u16::swap_bytes),
            WordOrder::DCBA => [w[3], w[2], w[1], w[0]].map(u16::swap_bytes),
        }
    }

    pub(crate) fn decode_f64(self, r: [u16; 4]) -> f64 {
        // Each permutation is an involution, so decoding re-applies it.
        let w = match self {
            WordOrder::ABCD => r,
            WordOrder::CDAB => [r[2], r[3], r[0], r[1]],
            WordOrder::BADC => r.map(u16::swap_bytes),
            WordOrder::DCBA => [r[3], r[2], r[1], r[0]].map(u16::swap_bytes),
        };
        let mut b = [0u8; 8];
        for k in 0..4 {
            b[2 * k..2 * k + 2].copy_from_slice(&w[k].to_be_bytes());
        }
        f64::from_be_bytes(b)
    }
}

/// u32 in two registers, high word first.
pub fn encode_u32(x: u32) -> [u16; 2] {
    [(x >> 16) as u16, x as u16]
}

pub fn decode_u32(r: [u16; 2]) -> u32 {
    ((r[0] as u32) << 16) | r[1] as u32
}

/// CRC-16/MODBUS: poly 0x8005 reflected (0xA001), init 0xFFFF.
pub fn crc16_modbus(data: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in data {
        crc ^= b as u16;
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xA001
            } else {
                crc >> 1
            };
        }
    }
    crc
}

/// One point record of the window.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Record {
    pub seq: u32,
    pub i: u16,
    pub j: u16,
    pub xyz: [f64; 3],
}

/// WIN_CRC over registers 100–102 and 104–215 of a 116-register window,
/// each register as big-endian bytes.
pub fn window_crc(window: &[u16]) -> u16 {
    let mut bytes = Vec::with_capacity(2 * window.len());
    for (k, r) in window.iter().enumerate() {
        if k as u16 + input::WINDOW != input::WIN_CRC {
            bytes.extend_from_slice(&r.to_be_bytes());
        }
    }
    crc16_modbus(&bytes)
}

/// Builds the 116 window registers for `records` (at most 7).
pub fn encode_window(first_seq: u32, records: &[Record], order: WordOrder) -> Vec<u16> {
    let mut w = vec![0u16; input::WINDOW_LEN as usize];
    w[0..2].copy_from_slice(&encode_u32(first_seq));
    w[2] = records.len().min(RECORDS_PER_WINDOW) as u16;
    for (k, r) in records.iter().take(RECORDS_PER_WINDOW).enumerate() {
        let base = 4 + RECORD_LEN * k;
        w[base..base + 2].copy_from_slice(&encode_u32(r.seq));
        w[base + 2] = r.i;
        w[base + 3] = r.j;
        for d in 0..3 {
            w[base + 4 + 4 * d..base + 8 + 4 * d].copy_from_slice(&order.encode_f64(r.xyz[d]));
        }
    }
    w[3] = window_crc(&w);
    w
}

/// Why a window was refused.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum WindowError {
    Length(usize),
    Crc { expected: u16, found: u16 },
    Count(u16),
    FirstSeq { expected: u32, found: u32 },
    NotContiguous { index: usize },
}

impl std::fmt::Display for WindowError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WindowError::Length(n) => write!(f, "window has {n} registers, expected 116"),
            WindowError::Crc { expected, found } => {
                write!(
                    f,
                    "window CRC {found:04X} does not match its contents ({expected:04X})"
                )
            }
            WindowError::Count(c) => write!(f, "window COUNT {c} exceeds 7"),
            WindowError::FirstSeq { expected, found } => {
                write!(f, "window starts at seq {found}, expected {expected}")
            }
            WindowError::NotContiguous { index } => write!(f, "record {index} breaks the sequence"),
        }
    }
}

impl std::error::Error for WindowError {}

/// Verifies and decodes a window; `expected_first` is ACKED + 1.
pub fn decode_window(
    w: &[u16],
    order: WordOrder,
    expected_first: Option<u32>,
) -> Result<Vec<Record>, WindowError> {
    if w.len() != input::WINDOW_LEN as usize {
        return Err(WindowError::Length(w.len()));
    }
    let expected = window_crc(w);
    if expected != w[3] {
        return Err(WindowError::Crc {
            expected,
            found: w[3],
        });
    }
    let first = decode_u32([w[0], w[1]]);
    let count = w[2];
    if count as usize > RECORDS_PER_WINDOW {
        return Err(WindowError::Count(count));
    }
    if let Some(e) = expected_first {
        if count > 0 && first != e {
            return Err(WindowError::FirstSeq {
                expected: e,
                found: first,
            });
        }
    }
    let mut out = Vec::with_capacity(count as usize);
    for k in 0..count as usize {
        let base = 4 + RECORD_LEN * k;
        let seq = decode_u32([w[base], w[base + 1]]);
        if seq != first.wrapping_add(k as u32) {
            return Err(WindowError::NotContiguous { index: k });
        }
        let f = |d: usize| {
            let s = base + 4 + 4 * d;
            order.decode_f64([w[s], w[s + 1], w[s + 2], w[s + 3]])
        };
        out.push(Record {
            seq,
            i: w[base + 2],
            j: w[base + 3],
            xyz: [f(0), f(1), f(2)],
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_modbus_check_value() {
        assert_eq!(crc16_modbus(b"123456789"), 0x4B37);
    }

    #[test]
    fn word_orders_round_trip_and_differ() {
        let x = ENDIAN_PROBE_VALUE;
        let regs: Vec<[u16; 4]> = WordOrder::ALL.iter().map(|o| o.encode_f64(x)).collect();
        for (o, r) in WordOrder::ALL.iter().zip(&regs) {
            assert_eq!(o.decode_f64(*r), x);
        }
        // ABCD is the plain big-endian image.
        assert_eq!(regs[0], [0x4093, 0x4A45, 0x6D5C, 0xFAAD]);
        for a in 0..4 {
            for b in a + 1..4 {
                assert_ne!(regs[a], regs[b]);
                // Decoding in the wrong order does not give the probe back.
                assert_ne!(WordOrder::ALL[b].decode_f64(regs[a]), x);
            }
        }
    }

    #[test]
    fn window_round_trips_and_rejects_damage() {
        let recs: Vec<Record> = (0..5)
            .map(|k| Record {
                seq: 41 + k,
                i: k as u16,
                j: 2,
                xyz: [k as f64 * 0.5, -1.25, 40.0 + k as f64],
            })
            .collect();
        for o in WordOrder::ALL {
            let w = encode_window(41, &recs, o);
            assert_eq!(decode_window(&w, o, Some(41)).unwrap(), recs);
            let mut bad = w.clone();
            bad[20] ^= 1;
            assert!(matches!(
                decode_window(&bad, o, Some(41)),
                Err(WindowError::Crc { .. })
            ));
            assert!(matches!(
                decode_window(&w, o, Some(40)),
                Err(WindowError::FirstSeq { .. })
            ));
        }
        let empty = encode_window(7, &[], WordOrder::ABCD);
        assert_eq!(
            decode_window(&empty, WordOrder::ABCD, Some(7)).unwrap(),
            vec![]
        );
    }
}
