//! Fuzzing on stable Rust with proptest, at bounded case counts: everything
//! that reads bytes from outside (scan CSV files, CMML/1 lines, Modbus
//! register windows) never panics on arbitrary input, refuses with a
//! sentence, and keeps memory bounded by the input.

use freeformd::protocol::cmml::{
    frame, parse_host_line, parse_line, unframe, Chunk, LineSplitter, MAX_LINE,
};
use freeformd::protocol::modbus_map::{
    decode_window, encode_window, input, window_crc, Record, WordOrder, RECORDS_PER_WINDOW,
};
use freeformd::scan::{read_scan_file, read_scan_stream, CsvOptions, FileDigest, Scan, MAX_NODES};
use proptest::prelude::*;

const CASES: u32 = 256;

/// An error message fit for stderr: one line, not empty, not a dump of the
/// input.
fn is_sentence(message: &str) -> bool {
    !message.trim().is_empty() && !message.contains('\n') && message.chars().count() <= 600
}

/// The lattice of a scan that was read is bounded by the points read.
fn bounded(scan: &Scan) -> Result<(), TestCaseError> {
    let cells = scan.nu * scan.nv;
    prop_assert_eq!(scan.nodes.len(), cells);
    prop_assert!(cells <= MAX_NODES);
    prop_assert!(
        cells <= 100 * scan.measured(),
        "{} x {} lattice for {} points",
        scan.nu,
        scan.nv,
        scan.measured()
    );
    for (_, _, p) in scan.iter_measured() {
        prop_assert!(p.iter().all(|x| x.is_finite()));
    }
    Ok(())
}

fn csv_outcome(text: &str) -> Result<(), TestCaseError> {
    match Scan::from_csv(text) {
        Ok(scan) => bounded(&scan),
        Err(e) => {
            prop_assert!(is_sentence(&e.to_string()), "{:?}", e.to_string());
            Ok(())
        }
    }
}

/// Pieces CSV files are made of, hostile ones included.
fn field() -> impl Strategy<Value = String> {
    prop_oneof![
        (0u32..40).prop_map(|k| k.to_string()),
        (0u32..20_000_000).prop_map(|k| k.to_string()),
        any::<f64>().prop_map(|x| x.to_string()),
        (-1e3f64..1e3).prop_map(|x| x.to_string()),
        (-1e3f64..1e3).prop_map(|x| x.to_string().replace('.', ",")),
        (-1e3f64..1e3).prop_map(|x| format!("\"{x}\"")),
        prop::sample::select(vec![
            "", "i", "J", "x", "\"Y\"", "Z (mm)", "k", "note", "nan", "-inf", "1e999", "1,5",
            "1.5", "\"1,5\"", "\"", "\"\"", "a\"b", "#", "-0", "+3", " 7 ", "\u{feff}", "1.2.3",
            "0x10", "1_000", "١٢",
        ])
        .prop_map(str::to_string),
        "[ -~]{0,12}",
    ]
}

fn csv_file() -> impl Strategy<Value = String> {
    let sep = prop::sample::select(vec![",", ";", "\t", " "]);
    let eol = prop::sample::select(vec!["\n", "\r\n", "\r"]);
    let header = prop_oneof![
        Just(vec!["i", "j", "x", "y", "z"]),
        Just(vec!["\"I\"", "\"J\"", "\"X\"", "\"Y\"", "\"Z\""]),
        Just(vec!["z", "note", "X (mm)", "y", "j", "i"]),
        Just(vec!["x", "y", "z", "i", "j", "k"]),
        Just(vec!["i", "j", "x", "y", "z", "x"]),
        Just(vec!["a", "b", "c"]),
    ]
    .prop_map(|h| h.into_iter().map(str::to_string).collect::<Vec<_>>());
    let rows = prop::collection::vec(prop::collection::vec(field(), 0..8), 0..40);
    (any::<bool>(), header, rows, sep, eol).prop_map(|(bom, header, rows, sep, eol)| {
        let mut text = String::from(if bom { "\u{feff}" } else { "" });
        text.push_str(&header.join(sep));
        for row in rows {
            text.push_str(eol);
            text.push_str(&row.join(sep));
        }
        text
    })
}

