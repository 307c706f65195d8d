//! Property tests of the CMML/1 line parser: arbitrary bytes never panic it,
//! and every encodable point round-trips exactly.

use freeformd::protocol::cmml::{parse_line, Chunk, LineSplitter, Message, MAX_LINE};
use proptest::prelude::*;

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let _ = parse_line(&bytes);
        let mut s = LineSplitter::new();
        let mut longest = 0;
        s.feed(&bytes, |c| {
            if let Chunk::Line(l) = c {
                longest = longest.max(l.len());
                let _ = parse_line(l);
            }
        });
        prop_assert!(longest <= MAX_LINE);
    }

    #[test]
    fn how_reads_split_the_stream_does_not_change_what_the_splitter_reports(
        bytes in proptest::collection::vec(
            prop_oneof![any::<u8>(), Just(b'$'), Just(b'\n'), Just(b'\r')], 0..600),
        cuts in proptest::collection::vec(0usize..600, 0..12),
    ) {
        fn chunks(parts: &[&[u8]]) -> Vec<String> {
            let mut s = LineSplitter::new();
            let mut got = Vec::new();
            for part in parts {
                s.feed(part, |c| got.push(match c {
                    Chunk::Line(l) => format!("L{l:?}"),
                    Chunk::Garbage(n) => format!("G{n}"),
                    Chunk::Overlong => "O".into(),
                    Chunk::Truncated => "T".into(),
                }));
            }
            got
        }
        let mut cuts: Vec<usize> = cuts.into_iter().map(|c| c.min(bytes.len())).collect();
        cuts.sort_unstable();
        let mut parts = Vec::new();
        let mut from = 0;
        for c in cuts {
            parts.push(&bytes[from..c]);
            from = c;
        }
        parts.push(&bytes[from..]);
        prop_assert_eq!(chunks(&parts), chunks(&[&bytes]));
    }

    #[test]
    fn points_round_trip_bit_for_bit(
        seq in 1u32.., grid in any::<u32>(), i in 0u32..100_000, j in 0u32..100_000,
        x in -1e4f64..1e4, y in -1e4f64..1e4, z in -1e4f64..1e4,
    ) {
        let m = Message::Point { seq, grid_id: grid, i, j, xyz: [x, y, z], probe_dir: None };
        let line = m.encode();
        prop_assert!(line.len() <= MAX_LINE);
        prop_assert_eq!(parse_line(line.as_bytes()).unwrap(), m);
    }

    #[test]
    fn a_flipped_byte_is_never_accepted_as_a_different_message(
        x in -1e3f64..1e3, k in 1usize..30, b in any::<u8>(),
    ) {
        let m = Message::Point { seq: 5, grid_id: 1, i: 2, j: 3, xyz: [x, 1.5, -2.0], probe_dir: None };
        let mut line = m.encode().into_bytes();
        let k = k.min(line.len() - 3);
        prop_assume!(line[k] != b);
        line[k] = b;
        // CRC-16 detects every single-byte error.
        if let Ok(parsed) = parse_line(&line) { prop_assert_eq!(parsed, m) }
    }
}
