//! QIF 3.0 Results export (ISO 23952:2020): one document per grid holding
//! the measured point set, the freeform surface as a feature, and every
//! reported number (form, fit RMS, Sa/Sq/Sz of roughness and waviness per
//! cut-off) as a characteristic with its limit and PASS/FAIL status.
//!
//! Structure follows the QIF 3.0 information model: Features and
//! Characteristics each as definition → nominal → item; in
//! `Results/MeasurementResultsSet/MeasurementResults` the feature
//! measurement (its `PointList` names the point set), the
//! `MeasuredPointSet` (`Points`, `Normals`, `Deviations`) and the
//! characteristic measurements; every element with an `id` unique in the
//! document, `idMax` the largest id, every list's `n` (and every point
//! list's `count`) equal to its length, and references (`…Id`) naming
//! existing ids. A limit is a `Tolerance` with `DefinedAsLimit`; a number
//! without one is `NonTolerance MEASURED`, status INDETERMINATE. The official XSDs are not in any package registry
//! reachable here, so tests check those rules (see `tests/qif.rs`) rather
//! than `xmllint --schema`.
//!
//! Lengths are in mm (declared in `FileUnits`). Areal parameters have no
//! dedicated QIF 3.0 characteristic (its surface texture characteristic
//! carries only Ra), so they are user-defined linear characteristics named
//! after ISO 25178-2 (`Sq roughness λc 0.8 mm`).

use crate::pipeline::Processed;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::fmt::Write;

/// `[qif]`: present = a QIF document is written with every result.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct QifConfig {
    /// File name inside the result directory.
    #[serde(default = "default_file")]
    pub file: String,
}

fn default_file() -> String {
    "result.qif".into()
}

pub const NAMESPACE: &str = "http://qifstandards.org/xsd/qif3";

/// One reported number.
struct Characteristic {
    name: String,
    value: f64,
    limit: Option<f64>,
    /// PASS / FAIL when a limit was checked; INDETERMINATE otherwise.
    status: &'static str,
}