/// Rows of a plausible scan: distinct small indices, finite coordinates,
/// so that most files are read and the lattice bound is checked on
/// success; sometimes one far node declares a large lattice.
fn plausible_scan() -> impl Strategy<Value = String> {
    let mm = || (-99_999i32..99_999).prop_map(|k| k as f64 / 1000.0);
    (
        prop::collection::btree_map((0u32..30, 0u32..30), (mm(), mm(), mm()), 1..100),
        prop::option::of((0u32..5000, 0u32..5000)),
    )
        .prop_map(|(rows, far)| {
            let mut text = String::from("i,j,x,y,z\n");
            for ((i, j), (x, y, z)) in rows {
                text.push_str(&format!("{i},{j},{x},{y},{z}\n"));
            }
            if let Some((i, j)) = far {
                text.push_str(&format!("{i},{j},0,0,0\n"));
            }
            text
        })
}

/// A scan and the same scan written in a random dialect: separator,
/// decimal comma (not with ','), quoting, BOM, line ends, case, column
/// order, an extra column, units in the header.
fn scan_in_a_dialect() -> impl Strategy<Value = (String, String)> {
    let mm = || (-99_999i32..99_999).prop_map(|k| k as f64 / 1000.0);
    let rows = prop::collection::btree_map((0u32..10, 0u32..10), (mm(), mm(), mm()), 1..60);
    let order = prop::sample::select(vec![
        [0usize, 1, 2, 3, 4],
        [4, 3, 2, 1, 0],
        [2, 3, 4, 0, 1],
        [0, 2, 1, 3, 4],
    ]);
    let sep = prop::sample::select(vec![',', ';', '\t']);
    let eol = prop::sample::select(vec!["\n", "\r\n", "\r"]);
    (rows, order, sep, eol, any::<[bool; 6]>()).prop_map(
        |(rows, order, sep, eol, [comma, quote, bom, upper, extra, units])| {
            let comma = comma && sep != ',';
            let mut plain = String::from("i,j,x,y,z\n");
            let names = ["i", "j", "x", "y", "z"];
            let mut header: Vec<String> = order
                .iter()
                .map(|&c| {
                    let mut n = names[c].to_string();
                    if upper {
                        n = n.to_uppercase();
                    }
                    if units && c >= 2 {
                        n.push_str(" [mm]");
                    }
                    if quote {
                        n = format!("\"{n}\"");
                    }
                    n
                })
                .collect();
            if extra {
                header.insert(1, "\"probe; tip\"".into());
            }
            let mut text = String::from(if bom { "\u{feff}" } else { "" });
            text.push_str(&header.join(&sep.to_string()));
            text.push_str(eol);
            for ((i, j), (x, y, z)) in rows {
                plain.push_str(&format!("{i},{j},{x},{y},{z}\n"));
                let values = [
                    i.to_string(),
                    j.to_string(),
                    x.to_string(),
                    y.to_string(),
                    z.to_string(),
                ];
                let mut cells: Vec<String> = order
                    .iter()
                    .map(|&c| {
                        let mut v = values[c].clone();
                        if comma {
                            v = v.replace('.', ",");
                        }
                        if quote {
                            v = format!("\"{v}\"");
                        }
                        v
                    })
                    .collect();
                if extra {
                    cells.insert(1, "\"T1; \"\"A\"\"\"".into());
                }
                text.push_str(&cells.join(&sep.to_string()));
                text.push_str(eol);
            }
            (plain, text)
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: CASES, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_never_panic_the_csv_reader(
        bytes in prop::collection::vec(any::<u8>(), 0..4096),
    ) {
        csv_outcome(&String::from_utf8_lossy(&bytes))?;
    }

    #[test]
    fn generated_csv_files_are_read_or_refused_with_a_sentence(text in csv_file()) {
        prop_assume!(text.len() <= 4096);
        csv_outcome(&text)?;
    }

    #[test]
    fn every_dialect_reads_the_same_scan_as_the_plain_file((plain, text) in scan_in_a_dialect()) {
        let expected = Scan::from_csv(&plain).unwrap();
        prop_assert_eq!(Scan::from_csv(&text), Ok(expected), "{:?}", text);
    }

    #[test]
    fn memory_is_bounded_by_the_points_read(text in plausible_scan()) {
        prop_assert!(text.len() <= 4096);
        csv_outcome(&text)?;
    }

    #[test]
    fn arbitrary_files_never_panic_read_scan_file(
        bytes in prop::collection::vec(any::<u8>(), 0..2048),
        csv in csv_file(),
        as_csv in any::<bool>(),
    ) {
        let path = std::env::temp_dir().join(format!("freeformd-fuzz-{}.csv", std::process::id()));
        let content = if as_csv { csv.into_bytes() } else { bytes };
        std::fs::write(&path, &content).unwrap();
        let outcome = read_scan_file(&path);
        let _ = std::fs::remove_file(&path);
        match outcome {
            Ok((scan, read)) => {
                prop_assert_eq!(read, content);
                bounded(&scan)?;
            }
            Err(e) => prop_assert!(is_sentence(&e.to_string()), "{:?}", e.to_string()),
        }
    }

    /// The streamed reader (`process`, the folder) reads what the
    /// whole-file reader reads, refuses what it refuses with the same
    /// sentence, and hashes the same bytes.
    #[test]
    fn the_streamed_reader_agrees_with_the_whole_file_reader(
        bytes in prop::collection::vec(any::<u8>(), 0..2048),
        csv in csv_file(),
        dialect in scan_in_a_dialect(),
        pick in 0u8..3,
    ) {
        let path = std::env::temp_dir().join(format!("freeformd-fuzz-stream-{}.csv", std::process::id()));
        let content = match pick {
            0 => bytes,
            1 => csv.into_bytes(),
            _ => dialect.1.into_bytes(),
        };
        std::fs::write(&path, &content).unwrap();
        let whole = read_scan_file(&path);
        let stream = read_scan_stream(&path, &CsvOptions::default());
        let _ = std::fs::remove_file(&path);
        match (whole, stream) {
            (Ok((a, raw)), Ok((b, digest))) => {
                prop_assert_eq!(a, b);
                prop_assert_eq!(digest, FileDigest::of(&raw));
            }
            (Err(a), Err(b)) => prop_assert_eq!(a.to_string(), b.to_string()),
            (a, b) => prop_assert!(false, "whole {:?}, stream {:?}", a.map(|r| r.0), b.map(|r| r.0)),
        }
    }

    /// Any text in a coordinate field is read as exactly the number Rust
    /// reads it as (a decimal comma as a point), or refused naming the line.
    #[test]
    fn number_fields_read_exactly_or_are_refused_with_their_line(
        s in prop_oneof![
            "[-+]?[0-9]{0,6}([.,][0-9]{0,6})?([eE][-+]?[0-9]{1,3})?",
            any::<f64>().prop_map(|x| format!("{x:e}")),
            any::<f64>().prop_map(|x| format!("{x:?}")),
            prop::sample::select(vec!["nan", "NaN", "inf", "-infinity", "1e400", "-0", ".5", "5.", "+.5e-3"])
                .prop_map(str::to_string),
        ],
        semicolon in any::<bool>(),
    ) {
        let sep = if semicolon { ";" } else { "," };
        // With ',' as separator a comma is a field boundary: quote it.
        let cell = if !semicolon && s.contains(',') { format!("\"{s}\"") } else { s.clone() };
        let text = format!("i{sep}j{sep}x{sep}y{sep}z\n0{sep}0{sep}{cell}{sep}0{sep}0\n0{sep}1{sep}0{sep}1{sep}0\n1{sep}0{sep}1{sep}0{sep}0\n");
        let expected = if s.contains(',') && s.contains('.') {
            None
        } else {
            s.replacen(',', ".", 1).parse::<f64>().ok().filter(|x| x.is_finite())
        };
        match (Scan::from_csv(&text), expected) {
            (Ok(scan), Some(x)) => {
                prop_assert_eq!(scan.get(0, 0).map(|p| p[0].to_bits()), Some(x.to_bits()));
            }
            (Err(e), None) => {
                let m = e.to_string();
                prop_assert!(m.starts_with("line 2: x = "), "{}", m);
            }
            (got, want) => prop_assert!(false, "{:?} read as {:?}, expected {:?}", s, got, want),
        }
    }

    #[test]
    fn every_f64_written_by_display_reads_back_bit_for_bit(x in any::<f64>()) {
        let text = format!("i,j,x,y,z\n0,0,1,2,{x}\n0,1,0,1,0\n1,0,1,0,0\n");
        match Scan::from_csv(&text) {
            Ok(scan) => {
                prop_assert!(x.is_finite());
                prop_assert_eq!(scan.get(0, 0).map(|p| p[2].to_bits()), Some(x.to_bits()));
            }
            Err(e) => {
                prop_assert!(!x.is_finite());
                prop_assert!(e.to_string().contains("line 2: z = ") && e.to_string().contains("not finite"));
            }
        }
    }

    #[test]
    fn arbitrary_bytes_never_panic_the_cmml_splitter_and_parsers(
        bytes in prop::collection::vec(any::<u8>(), 0..2048),
    ) {
        let _ = parse_line(&bytes);
        let _ = parse_host_line(&bytes);
        let _ = unframe(&bytes);
        let mut s = LineSplitter::new();
        let mut total = 0;
        s.feed(&bytes, |c| {
            if let Chunk::Line(l) = c {
                assert!(l.len() <= MAX_LINE);
                total += l.len();
                if let Err(e) = parse_line(l) {
                    assert!(is_sentence(&e.to_string()));
                }
                let _ = parse_host_line(l);
            }
        });
        prop_assert!(total <= bytes.len());
    }

    /// Well-framed bodies (the CRC right) of every message type with
    /// arbitrary fields: parsed or refused, and what is accepted encodes to
    /// a line that parses back to the same message.
    #[test]
    fn framed_bodies_with_arbitrary_fields_parse_or_are_refused(
        kind in prop::sample::select(vec!["HELLO", "GRID", "PT", "END", "STATUS", "ACK", "NAK", "BYE", ""]),
        fields in prop::collection::vec(
            prop_oneof![
                (0u32..100).prop_map(|k| k.to_string()),
                any::<u32>().prop_map(|k| k.to_string()),
                any::<u64>().prop_map(|k| k.to_string()),
                (-1e4f64..1e4).prop_map(|x| x.to_string()),
                any::<f64>().prop_map(|x| x.to_string()),
                "[ -#%-)+-~]{0,10}",
                prop::sample::select(vec!["-", "RM", "SN", "mm", "CMM01", "1e5", "nan", "", "-0", "+1"])
                    .prop_map(str::to_string),
            ],
            0..12,
        ),
    ) {
        let mut body = kind.to_string();
        for f in &fields {
            body.push(',');
            body.push_str(f);
        }
        let line = frame(&body);
        match parse_line(line.as_bytes()) {
            Ok(m) => {
                let again = m.encode();
                if again.len() <= MAX_LINE {
                    prop_assert_eq!(parse_line(again.as_bytes()), Ok(m));
                }
            }
            Err(e) => prop_assert!(is_sentence(&e.to_string())),
        }
        let _ = parse_host_line(line.as_bytes());
    }

    #[test]
    fn arbitrary_register_windows_never_panic_the_decoder(
        regs in prop::collection::vec(any::<u16>(), 0..300),
        fix_length in any::<bool>(),
        fix_crc in any::<bool>(),
        count in prop::option::of(0u16..12),
        order in prop::sample::select(WordOrder::ALL.to_vec()),
        expected_first in prop::option::of(any::<u32>()),
    ) {
        let mut w = regs;
        if fix_length {
            w.resize(input::WINDOW_LEN as usize, 0);
        }
        if let (Some(c), true) = (count, w.len() > 2) {
            w[2] = c;
        }
        if fix_crc && w.len() > 3 {
            w[3] = window_crc(&w);
        }
        match decode_window(&w, order, expected_first) {
            Ok(records) => {
                prop_assert_eq!(w.len(), input::WINDOW_LEN as usize);
                prop_assert!(records.len() <= RECORDS_PER_WINDOW);
                for (k, r) in records.iter().enumerate() {
                    prop_assert_eq!(r.seq, records[0].seq.wrapping_add(k as u32));
                }
            }
            Err(e) => prop_assert!(is_sentence(&e.to_string())),
        }
    }

    #[test]
    fn encoded_windows_decode_to_the_same_records(
        first in any::<u32>(),
        points in prop::collection::vec((any::<u16>(), any::<u16>(), any::<[f64; 3]>()), 0..=7),
        order in prop::sample::select(WordOrder::ALL.to_vec()),
    ) {
        let records: Vec<Record> = points
            .iter()
            .enumerate()
            .map(|(k, &(i, j, xyz))| Record { seq: first.wrapping_add(k as u32), i, j, xyz })
            .collect();
        let w = encode_window(first, &records, order);
        let back = decode_window(&w, order, Some(first)).unwrap();
        prop_assert_eq!(back.len(), records.len());
        for (a, b) in back.iter().zip(&records) {
            prop_assert_eq!((a.seq, a.i, a.j), (b.seq, b.i, b.j));
            prop_assert_eq!(a.xyz.map(f64::to_bits), b.xyz.map(f64::to_bits));
        }
    }
}

/// A value for the key of `BOUNDS[which]` as TOML, and whether its range
/// takes it.
fn bound_case(which: usize, bits: u64, whole: bool) -> (String, String, bool) {
    use freeformd::config::{Range, BOUNDS};
    let b = BOUNDS[which % BOUNDS.len()];
    let table = b.tables[(bits as usize) % b.tables.len()];
    let (text, inside) = match (b.range, whole) {
        (Range::Whole { min, max }, true) => {
            let n = bits as i64;
            (n.to_string(), (min..=max).contains(&n))
        }
        (range, _) => {
            let x = f64::from_bits(bits);
            let shown = if x.is_nan() {
                "nan".to_string()
            } else if x.is_infinite() {
                if x > 0.0 { "inf" } else { "-inf" }.to_string()
            } else {
                format!("{x:?}")
            };
            let inside = match range {
                Range::Real {
                    min,
                    max,
                    above_min,
                } => (if above_min { x > min } else { x >= min }) && x <= max,
                Range::Whole { .. } => false,
            };
            (shown, inside)
        }
    };
    let key = b.key.replace(".*", ".Sq_max_mm");
    let assignment = match key.split_once('.') {
        Some((head, inner)) => format!("{head} = {{ {inner} = {text} }}"),
        None => format!("{key} = {text}"),
    };
    let header = if table == "tolerance.filter" {
        "[[tolerance.filter]]".to_string()
    } else {
        format!("[{table}]")
    };
    (
        format!("{header}\n{assignment}\n"),
        format!("{table}.{key}"),
        inside,
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: CASES, ..ProptestConfig::default() })]

    /// Any number for any bounded key: never a panic; outside its range a
    /// refusal at its line and key.
    #[test]
    fn any_number_for_any_configuration_key_is_taken_or_refused_at_its_key(
        which in 0usize..1000,
        bits in any::<u64>(),
        whole in any::<bool>(),
    ) {
        let (text, key, inside) = bound_case(which, bits, whole);
        let r = freeformd::config::Config::parse(&text, std::path::Path::new("f.toml"));
        if !inside {
            let e = r.unwrap_err();
            prop_assert_eq!(e.line, Some(2), "{}: {}", text, e);
            prop_assert_eq!(e.key.as_deref(), Some(key.as_str()), "{}: {}", text, e);
        }
    }
}
