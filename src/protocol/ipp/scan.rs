//! The I++ DME scanning commands and replies (specification 1.4.3, §11.1.2
//! and §11.2.5–11.2.8) as the lattice scan uses them: one `ScanOnCurve` a
//! lattice row with one reported point a nominal. Pure: no I/O.
//!
//! A scan reply has no names: each `#` line is bare numbers in the order
//! `OnScanReport` set, and a server may block several points in one line
//! (§11.1.2: "the number of values in a return string must be multiple of
//! the definition done by OnScanReport"). So the client must know the
//! order it asked for, and a count that is not a multiple is refused whole
//! rather than shifted into the wrong fields.

use std::fmt;

use super::{fmt_number, parse_items, Item};

/// A property a scan can report (§11.1.2: what `Get` allows, and IJK, ER, Q).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScanField {
    X,
    Y,
    Z,
    /// The direction from the surface to the tip centre: three values.
    Ijk,
    /// The effective radius of the tip.
    Er,
    /// Quality, 0 (good) to 100 (a bad point).
    Q,
}

impl ScanField {
    pub const ALL: [ScanField; 6] = [
        ScanField::X,
        ScanField::Y,
        ScanField::Z,
        ScanField::Ijk,
        ScanField::Er,
        ScanField::Q,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ScanField::X => "X",
            ScanField::Y => "Y",
            ScanField::Z => "Z",
            ScanField::Ijk => "IJK",
            ScanField::Er => "ER",
            ScanField::Q => "Q",
        }
    }

    /// How many numbers the field takes in a reply line.
    pub fn width(self) -> usize {
        match self {
            ScanField::Ijk => 3,
            _ => 1,
        }
    }

    fn from_name(name: &str) -> Option<ScanField> {
        ScanField::ALL.into_iter().find(|f| f.name() == name)
    }
}

/// Why a scan command or reply was refused.
#[derive(Clone, Debug, PartialEq)]
pub enum ScanError {
    /// The line or command is not of the grammar.
    Syntax(String),
    /// `OnScanReport` without X, Y or Z, or with a field twice.
    BadFormat(String),
    /// A value that is not a finite number (NaN, inf, a name).
    NotANumber { index: usize, text: String },
    /// A `#` line whose count is not a multiple of the report's width.
    Ragged { values: usize, width: usize },
    /// A reply with another number of points than nominals sent.
    Count { nominals: usize, points: usize },
    /// A value out of its range (a zero IJK, a negative ER or Q).
    OutOfRange(String),
}

impl fmt::Display for ScanError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ScanError::Syntax(s) => write!(f, "the scan line is not of the grammar: {s}"),
            ScanError::BadFormat(s) => write!(f, "the scan report format is not usable: {s}"),
            ScanError::NotANumber { index, text } => write!(
                f,
                "value {} of the scan line, {text:?}, is not a finite number",
                index + 1
            ),
            ScanError::Ragged { values, width } => write!(
                f,
                "a scan line of {values} values is not a whole number of points \
                 of {width} values each (OnScanReport's order)"
            ),
            ScanError::Count { nominals, points } => write!(
                f,
                "the scan of {nominals} nominal points returned {points} points \
                 (AtNominals(1) asks for exactly one a nominal)"
            ),
            ScanError::OutOfRange(s) => write!(f, "a scanned point is out of range: {s}"),
        }
    }
}

impl std::error::Error for ScanError {}

/// The fields of a scan reply in `OnScanReport` order: X, Y and Z each
/// once, the others at most once.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ScanFormat {
    fields: Vec<ScanField>,
}

impl ScanFormat {
    /// What the client asks for first: `OnScanReport(X(), Y(), Z(), IJK(), ER(), Q())`.
    pub fn full() -> ScanFormat {
        ScanFormat {
            fields: ScanField::ALL.to_vec(),
        }
    }

    /// What a server uses after `StartSession` (X, Y, Z, Q).
    pub fn session_default() -> ScanFormat {
        ScanFormat {
            fields: vec![ScanField::X, ScanField::Y, ScanField::Z, ScanField::Q],
        }
    }

    pub fn new(fields: Vec<ScanField>) -> Result<ScanFormat, ScanError> {
        for f in ScanField::ALL {
            let n = fields.iter().filter(|g| **g == f).count();
            let needed = matches!(f, ScanField::X | ScanField::Y | ScanField::Z);
            if n > 1 || (needed && n == 0) {
                return Err(ScanError::BadFormat(format!(
                    "{} appears {n} times (X, Y and Z once each, the others at most once)",
                    f.name()
                )));
            }
        }
        Ok(ScanFormat { fields })
    }

