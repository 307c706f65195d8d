//! The QIF 3.0 Results document `freeformd process` writes with `[qif]`.
//!
//! The official QIF 3.0 XSDs are not in any package registry this project
//! can install from, so `xmllint --schema` is not possible here. Instead the
//! document is parsed (well-formed XML in the QIF 3.0 namespace) and held to
//! the rules the schema and the QIF model state that can be checked without
//! it: ids unique and at most `idMax`; every `n` equal to the number of
//! children and every `count` to the number of listed values; every
//! reference naming an element of the right kind; and the
//! content equal to result.json (point count and coordinates, deviations,
//! characteristic values and PASS/FAIL per limit).

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Command;

const NS: &str = "http://qifstandards.org/xsd/qif3";

fn run_process(name: &str, config: &str) -> (PathBuf, serde_json::Value, String) {
    let dir = std::env::temp_dir().join(format!("freeformd-qif-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mut rows = String::from("i,j,x,y,z\n");
    for i in 0..24 {
        for j in 0..20 {
            let (x, y) = (i as f64 * 0.1, j as f64 * 0.1);
            let z = 2.0 - (x - 1.0).powi(2) / 8.0
                + 0.001 * (9.0 * x).sin() * (7.0 * y).cos()
                + 0.0005 * ((i * 7919 + j * 6841) % 89) as f64 / 89.0;
            rows.push_str(&format!("{i},{j},{x},{y},{z}\n"));
        }
    }
    std::fs::write(dir.join("scan.csv"), rows).unwrap();
    std::fs::write(dir.join("c.toml"), config).unwrap();
    let out = dir.join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_freeformd"))
        .args(["process", dir.join("scan.csv").to_str().unwrap()])
        .args(["--out", out.to_str().unwrap()])
        .args(["--config", dir.join("c.toml").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r =
        serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap()).unwrap();
    let qif = std::fs::read_to_string(out.join("result.qif")).unwrap();
    (dir, r, qif)
}

const CONFIG: &str = "[fit]\ncontrol_points = [7, 7]\n[filter]\ncutoffs_mm = [0.5, 1.0]\n[plots]\nenabled = false\n[qif]\n[tolerance]\nfit_rms_max_mm = 0.1\nform_max_abs_mm = 1e-6\n[[tolerance.filter]]\ncutoff_mm = 0.5\nroughness.Sq_max_mm = 0.01\n";

fn text<'a>(n: roxmltree::Node<'a, 'a>, child: &str) -> Option<&'a str> {
    n.children()
        .find(|c| c.has_tag_name((NS, child)))
        .and_then(|c| c.text())
}

#[test]
fn qif_document_follows_the_structure_rules_and_the_result() {
    let (dir, r, qif) = run_process("rules", CONFIG);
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
    assert!(lists >= 8);

    // References name an existing element of the kind the name says:
    // FeatureDefinitionId → *FeatureDefinition, CharacteristicItemId →
    // *CharacteristicItem, ...; `<Id>` inside FeatureItemIds → *FeatureItem.
    let mut refs = 0;
    for n in doc.descendants().filter(|n| n.is_element()) {
        let name = n.tag_name().name();
        let kind = if name == "Id" {
            let parent = n.parent_element().unwrap().tag_name().name();
            parent.strip_suffix("Ids").unwrap().to_string()
        } else if name.ends_with("PointSetId") {
            // Whole/Range/SinglePointSetId name a point set.
            "PointSet".to_string()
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
    // the result's deviations; `count` matches every list.
    let set = doc
        .descendants()
        .find(|n| n.has_tag_name((NS, "MeasuredPointSet")))
        .unwrap();
    let n_points = r["points"].as_u64().unwrap() as usize;
    assert_eq!(set.attribute("count"), Some(n_points.to_string().as_str()));
    let numbers = |tag: &str| -> Vec<f64> {
        let e = set.children().find(|c| c.has_tag_name((NS, tag))).unwrap();
        assert_eq!(
            e.attribute("count"),
            Some(n_points.to_string().as_str()),
            "{tag}"
        );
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

    // Characteristics: name → (value, status), against result.json.
    let mut names = HashMap::new();
    for n in doc
        .descendants()
        .filter(|n| n.has_tag_name((NS, "UserDefinedLinearCharacteristicItem")))
    {
        names.insert(
            n.attribute("id").unwrap().to_string(),
            text(n, "Name").unwrap().to_string(),
        );
    }
    let mut measured = HashMap::new();
    for m in doc
        .descendants()
        .filter(|n| n.has_tag_name((NS, "UserDefinedLinearCharacteristicMeasurement")))
    {
        let item = text(m, "CharacteristicItemId").unwrap();
        let status = m
            .descendants()
            .find(|c| c.has_tag_name((NS, "CharacteristicStatusEnum")))
            .and_then(|c| c.text())
            .unwrap();
        let value: f64 = text(m, "Value").unwrap().parse().unwrap();
        measured.insert(names[item].clone(), (value, status.to_string()));
    }
    // 2 form numbers + 2 cut-offs × 2 components × Sa/Sq/Sz.
    assert_eq!(measured.len(), 2 + 2 * 2 * 3);
    let rms = r["fit"]["rms"].as_f64().unwrap();
    assert_eq!(
        measured["fit RMS of the normal residuals"],
        (rms, "PASS".into())
    );
    assert_eq!(
        measured["form max |residual| from the fitted B-spline surface"].1, "FAIL",
        "1e-6 mm is violated"
    );
    let sq = r["filters"][0]["roughness"]["Sq"].as_f64().unwrap();
    assert_eq!(measured["Sq roughness λc 0.5 mm"], (sq, "PASS".into()));
    let wsa = r["filters"][1]["waviness"]["Sa"].as_f64().unwrap();
    assert_eq!(
        measured["Sa waviness λc 1 mm"],
        (wsa, "INDETERMINATE".into())
    );
    let overall = doc
        .descendants()
        .find(|n| n.has_tag_name((NS, "InspectionStatusEnum")))
        .and_then(|n| n.text());
    assert_eq!(overall, Some("FAIL"));
    assert_eq!(r["verdict"]["status"], "FAIL");
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn the_same_input_gives_the_same_document() {
    let (d1, _, a) = run_process("same-a", CONFIG);
    let (d2, _, b) = run_process("same-b", CONFIG);
    assert_eq!(a, b);
    let _ = (std::fs::remove_dir_all(d1), std::fs::remove_dir_all(d2));
}
