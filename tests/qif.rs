//! The QIF 3.0 Results document `freeformd process` writes with `[qif]`.
//!
//! Every document this file produces is validated with `xmllint --schema`
//! against the official QIF 3.0.0 XSDs in `shared/qif3/` (element order,
//! types, keys and keyrefs): with and without `[tolerance]`, a lattice with
//! holes, a NOT_EVALUATED verdict, several cut-offs with limits on every
//! parameter. The daemon's documents are validated where the tests read a
//! result (`common::Env::result`, `tests/golden.rs`). Beyond the schema,
//! the structure rules the schema cannot state are checked (`n` equal to the
//! number of children, `count` to the points, references of the right kind,
//! ids up to `idMax`), and the content against result.json.

mod common;

use common::{textured_rows, validate_qif, xmllint_qif};
use std::collections::HashMap;
use std::path::PathBuf;

const NS: &str = "http://qifstandards.org/xsd/qif3";

/// `freeformd process` of `rows` with `config`; the QIF document must
/// validate. Returns the directory, result.json and the document.
fn run_process(name: &str, config: &str, rows: &str) -> (PathBuf, serde_json::Value, String) {
    let (dir, r) = common::process_in(&format!("qif-{name}"), rows, config);
    let out = dir.join("out");
    validate_qif(&out.join("result.qif"));
    let qif = std::fs::read_to_string(out.join("result.qif")).unwrap();
    (dir, r, qif)
}

const CONFIG: &str = "[fit]\ncontrol_points = [7, 7]\n[filter]\ncutoffs_mm = [0.5, 1.0]\n[plots]\nenabled = false\n[qif]\n[tolerance]\nfit_rms_max_mm = 0.1\nform_max_abs_mm = 1e-6\n[[tolerance.filter]]\ncutoff_mm = 0.5\nroughness.Sq_max_mm = 0.01\nroughness.Sa_max_mm = 1e-7\n";

fn text<'a>(n: roxmltree::Node<'a, 'a>, child: &str) -> Option<&'a str> {
    n.children()
        .find(|c| c.has_tag_name((NS, child)))
        .and_then(|c| c.text())
}

/// Characteristic name → (element family, value, status), from the items
/// and measurements of any characteristic type.
fn measured(doc: &roxmltree::Document) -> HashMap<String, (String, f64, String)> {
    let mut names = HashMap::new();
    for n in doc.descendants().filter(|n| {
        n.is_element()
            && n.tag_name().namespace() == Some(NS)
            && n.tag_name().name().ends_with("CharacteristicItem")
    }) {
        names.insert(
            n.attribute("id").unwrap().to_string(),
            text(n, "Name").unwrap().to_string(),
        );
    }
    let mut out = HashMap::new();
    for m in doc
        .descendants()
        .filter(|n| n.is_element() && n.tag_name().name().ends_with("CharacteristicMeasurement"))
    {
        let family = m
            .tag_name()
            .name()
            .strip_suffix("Measurement")
            .unwrap()
            .to_string();
        let item = text(m, "CharacteristicItemId").unwrap();
        let status = m
            .descendants()
            .find(|c| c.has_tag_name((NS, "CharacteristicStatusEnum")))
            .and_then(|c| c.text())
            .unwrap();
        let value = text(m, "Value")
            .or_else(|| text(m, "RoughnessAverageValue"))
            .unwrap();
        out.insert(
            names[item].clone(),
            (family, value.parse().unwrap(), status.to_string()),
        );
    }
    out
}

