//! The QIF 3.0 results reader (`scan::scan_from_qif`, `freeformd process
//! FILE.qif`), against three kinds of document:
//!
//! - the document freeformd itself writes (`process` with `[qif]`, which
//!   validates against the official XSDs): it reads back into the very scan
//!   it came from, bit for bit, with no `--lattice` (freeformd writes the
//!   shortest round-trip digits and records the lattice in the point set's
//!   `Attributes`), and `process` of it gives the CSV's result exactly; the
//!   daemon's pinned document (`tests/golden/daemon`) holds its scan.csv;
//! - the QIF community's sample (`shared/qif3/sample-results.qif`, a
//!   CheckMate widget report): six point-feature measurements and no
//!   lattice, refused without one and read as those six points with one;
//! - documents made here, in inches, as a `MeasuredPointSet` and as one
//!   `PointFeatureMeasurement` per node in serpentine order, each validated
//!   with xmllint against the XSDs first: every node is within 1e-15
//!   relative of the mm value (the inch digits are the mm values / 25.4
//!   rounded to the shortest round-trip double, read back × 25.4: an ulp or
//!   two per coordinate), and `process --lattice` of them gives the CSV's
//!   (mm) result within 1e-6 relative (those ulps of 2 mm coordinates are
//!   ~1e-12 of the 1e-4 mm residuals; the fit's conditioning and Ssk's
//!   division by Sq³ amplify them to ~1e-8 relative, measured).
//!
//! Bad documents (garbage, truncated XML, a count mismatch, too many
//! points, not QIF, no unit) are refused with a one-line sentence, exit 1
//! and no output directory; mutated documents never panic the reader, and
//! the depth the reader counts before parsing is the parser's own (random
//! trees of elements, comments, CDATA and quoted `>`), so a document
//! nested deeper than `MAX_XML_DEPTH` is refused before the parser could
//! recurse into it.

mod common;

use common::{bin, csv_rows, process_in, textured_points, validate_qif};
use freeformd::protocol::cmml::ScanOrder;
use freeformd::scan::{check_depth, scan_from_qif, PointSource, QifReadError, Scan, MAX_XML_DEPTH};
use proptest::prelude::*;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The lattice of `common::textured_points`.
const NU: usize = 24;
const NV: usize = 20;

const CONFIG: &str = "[fit]\ncontrol_points = [7, 7]\n[filter]\ncutoffs_mm = [0.5, 1.0]\n[plots]\nenabled = false\n[qif]\n[tolerance]\nfit_rms_max_mm = 0.1\n";

/// `freeformd process FILE --out DIR --config CONFIG ARGS`.
fn process(file: &Path, out: &Path, config: &Path, args: &[&str]) -> std::process::Output {
    Command::new(bin())
        .arg("process")
        .arg(file)
        .arg("--out")
        .arg(out)
        .arg("--config")
        .arg(config)
        .args(args)
        .output()
        .unwrap()
}

fn result_json(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap()).unwrap()
}

/// Two results agree: every number within `rel` (relative, or 1e-15
/// absolute), every other value equal; `input` and `timings_ms` (which
/// differ by nature) left out.
fn assert_same_result(a: &serde_json::Value, b: &serde_json::Value, rel: f64) {
    fn walk(a: &serde_json::Value, b: &serde_json::Value, at: &str, rel: f64) {
        use serde_json::Value as V;
        match (a, b) {
            (V::Object(x), V::Object(y)) => {
                let keys: Vec<_> = x
                    .keys()
                    .filter(|k| *k != "input" && *k != "timings_ms")
                    .collect();
                assert_eq!(
                    keys.len(),
                    y.keys()
                        .filter(|k| *k != "input" && *k != "timings_ms")
                        .count(),
                    "{at}"
                );
                for k in keys {
                    walk(&x[k], &y[k], &format!("{at}.{k}"), rel);
                }
            }
            (V::Array(x), V::Array(y)) => {
                assert_eq!(x.len(), y.len(), "{at}");
                for (k, (p, q)) in x.iter().zip(y).enumerate() {
                    walk(p, q, &format!("{at}[{k}]"), rel);
                }
            }
            (V::Number(p), V::Number(q)) => {
                let (p, q) = (p.as_f64().unwrap(), q.as_f64().unwrap());
                assert!(
                    (p - q).abs()
                        <= rel * p.abs().max(q.abs()) + if rel > 0.0 { 1e-15 } else { 0.0 },
                    "{at}: {p} vs {q}"
                );
            }
            _ => assert_eq!(a, b, "{at}"),
        }
    }
    walk(a, b, "", rel);
}

