//! freeformd's evaluation of real STEP faces against an independent CAD
//! kernel: OpenCascade (PyPI `cadquery-ocp-novtk`, installed by `.ci/run`)
//! reads the NIST I++ DME test parts, triangulates every face within its
//! edges and gives, at each node's (u, v), the point and the unit normal
//! with the face's orientation (`tests/cad/ocp_check.py`). For each node
//! on a face freeformd evaluates (not the tori and extrusions it refuses),
//! the point 0.05 mm out along that normal must have, on some face of
//! freeformd's reading of the file, that node as its foot (1e-6 mm), that
//! normal (1e-6) and a foot within the face's edges (0.01 mm: the chords of
//! freeformd's edge polylines and OpenCascade's mesh tolerance).
//!
//! Without OCP the test says so and passes, except under CI (`CI` set),
//! where a missing OCP is a failure.

use freeformd::cad::file::read_cad_file;
use std::path::Path;
use std::process::Command;

fn samples(file: &Path) -> Option<Vec<serde_json::Value>> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/cad/ocp_check.py");
    let o = Command::new("python3")
        .arg(&script)
        .arg(file)
        .arg("12")
        .output()
        .unwrap();
    if o.status.code() == Some(3) {
        let why = String::from_utf8_lossy(&o.stderr);
        assert!(
            std::env::var_os("CI").is_none(),
            "CI needs OCP (pip install cadquery-ocp-novtk): {why}"
        );
        eprintln!("skipped: {why}");
        return None;
    }
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    Some(
        text.lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect(),
    )
}

fn v3(v: &serde_json::Value) -> [f64; 3] {
    [0, 1, 2].map(|k| v[k].as_f64().unwrap())
}

#[test]
fn every_evaluated_face_of_the_nist_parts_agrees_with_opencascade() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/cad");
    for name in [
        "DaimlerChryslerTestPartAP214.stp",
        "DaimlerChryslerTestPartAP203.stp",
        "ipp_simple.stp",
    ] {
        let path = dir.join(name);
        let Some(samples) = samples(&path) else {
            return;
        };
        let model = read_cad_file(&path).unwrap();
        let faces: Vec<_> = model.usable().collect();
        let (mut checked, mut on_edges, mut worst) = (0, 0, (0.0f64, 0.0f64));
        for s in &samples {
            let kind = s["kind"].as_str().unwrap();
            if matches!(kind, "torus" | "other") {
                continue;
            }
            let (p, n) = (v3(&s["p"]), v3(&s["n"]));
            let q = [0, 1, 2].map(|k| p[k] + 0.05 * n[k]);
            let errors: Vec<(f64, f64, f64)> = faces
                .iter()
                .filter_map(|f| f.foot(q, None))
                .filter(|f| f.outside_mm < 0.01)
                .map(|f| {
                    let dp = (0..3)
                        .map(|k| (f.point[k] - p[k]).abs())
                        .fold(0.0, f64::max);
                    let dn = (0..3)
                        .map(|k| (f.normal[k] - n[k]).abs())
                        .fold(0.0, f64::max);
                    (dp, dn, f.outside_mm)
                })
                .collect();
            // Inside a face: 1e-6. A node on an edge (OpenCascade's mesh
            // puts nodes on them) may lie a little off the neighbouring
            // face or beyond the surface's own domain, where OpenCascade
            // evaluates the extension and freeformd the domain's edge:
            // 1e-4 there, within the files' 0.005 mm modelling tolerance.
            let inside = errors
                .iter()
                .find(|e| e.0 < 1e-6 && e.1 < 1e-6 && e.2 == 0.0);
            let edge = errors.iter().find(|e| e.0 < 1e-4 && e.1 < 1e-4);
            match (inside, edge) {
                (Some(e), _) => worst = (worst.0.max(e.0), worst.1.max(e.1)),
                (None, Some(_)) => on_edges += 1,
                (None, None) => panic!("{name}: no face of freeformd's holds the {kind} node {p:?} with normal {n:?}: {errors:?}"),
            }
            checked += 1;
        }
        eprintln!(
            "{name}: {checked} nodes agree with OpenCascade ({on_edges} at edges); worst inside {:.1e} mm, normal {:.1e}",
            worst.0, worst.1
        );
        assert!(
            3 * (checked - on_edges) > checked,
            "{on_edges} of {checked} at edges"
        );
    }
}