    /// The same order less `field` (a server refused it).
    pub fn without(&self, field: ScanField) -> Result<ScanFormat, ScanError> {
        ScanFormat::new(
            self.fields
                .iter()
                .copied()
                .filter(|f| *f != field)
                .collect(),
        )
    }

    pub fn fields(&self) -> &[ScanField] {
        &self.fields
    }

    pub fn has(&self, field: ScanField) -> bool {
        self.fields.contains(&field)
    }

    /// Numbers a point takes in a reply line.
    pub fn width(&self) -> usize {
        self.fields.iter().map(|f| f.width()).sum()
    }

    /// `OnScanReport(X(), Y(), Z(), IJK(), ER(), Q())`.
    pub fn command(&self) -> String {
        let names: Vec<String> = self
            .fields
            .iter()
            .map(|f| format!("{}()", f.name()))
            .collect();
        format!("OnScanReport({})", names.join(", "))
    }

    /// Reads `OnScanReport`'s arguments (the server's side); a property it
    /// does not know is named in the error (the specification's "Bad
    /// property").
    pub fn from_args(args: &[Item]) -> Result<ScanFormat, ScanError> {
        let fields = args
            .iter()
            .map(|a| match a {
                Item::Call(name, inner) if inner.is_empty() => ScanField::from_name(name)
                    .ok_or_else(|| {
                        ScanError::BadFormat(format!("{name}() is not a scan property"))
                    }),
                other => Err(ScanError::BadFormat(format!("{other:?} is not NAME()"))),
            })
            .collect::<Result<Vec<_>, _>>()?;
        ScanFormat::new(fields)
    }

    /// Formats points as `#` line data, `per_line` points a line (the
    /// server's side; at least one a line).
    pub fn data_lines(&self, points: &[ScanPoint], per_line: usize) -> Vec<String> {
        points
            .chunks(per_line.max(1))
            .map(|chunk| {
                let values: Vec<String> = chunk
                    .iter()
                    .flat_map(|p| self.values(p))
                    .map(fmt_number)
                    .collect();
                values.join(", ")
            })
            .collect()
    }

    fn values(&self, p: &ScanPoint) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.width());
        for f in &self.fields {
            match f {
                ScanField::X => out.push(p.xyz[0]),
                ScanField::Y => out.push(p.xyz[1]),
                ScanField::Z => out.push(p.xyz[2]),
                ScanField::Ijk => out.extend(p.ijk.unwrap_or([0.0, 0.0, 1.0])),
                ScanField::Er => out.push(p.er.unwrap_or(0.0)),
                ScanField::Q => out.push(p.q.unwrap_or(0.0)),
            }
        }
        out
    }

    /// One point from `width()` values in this order.
    fn point(&self, v: &[f64]) -> Result<ScanPoint, ScanError> {
        let mut p = ScanPoint::default();
        let mut at = 0;
        for f in &self.fields {
            match f {
                ScanField::X => p.xyz[0] = v[at],
                ScanField::Y => p.xyz[1] = v[at],
                ScanField::Z => p.xyz[2] = v[at],
                ScanField::Ijk => p.ijk = Some([v[at], v[at + 1], v[at + 2]]),
                ScanField::Er => p.er = Some(v[at]),
                ScanField::Q => p.q = Some(v[at]),
            }
            at += f.width();
        }
        p.check()?;
        Ok(p)
    }
}

/// A reported scan point: the tip centre (machine or part coordinates, as
/// the session's csy), and what else `OnScanReport` asked for.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ScanPoint {
    pub xyz: [f64; 3],
    pub ijk: Option<[f64; 3]>,
    pub er: Option<f64>,
    pub q: Option<f64>,
}

/// Q from which a point is bad (§11.1.2: "a value of 100 marks bad points").
pub const BAD_QUALITY: f64 = 100.0;

impl ScanPoint {
    /// Q ≥ 100: its coordinates are not to be used.
    pub fn is_bad(&self) -> bool {
        self.q.is_some_and(|q| q >= BAD_QUALITY)
    }

    /// The surface point: the centre less the radius along IJK (the
    /// nominal normal where IJK was not reported, `radius` where ER was not).
    pub fn surface(&self, nominal_normal: [f64; 3], radius: f64) -> [f64; 3] {
        let n = self.ijk.and_then(unit).unwrap_or(nominal_normal);
        let r = self.er.unwrap_or(radius);
        [0, 1, 2].map(|a| self.xyz[a] - r * n[a])
    }

