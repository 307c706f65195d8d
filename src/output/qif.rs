//! QIF 3.0 Results export (ISO 23952:2020): one document per grid holding
//! the measured point set, the freeform surface as a feature, and the
//! reported numbers (form, fit RMS, Sa/Sq/Sz of roughness and waviness per
//! cut-off, and every other parameter that has a limit) as characteristics
//! with their limits and PASS/FAIL status.
//!
//! The document validates against the official QIF 3.0.0 XSDs
//! (`QIFApplications/QIFDocument.xsd`, element order, types and every
//! key/keyref); `tests/qif.rs` runs `xmllint --schema` on every document the
//! test suite produces. What goes where (docs/formats.md has the table):
//!
//! - `StandardsDefinitions`: ISO 25178-2, the `FormalStandardId` of the
//!   characteristics; `SoftwareDefinitions`: freeformd and its version,
//!   named as the analysis software in the results' `InspectionTraceability`
//!   (with the grid id as `ReportNumber` and the acquisition's start and
//!   end); `MeasurementResources`: the instrument (daemon results only).
//! - `Features`: the scanned surface as an `OtherSurfaceFeature` (QIF has no
//!   freeform surface feature; `PointDefinedSurface` needs nominal defining
//!   points, which a scan without CAD does not have).
//! - `Characteristics`: Sa of the roughness at a cut-off that has an Sa limit
//!   is a `SurfaceTextureCharacteristic`, QIF's dedicated element. It
//!   carries exactly one limit (`RoughnessAverage`, the Ra callout of ASME
//!   Y14.36; Sa is its areal counterpart, so `OtherSurfaceParameter` says
//!   `Sa`), the cut-off (`Cutoff`) and one value (`RoughnessAverageValue`).
//!   It cannot carry Sq, Sz, Sp, Sv, Ssk or Sku, a waviness parameter, or a
//!   value without a specification, so those, the form deviation and the
//!   fit RMS are `UserDefinedLinearCharacteristic`s (their `WhatToMeasure`
//!   says what they are). A limit is a `Tolerance` (`MaxValue`,
//!   `DefinedAsLimit`); a number without one is `NonTolerance MEASURED`.
//! - `Results`: the feature measurement (its `PointList` names the point
//!   set), the `MeasuredPointSet` (`Attributes`: the lattice, `nu nv`, and
//!   the nodes not measured, so freeformd reads its own document back
//!   without `--lattice`; `Points`: the measured nodes in `(i, j)` order; `Normals`: the unit normals of
//!   the fitted surface at the foot points; `Deviations`: the signed normal
//!   residuals; the lattice triangles as `PointIndices`), every
//!   characteristic's value and status (PASS/FAIL when its limit was
//!   checked, INDETERMINATE otherwise), and `InspectionStatus` (PASS, FAIL,
//!   or NOT_CALCULATED for a NOT_EVALUATED verdict, whose reason is an
//!   attribute of the measurement results).
//!
//! Lengths are in mm (declared in `FileUnits`). Ids are unique and handed
//! out in document order; `idMax` is the last.

use super::record::ResultRecord;
use crate::areal::Parameter;
use crate::pipeline::Processed;
use crate::verdict::{CheckKey, Component, Status, Tolerance, Verdict};
use std::fmt::Write;

pub(crate) const NAMESPACE: &str = "http://qifstandards.org/xsd/qif3";

/// The QIF element family a characteristic is written as.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    UserDefinedLinear,
    /// Roughness Sa with its limit.
    SurfaceTexture {
        cutoff_mm: f64,
    },
}

impl Kind {
    fn element(self) -> &'static str {
        match self {
            Kind::UserDefinedLinear => "UserDefinedLinearCharacteristic",
            Kind::SurfaceTexture { .. } => "SurfaceTextureCharacteristic",
        }
    }
}

/// One reported number.
struct Characteristic {
    name: String,
    what: String,
    kind: Kind,
    value: f64,
    limit: Option<f64>,
    /// PASS / FAIL when the limit was checked; INDETERMINATE otherwise.
    status: &'static str,
}

