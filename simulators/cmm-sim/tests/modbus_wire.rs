//! The Modbus wire format checked with an independent client: raw Modbus
//! TCP ADUs over a std TcpStream and raw RTU frames over the pty with plain
//! file I/O, decoded by hand (only the shared CRC and word-order helpers are
//! reused, and those have their own check-value tests).

use cmm_sim::modbus::{ModbusFaults, ModbusOptions, ModbusSim};
use freeformd::protocol::modbus_map::{crc16_modbus, status, WordOrder, ENDIAN_PROBE_VALUE, MAGIC};
use freeformd::scan::Scan;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

fn scan(nu: usize, nv: usize) -> Scan {
    let mut s = Scan::new(nu, nv);
    for i in 0..nu {
        for j in 0..nv {
            s.set(
                i,
                j,
                [
                    i as f64 * 0.25,
                    j as f64 * -0.5,
                    40.0 + (i + j) as f64 / 7.0,
                ],
            );
        }
    }
    s
}

struct RawTcp {
    s: TcpStream,
    tid: u16,
}

impl RawTcp {
    fn connect(addr: std::net::SocketAddr) -> RawTcp {
        let s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        RawTcp { s, tid: 0 }
    }

    /// Sends a PDU, returns the response PDU.
    fn call(&mut self, pdu: &[u8]) -> Vec<u8> {
        self.tid = self.tid.wrapping_add(1);
        let mut adu = Vec::new();
        adu.extend_from_slice(&self.tid.to_be_bytes());
        adu.extend_from_slice(&[0, 0]);
        adu.extend_from_slice(&((pdu.len() + 1) as u16).to_be_bytes());
        adu.push(1); // unit
        adu.extend_from_slice(pdu);
        self.s.write_all(&adu).unwrap();
        let mut hdr = [0u8; 7];
        self.s.read_exact(&mut hdr).unwrap();
        assert_eq!(u16::from_be_bytes([hdr[0], hdr[1]]), self.tid);
        let len = u16::from_be_bytes([hdr[4], hdr[5]]) as usize - 1;
        let mut body = vec![0u8; len];
        self.s.read_exact(&mut body).unwrap();
        body
    }

    fn read_input(&mut self, addr: u16, n: u16) -> Vec<u16> {
        let mut pdu = vec![4];
        pdu.extend_from_slice(&addr.to_be_bytes());
        pdu.extend_from_slice(&n.to_be_bytes());
        let r = self.call(&pdu);
        assert_eq!(r[0], 4, "exception {r:?}");
        assert_eq!(r[1] as usize, 2 * n as usize);
        r[2..]
            .chunks(2)
            .map(|c| u16::from_be_bytes([c[0], c[1]]))
            .collect()
    }

    fn write_ack(&mut self, seq: u32) {
        let mut pdu = vec![16, 0, 0, 0, 2, 4];
        pdu.extend_from_slice(&seq.to_be_bytes());
        let r = self.call(&pdu);
        assert_eq!(r[0], 16, "exception {r:?}");
    }
}

fn u32_at(r: &[u16], k: usize) -> u32 {
    ((r[k] as u32) << 16) | r[k + 1] as u32
}

/// Decodes an f64 from 4 registers by hand for each word order.
fn f64_by_hand(r: &[u16], order: &str) -> f64 {
    let b: Vec<u8> = r.iter().flat_map(|w| w.to_be_bytes()).collect();
    // b holds the bytes as sent; map back to big-endian ABCDEFGH.
    let idx: [usize; 8] = match order {
        "ABCD" => [0, 1, 2, 3, 4, 5, 6, 7],
        "CDAB" => [4, 5, 6, 7, 0, 1, 2, 3],
        "BADC" => [1, 0, 3, 2, 5, 4, 7, 6],
        "DCBA" => [7, 6, 5, 4, 3, 2, 1, 0],
        _ => unreachable!(),
    };
    let mut be = [0u8; 8];
    for k in 0..8 {
        be[k] = b[idx[k]];
    }
    f64::from_be_bytes(be)
}

fn window_crc_by_hand(w: &[u16]) -> u16 {
    let mut bytes = Vec::new();
    for (k, r) in w.iter().enumerate() {
        if k != 3 {
            bytes.extend_from_slice(&r.to_be_bytes());
        }
    }
    crc16_modbus(&bytes)
}

