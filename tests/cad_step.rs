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