/// What an areal parameter is, for `WhatToMeasure`.
fn parameter_meaning(p: Parameter) -> &'static str {
    match p {
        Parameter::Sa => "arithmetic mean height",
        Parameter::Sq => "root mean square height",
        Parameter::Sp => "maximum peak height",
        Parameter::Sv => "maximum pit depth",
        Parameter::Sz => "maximum height",
        Parameter::Ssk => "skewness",
        Parameter::Sku => "kurtosis",
        Parameter::Sdq => "root mean square gradient",
        Parameter::Sdr => "developed interfacial area ratio",
        Parameter::Sk => "core height",
        Parameter::Spk => "reduced peak height",
        Parameter::Svk => "reduced dale depth",
        Parameter::Smr1 => "material ratio of the peaks",
        Parameter::Smr2 => "material ratio of the dales",
        Parameter::Sxp => "peak extreme height",
        Parameter::Vmp => "peak material volume",
        Parameter::Vmc => "core material volume",
        Parameter::Vvc => "core void volume",
        Parameter::Vvv => "dale void volume",
    }
}

/// The numbers the document reports: form, fit RMS, and per cut-off and
/// component Sa, Sq, Sz and any other parameter with a limit. Limits come
/// from `tol`, statuses from the verdict's checks (found by key).
fn characteristics(r: &ResultRecord, verdict: &Verdict, tol: &Tolerance) -> Vec<Characteristic> {
    let mut out = Vec::new();
    let mut push = |name: String, what: String, key: CheckKey, value: Option<f64>| {
        // A number JSON cannot hold (NaN) is not reported.
        let Some(value) = value.filter(|v| v.is_finite()) else {
            return;
        };
        let limit = tol.limit(key);
        let check = verdict.checks.iter().find(|c| c.key == Some(key));
        let kind = match key {
            CheckKey::Areal {
                component: Component::Roughness,
                parameter: Parameter::Sa,
                cutoff_mm,
            } if limit.is_some() => Kind::SurfaceTexture { cutoff_mm },
            _ => Kind::UserDefinedLinear,
        };
        out.push(Characteristic {
            name,
            what,
            kind,
            value,
            limit,
            status: match check {
                Some(c) if c.pass => "PASS",
                Some(_) => "FAIL",
                None => "INDETERMINATE",
            },
        });
    };
    push(
        "form max |residual| from the fitted B-spline surface".into(),
        "the largest absolute normal residual of the measured points from the fitted least-squares B-spline reference surface, mm".into(),
        CheckKey::FormMaxAbs,
        Some(r.fit.max_abs),
    );
    push(
        "fit RMS of the normal residuals".into(),
        "the root mean square of the normal residuals of the measured points from the fitted least-squares B-spline reference surface, mm".into(),
        CheckKey::FitRms,
        Some(r.fit.rms),
    );
    for f in &r.filters {
        let c = f.cutoff_mm;
        for (component, params) in [
            (Component::Roughness, &f.roughness),
            (Component::Waviness, &f.waviness),
        ] {
            for parameter in Parameter::ALL {
                let key = CheckKey::Areal {
                    component,
                    parameter,
                    cutoff_mm: c,
                };
                let always = matches!(parameter, Parameter::Sa | Parameter::Sq | Parameter::Sz);
                if !always && tol.limit(key).is_none() {
                    continue;
                }
                let part = match component {
                    Component::Roughness => "the roughness (the residual minus its smooth part)",
                    Component::Waviness => "the waviness (the smooth part of the residual)",
                };
                push(
                    format!("{} {} λc {c} mm", parameter.as_str(), component.as_str()),
                    format!(
                        "{} ({}, ISO 25178-2) of {part} after heat-diffusion filtering on the surface equivalent to the ISO 16610-61 areal Gaussian at cut-off {c} mm, area weighted over the interior nodes beyond the boundary margin, {}",
                        parameter.as_str(),
                        parameter_meaning(parameter),
                        parameter.unit().symbol().unwrap_or("dimensionless"),
                    ),
                    key,
                    params.as_ref().map(|a| a.get(parameter)),
                );
            }
        }
    }
    out
}