fn characteristics(r: &Value) -> Vec<Characteristic> {
    let checks: Vec<(String, f64, bool)> = r["verdict"]["checks"]
        .as_array()
        .map(|cs| {
            cs.iter()
                .filter_map(|c| {
                    Some((
                        c["name"].as_str()?.to_string(),
                        c["limit"].as_f64()?,
                        c["pass"].as_bool()?,
                    ))
                })
                .collect()
        })
        .unwrap_or_default();
    let mut out = Vec::new();
    let mut push = |name: String, check_name: String, value: Option<f64>| {
        let Some(value) = value else { return };
        let check = checks.iter().find(|c| c.0 == check_name);
        out.push(Characteristic {
            name,
            value,
            limit: check.map(|c| c.1),
            status: match check {
                Some((_, _, true)) => "PASS",
                Some((_, _, false)) => "FAIL",
                None => "INDETERMINATE",
            },
        });
    };
    push(
        "form max |residual| from the fitted B-spline surface".into(),
        "form max |residual|".into(),
        r["fit"]["max_abs"].as_f64(),
    );
    push(
        "fit RMS of the normal residuals".into(),
        "fit RMS".into(),
        r["fit"]["rms"].as_f64(),
    );
    for f in r["filters"].as_array().into_iter().flatten() {
        let Some(c) = f["cutoff_mm"].as_f64() else {
            continue;
        };
        for component in ["roughness", "waviness"] {
            for p in ["Sa", "Sq", "Sz"] {
                push(
                    format!("{p} {component} λc {c} mm"),
                    format!("{component} {p} at {c} mm"),
                    f[component][p].as_f64(),
                );
            }
        }
    }
    out
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// A version-4-shaped UUID derived from the input hash and grid, so the
/// same result always gets the same QPId (a replay does not mint a new
/// identity) and different results differ.
fn qpid(seed: &str) -> String {
    use sha2::Digest;
    let h = sha2::Sha256::digest(seed.as_bytes());
    let mut b = [0u8; 16];
    b.copy_from_slice(&h[..16]);
    b[6] = (b[6] & 0x0f) | 0x40;
    b[8] = (b[8] & 0x3f) | 0x80;
    let x: String = b.iter().map(|v| format!("{v:02x}")).collect();
    format!(
        "{}-{}-{}-{}-{}",
        &x[0..8],
        &x[8..12],
        &x[12..16],
        &x[16..20],
        &x[20..32]
    )
}

/// The QIF document of result `r` (result.json) computed as `p`.
pub fn document(r: &Value, p: &Processed) -> String {
    let chars = characteristics(r);
    let mut next = 0u32;
    let mut id = || {
        next += 1;
        next
    };
    let (fdef, fnom, fitem) = (id(), id(), id());
    let cdefs: Vec<u32> = chars.iter().map(|_| id()).collect();
    let cnoms: Vec<u32> = chars.iter().map(|_| id()).collect();
    let citems: Vec<u32> = chars.iter().map(|_| id()).collect();
    let results_id = id();
    let fmeas = id();
    let pset = id();
    let cmeas: Vec<u32> = chars.iter().map(|_| id()).collect();
    let id_max = next;

    let instrument = r["instrument"].as_str().unwrap_or("");
    let grid = r["grid_id"].to_string();
    // `process` of a file has no acquisition time: no time stamps then, so
    // the same input gives the same bytes.
    let when = r["ended"].as_str();
    let sha = r["input"]["sha256"].as_str().unwrap_or("");
    let overall = match r["verdict"]["status"].as_str() {
        Some("PASS") => "PASS",
        Some("FAIL") => "FAIL",
        _ => "INDETERMINATE",
    };
    let feature = format!("freeform surface, {instrument} grid {grid}");

    let mut x = String::with_capacity(200 + p.points.len() * 64);
    let _ = writeln!(x, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
    let _ = writeln!(
        x,
        r#"<QIFDocument xmlns="{NAMESPACE}" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:schemaLocation="{NAMESPACE} ../QIFApplications/QIFDocument.xsd" versionQIF="3.0.0" idMax="{id_max}">"#
    );
    let _ = writeln!(x, "  <QPId>{}</QPId>", qpid(&format!("doc:{sha}:{grid}")));
    if let Some(when) = when {
        let _ = writeln!(
            x,
            "  <Version>\n    <TimeCreated>{}</TimeCreated>\n  </Version>",
            esc(when)
        );
    }
    let _ = writeln!(
        x,
        "  <Header>\n    <Application>\n      <Name>freeformd</Name>\n      <Organization>freeformd</Organization>\n      <Version>{}</Version>\n    </Application>\n  </Header>",
        env!("CARGO_PKG_VERSION")
    );
    x.push_str(
        "  <FileUnits>\n    <PrimaryUnits>\n      <AngularUnit>\n        <SIUnitName>radian</SIUnitName>\n        <UnitName>radian</UnitName>\n      </AngularUnit>\n      <LinearUnit>\n        <SIUnitName>meter</SIUnitName>\n        <UnitName>mm</UnitName>\n        <UnitConversion>\n          <Factor>0.001</Factor>\n        </UnitConversion>\n      </LinearUnit>\n    </PrimaryUnits>\n  </FileUnits>\n",
    );

    // Features: the scanned freeform surface.
    let _ = writeln!(
        x,
        "  <Features>\n    <FeatureDefinitions n=\"1\">\n      <OtherShapeFeatureDefinition id=\"{fdef}\"/>\n    </FeatureDefinitions>\n    <FeatureNominals n=\"1\">\n      <OtherShapeFeatureNominal id=\"{fnom}\">\n        <FeatureDefinitionId>{fdef}</FeatureDefinitionId>\n      </OtherShapeFeatureNominal>\n    </FeatureNominals>\n    <FeatureItems n=\"1\">\n      <OtherShapeFeatureItem id=\"{fitem}\">\n        <FeatureName>{}</FeatureName>\n        <FeatureNominalId>{fnom}</FeatureNominalId>\n      </OtherShapeFeatureItem>\n    </FeatureItems>\n  </Features>",
        esc(&feature)
    );

    // Characteristics: definition (with the limit), nominal, item.
    let n = chars.len();
    let _ = writeln!(
        x,
        "  <Characteristics>\n    <CharacteristicDefinitions n=\"{n}\">"
    );
    for (c, d) in chars.iter().zip(&cdefs) {
        match c.limit {
            Some(l) => {
                let _ = writeln!(
                    x,
                    "      <UserDefinedLinearCharacteristicDefinition id=\"{d}\">\n        <Tolerance>\n          <MaxValue>{l}</MaxValue>\n          <MinValue>0</MinValue>\n          <DefinedAsLimit>true</DefinedAsLimit>\n        </Tolerance>\n      </UserDefinedLinearCharacteristicDefinition>"
                );
            }
            None => {
                let _ = writeln!(
                    x,
                    "      <UserDefinedLinearCharacteristicDefinition id=\"{d}\">\n        <NonTolerance>MEASURED</NonTolerance>\n      </UserDefinedLinearCharacteristicDefinition>"
                );
            }
        }
    }
    let _ = writeln!(
        x,
        "    </CharacteristicDefinitions>\n    <CharacteristicNominals n=\"{n}\">"
    );
    for (k, c) in chars.iter().enumerate() {
        let _ = writeln!(
            x,
            "      <UserDefinedLinearCharacteristicNominal id=\"{}\">\n        <CharacteristicDefinitionId>{}</CharacteristicDefinitionId>\n        <Name>{}</Name>\n      </UserDefinedLinearCharacteristicNominal>",
            cnoms[k],
            cdefs[k],
            esc(&c.name)
        );
    }
    let _ = writeln!(
        x,
        "    </CharacteristicNominals>\n    <CharacteristicItems n=\"{n}\">"
    );
    for (k, c) in chars.iter().enumerate() {
        let _ = writeln!(
            x,
            "      <UserDefinedLinearCharacteristicItem id=\"{}\">\n        <Name>{}</Name>\n        <FeatureItemIds n=\"1\">\n          <Id>{fitem}</Id>\n        </FeatureItemIds>\n        <CharacteristicNominalId>{}</CharacteristicNominalId>\n      </UserDefinedLinearCharacteristicItem>",
            citems[k],
            esc(&c.name),
            cnoms[k]
        );
    }
    let _ = writeln!(x, "    </CharacteristicItems>\n  </Characteristics>");

    // Results: the measured points with their normal residuals, and every
    // characteristic's value and status.
    let _ = writeln!(
        x,
        "  <Results>\n    <MeasurementResultsSet n=\"1\">\n      <MeasurementResults id=\"{results_id}\">\n        <ThisResultsInstanceQPId>{}</ThisResultsInstanceQPId>",
        qpid(&format!("results:{sha}:{grid}"))
    );
    let _ = writeln!(
        x,
        "        <MeasuredFeatures n=\"1\">\n          <OtherShapeFeatureMeasurement id=\"{fmeas}\">\n            <FeatureItemId>{fitem}</FeatureItemId>"
    );
    if let Some(when) = when {
        let _ = writeln!(x, "            <TimeStamp>{}</TimeStamp>", esc(when));
    }
    let _ = writeln!(
        x,
        "            <PointList n=\"1\">\n              <WholePointSetId>{pset}</WholePointSetId>\n            </PointList>\n          </OtherShapeFeatureMeasurement>\n        </MeasuredFeatures>"
    );
    // The point set: coordinates, unit normals of the reference surface at
    // the foot points, and the signed normal deviations, one point per line.
    let count = p.points.len();
    let _ = writeln!(
        x,
        "        <MeasuredPointSets n=\"1\">\n          <MeasuredPointSet id=\"{pset}\" count=\"{count}\">"
    );
    // ryu: shortest round-trip digits, several times faster than Display
    // (a 1000 x 1000 lattice is 7 M numbers).
    let mut buf = ryu::Buffer::new();
    let mut list = |x: &mut String, tag: &str, rows: &mut dyn Iterator<Item = &[f64]>| {
        let _ = write!(x, "            <{tag} count=\"{count}\">");
        for row in rows {
            x.push_str("\n              ");
            for (k, &c) in row.iter().enumerate() {
                if k > 0 {
                    x.push(' ');
                }
                x.push_str(if c.is_finite() {
                    buf.format_finite(c)
                } else {
                    "NaN"
                });
            }
        }
        let _ = writeln!(x, "\n            </{tag}>");
    };
    list(&mut x, "Points", &mut p.points.iter().map(|q| &q[..]));
    list(
        &mut x,
        "Normals",
        &mut p.fit.feet.iter().map(|f| &f.normal[..]),
    );
    list(
        &mut x,
        "Deviations",
        &mut p.fit.feet.iter().map(|f| std::slice::from_ref(&f.residual)),
    );
    let _ = writeln!(
        x,
        "          </MeasuredPointSet>\n        </MeasuredPointSets>"
    );
    let _ = writeln!(
        x,
        "        <MeasuredCharacteristics>\n          <CharacteristicMeasurements n=\"{n}\">"
    );
    for (k, c) in chars.iter().enumerate() {
        let _ = writeln!(
            x,
            "            <UserDefinedLinearCharacteristicMeasurement id=\"{}\">\n              <Status>\n                <CharacteristicStatusEnum>{}</CharacteristicStatusEnum>\n              </Status>\n              <CharacteristicItemId>{}</CharacteristicItemId>\n              <FeatureMeasurementIds n=\"1\">\n                <Id>{fmeas}</Id>\n              </FeatureMeasurementIds>\n              <Value>{}</Value>\n            </UserDefinedLinearCharacteristicMeasurement>",
            cmeas[k], c.status, citems[k], c.value
        );
    }
    let _ = writeln!(
        x,
        "          </CharacteristicMeasurements>\n        </MeasuredCharacteristics>\n        <InspectionStatus>\n          <InspectionStatusEnum>{overall}</InspectionStatusEnum>\n        </InspectionStatus>\n      </MeasurementResults>\n    </MeasurementResultsSet>\n  </Results>\n</QIFDocument>"
    );
    x
}
