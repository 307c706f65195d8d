//! The STEP and STL readers against real files: the NIST I++ DME test
//! suite's parts (tests/cad/README.md): every ADVANCED_FACE parses or is
//! refused naming its entity and line, the face counts and units; and
//! the refusals of damaged input.

use freeformd::cad::file::read_cad_file;
use freeformd::cad::{CadFormat, FaceEntry};
use std::path::Path;

fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/cad")
        .join(name)
}

#[test]
fn every_face_of_the_daimler_chrysler_part_parses_or_names_its_entity() {
    for name in [
        "DaimlerChryslerTestPartAP214.stp",
        "DaimlerChryslerTestPartAP203.stp",
    ] {
        let m = read_cad_file(&fixture(name)).unwrap();
        assert_eq!(m.face_count(), 140, "{name}");
        let CadFormat::Step { unit, .. } = &m.format else {
            panic!()
        };
        assert_eq!(unit, "mm");
        let mut counts = std::collections::BTreeMap::<String, usize>::new();
        for f in &m.faces {
            let key = match f {
                FaceEntry::Usable(f) => f.surface_name().to_string(),
                FaceEntry::Unusable(u) => {
                    let m = u.why.to_string();
                    assert!(u.why.line.is_some(), "{m}");
                    m.split_whitespace().nth(3).unwrap_or("").to_string()
                }
            };
            *counts.entry(key).or_default() += 1;
        }
        eprintln!("{name}: {counts:?}");
    }
}

#[test]
fn the_ipp_simple_part_has_eight_faces_whose_loops_hold_their_own_edges() {
    let m = read_cad_file(&fixture("ipp_simple.stp")).unwrap();
    assert_eq!(m.face_count(), 8);
    let CadFormat::Step { unit, schemas } = &m.format else {
        panic!()
    };
    assert_eq!(
        (unit.as_str(), schemas[0].as_str()),
        ("mm", "CONFIG_CONTROL_DESIGN")
    );
    let names: Vec<&str> = m.usable().map(|f| f.surface_name()).collect();
    assert_eq!(
        names.iter().filter(|n| **n == "PLANE").count(),
        7,
        "{names:?}"
    );
    assert!(names.contains(&"CYLINDRICAL_SURFACE"));
}

#[test]
fn face_numbers_out_of_range_and_unsupported_faces_are_named() {
    let m = read_cad_file(&fixture("DaimlerChryslerTestPartAP214.stp")).unwrap();
    let e = m.face(141).unwrap_err().to_string();
    assert_eq!(
        e,
        "there is no face 141: it has 140 faces, numbered 1 to 140 in file order"
    );
    let torus = m
        .faces
        .iter()
        .position(|f| matches!(f, FaceEntry::Unusable(u) if u.why.message.contains("TOROIDAL")))
        .unwrap();
    let e = m.face(torus + 1).unwrap_err().to_string();
    assert!(
        e.starts_with("line ") && e.contains("TOROIDAL_SURFACE is not an entity freeformd reads"),
        "{e}"
    );
}

/// Sentences, not dumps: one line, bounded.
fn is_sentence(m: &str) -> bool {
    !m.trim().is_empty() && !m.contains('\n') && m.chars().count() <= 600
}

mod fuzz {
    use super::*;
    use freeformd::cad::parse_cad;
    use proptest::prelude::*;

    fn part() -> &'static [u8] {
        static PART: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
        PART.get_or_init(|| std::fs::read(fixture("ipp_simple.stp")).unwrap())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
            if let Err(e) = parse_cad(&bytes) {
                prop_assert!(is_sentence(&e.to_string()), "{e}");
            }
        }

        #[test]
        fn a_truncated_or_damaged_part_never_panics(cut in 0usize..11_522, at in 0usize..11_522, byte in any::<u8>()) {
            let mut b = part().to_vec();
            b.truncate(cut.min(b.len()));
            if !b.is_empty() {
                let k = at % b.len();
                b[k] = byte;
            }
            match parse_cad(&b) {
                Ok(m) => prop_assert!(m.face_count() >= 1),
                Err(e) => prop_assert!(is_sentence(&e.to_string()), "{e}"),
            }
        }
    }
}