    fn check(&self) -> Result<(), ScanError> {
        if let Some(q) = self.q.filter(|q| *q < 0.0) {
            return Err(ScanError::OutOfRange(format!("Q {q} is below 0")));
        }
        if let Some(r) = self.er.filter(|r| *r < 0.0) {
            return Err(ScanError::OutOfRange(format!("ER {r} is below 0")));
        }
        match self.ijk {
            Some(v) if !self.is_bad() && unit(v).is_none() => {
                Err(ScanError::OutOfRange(format!("IJK {v:?} has no direction")))
            }
            _ => Ok(()),
        }
    }
}

fn unit(v: [f64; 3]) -> Option<[f64; 3]> {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    (n > 1e-9).then(|| v.map(|c| c / n))
}

/// The points of one scan reply, gathered a `#` line at a time.
#[derive(Clone, Debug)]
pub struct ScanCollector {
    format: ScanFormat,
    points: Vec<ScanPoint>,
}

/// `values` numbers are a whole number of points of `width` values, at
/// least one: anything else is [`ScanError::Ragged`].
fn whole_points(values: usize, width: usize) -> Result<(), ScanError> {
    match values != 0 && values.is_multiple_of(width) {
        true => Ok(()),
        false => Err(ScanError::Ragged { values, width }),
    }
}

impl ScanCollector {
    pub fn new(format: ScanFormat) -> ScanCollector {
        ScanCollector {
            format,
            points: Vec::new(),
        }
    }

    /// Adds a `#` line's data. A refused line adds nothing.
    pub fn push_line(&mut self, data: &str) -> Result<(), ScanError> {
        let values = scan_values(data)?;
        let width = self.format.width();
        whole_points(values.len(), width)?;
        let points = values
            .chunks(width)
            .map(|v| self.format.point(v))
            .collect::<Result<Vec<_>, _>>()?;
        self.points.extend(points);
        Ok(())
    }

    /// The points, when there is exactly one a nominal.
    pub fn finish(self, nominals: usize) -> Result<Vec<ScanPoint>, ScanError> {
        if self.points.len() != nominals {
            return Err(ScanError::Count {
                nominals,
                points: self.points.len(),
            });
        }
        Ok(self.points)
    }
}

/// A `#` line's bare numbers; anything else is named.
fn scan_values(data: &str) -> Result<Vec<f64>, ScanError> {
    let items = parse_items(data).map_err(|e| ScanError::Syntax(e.to_string()))?;
    items
        .iter()
        .enumerate()
        .map(|(index, item)| {
            item.number().ok_or_else(|| ScanError::NotANumber {
                index,
                text: match item {
                    Item::Name(s) | Item::Str(s) => s.clone(),
                    other => format!("{other:?}"),
                },
            })
        })
        .collect()
}

/// `ScanOnCurveDensity(AtNominals(1))`: one reported point a nominal.
pub fn density_at_nominals() -> String {
    "ScanOnCurveDensity(AtNominals(1))".to_string()
}

/// `SetProp(Tool.ScanPar.Speed(v))`, mm/s.
pub fn scan_speed(v: f64) -> String {
    format!("SetProp(Tool.ScanPar.Speed({}))", fmt_number(v))
}

/// `ScanOnCurveHint(Deviation, MinRadiusOfCurvature)`.
pub fn scan_on_curve_hint(deviation: f64, min_radius: f64) -> String {
    format!(
        "ScanOnCurveHint({}, {})",
        fmt_number(deviation),
        fmt_number(min_radius)
    )
}

/// A nominal point of a curve: on the surface (`tag` +1) or not (-1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CurvePoint {
    pub p: [f64; 3],
    pub n: [f64; 3],
    pub on_surface: bool,
}

/// `ScanOnCurve(Closed(0), Format(X(), Y(), Z(), IJK(), tag), Data(x1, y1,
/// z1, i1, j1, k1, 1, ...))`: an open curve through surface points
/// (§11.2.7: tag +1 on the surface; the example's 0 is not a valid tag).
pub fn scan_on_curve(points: &[([f64; 3], [f64; 3])]) -> String {
    let data: Vec<String> = points
        .iter()
        .flat_map(|(p, n)| p.iter().chain(n.iter()).copied().map(fmt_number))
        .collect::<Vec<_>>()
        .chunks(6)
        .map(|c| format!("{}, 1", c.join(", ")))
        .collect();
    format!(
        "ScanOnCurve(Closed(0), Format(X(), Y(), Z(), IJK(), tag), Data({}))",
        data.join(", ")
    )
}