#[test]
fn raw_fc04_reads_the_map_in_every_word_order_and_collects_a_whole_scan() {
    for (order, name) in [
        (WordOrder::ABCD, "ABCD"),
        (WordOrder::CDAB, "CDAB"),
        (WordOrder::BADC, "BADC"),
        (WordOrder::DCBA, "DCBA"),
    ] {
        let s = scan(9, 6);
        let opts = ModbusOptions {
            word_order: order,
            device_id: 0x0102_0304,
            idle: Duration::from_millis(10),
            ..ModbusOptions::default()
        };
        let sim =
            ModbusSim::start_tcp(vec![s.clone()], opts, "127.0.0.1:0".parse().unwrap()).unwrap();
        let mut c = RawTcp::connect(sim.addr.unwrap());
        let st = c.read_input(0, 21);
        assert_eq!(st[0], MAGIC);
        assert_eq!(st[1], 1);
        assert_eq!(u32_at(&st, 2), 0x0102_0304);
        assert_eq!(f64_by_hand(&st[4..8], name), ENDIAN_PROBE_VALUE, "{name}");
        let mut got = Scan::new(9, 6);
        let mut acked = 0u32;
        let t0 = Instant::now();
        loop {
            assert!(t0.elapsed() < Duration::from_secs(20), "timed out");
            let w = c.read_input(100, 116);
            assert_eq!(w[3], window_crc_by_hand(&w), "WIN_CRC");
            let first = u32_at(&w, 0);
            let count = w[2] as usize;
            assert_eq!(first, acked + 1);
            for k in 0..count {
                let r = &w[4 + 16 * k..20 + 16 * k];
                assert_eq!(u32_at(r, 0), first + k as u32);
                let xyz = [
                    f64_by_hand(&r[4..8], name),
                    f64_by_hand(&r[8..12], name),
                    f64_by_hand(&r[12..16], name),
                ];
                got.set(r[2] as usize, r[3] as usize, xyz);
            }
            if count > 0 {
                acked = first + count as u32 - 1;
                c.write_ack(acked);
            }
            let st = c.read_input(0, 21);
            if st[8] & status::GRID_DONE != 0
                && u32_at(&st, 16) == u32_at(&st, 18)
                && u32_at(&st, 16) > 0
            {
                break;
            }
        }
        assert_eq!(got, s, "{name}");
        sim.stop();
    }
}

#[test]
fn exceptions_and_missing_replies_are_injected() {
    let faults = ModbusFaults {
        exception: 0.3,
        missing: 0.0,
        ..ModbusFaults::default()
    };
    let sim = ModbusSim::start_tcp(
        vec![scan(3, 3)],
        ModbusOptions {
            faults,
            ..ModbusOptions::default()
        },
        "127.0.0.1:0".parse().unwrap(),
    )
    .unwrap();
    let mut c = RawTcp::connect(sim.addr.unwrap());
    let mut exceptions = 0;
    for _ in 0..50 {
        let r = c.call(&[4, 0, 0, 0, 21]);
        if r[0] == 0x84 {
            assert_eq!(r[1], 6, "server device busy");
            exceptions += 1;
        }
    }
    assert!((5..=30).contains(&exceptions), "{exceptions}");
    // Out-of-map addresses give an illegal-data-address exception.
    assert_eq!(c.call(&[4, 0, 50, 0, 2]), vec![0x84, 2]);
    sim.stop();

    let faults = ModbusFaults {
        missing: 1.0,
        ..ModbusFaults::default()
    };
    let sim = ModbusSim::start_tcp(
        vec![],
        ModbusOptions {
            faults,
            ..ModbusOptions::default()
        },
        "127.0.0.1:0".parse().unwrap(),
    )
    .unwrap();
    let mut c = RawTcp::connect(sim.addr.unwrap());
    c.s.set_read_timeout(Some(Duration::from_millis(300)))
        .unwrap();
    c.s.write_all(&[0, 1, 0, 0, 0, 6, 1, 4, 0, 0, 0, 1])
        .unwrap();
    let mut b = [0u8; 16];
    assert!(c.s.read(&mut b).is_err(), "a reply arrived");
    sim.stop();
}

#[test]
fn rtu_over_a_pty_answers_raw_frames() {
    let sim = ModbusSim::start_rtu(
        vec![scan(2, 2)],
        ModbusOptions {
            unit_id: 7,
            ..ModbusOptions::default()
        },
        None,
    )
    .unwrap();
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(sim.path.as_ref().unwrap())
        .unwrap();
    let mut req = vec![7u8, 4, 0, 0, 0, 8];
    let crc = crc16_modbus(&req);
    req.extend_from_slice(&crc.to_le_bytes());
    f.write_all(&req).unwrap();
    let mut resp = Vec::new();
    let t0 = Instant::now();
    while resp.len() < 5 + 16 && t0.elapsed() < Duration::from_secs(5) {
        let mut b = [0u8; 64];
        let n = f.read(&mut b).unwrap();
        resp.extend_from_slice(&b[..n]);
    }
    assert_eq!(&resp[..3], &[7, 4, 16]);
    let n = resp.len();
    assert_eq!(
        crc16_modbus(&resp[..n - 2]).to_le_bytes(),
        [resp[n - 2], resp[n - 1]]
    );
    assert_eq!(u16::from_be_bytes([resp[3], resp[4]]), MAGIC);
    let probe: Vec<u16> = resp[11..19]
        .chunks(2)
        .map(|c| u16::from_be_bytes([c[0], c[1]]))
        .collect();
    assert_eq!(f64_by_hand(&probe, "ABCD"), ENDIAN_PROBE_VALUE);
    sim.stop();
}