#[test]
fn qif_document_follows_the_structure_rules_and_the_result() {
    let (dir, r, qif) = run_process("rules", CONFIG, &textured_rows(&[]));
    let doc = roxmltree::Document::parse(&qif).expect("well-formed XML");
    let root = doc.root_element();
    assert!(root.has_tag_name((NS, "QIFDocument")));
    assert_eq!(root.attribute("versionQIF"), Some("3.0.0"));

    // Ids: unique, positive, none above idMax (which is the largest).
    let mut ids: HashMap<u32, roxmltree::Node> = HashMap::new();
    for n in doc.descendants().filter(|n| n.is_element()) {
        if let Some(id) = n.attribute("id") {
            let id: u32 = id.parse().expect("ids are unsigned integers");
            assert!(id > 0);
            assert!(ids.insert(id, n).is_none(), "id {id} used twice");
        }
    }
    let id_max: u32 = root.attribute("idMax").unwrap().parse().unwrap();
    assert_eq!(ids.keys().max().copied(), Some(id_max));

    // Every list's n equals its element children.
    let mut lists = 0;
    for n in doc.descendants().filter(|n| n.is_element()) {
        if let Some(count) = n.attribute("n") {
            let children = n.children().filter(|c| c.is_element()).count();
            assert_eq!(
                count.parse::<usize>().unwrap(),
                children,
                "{}",
                n.tag_name().name()
            );
            lists += 1;
        }
    }
    assert!(lists >= 10);

    // References name an existing element of the kind the name says:
    // FeatureDefinitionId → *FeatureDefinition, CharacteristicItemId →
    // *CharacteristicItem, ...; `<Id>` inside FeatureItemIds → *FeatureItem.
    let mut refs = 0;
    for n in doc.descendants().filter(|n| n.is_element()) {
        let name = n.tag_name().name();
        let kind = if name == "Id" {
            let parent = n.parent_element().unwrap().tag_name().name();
            match parent {
                "AnalysisSoftware" => "Software".to_string(),
                _ => parent.strip_suffix("Ids").unwrap().to_string(),
            }
        } else if name.ends_with("PointSetId") {
            // Whole/Range/SinglePointSetId name a point set.
            "PointSet".to_string()
        } else if name == "FormalStandardId" {
            "Standard".to_string()
        } else if name.ends_with("Id") && !name.ends_with("QPId") {
            name.strip_suffix("Id").unwrap().to_string()
        } else {
            continue;
        };
        let id: u32 = n.text().unwrap().trim().parse().unwrap();
        let target = ids
            .get(&id)
            .unwrap_or_else(|| panic!("{name} {id} dangles"));
        assert!(
            target.tag_name().name().ends_with(&kind),
            "{name} {id} points at a {}",
            target.tag_name().name()
        );
        refs += 1;
    }
    assert!(refs > 20);

    // QPIds are UUIDs.
    for n in doc
        .descendants()
        .filter(|n| n.tag_name().name().ends_with("QPId"))
    {
        let t = n.text().unwrap();
        assert_eq!(t.len(), 36);
        assert_eq!(t.matches('-').count(), 4);
    }

    // The measured point set is the scan's points, with unit normals and
    // the result's deviations; `count` is the number of points.
    let set = doc
        .descendants()
        .find(|n| n.has_tag_name((NS, "MeasuredPointSet")))
        .unwrap();
    let n_points = r["points"].as_u64().unwrap() as usize;
    assert_eq!(set.attribute("count"), Some(n_points.to_string().as_str()));
    let numbers = |tag: &str| -> Vec<f64> {
        let e = set.children().find(|c| c.has_tag_name((NS, tag))).unwrap();
        e.text()
            .unwrap()
            .split_whitespace()
            .map(|v| v.parse().unwrap())
            .collect()
    };
    let (pts, normals, devs) = (numbers("Points"), numbers("Normals"), numbers("Deviations"));
    assert_eq!(
        (pts.len(), normals.len(), devs.len()),
        (3 * n_points, 3 * n_points, n_points)
    );
    let scan = std::fs::read_to_string(dir.join("scan.csv")).unwrap();
    let first: Vec<f64> = scan
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .skip(2)
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(pts[..3], first[..]);
    for nrm in normals.chunks(3) {
        let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
        assert!((len - 1.0).abs() < 1e-12, "normal length {len}");
    }
    let max_dev = devs.iter().map(|d| d.abs()).fold(0.0, f64::max);
    assert_eq!(max_dev, r["fit"]["max_abs"].as_f64().unwrap());
    // A full 24 x 20 lattice: two triangles per quad, indices 1-based, each
    // facet's right-hand normal along the surface normal of its first point.
    let facets: Vec<usize> = text(set, "PointIndices")
        .unwrap()
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(facets.len(), 3 * 2 * 23 * 19);
    assert_eq!(text(set, "NumberOfFacets"), Some("874"));
    assert!(facets.iter().all(|&k| (1..=n_points).contains(&k)));
    for t in facets.chunks(3) {
        let p = |k: usize| [pts[3 * k - 3], pts[3 * k - 2], pts[3 * k - 1]];
        let (a, b, c) = (p(t[0]), p(t[1]), p(t[2]));
        let (u, v) = (
            [b[0] - a[0], b[1] - a[1], b[2] - a[2]],
            [c[0] - a[0], c[1] - a[1], c[2] - a[2]],
        );
        let cross = [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ];
        let k = 3 * (t[0] - 1);
        let dot = cross[0] * normals[k] + cross[1] * normals[k + 1] + cross[2] * normals[k + 2];
        assert!(dot > 0.0, "facet {t:?} is wound against the surface normal");
    }

    // Characteristics: name → (family, value, status), against result.json.
    let measured = measured(&doc);
    // 2 form numbers + 2 cut-offs × 2 components × Sa/Sq/Sz.
    assert_eq!(measured.len(), 2 + 2 * 2 * 3);
    let rms = r["fit"]["rms"].as_f64().unwrap();
    let udl = "UserDefinedLinearCharacteristic".to_string();
    assert_eq!(
        measured["fit RMS of the normal residuals"],
        (udl.clone(), rms, "PASS".into())
    );
    assert_eq!(
        measured["form max |residual| from the fitted B-spline surface"].2, "FAIL",
        "1e-6 mm is violated"
    );
    let sq = r["filters"][0]["roughness"]["Sq"].as_f64().unwrap();
    assert_eq!(
        measured["Sq roughness λc 0.5 mm"],
        (udl.clone(), sq, "PASS".into())
    );
    // Sa of the roughness with a limit: QIF's own surface texture
    // characteristic, with the limit as its roughness average and the
    // cut-off in the nominal.
    let sa = r["filters"][0]["roughness"]["Sa"].as_f64().unwrap();
    assert_eq!(
        measured["Sa roughness λc 0.5 mm"],
        ("SurfaceTextureCharacteristic".into(), sa, "FAIL".into())
    );
    let st = doc
        .descendants()
        .find(|n| n.has_tag_name((NS, "SurfaceTextureCharacteristicNominal")))
        .unwrap();
    assert_eq!(text(st, "Cutoff"), Some("0.5"));
    assert_eq!(text(st, "OtherSurfaceParameter"), Some("Sa"));
    let std_def = doc
        .descendants()
        .find(|n| n.has_tag_name((NS, "SurfaceTextureCharacteristicDefinition")))
        .unwrap();
    assert_eq!(text(std_def, "RoughnessAverage"), Some("0.0000001"));
    // Without a limit: user defined, measured, not judged.
    let wsa = r["filters"][1]["waviness"]["Sa"].as_f64().unwrap();
    assert_eq!(
        measured["Sa waviness λc 1 mm"],
        (udl, wsa, "INDETERMINATE".into())
    );
    let overall = doc
        .descendants()
        .find(|n| n.has_tag_name((NS, "InspectionStatusEnum")))
        .and_then(|n| n.text());
    assert_eq!(overall, Some("FAIL"));
    assert_eq!(r["verdict"]["status"], "FAIL");
    let analysis = doc
        .descendants()
        .find(|n| n.has_tag_name((NS, "Software")))
        .unwrap();
    assert_eq!(text(analysis, "Version"), Some(env!("CARGO_PKG_VERSION")));
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn every_kind_of_result_gives_a_document_that_validates() {
    let base = "[fit]\ncontrol_points = [7, 7]\n[plots]\nenabled = false\n[qif]\n";
    // No [tolerance]: NOT_EVALUATED, said as NOT_CALCULATED with the reason.
    let (d1, r, qif) = run_process(
        "no-tolerance",
        &format!("{base}[filter]\ncutoffs_mm = [0.5]\n"),
        &textured_rows(&[]),
    );
    assert_eq!(r["verdict"]["status"], "NOT_EVALUATED");
    assert!(qif.contains("<InspectionStatusEnum>NOT_CALCULATED</InspectionStatusEnum>"));
    assert!(qif.contains("value=\"NOT_EVALUATED: no tolerance is configured\""));
    assert!(!qif.contains("<Tolerance>"));

    // A lattice with holes: coverage below min_coverage (NOT_EVALUATED
    // although limits are set), and no triangle over a missing node.
    let holes = [(0, 0), (5, 5), (5, 6), (6, 5), (12, 19), (23, 0)];
    let limits = "[tolerance]\nfit_rms_max_mm = 0.1\nform_max_abs_mm = 1\n";
    let (d2, r, qif) = run_process(
        "holes",
        &format!("{base}[filter]\ncutoffs_mm = [0.5]\n{limits}[[tolerance.filter]]\ncutoff_mm = 0.5\nroughness.Sa_max_mm = 0.01\n"),
        &textured_rows(&holes),
    );
    assert_eq!(r["verdict"]["status"], "NOT_EVALUATED");
    assert_eq!(r["points"], 24 * 20 - holes.len());
    let doc = roxmltree::Document::parse(&qif).unwrap();
    // Limits are kept, checks are not made.
    let m = measured(&doc);
    assert_eq!(m["fit RMS of the normal residuals"].2, "INDETERMINATE");
    assert_eq!(
        m["Sa roughness λc 0.5 mm"].0,
        "SurfaceTextureCharacteristic"
    );
    assert!(qif.contains("coverage"));

    // Every cut-off, with limits on every parameter of both components.
    let all = "Sa_max_mm = 1, Sq_max_mm = 1, Sz_max_mm = 1, Sp_max_mm = 1, Sv_max_mm = 1, \
               Sdq_max = 100, Sdr_max_percent = 1e6, Sk_max_mm = 1, Spk_max_mm = 1, \
               Svk_max_mm = 1, Smr1_max_percent = 101, Smr2_max_percent = 101, Sxp_max_mm = 1, \
               Vmp_max_mm3_per_mm2 = 1, Vmc_max_mm3_per_mm2 = 1, Vvc_max_mm3_per_mm2 = 1, \
               Vvv_max_mm3_per_mm2 = 1";
    // 0.25 mm spans fewer than 4 node spacings: on_warning = "pass" so the
    // limits there are judged (by default NOT_EVALUATED, tests/warnings.rs).
    let mut cfg =
        format!("{base}[filter]\ncutoffs_mm = [0.25, 0.5, 0.8]\n{limits}on_warning = \"pass\"\n");
    for c in ["0.25", "0.5", "0.8"] {
        cfg.push_str(&format!(
            "[[tolerance.filter]]\ncutoff_mm = {c}\nroughness = {{ {all} }}\nwaviness = {{ {all} }}\n"
        ));
    }
    let (d3, r, qif) = run_process("cutoffs", &cfg, &textured_rows(&[]));
    assert_eq!(r["verdict"]["status"], "PASS");
    let doc = roxmltree::Document::parse(&qif).unwrap();
    let m = measured(&doc);
    // 2 + 3 cut-offs × 2 components × 17 limited parameters (every one
    // that takes a limit), each valid against the QIF schema.
    assert_eq!(m.len(), 2 + 3 * 2 * 17, "{:?}", m.keys());
    assert!(m.values().all(|(_, _, s)| s == "PASS"));
    assert_eq!(
        m.values()
            .filter(|(f, _, _)| f == "SurfaceTextureCharacteristic")
            .count(),
        3
    );
    for d in [d1, d2, d3] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn the_validator_rejects_a_document_that_breaks_the_schema() {
    // The validation above is real: a document without FormalStandardId
    // (or with an element out of order) fails it.
    let (dir, _, qif) = run_process("broken", CONFIG, &textured_rows(&[]));
    let start = qif.find("    <FormalStandardId>").unwrap();
    let end = qif[start..].find('\n').unwrap() + start + 1;
    let broken = format!("{}{}", &qif[..start], &qif[end..]);
    let path = dir.join("broken.qif");
    std::fs::write(&path, broken).unwrap();
    let err =
        xmllint_qif(&path).expect_err("a document without FormalStandardId must not validate");
    assert!(err.contains("FormalStandardId"), "{err}");
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn the_same_input_gives_the_same_document() {
    let rows = textured_rows(&[]);
    let (d1, _, a) = run_process("same-a", CONFIG, &rows);
    let (d2, _, b) = run_process("same-b", CONFIG, &rows);
    assert_eq!(a, b);
    let _ = (std::fs::remove_dir_all(d1), std::fs::remove_dir_all(d2));
}