/// A parsed `ScanOnCurve` (the server's side).
#[derive(Clone, Debug, PartialEq)]
pub struct Curve {
    pub closed: bool,
    pub points: Vec<CurvePoint>,
}

impl Curve {
    /// Reads `Closed(b), Format(X(), Y(), Z(), IJK(), tag[, pi, pj, pk[, si,
    /// sj, sk]]), Data(...)`; the optional tool directions are read past.
    pub fn from_args(args: &[Item]) -> Result<Curve, ScanError> {
        let bad = |s: &str| ScanError::Syntax(format!("ScanOnCurve: {s}"));
        let [Item::Call(c, closed), Item::Call(f, format), Item::Call(d, data)] = args else {
            return Err(bad("expected Closed(..), Format(..), Data(..)"));
        };
        if (c.as_str(), f.as_str(), d.as_str()) != ("Closed", "Format", "Data") {
            return Err(bad(
                "expected Closed(..), Format(..), Data(..) in that order",
            ));
        }
        let closed = match closed.as_slice() {
            [Item::Number(v)] if *v == 0.0 || *v == 1.0 => *v == 1.0,
            _ => return Err(bad("Closed takes 0 or 1")),
        };
        let width = curve_width(format).ok_or_else(|| {
            bad("Format is not X(), Y(), Z(), IJK(), tag[, pi, pj, pk[, si, sj, sk]]")
        })?;
        let values: Option<Vec<f64>> = data.iter().map(Item::number).collect();
        let values = values.ok_or_else(|| bad("Data holds a value that is not a number"))?;
        whole_points(values.len(), width)?;
        let points = values
            .chunks(width)
            .map(|v| match v[6] {
                t if t == 1.0 || t == -1.0 => Ok(CurvePoint {
                    p: [v[0], v[1], v[2]],
                    n: [v[3], v[4], v[5]],
                    on_surface: t == 1.0,
                }),
                t => Err(bad(&format!("tag {t} is neither +1 nor -1"))),
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Curve { closed, points })
    }
}

/// Numbers a nominal takes under a `Format(..)`: 7, 10 or 13.
fn curve_width(format: &[Item]) -> Option<usize> {
    let names: Vec<&str> = format
        .iter()
        .map(|i| match i {
            Item::Call(n, a) if a.is_empty() => Some(n.as_str()),
            Item::Name(n) => Some(n.as_str()),
            _ => None,
        })
        .collect::<Option<_>>()?;
    let base = ["X", "Y", "Z", "IJK", "tag"];
    let tail = [["pi", "pj", "pk"], ["si", "sj", "sk"]].concat();
    if names.len() < base.len() || names[..5] != base {
        return None;
    }
    let extra = &names[5..];
    (matches!(extra.len(), 0 | 3 | 6) && extra == &tail[..extra.len()]).then(|| 7 + extra.len())
}

#[cfg(test)]
mod tests {
    use super::super::{parse_command, parse_response, Reply, Tag};
    use super::*;
    use proptest::prelude::*;

    fn full_collector() -> ScanCollector {
        ScanCollector::new(ScanFormat::full())
    }