/// A fresh directory for one test.
fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("freeformd-qifr-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn freeformds_own_document_reads_back_into_the_same_scan_and_result() {
    let holes = [(0, 0), (5, 7), (5, 8), (23, 19)];
    let rows = csv_rows(&textured_points(&holes));
    let (d, from_csv) = process_in("qifr-own", &rows, CONFIG);
    let qif_path = d.join("out").join("result.qif");
    validate_qif(&qif_path);
    let text = std::fs::read_to_string(&qif_path).unwrap();
    let want = Scan::from_csv(&rows).unwrap();
    // Bit for bit (PartialEq on f64; -0.0 does not occur), holes included,
    // and no lattice needed.
    let back = scan_from_qif(&text, None, ScanOrder::Serpentine).unwrap();
    assert_eq!(back, want);
    assert_eq!(back.get(0, 0), None);
    assert_eq!(back.measured(), NU * NV - holes.len());
    // The lattice given agrees, or is refused as a contradiction.
    assert_eq!(
        scan_from_qif(&text, Some([NU, NV]), ScanOrder::Raster).as_ref(),
        Ok(&want)
    );
    let e = scan_from_qif(&text, Some([NV, NU]), ScanOrder::Raster).unwrap_err();
    assert!(e.to_string().contains("20 x 24, is not the 24 x 20"), "{e}");
    // process of the QIF gives exactly the CSV's result.
    let out = d.join("from-qif");
    let o = process(&qif_path, &out, &d.join("c.toml"), &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_same_result(&from_csv, &result_json(&out), 0.0);
    assert_eq!(
        std::fs::read_to_string(out.join("points.csv")).unwrap(),
        std::fs::read_to_string(d.join("out").join("points.csv")).unwrap()
    );
    // Its own QIF (written from a QIF) holds the same points again.
    let again = std::fs::read_to_string(out.join("result.qif")).unwrap();
    assert_eq!(
        scan_from_qif(&again, None, ScanOrder::Raster).unwrap(),
        want
    );
}

#[test]
fn the_daemons_pinned_document_holds_the_daemons_scan() {
    let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/daemon");
    // The pinned file has its time stamps masked as `<TIME>`.
    let qif = std::fs::read_to_string(golden.join("result.qif"))
        .unwrap()
        .replace("<TIME>", "2026-12-17T22:00:00.000Z");
    let scan = Scan::from_csv(&std::fs::read_to_string(golden.join("scan.csv")).unwrap()).unwrap();
    assert_eq!(scan_from_qif(&qif, None, ScanOrder::Raster).unwrap(), scan);
}

#[test]
fn the_community_sample_holds_six_point_features_and_no_lattice() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/qif3/sample-results.qif");
    let text = std::fs::read_to_string(&path).unwrap();
    let e = scan_from_qif(&text, None, ScanOrder::Raster).unwrap_err();
    assert_eq!(
        e,
        QifReadError::NoLattice {
            points: 6,
            source: PointSource::PointFeatures
        }
    );
    assert!(
        e.to_string()
            .contains("holds 6 points (PointFeatureMeasurement)"),
        "{e}"
    );
    // With a lattice: the six Locations, in document order, in mm.
    let s = scan_from_qif(&text, Some([2, 3]), ScanOrder::Raster).unwrap();
    assert_eq!(s.get(0, 0), Some([-5.584, 27.902, -104.726]));
    assert_eq!(s.get(1, 2), Some([-10.052, 1.057, -49.786]));
    let e = scan_from_qif(&text, Some([2, 2]), ScanOrder::Raster).unwrap_err();
    assert!(
        e.to_string()
            .contains("holds 6 points but the 2 x 2 lattice has 4"),
        "{e}"
    );
    // process says the same and writes nothing.
    let d = dir("sample");
    std::fs::write(d.join("c.toml"), CONFIG).unwrap();
    let o = process(&path, &d.join("out"), &d.join("c.toml"), &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--lattice NU,NV"));
    assert!(!d.join("out").exists());
}

/// A QIF document in inches holding `measured`, valid against the XSDs:
/// one `MeasuredPointSet` or one `PointFeatureMeasurement` per point.
fn inch_document(points: &[[f64; 3]], as_features: bool) -> String {
    let inch = |p: &[f64; 3]| format!("{} {} {}", p[0] / 25.4, p[1] / 25.4, p[2] / 25.4);
    let mut x = String::from(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<QIFDocument xmlns=\"http://qifstandards.org/xsd/qif3\" versionQIF=\"3.0.0\" idMax=\"IDMAX\">\n  <QPId>7b31d53b-b557-4f5d-8a95-660b0df83c56</QPId>\n  <FileUnits>\n    <PrimaryUnits>\n      <LinearUnit>\n        <SIUnitName>meter</SIUnitName>\n        <UnitName>inch</UnitName>\n        <UnitConversion>\n          <Factor>0.0254</Factor>\n        </UnitConversion>\n      </LinearUnit>\n    </PrimaryUnits>\n  </FileUnits>\n",
    );
    let n = points.len();
    let mut id = 0;
    if as_features {
        x.push_str("  <Features>\n    <FeatureDefinitions n=\"1\">\n      <PointFeatureDefinition id=\"1\"/>\n    </FeatureDefinitions>\n");
        x.push_str(&format!("    <FeatureNominals n=\"{n}\">\n"));
        for (k, p) in points.iter().enumerate() {
            x.push_str(&format!("      <PointFeatureNominal id=\"{}\">\n        <FeatureDefinitionId>1</FeatureDefinitionId>\n        <Location>{}</Location>\n      </PointFeatureNominal>\n", 2 + k, inch(&[p[0], p[1], 0.0])));
        }
        x.push_str(&format!(
            "    </FeatureNominals>\n    <FeatureItems n=\"{n}\">\n"
        ));
        for k in 0..n {
            x.push_str(&format!("      <PointFeatureItem id=\"{}\">\n        <FeatureNominalId>{}</FeatureNominalId>\n        <FeatureName>P{k}</FeatureName>\n        <DeterminationMode><Checked><CheckDetails><Measured/></CheckDetails></Checked></DeterminationMode>\n      </PointFeatureItem>\n", 2 + n + k, 2 + k));
        }
        x.push_str("    </FeatureItems>\n  </Features>\n");
        id = 1 + 2 * n;
    }
    id += 1;
    x.push_str(&format!("  <Results>\n    <MeasurementResultsSet n=\"1\">\n      <MeasurementResults id=\"{id}\">\n"));
    if as_features {
        x.push_str(&format!("        <MeasuredFeatures n=\"{n}\">\n"));
        for (k, p) in points.iter().enumerate() {
            id += 1;
            x.push_str(&format!("          <PointFeatureMeasurement id=\"{id}\">\n            <FeatureItemId>{}</FeatureItemId>\n            <Location>{}</Location>\n          </PointFeatureMeasurement>\n", 2 + n + k, inch(p)));
        }
        x.push_str("        </MeasuredFeatures>\n");
    } else {
        id += 1;
        x.push_str(&format!("        <MeasuredPointSets n=\"1\">\n          <MeasuredPointSet id=\"{id}\" count=\"{n}\">\n            <Points>"));
        for p in points {
            x.push_str("\n              ");
            x.push_str(&inch(p));
        }
        x.push_str("\n            </Points>\n            <Compensated>true</Compensated>\n          </MeasuredPointSet>\n        </MeasuredPointSets>\n");
    }
    x.push_str("        <InspectionStatus>\n          <InspectionStatusEnum>PASS</InspectionStatusEnum>\n        </InspectionStatus>\n      </MeasurementResults>\n    </MeasurementResultsSet>\n  </Results>\n</QIFDocument>\n");
    x.replace("IDMAX", &id.to_string())
}

/// The lattice's points in serpentine order (odd rows backwards).
fn serpentine(all: &[(usize, usize, [f64; 3])]) -> Vec<[f64; 3]> {
    (0..NU * NV)
        .map(|k| {
            let (i, j) = ScanOrder::Serpentine.node(k, NV);
            all[i * NV + j].2
        })
        .collect()
}

#[test]
fn inch_documents_of_point_sets_and_point_features_give_the_csv_result() {
    let all = textured_points(&[]);
    let (d, from_csv) = process_in("qifr-inch", &csv_rows(&all), CONFIG);
    let raster: Vec<[f64; 3]> = all.iter().map(|p| p.2).collect();
    for (name, doc, order) in [
        ("set.qif", inch_document(&raster, false), "raster"),
        (
            "features.qif",
            inch_document(&serpentine(&all), true),
            "serpentine",
        ),
    ] {
        let path = d.join(name);
        std::fs::write(&path, &doc).unwrap();
        validate_qif(&path);
        let order_enum = if order == "raster" {
            ScanOrder::Raster
        } else {
            ScanOrder::Serpentine
        };
        let scan = scan_from_qif(&doc, Some([NU, NV]), order_enum).unwrap();
        for (i, j, p) in &all {
            let q = scan.get(*i, *j).unwrap();
            for c in 0..3 {
                assert!(
                    (p[c] - q[c]).abs() <= 1e-15 * p[c].abs().max(1.0),
                    "{name} ({i},{j}): {p:?} vs {q:?}"
                );
            }
        }
        let out = d.join(format!("out-{name}"));
        let o = process(
            &path,
            &out,
            &d.join("c.toml"),
            &["--lattice", "24,20", "--order", order],
        );
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert_same_result(&from_csv, &result_json(&out), 1e-6);
        // Without the lattice: refused, naming where the points were.
        let o = process(&path, &d.join("none"), &d.join("c.toml"), &[]);
        assert_eq!(o.status.code(), Some(1), "{name}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("holds 480 points"), "{err}");
    }
}

#[test]
fn bad_documents_are_refused_with_a_sentence_and_no_output() {
    let raster: Vec<[f64; 3]> = textured_points(&[]).iter().map(|p| p.2).take(4).collect();
    let good = inch_document(&raster, false);
    let d = dir("bad");
    std::fs::write(d.join("c.toml"), CONFIG).unwrap();
    let cases: Vec<(&str, String, &str)> = vec![
        ("garbage.qif", "this is not XML at all\n".into(), "not well-formed XML"),
        ("truncated.qif", good[..good.len() / 2].into(), "not well-formed XML"),
        ("count.qif", good.replace("count=\"4\"", "count=\"5\""), "count=\"5\" points but its Points hold 12 numbers, not 15"),
        ("many.qif", good.replace("count=\"4\"", "count=\"16777217\""), "more than the 16777216 a scan may have"),
        ("svg.xml", "<?xml version=\"1.0\"?><svg xmlns=\"http://www.w3.org/2000/svg\"/>".into(), "root element is svg"),
        ("nounit.qif", good.replace("<UnitName>inch</UnitName>", "<UnitName>league</UnitName>").replace("<UnitConversion>\n          <Factor>0.0254</Factor>\n        </UnitConversion>\n", ""), "\"league\" has no UnitConversion"),
        ("number.qif", good.replacen("<Points>\n              ", "<Points>\n              1.2.3 ", 1), "\"1.2.3\" is not a number"),
        ("entity.qif", "<?xml version=\"1.0\"?><!DOCTYPE q [<!ENTITY a \"aaaa\">]><QIFDocument/>".into(), "not well-formed XML"),
    ];
    for (name, text, want) in cases {
        let path = d.join(name);
        std::fs::write(&path, &text).unwrap();
        let out = d.join(format!("out-{name}"));
        let o = process(&path, &out, &d.join("c.toml"), &["--lattice", "2,2"]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{name}: {err}");
        assert_eq!(err.lines().count(), 1, "{name}: {err}");
        assert!(
            err.starts_with(&format!("freeformd: {}: ", path.display())),
            "{err}"
        );
        assert!(err.contains(want), "{name}: {err}");
        assert!(!out.exists(), "{name} left output");
    }
}

/// An error message fit for stderr: one line, not empty, bounded.
fn is_sentence(message: &str) -> bool {
    !message.trim().is_empty() && !message.contains('\n') && message.chars().count() <= 600
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn mutated_documents_never_panic_the_reader(
        cut in 0usize..4000,
        flips in prop::collection::vec((0usize..4000, any::<u8>()), 0..6),
        lattice in prop::option::of((1usize..5, 1usize..5)),
    ) {
        let raster: Vec<[f64; 3]> = textured_points(&[]).iter().map(|p| p.2).take(4).collect();
        let mut bytes = inch_document(&raster, cut % 2 == 0).into_bytes();
        for (at, b) in flips {
            let k = at % bytes.len();
            bytes[k] = b;
        }
        bytes.truncate(cut.max(1).min(bytes.len()));
        let text = String::from_utf8_lossy(&bytes);
        match scan_from_qif(&text, lattice.map(|(a, b)| [a, b]), ScanOrder::Serpentine) {
            Ok(scan) => {
                prop_assert_eq!(scan.nodes.len(), scan.nu * scan.nv);
                prop_assert!(scan.iter_measured().all(|(_, _, p)| p.iter().all(|c| c.is_finite())));
            }
            Err(e) => prop_assert!(is_sentence(&e.to_string()), "{:?}", e.to_string()),
        }
    }
}

/// A piece of a generated XML tree.
#[derive(Clone, Debug)]
enum Piece {
    /// `n` start tags, some with attributes holding `>` and `/>`.
    Open(usize),
    /// `n` end tags (of what is open).
    Close(usize),
    /// Markup that holds tags but opens no element.
    Text(&'static str),
}

fn piece() -> impl Strategy<Value = Piece> {
    prop_oneof![
        (1usize..200).prop_map(Piece::Open),
        (1usize..200).prop_map(Piece::Close),
        prop::sample::select(vec![
            "<e/>",
            "<e a='/>' b=\"x>y\"/>",
            "<!-- <e> <e> -->",
            "<![CDATA[<e><e>]]>",
            "<?pi <e> ?>",
            "text &amp; more",
        ])
        .prop_map(Piece::Text),
    ]
}

/// A well-formed document of `pieces` in a QIF root, and its depth (the
/// root is level 1).
fn tree(pieces: &[Piece]) -> (String, usize) {
    let mut text = String::from(
        "<?xml version=\"1.0\"?><QIFDocument xmlns=\"http://qifstandards.org/xsd/qif3\">",
    );
    let (mut open, mut deepest) = (0usize, 0usize);
    for p in pieces {
        match *p {
            Piece::Open(n) => {
                for k in 0..n {
                    text.push_str(if k % 3 == 0 { "<e q=\"a>b\">" } else { "<e>" });
                }
                open += n;
                deepest = deepest.max(open);
            }
            Piece::Close(n) => {
                let n = n.min(open);
                text.push_str(&"</e>".repeat(n));
                open -= n;
            }
            Piece::Text(t) => {
                text.push_str(t);
                if t.starts_with("<e") {
                    deepest = deepest.max(open + 1);
                }
            }
        }
    }
    text.push_str(&"</e>".repeat(open));
    text.push_str("</QIFDocument>");
    (text, deepest + 1)
}

/// The deepest element of a parsed document (the root is level 1).
fn parsed_depth(text: &str) -> usize {
    let doc = roxmltree::Document::parse(text).unwrap();
    doc.descendants()
        .filter(|n| n.is_element())
        .map(|n| n.ancestors().filter(|a| a.is_element()).count())
        .max()
        .unwrap_or(0)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn the_depth_counted_before_parsing_is_the_parsers_and_bounds_it(
        pieces in prop::collection::vec(piece(), 0..12),
    ) {
        let (text, depth) = tree(&pieces);
        match check_depth(&text) {
            Ok(()) => {
                prop_assert!(depth <= MAX_XML_DEPTH, "depth {depth} passed");
                prop_assert_eq!(parsed_depth(&text), depth);
            }
            Err(QifReadError::TooDeep { line }) => {
                prop_assert!(depth > MAX_XML_DEPTH, "depth {depth} refused");
                prop_assert_eq!(line, 1);
            }
            Err(e) => prop_assert!(false, "{e}"),
        }
        // The reader itself: refused with a sentence, on a small stack.
        let outcome = std::thread::Builder::new()
            .stack_size(256 << 10)
            .spawn(move || scan_from_qif(&text, Some([1, 1]), ScanOrder::Raster))
            .unwrap()
            .join()
            .unwrap();
        let e = outcome.unwrap_err();
        prop_assert!(is_sentence(&e.to_string()), "{:?}", e.to_string());
    }
}