/// Text for element content and attribute values: the five XML escapes, and
/// no control characters (XML 1.0 cannot hold them).
fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            c if (c as u32) < 0x20 && !matches!(c, '\t' | '\n' | '\r') => out.push(' '),
            c => out.push(c),
        }
    }
    out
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

/// Element ids, handed out in document order (`idMax` is the last).
struct Ids {
    standard: u32,
    software: u32,
    device: Option<u32>,
    fdef: u32,
    fnom: u32,
    fitem: u32,
    cdefs: Vec<u32>,
    cnoms: Vec<u32>,
    citems: Vec<u32>,
    results_id: u32,
    fmeas: u32,
    pset: u32,
    cmeas: Vec<u32>,
    /// The ActualComponent of a part with a serial (the last id).
    component: Option<u32>,
    id_max: u32,
}

impl Ids {
    fn new(n: usize, with_device: bool, with_component: bool) -> Ids {
        let mut next = 0u32;
        let mut id = || {
            next += 1;
            next
        };
        let (standard, software) = (id(), id());
        let device = with_device.then(&mut id);
        let (fdef, fnom, fitem) = (id(), id(), id());
        let cdefs: Vec<u32> = (0..n).map(|_| id()).collect();
        let cnoms: Vec<u32> = (0..n).map(|_| id()).collect();
        let citems: Vec<u32> = (0..n).map(|_| id()).collect();
        let (results_id, fmeas, pset) = (id(), id(), id());
        let cmeas: Vec<u32> = (0..n).map(|_| id()).collect();
        let component = with_component.then(&mut id);
        Ids {
            standard,
            software,
            device,
            fdef,
            fnom,
            fitem,
            cdefs,
            cnoms,
            citems,
            results_id,
            fmeas,
            pset,
            cmeas,
            component,
            id_max: next,
        }
    }

    /// `<MeasurementDeviceIds>` (empty without a device).
    fn device_ids(&self, indent: &str) -> String {
        match self.device {
            Some(d) => format!(
                "{indent}<MeasurementDeviceIds n=\"1\">\n{indent}  <Id>{d}</Id>\n{indent}</MeasurementDeviceIds>\n"
            ),
            None => String::new(),
        }
    }
}

/// What the document says of the result beyond its numbers.
struct About<'a> {
    /// The daemon's grid: instrument, device id, start and end.
    grid: Option<&'a super::record::GridInfo>,
    /// The grid id, or "null" for `process` (as the JSON of its id), which
    /// also seeds its QPIds.
    grid_id: String,
    sha: &'a str,
    overall: &'static str,
    reason: Option<&'a str>,
    /// The verdict's warnings: a note each (`AttributeStr` "freeformd
    /// warning") on the measurement results.
    warnings: &'a [crate::pipeline::Warning],
    /// The part's serial: `ActualComponent/SerialNumber`.
    serial: Option<&'a str>,
}

impl<'a> About<'a> {
    fn of(r: &'a ResultRecord, verdict: &'a Verdict) -> About<'a> {
        About {
            grid: r.grid.as_ref(),
            grid_id: r
                .grid
                .as_ref()
                .map_or_else(|| "null".to_string(), |g| g.grid_id.to_string()),
            sha: r.input.sha256.as_str(),
            overall: match verdict.status {
                Status::Pass => "PASS",
                Status::Fail => "FAIL",
                Status::NotEvaluated => "NOT_CALCULATED",
            },
            reason: verdict.reason.as_deref(),
            warnings: &verdict.warnings,
            serial: r.part.as_ref().and_then(|p| p.serial_str()),
        }
    }

    /// `process` of a file has no acquisition time: no time stamps then,
    /// so the same input gives the same bytes.
    fn when(&self) -> Option<&'a str> {
        self.grid.map(|g| g.ended.as_str())
    }
}

