//! Fuzzing, at bounded case counts, of the other readers of outside
//! bytes: the TOML configuration, the xyz point lines and the journal
//! reader. None panics on arbitrary input; a journal with one damaged
//! byte loses at most the one record that holds it.

use freeformd::config::Config;
use freeformd::daemon::journal::{replay, JournalWriter, Replay};
use freeformd::protocol::part::PartId;
use freeformd::sources::xyz::parse_xyz;
use proptest::prelude::*;
use std::path::{Path, PathBuf};

const CASES: u32 = 256;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("freeformd-fuzz-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The size of a journal's header record (the file before any point).
fn header_len(dir: &Path) -> usize {
    let path = dir.join("empty.journal");
    let mut w = JournalWriter::create(&path, 3, 10, 10, "FUZZ", 1, &PartId::device()).unwrap();
    w.sync().unwrap();
    drop(w);
    std::fs::metadata(&path).unwrap().len() as usize
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(CASES))]

    #[test]
    fn any_text_as_a_config_is_parsed_or_refused_with_a_located_sentence(text in "\\PC{0,300}") {
        if let Err(e) = Config::parse(&text, Path::new("fuzz.toml")) {
            let s = e.to_string();
            prop_assert!(s.starts_with("fuzz.toml"), "{s}");
            prop_assert!(!e.message.trim().is_empty());
        }
    }

    #[test]
    fn config_shaped_text_never_panics(
        table in prop::sample::select(vec!["fit", "filter", "instrument", "scan", "state", "plc", "mqtt", "qif", "tolerance", "log"]),
        key in "[a-z_]{1,16}",
        value in prop::sample::select(vec!["1", "-1", "1e308", "nan", "inf", "\"\"", "\"x\"", "[]", "[0.8, 0.8]", "true", "{}", "\"\\u0000\""]),
    ) {
        let text = format!("[{table}]\n{key} = {value}\n");
        let _ = Config::parse(&text, Path::new("fuzz.toml"));
    }

    #[test]
    fn any_xyz_line_gives_a_finite_point_or_none(line in "\\PC{0,120}", sep in prop::option::of(prop::sample::select(vec![',', ';', ' ', '\t']))) {
        if let Some(p) = parse_xyz(&line, sep) {
            prop_assert!(p.iter().all(|x| x.is_finite()), "{line:?} -> {p:?}");
        }
    }

    #[test]
    fn number_shaped_xyz_lines_never_panic(a in any::<f64>(), b in any::<f64>(), c in any::<f64>(), sep in prop::sample::select(vec![",", ";", " ", "\t", ", "])) {
        let line = format!("{a}{sep}{b}{sep}{c}");
        match parse_xyz(&line, None) {
            Some(p) => prop_assert_eq!(p, [a, b, c]),
            None => prop_assert!(![a, b, c].iter().all(|x| x.is_finite()), "{line:?} refused"),
        }
    }

    #[test]
    fn arbitrary_bytes_as_a_journal_are_replayed_or_quarantined(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        let dir = tmp("journal-bytes");
        let path = dir.join("grid-7.journal");
        std::fs::write(&path, &bytes).unwrap();
        let r = replay(&path);
        prop_assert!(r.is_ok(), "{r:?}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_journal_with_one_damaged_byte_loses_at_most_one_point(
        n in 1usize..60,
        flip in any::<prop::sample::Index>(),
        byte in 1u8..=255,
    ) {
        let dir = tmp("journal-flip");
        let path = dir.join("grid-3.journal");
        let mut w = JournalWriter::create(&path, 3, 10, 10, "FUZZ", 1, &PartId::device()).unwrap();
        for k in 0..n {
            let (i, j) = ((k / 10) as u32, (k % 10) as u32);
            w.point(k as u64 + 1, i, j, [i as f64, j as f64, 0.5]);
        }
        w.sync().unwrap();
        drop(w);
        let mut bytes = std::fs::read(&path).unwrap();
        let at = flip.index(bytes.len());
        bytes[at] ^= byte;
        std::fs::write(&path, &bytes).unwrap();
        match replay(&path).unwrap() {
            Replay::Grid { record, .. } => {
                // Points come back in order; a damaged one may be missing,
                // never invented or changed.
                for &(token, i, j, xyz) in &record.points {
                    let k = token as usize - 1;
                    prop_assert!(k < n);
                    prop_assert_eq!((i, j), ((k / 10) as u32, (k % 10) as u32));
                    prop_assert_eq!(xyz, [i as f64, j as f64, 0.5]);
                }
                // One flipped byte damages at most one record.
                prop_assert!(record.points.len() + 1 >= n, "{} of {n} points back", record.points.len());
            }
            // Only a damaged header quarantines the file.
            Replay::Quarantined { .. } => {
                prop_assert!(at < header_len(&dir), "quarantined for damage at byte {at}")
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