    #[test]
    fn the_commands_have_the_specifications_text() {
        assert_eq!(
            ScanFormat::full().command(),
            "OnScanReport(X(), Y(), Z(), IJK(), ER(), Q())"
        );
        assert_eq!(density_at_nominals(), "ScanOnCurveDensity(AtNominals(1))");
        assert_eq!(scan_speed(12.5), "SetProp(Tool.ScanPar.Speed(12.5))");
        assert_eq!(scan_on_curve_hint(0.01, 0.5), "ScanOnCurveHint(0.01, 0.5)");
        assert_eq!(
            scan_on_curve(&[
                ([10.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
                ([22.0, 0.5, -1.0], [0.0, 0.6, 0.8])
            ]),
            "ScanOnCurve(Closed(0), Format(X(), Y(), Z(), IJK(), tag), \
             Data(10, 0, 0, 0, 0, 1, 1, 22, 0.5, -1, 0, 0.6, 0.8, 1))"
        );
    }

    #[test]
    fn a_scan_on_curve_command_reads_back_as_its_nominals() {
        let nominals = [
            ([10.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
            ([22.0, 0.5, -1.0], [0.0, 0.6, 0.8]),
        ];
        let line = format!("00017 {}", scan_on_curve(&nominals));
        let cmd = parse_command(&line).unwrap();
        assert_eq!(cmd.name, "ScanOnCurve");
        let curve = Curve::from_args(&cmd.args).unwrap();
        assert!(!curve.closed);
        let back: Vec<_> = curve.points.iter().map(|c| (c.p, c.n)).collect();
        assert_eq!(back, nominals);
        assert!(curve.points.iter().all(|c| c.on_surface));
    }

    #[test]
    fn the_specifications_example_curve_with_tool_directions_is_read() {
        let line = "00017 ScanOnCurve(Closed(0),Format(X(),Y(),Z(),IJK(),tag,pi,pj,pk),\
                    Data(10.0,0.0,0.0,0,0,1,1,0,0,1,22.0,0.0,0.0,0,0,1,-1,0,0,1))";
        let cmd = parse_command(line).unwrap();
        let curve = Curve::from_args(&cmd.args).unwrap();
        assert_eq!(curve.points.len(), 2);
        assert!(!curve.points[1].on_surface);
    }

    #[test]
    fn the_examples_tag_zero_is_refused_with_a_sentence() {
        let line = "00017 ScanOnCurve(Closed(0),Format(X(),Y(),Z(),IJK(),tag),Data(1,2,3,0,0,1,0))";
        let cmd = parse_command(line).unwrap();
        let e = Curve::from_args(&cmd.args).unwrap_err();
        assert!(e.to_string().contains("tag 0 is neither +1 nor -1"), "{e}");
    }

    #[test]
    fn the_specifications_blocked_reply_lines_parse() {
        // §11.2.8 with OnScanReport(X(), Y(), Z(), IJK(), Q()): one point,
        // then two blocked in one line, `#` without a space after it.
        let format = ScanFormat::new(vec![
            ScanField::X,
            ScanField::Y,
            ScanField::Z,
            ScanField::Ijk,
            ScanField::Q,
        ])
        .unwrap();
        let mut c = ScanCollector::new(format);
        for line in [
            "00017 #10.0,0.0,1.5,0.001,0.002,0.999,0.01",
            "00017 # 11.0,0.0,1.5,0.001,0.002,0.999,0.01,12.02,0.0,1.501,0,0,1,0",
        ] {
            let Reply::Data(d) = parse_response(line).unwrap().reply else {
                panic!("not data");
            };
            c.push_line(&d).unwrap();
        }
        let pts = c.finish(3).unwrap();
        assert_eq!(pts[2].xyz, [12.02, 0.0, 1.501]);
        assert_eq!(pts[0].q, Some(0.01));
        assert_eq!(pts[0].er, None);
        let t = parse_response("00017 %").unwrap();
        assert_eq!((t.tag, t.reply), (Tag::Command(17), Reply::Done));
    }

    #[test]
    fn a_line_of_too_few_or_too_many_values_is_refused_and_adds_nothing() {
        let mut c = full_collector();
        let e = c.push_line("1, 2, 3, 0, 0, 1, 0.5").unwrap_err();
        assert_eq!(
            e,
            ScanError::Ragged {
                values: 7,
                width: 8
            }
        );
        assert!(e
            .to_string()
            .contains("7 values is not a whole number of points of 8"));
        let e = c.push_line("1, 2, 3, 0, 0, 1, 0.5, 0, 9").unwrap_err();
        assert_eq!(
            e,
            ScanError::Ragged {
                values: 9,
                width: 8
            }
        );
        assert_eq!(c.finish(0).unwrap(), vec![]);
    }

    #[test]
    fn nan_or_infinity_in_a_reply_is_refused_by_position() {
        for (line, at) in [
            ("1, 2, NaN, 0, 0, 1, 0.5, 0", "value 3"),
            ("1, 2, 3, 0, 0, 1, inf, 0", "value 7"),
            ("1, 2, 3, 0, 0, 1e999, 0.5, 0", "not a number"),
        ] {
            let mut c = full_collector();
            let e = c.push_line(line).unwrap_err();
            assert!(e.to_string().contains(at), "{line}: {e}");
            assert_eq!(c.finish(0).unwrap(), vec![], "{line}");
        }
    }

    #[test]
    fn a_reply_with_another_count_than_nominals_is_refused() {
        let mut c = full_collector();
        c.push_line("1, 2, 3, 0, 0, 1, 0.5, 0").unwrap();
        let e = c.clone().finish(2).unwrap_err();
        assert!(
            e.to_string().contains("2 nominal points returned 1 points"),
            "{e}"
        );
        assert_eq!(c.finish(1).unwrap().len(), 1);
    }

    #[test]
    fn q_of_100_or_more_is_a_bad_point_and_negative_values_are_refused() {
        let mut c = full_collector();
        c.push_line("1, 2, 3, 0, 0, 0, 0.5, 100, 1, 2, 3, 0, 0, 1, 0.5, 99.9")
            .unwrap();
        let pts = c.finish(2).unwrap();
        assert!(pts[0].is_bad());
        assert!(!pts[1].is_bad());
        for line in [
            "1, 2, 3, 0, 0, 1, 0.5, -1",
            "1, 2, 3, 0, 0, 1, -0.5, 0",
            "1, 2, 3, 0, 0, 0, 0.5, 0",
        ] {
            assert!(full_collector().push_line(line).is_err(), "{line}");
        }
    }

    #[test]
    fn the_surface_point_is_the_centre_less_the_radius_along_ijk() {
        let p = ScanPoint {
            xyz: [1.0, 2.0, 3.5],
            ijk: Some([0.0, 0.0, 2.0]),
            er: Some(0.5),
            q: Some(0.0),
        };
        assert_eq!(p.surface([1.0, 0.0, 0.0], 9.0), [1.0, 2.0, 3.0]);
        let bare = ScanPoint {
            ijk: None,
            er: None,
            ..p
        };
        assert_eq!(bare.surface([1.0, 0.0, 0.0], 0.5), [0.5, 2.0, 3.5]);
    }

    #[test]
    fn a_server_reads_on_scan_report_and_refuses_unknown_properties() {
        let cmd = parse_command("00003 OnScanReport(X(), Y(), Z(), IJK(), ER(), Q())").unwrap();
        assert_eq!(
            ScanFormat::from_args(&cmd.args).unwrap(),
            ScanFormat::full()
        );
        let cmd = parse_command("00003 OnScanReport(X(), Y(), Z(), Tool.A())").unwrap();
        let e = ScanFormat::from_args(&cmd.args).unwrap_err();
        assert!(
            e.to_string().contains("Tool.A() is not a scan property"),
            "{e}"
        );
        let cmd = parse_command("00003 OnScanReport(X(), Y(), IJK())").unwrap();
        assert!(ScanFormat::from_args(&cmd.args).is_err());
        assert_eq!(
            ScanFormat::full().without(ScanField::Er).unwrap().width(),
            7
        );
        assert!(ScanFormat::full().without(ScanField::X).is_err());
    }

    fn arb_point() -> impl Strategy<Value = ScanPoint> {
        let c = -1.0e3..1.0e3f64;
        (
            [c.clone(), c.clone(), c],
            prop::sample::select(vec![[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, -1.0, 0.0]]),
            0.0..5.0f64,
            prop::sample::select(vec![0.0, 12.0, 100.0]),
        )
            .prop_map(|(xyz, ijk, er, q)| ScanPoint {
                xyz,
                ijk: Some(ijk),
                er: Some(er),
                q: Some(q),
            })
    }

    proptest! {
        #[test]
        fn any_blocking_of_the_same_points_parses_to_the_same_points(
            points in prop::collection::vec(arb_point(), 1..40),
            per_line in 1usize..12,
            drop_er in any::<bool>(),
        ) {
            let format = if drop_er {
                ScanFormat::full().without(ScanField::Er).unwrap()
            } else {
                ScanFormat::full()
            };
            let mut one = ScanCollector::new(format.clone());
            for line in format.data_lines(&points, 1) {
                one.push_line(&line).unwrap();
            }
            let mut blocked = ScanCollector::new(format.clone());
            for line in format.data_lines(&points, per_line) {
                let wire = format!("00017 # {line}");
                let Reply::Data(d) = parse_response(&wire).unwrap().reply else {
                    panic!("not data");
                };
                blocked.push_line(&d).unwrap();
            }
            let one = one.finish(points.len()).unwrap();
            let blocked = blocked.finish(points.len()).unwrap();
            prop_assert_eq!(&one, &blocked);
            for (p, q) in points.iter().zip(&blocked) {
                for a in 0..3 {
                    prop_assert!((p.xyz[a] - q.xyz[a]).abs() < 1e-9, "{:?} {:?}", p.xyz, q.xyz);
                }
                prop_assert_eq!(p.q, q.q);
            }
        }
    }
}