/// The QIF document of result `r` computed as `p`, judged by `verdict`
/// (whose checks carry their keys: the one judged in this process) against
/// the limits of `tol`.
pub fn document(r: &ResultRecord, verdict: &Verdict, p: &Processed, tol: &Tolerance) -> String {
    let chars = characteristics(r, verdict, tol);
    let about = About::of(r, verdict);
    let ids = Ids::new(chars.len(), about.grid.is_some(), about.serial.is_some());
    let mut x = String::with_capacity(4000 + chars.len() * 1500 + p.points.len() * 130);
    header(&mut x, &ids, &about);
    features(&mut x, &ids, &about);
    characteristic_lists(&mut x, &ids, &chars);
    results(&mut x, &ids, &about, &chars, p);
    x
}

fn header(x: &mut String, ids: &Ids, about: &About) {
    let id_max = ids.id_max;
    let (sha, grid) = (about.sha, &about.grid_id);
    let _ = writeln!(x, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
    let _ = writeln!(
        x,
        r#"<QIFDocument xmlns="{NAMESPACE}" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:schemaLocation="{NAMESPACE} ../QIFApplications/QIFDocument.xsd" versionQIF="3.0.0" idMax="{id_max}">"#
    );
    let _ = writeln!(x, "  <QPId>{}</QPId>", qpid(&format!("doc:{sha}:{grid}")));
    if let Some(when) = about.when() {
        let _ = writeln!(
            x,
            "  <Version>\n    <TimeCreated>{}</TimeCreated>\n  </Version>",
            esc(when)
        );
    }
    x.push_str(
        "  <Header>\n    <Application>\n      <Name>freeformd</Name>\n      <Organization>freeformd</Organization>\n    </Application>\n  </Header>\n",
    );
    let _ = writeln!(
        x,
        "  <StandardsDefinitions n=\"1\">\n    <Standard id=\"{}\">\n      <Organization>\n        <StandardsOrganizationEnum>ISO</StandardsOrganizationEnum>\n      </Organization>\n      <Designator>25178-2</Designator>\n      <Title>Geometrical product specifications (GPS) - Surface texture: Areal - Part 2: Terms, definitions and surface texture parameters</Title>\n    </Standard>\n  </StandardsDefinitions>",
        ids.standard
    );
    let _ = writeln!(
        x,
        "  <SoftwareDefinitions n=\"1\">\n    <Software id=\"{}\">\n      <VendorName>freeformd</VendorName>\n      <ApplicationName>freeformd</ApplicationName>\n      <Version>{}</Version>\n    </Software>\n  </SoftwareDefinitions>",
        ids.software,
        env!("CARGO_PKG_VERSION")
    );
    x.push_str(
        "  <FileUnits>\n    <PrimaryUnits>\n      <AngularUnit>\n        <SIUnitName>radian</SIUnitName>\n        <UnitName>radian</UnitName>\n      </AngularUnit>\n      <LinearUnit>\n        <SIUnitName>meter</SIUnitName>\n        <UnitName>mm</UnitName>\n        <UnitConversion>\n          <Factor>0.001</Factor>\n        </UnitConversion>\n      </LinearUnit>\n    </PrimaryUnits>\n  </FileUnits>\n",
    );
    if let (Some(d), Some(g)) = (ids.device, about.grid) {
        let _ = writeln!(
            x,
            "  <MeasurementResources>\n    <MeasurementDevices n=\"1\">\n      <MeasurementDevice id=\"{d}\">\n        <Name>{}</Name>\n        <Description>{}</Description>\n      </MeasurementDevice>\n    </MeasurementDevices>\n  </MeasurementResources>",
            esc(&g.instrument),
            esc(&format!("CMM, device id {}", g.device_id))
        );
    }
}

fn features(x: &mut String, ids: &Ids, about: &About) {
    let (fdef, fnom, fitem) = (ids.fdef, ids.fnom, ids.fitem);
    let feature = match about.grid {
        Some(g) => format!("freeform surface, {} grid {}", g.instrument, g.grid_id),
        None => "freeform surface".to_string(),
    };
    // Features: the scanned freeform surface.
    let _ = writeln!(
        x,
        "  <Features>\n    <FeatureDefinitions n=\"1\">\n      <OtherSurfaceFeatureDefinition id=\"{fdef}\"/>\n    </FeatureDefinitions>\n    <FeatureNominals n=\"1\">\n      <OtherSurfaceFeatureNominal id=\"{fnom}\">\n        <Name>freeform surface</Name>\n        <FeatureDefinitionId>{fdef}</FeatureDefinitionId>\n      </OtherSurfaceFeatureNominal>\n    </FeatureNominals>\n    <FeatureItems n=\"1\">\n      <OtherSurfaceFeatureItem id=\"{fitem}\">\n        <FeatureNominalId>{fnom}</FeatureNominalId>\n        <FeatureName>{}</FeatureName>\n        <DeterminationMode>\n          <Checked>\n            <CheckDetails>\n              <Measured/>\n            </CheckDetails>\n          </Checked>\n        </DeterminationMode>\n      </OtherSurfaceFeatureItem>\n    </FeatureItems>\n  </Features>",
        esc(&feature)
    );
}

fn characteristic_lists(x: &mut String, ids: &Ids, chars: &[Characteristic]) {
    let (cdefs, cnoms, citems) = (&ids.cdefs, &ids.cnoms, &ids.citems);
    let (fnom, fitem) = (ids.fnom, ids.fitem);
    // Characteristics: definition (with the limit), nominal, item.
    let n = chars.len();
    let _ = writeln!(
        x,
        "  <Characteristics>\n    <FormalStandardId>{}</FormalStandardId>\n    <CharacteristicDefinitions n=\"{n}\">",
        ids.standard
    );
    for (c, d) in chars.iter().zip(cdefs) {
        let e = c.kind.element();
        let _ = writeln!(x, "      <{e}Definition id=\"{d}\">");
        match (c.kind, c.limit) {
            (Kind::SurfaceTexture { .. }, Some(l)) => {
                let _ = writeln!(
                    x,
                    "        <Description>{}</Description>\n        <RoughnessAverage>{l}</RoughnessAverage>",
                    esc(&c.what)
                );
            }
            (_, Some(l)) => {
                let _ = writeln!(
                    x,
                    "        <Tolerance>\n          <MaxValue>{l}</MaxValue>\n          <DefinedAsLimit>true</DefinedAsLimit>\n        </Tolerance>\n        <WhatToMeasure>{}</WhatToMeasure>",
                    esc(&c.what)
                );
            }
            (_, None) => {
                let _ = writeln!(
                    x,
                    "        <NonTolerance>MEASURED</NonTolerance>\n        <WhatToMeasure>{}</WhatToMeasure>",
                    esc(&c.what)
                );
            }
        }
        let _ = writeln!(x, "      </{e}Definition>");
    }
    let _ = writeln!(
        x,
        "    </CharacteristicDefinitions>\n    <CharacteristicNominals n=\"{n}\">"
    );
    for (k, c) in chars.iter().enumerate() {
        let e = c.kind.element();
        let _ = writeln!(
            x,
            "      <{e}Nominal id=\"{}\">\n        <CharacteristicDefinitionId>{}</CharacteristicDefinitionId>\n        <FeatureNominalIds n=\"1\">\n          <Id>{fnom}</Id>\n        </FeatureNominalIds>\n        <Name>{}</Name>",
            cnoms[k],
            cdefs[k],
            esc(&c.name)
        );
        if let Kind::SurfaceTexture { cutoff_mm } = c.kind {
            let _ = writeln!(
                x,
                "        <Cutoff>{cutoff_mm}</Cutoff>\n        <OtherSurfaceParameter>Sa</OtherSurfaceParameter>"
            );
        }
        let _ = writeln!(x, "      </{e}Nominal>");
    }
    let _ = writeln!(
        x,
        "    </CharacteristicNominals>\n    <CharacteristicItems n=\"{n}\">"
    );
    for (k, c) in chars.iter().enumerate() {
        let e = c.kind.element();
        let _ = write!(
            x,
            "      <{e}Item id=\"{}\">\n        <Name>{}</Name>\n        <FeatureItemIds n=\"1\">\n          <Id>{fitem}</Id>\n        </FeatureItemIds>\n{}",
            citems[k],
            esc(&c.name),
            ids.device_ids("        ")
        );
        let _ = writeln!(
            x,
            "        <CharacteristicNominalId>{}</CharacteristicNominalId>\n      </{e}Item>",
            cnoms[k]
        );
    }
    let _ = writeln!(x, "    </CharacteristicItems>\n  </Characteristics>");
}

fn results(x: &mut String, ids: &Ids, about: &About, chars: &[Characteristic], p: &Processed) {
    let (results_id, fmeas, fitem, pset) = (ids.results_id, ids.fmeas, ids.fitem, ids.pset);
    let (sha, grid) = (about.sha, &about.grid_id);
    // Results: the measured points with their normal residuals, and every
    // characteristic's value and status.
    let _ = writeln!(
        x,
        "  <Results>\n    <MeasurementResultsSet n=\"1\">\n      <MeasurementResults id=\"{results_id}\">"
    );
    // The notes on the results: why they were not evaluated, and every
    // warning (QIF has no warning element; an attribute is its note).
    let mut notes: Vec<String> = Vec::new();
    if let Some(reason) = about.reason {
        notes.push(format!(
            "          <AttributeStr name=\"freeformd verdict\" value=\"NOT_EVALUATED: {}\"/>",
            esc(reason)
        ));
    }
    for w in about.warnings {
        notes.push(format!(
            "          <AttributeStr name=\"freeformd warning\" value=\"{}: {}\"/>",
            w.kind.as_str(),
            esc(&w.message)
        ));
    }
    if !notes.is_empty() {
        let _ = writeln!(
            x,
            "        <Attributes n=\"{}\">\n{}\n        </Attributes>",
            notes.len(),
            notes.join("\n")
        );
    }
    x.push_str("        <InspectionTraceability>\n");
    if let Some(g) = about.grid {
        let _ = writeln!(
            x,
            "          <ReportNumber>{}</ReportNumber>\n          <InspectionStart>{}</InspectionStart>\n          <InspectionEnd>{}</InspectionEnd>",
            g.grid_id,
            esc(&g.started),
            esc(&g.ended)
        );
    }
    let _ = writeln!(
        x,
        "          <InspectionSoftwareItems>\n            <AnalysisSoftware n=\"1\">\n              <Id>{}</Id>\n            </AnalysisSoftware>\n          </InspectionSoftwareItems>\n        </InspectionTraceability>",
        ids.software
    );
    let _ = writeln!(
        x,
        "        <ThisResultsInstanceQPId>{}</ThisResultsInstanceQPId>",
        qpid(&format!("results:{sha}:{grid}"))
    );
    let _ = writeln!(
        x,
        "        <MeasuredFeatures n=\"1\">\n          <OtherSurfaceFeatureMeasurement id=\"{fmeas}\">\n            <FeatureItemId>{fitem}</FeatureItemId>"
    );
    if let Some(when) = about.when() {
        let _ = writeln!(x, "            <TimeStamp>{}</TimeStamp>", esc(when));
    }
    x.push_str(&ids.device_ids("            "));
    let _ = writeln!(
        x,
        "            <PointList n=\"1\">\n              <WholePointSetId>{pset}</WholePointSetId>\n            </PointList>\n          </OtherSurfaceFeatureMeasurement>\n        </MeasuredFeatures>"
    );
    point_set(x, ids, about, p);
    measurements(x, ids, about, chars);
}

/// The lattice triangles over the measured points (1-based indices into
/// the point set): quad (i,j),(i+1,j),(i+1,j+1),(i,j+1) split along
/// (i,j)-(i+1,j+1), a triangle wherever its three nodes were measured, each
/// ordered so its right-hand normal agrees with the surface normal
/// S_u x S_v (i runs along u, j along v).
fn facets(nodes: &[(usize, usize)]) -> Vec<[usize; 3]> {
    let nu = nodes.iter().map(|n| n.0 + 1).max().unwrap_or(0);
    let nv = nodes.iter().map(|n| n.1 + 1).max().unwrap_or(0);
    let mut index = vec![0usize; nu * nv];
    for (k, &(i, j)) in nodes.iter().enumerate() {
        index[i * nv + j] = k + 1;
    }
    let at = |i: usize, j: usize| index[i * nv + j];
    let mut out = Vec::new();
    for i in 0..nu.saturating_sub(1) {
        for j in 0..nv.saturating_sub(1) {
            let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
            if a > 0 && b > 0 && c > 0 {
                out.push([a, b, c]);
            }
            if a > 0 && c > 0 && d > 0 {
                out.push([a, c, d]);
            }
        }
    }
    out
}

/// The lattice of the point set (so `scan::scan_from_qif` reads the
/// document back without being told it): `nu nv` as an `AttributeI2`, and
/// the nodes not measured, as ranges of `i * nv + j`, in an `AttributeStr`.
fn lattice_attributes(x: &mut String, nodes: &[(usize, usize)]) {
    let nu = nodes.iter().map(|n| n.0 + 1).max().unwrap_or(0);
    let nv = nodes.iter().map(|n| n.1 + 1).max().unwrap_or(0);
    let mut measured = vec![false; nu * nv];
    for &(i, j) in nodes {
        measured[i * nv + j] = true;
    }
    let missing: Vec<usize> = (0..nu * nv).filter(|&k| !measured[k]).collect();
    let n = if missing.is_empty() { 1 } else { 2 };
    let _ = writeln!(
        x,
        "            <Attributes n=\"{n}\">\n              <AttributeI2 name=\"{}\" value=\"{nu} {nv}\"/>",
        crate::scan::LATTICE_ATTRIBUTE
    );
    if !missing.is_empty() {
        let _ = writeln!(
            x,
            "              <AttributeStr name=\"{}\" value=\"{}\"/>",
            crate::scan::MISSING_ATTRIBUTE,
            crate::scan::format_ranges(&missing)
        );
    }
    x.push_str("            </Attributes>\n");
}

/// The point set: coordinates, unit normals of the reference surface at
/// the foot points, and the signed normal deviations, one point per line;
/// then the lattice triangles.
fn point_set(x: &mut String, ids: &Ids, about: &About, p: &Processed) {
    let (pset, count) = (ids.pset, p.points.len());
    let _ = writeln!(
        x,
        "        <MeasuredPointSets n=\"1\">\n          <MeasuredPointSet id=\"{pset}\" count=\"{count}\">"
    );
    lattice_attributes(x, &p.nodes);
    // ryu: shortest round-trip digits, several times faster than Display
    // (a 1000 x 1000 lattice is 7 M numbers).
    let mut buf = ryu::Buffer::new();
    let mut list = |x: &mut String, tag: &str, rows: &mut dyn Iterator<Item = &[f64]>| {
        let _ = write!(x, "            <{tag}>");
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
    list(x, "Points", &mut p.points.iter().map(|q| &q[..]));
    list(x, "Normals", &mut p.fit.feet.iter().map(|f| &f.normal[..]));
    // The CMM reports surface points (probe radius compensated).
    x.push_str("            <Compensated>true</Compensated>\n");
    if let Some(d) = ids.device {
        let _ = writeln!(
            x,
            "            <MeasurementDeviceId>{d}</MeasurementDeviceId>"
        );
    }
    if let Some(when) = about.when() {
        let _ = writeln!(x, "            <TimeStamp>{}</TimeStamp>", esc(when));
    }
    list(
        x,
        "Deviations",
        &mut p.fit.feet.iter().map(|f| std::slice::from_ref(&f.residual)),
    );
    let tri = facets(&p.nodes);
    if !tri.is_empty() {
        let _ = write!(
            x,
            "            <NumberOfFacets>{}</NumberOfFacets>\n            <PointIndices count=\"{}\">",
            tri.len(),
            tri.len()
        );
        let mut ib = itoa::Buffer::new();
        for t in &tri {
            x.push_str("\n              ");
            for (k, v) in t.iter().enumerate() {
                if k > 0 {
                    x.push(' ');
                }
                x.push_str(ib.format(*v));
            }
        }
        x.push_str("\n            </PointIndices>\n");
    }
    let _ = writeln!(
        x,
        "          </MeasuredPointSet>\n        </MeasuredPointSets>"
    );
}

fn measurements(x: &mut String, ids: &Ids, about: &About, chars: &[Characteristic]) {
    let (cmeas, citems, fmeas, overall) = (&ids.cmeas, &ids.citems, ids.fmeas, about.overall);
    let n = chars.len();
    let _ = writeln!(
        x,
        "        <MeasuredCharacteristics>\n          <CharacteristicMeasurements n=\"{n}\">"
    );
    let stamp = about
        .when()
        .map(|w| format!("              <TimeStamp>{}</TimeStamp>\n", esc(w)))
        .unwrap_or_default();
    for (k, c) in chars.iter().enumerate() {
        let e = c.kind.element();
        let value = match c.kind {
            Kind::SurfaceTexture { .. } => "RoughnessAverageValue",
            Kind::UserDefinedLinear => "Value",
        };
        let _ = writeln!(
            x,
            "            <{e}Measurement id=\"{}\">\n              <Status>\n                <CharacteristicStatusEnum>{}</CharacteristicStatusEnum>\n              </Status>\n              <CharacteristicItemId>{}</CharacteristicItemId>\n{stamp}              <FeatureMeasurementIds n=\"1\">\n                <Id>{fmeas}</Id>\n              </FeatureMeasurementIds>\n{}              <{value}>{}</{value}>\n            </{e}Measurement>",
            cmeas[k],
            c.status,
            citems[k],
            ids.device_ids("              "),
            c.value
        );
    }
    let _ = writeln!(
        x,
        "          </CharacteristicMeasurements>\n        </MeasuredCharacteristics>\n        <InspectionStatus>\n          <InspectionStatusEnum>{overall}</InspectionStatusEnum>\n        </InspectionStatus>"
    );
    let (Some(id), Some(serial)) = (ids.component, about.serial) else {
        x.push_str("      </MeasurementResults>\n    </MeasurementResultsSet>\n  </Results>\n</QIFDocument>\n");
        return;
    };
    // The part measured, by its serial (QIFResults: ActualComponentIds
    // of the results, the component in ActualComponentSets).
    let _ = writeln!(
        x,
        "        <ActualComponentIds n=\"1\">\n          <Id>{id}</Id>\n        </ActualComponentIds>\n      </MeasurementResults>\n    </MeasurementResultsSet>\n    <ActualComponentSets n=\"1\">\n      <ActualComponentSet n=\"1\">\n        <ActualComponent id=\"{id}\">\n          <SerialNumber>{}</SerialNumber>\n          <Status>\n            <InspectionStatusEnum>{overall}</InspectionStatusEnum>\n          </Status>\n        </ActualComponent>\n      </ActualComponentSet>\n    </ActualComponentSets>\n  </Results>\n</QIFDocument>",
        esc(serial)
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn facets_cover_the_measured_quads_and_skip_holes() {
        // 3 x 3 lattice without its centre: no triangle uses node (1, 1).
        let nodes: Vec<(usize, usize)> = (0..3)
            .flat_map(|i| (0..3).map(move |j| (i, j)))
            .filter(|&n| n != (1, 1))
            .collect();
        // Only two of the eight triangles avoid the centre; points are
        // numbered 1..8 in (i, j) order without it.
        assert_eq!(facets(&nodes), [[2, 5, 3], [4, 6, 7]]);
        let full: Vec<(usize, usize)> = (0..3).flat_map(|i| (0..3).map(move |j| (i, j))).collect();
        let t = facets(&full);
        assert_eq!(t.len(), 8);
        // (0,0),(1,0),(1,1) are points 1, 4, 5 (1-based, (i, j) order).
        assert_eq!(t[0], [1, 4, 5]);
        assert!(t.iter().flatten().all(|&k| (1..=9).contains(&k)));
    }

    #[test]
    fn control_characters_never_reach_the_document() {
        assert_eq!(esc("a\u{1}b<&\"\n"), "a b&lt;&amp;&quot;\n");
    }
}
