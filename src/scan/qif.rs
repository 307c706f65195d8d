//! The QIF 3.0 Results reader: the measured points of a QIF document (text
//! in, [`Scan`] out; no I/O).
//!
//! Measuring programs (Calypso, PC-DMIS, the CheckMate sample in
//! `../shared/qif3/`) write the points of a scanned surface as a
//! `MeasuredPointSet` (`count` points, `Points` holding `3 × count`
//! doubles), or a lattice probed point by point as one
//! `PointFeatureMeasurement` per node (its `Location`). The reader takes
//! every `MeasuredPointSet` in document order; only a document without one
//! is read from its point-feature measurements (a document with both holds
//! the scan in its sets; the single points are then other features).
//!
//! QIF does not say which lattice node a point is, so the caller gives the
//! lattice size and order (`[folder] lattice`/`order`, `process
//! --lattice --order`), and the points must fill it exactly. A document
//! freeformd wrote says it itself: its point set carries the attributes
//! [`LATTICE_ATTRIBUTE`] (`nu nv`) and, when nodes were not measured,
//! [`MISSING_ATTRIBUTE`] (their indices `i · nv + j`, as ranges `a-b`); its
//! points are the measured nodes in `(i, j)` order. So the round trip needs
//! no lattice, and gives back every node bit for bit (freeformd writes the
//! shortest round-trip digits).
//!
//! Lengths are converted to mm from the unit the document declares: a
//! point's `linearUnit`, else the point set's `Units`, else
//! `FileUnits/PrimaryUnits/LinearUnit`. A unit is known by its
//! `UnitConversion/Factor` to metres, or by its name (mm, cm, m, µm, inch,
//! foot) when it has none. A document that declares no length unit is
//! refused rather than guessed as mm or inch.
//!
//! Limits: at most [`MAX_QIF_BYTES`] of text, [`MAX_XML_DEPTH`] levels of
//! nested elements (counted on the text before it is parsed: the parser
//! recurses once per level, so a 40 KB file of a few thousand nested
//! elements would overflow the reading thread's stack and abort the
//! process), [`MAX_XML_NODES`] XML nodes (checked while parsing, so a
//! document of a million tiny elements does not become a gigabyte tree),
//! [`MAX_NODES`] points and lattice nodes; no DTD (so no entity expansion).

use super::{Scan, MAX_INPUT_BYTES, MAX_NODES};
use crate::protocol::cmml::ScanOrder;
use roxmltree::{Document, Node, ParsingOptions};
use std::fmt;

/// The QIF 3.0 namespace every element read must be in.
const NAMESPACE: &str = "http://qifstandards.org/xsd/qif3";

/// Largest QIF text read: the bound of every scan file (1 GiB).
pub const MAX_QIF_BYTES: usize = MAX_INPUT_BYTES as usize;

/// Most XML nodes (elements, text, attributes' owners) a document may
/// have: 8 Mi, about 60 bytes of tree each, so half a gigabyte at most. A
/// point set is a handful of nodes whatever its size; a point-feature
/// measurement is about ten, so this allows lattices of some 800 000 single
/// points.
pub const MAX_XML_NODES: u32 = 1 << 23;

/// Deepest nesting of elements a document may have. QIF documents nest a
/// dozen levels or so (freeformd's own: 7); `roxmltree` spends a few
/// hundred bytes of stack per level, so 256 levels stay far inside the
/// smallest thread stack the daemon runs a reader on.
pub const MAX_XML_DEPTH: usize = 256;

/// Attribute (`AttributeI2`, value `nu nv`) of the point set freeformd
/// writes: the lattice its points are on.
pub const LATTICE_ATTRIBUTE: &str = "freeformd lattice";

/// Attribute (`AttributeStr`) of the point set freeformd writes when nodes
/// were not measured: their indices `i · nv + j`, ascending, as `a` or
/// `a-b` (inclusive) separated by spaces.
pub const MISSING_ATTRIBUTE: &str = "freeformd missing nodes";

/// Where the points were found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PointSource {
    PointSets,
    PointFeatures,
}

impl fmt::Display for PointSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PointSource::PointSets => "MeasuredPointSet",
            PointSource::PointFeatures => "PointFeatureMeasurement",
        })
    }
}

/// Why a QIF document gave no scan. Displays as a sentence.
#[derive(Clone, Debug, PartialEq)]
pub enum QifReadError {
    TooLarge {
        bytes: usize,
    },
    /// Not well-formed XML (the parser's message, with line and column).
    Xml(String),
    TooManyXmlNodes,
    /// Elements nested deeper than [`MAX_XML_DEPTH`]; `line` is where the
    /// first element past it opens.
    TooDeep {
        line: usize,
    },
    NotQif {
        root: String,
    },
    NoPoints,
    /// Points, but no lattice from the caller or the document.
    NoLattice {
        points: usize,
        source: PointSource,
    },
    TooManyPoints {
        points: usize,
    },
    /// A `MeasuredPointSet` whose `count` is missing or not a number.
    NoCount {
        line: u32,
    },
    /// `count` says one number of points, `Points` holds another.
    CountMismatch {
        line: u32,
        count: usize,
        numbers: usize,
    },
    /// A point set with `BinaryPoints` only.
    BinaryPoints {
        line: u32,
    },
    /// A point-feature measurement without a `Location`.
    NoLocation {
        line: u32,
    },
    /// A `Location` that is not three numbers.
    NotAPoint {
        line: u32,
        numbers: usize,
    },
    BadNumber {
        line: u32,
        text: String,
    },
    NotFinite {
        line: u32,
    },
    NoUnit,
    UnknownUnit {
        name: String,
    },
    /// A unit whose conversion freeformd cannot apply or that contradicts
    /// its name.
    BadUnit {
        name: String,
        why: String,
    },
    BadAttribute {
        name: &'static str,
        value: String,
    },
    BadLattice {
        nu: usize,
        nv: usize,
    },
    /// The caller's lattice is not the one the document declares.
    ConflictingLattice {
        given: [usize; 2],
        declared: [usize; 2],
    },
    /// The points do not fill the lattice.
    LatticeMismatch {
        points: usize,
        nu: usize,
        nv: usize,
        missing: usize,
    },
}

impl fmt::Display for QifReadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use QifReadError as E;
        match self {
            E::TooLarge { bytes } => write!(
                f,
                "the QIF document is {bytes} bytes, more than the {MAX_QIF_BYTES} a scan file may have"
            ),
            E::Xml(e) => write!(f, "the file is not well-formed XML: {e}"),
            E::TooManyXmlNodes => write!(
                f,
                "the QIF document has more than {MAX_XML_NODES} XML nodes, more than a scan may have"
            ),
            E::TooDeep { line } => write!(
                f,
                "line {line}: the elements nest more than {MAX_XML_DEPTH} deep; a QIF document nests a few dozen at most, so this is not one freeformd reads"
            ),
            E::NotQif { root } => write!(
                f,
                "this is XML but not a QIF 3.0 document: its root element is {root}, not QIFDocument in namespace {NAMESPACE}"
            ),
            E::NoPoints => write!(
                f,
                "the QIF document holds no measured points (no MeasuredPointSet and no PointFeatureMeasurement)"
            ),
            E::NoLattice { points, source } => write!(
                f,
                "the QIF document holds {points} points ({source}) but does not say which lattice node each is; give the lattice (process --lattice NU,NV --order raster|serpentine, or [folder] lattice and order)"
            ),
            E::TooManyPoints { points } => write!(
                f,
                "the QIF document holds at least {points} points, more than the {MAX_NODES} a scan may have"
            ),
            E::NoCount { line } => write!(
                f,
                "line {line}: the MeasuredPointSet has no count attribute (a whole number), which QIF requires"
            ),
            E::CountMismatch { line, count, numbers } => write!(
                f,
                "line {line}: the MeasuredPointSet says count=\"{count}\" points but its Points hold {numbers} numbers, not {}",
                count.saturating_mul(3)
            ),
            E::BinaryPoints { line } => write!(
                f,
                "line {line}: the MeasuredPointSet holds BinaryPoints, which freeformd does not read; export the points as text (Points)"
            ),
            E::NoLocation { line } => write!(
                f,
                "line {line}: the PointFeatureMeasurement has no Location"
            ),
            E::NotAPoint { line, numbers } => write!(
                f,
                "line {line}: the Location holds {numbers} numbers, not the 3 of a point (x y z)"
            ),
            E::BadNumber { line, text } => {
                write!(f, "line {line}: {text:?} is not a number")
            }
            E::NotFinite { line } => write!(
                f,
                "line {line}: a coordinate is not finite (NaN or INF)"
            ),
            E::NoUnit => write!(
                f,
                "the QIF document declares no length unit (FileUnits/PrimaryUnits/LinearUnit); freeformd does not guess between mm and inch"
            ),
            E::UnknownUnit { name } => write!(
                f,
                "the length unit {name:?} has no UnitConversion and is not one freeformd knows (mm, cm, m, µm, inch, foot)"
            ),
            E::BadUnit { name, why } => write!(f, "the length unit {name:?} {why}"),
            E::BadAttribute { name, value } => write!(
                f,
                "the point set's attribute {name:?} = {value:?} is not what freeformd writes there"
            ),
            E::BadLattice { nu, nv } => write!(
                f,
                "a lattice of {nu} x {nv} nodes is not a scan (each side at least 1, at most {MAX_NODES} nodes)"
            ),
            E::ConflictingLattice { given, declared } => write!(
                f,
                "the lattice given, {} x {}, is not the {} x {} the document declares",
                given[0], given[1], declared[0], declared[1]
            ),
            E::LatticeMismatch { points, nu, nv, missing } => {
                write!(f, "the QIF document holds {points} points but the {nu} x {nv} lattice")?;
                if *missing > 0 {
                    write!(f, " without its {missing} missing nodes")?;
                }
                write!(f, " has {}", nu * nv - missing)
            }
        }
    }
}

impl std::error::Error for QifReadError {}

/// True when `text` looks like XML (after a byte-order mark and blanks):
/// `process` then reads it as QIF whatever the file's name.
pub fn looks_like_xml(text: &str) -> bool {
    let t = text.trim_start_matches('\u{feff}').trim_start();
    t.starts_with("<?xml") || t.starts_with("<QIF") || t.starts_with("<qif:QIF")
}

/// The scan in QIF document `text`: its measured points, in document
/// order, on `lattice` (nu, nv) in `order`, or on the lattice the document
/// declares when freeformd wrote it.
pub fn scan_from_qif(
    text: &str,
    lattice: Option<[usize; 2]>,
    order: ScanOrder,
) -> Result<Scan, QifReadError> {
    if text.len() > MAX_QIF_BYTES {
        return Err(QifReadError::TooLarge { bytes: text.len() });
    }
    check_depth(text)?;
    let options = ParsingOptions {
        allow_dtd: false,
        nodes_limit: MAX_XML_NODES,
    };
    let doc = Document::parse_with_options(text, options).map_err(|e| match e {
        roxmltree::Error::NodesLimitReached => QifReadError::TooManyXmlNodes,
        e => QifReadError::Xml(e.to_string()),
    })?;
    let root = doc.root_element();
    if !is(root, "QIFDocument") {
        return Err(QifReadError::NotQif {
            root: root.tag_name().name().to_string(),
        });
    }
    let units = Units::of(root)?;
    let found = collect_points(&doc, &units)?;
    place(found, lattice, order)
}

/// Refuses text whose elements nest deeper than [`MAX_XML_DEPTH`], from a
/// scan of its markup (start and end tags; comments, CDATA sections,
/// processing instructions and declarations skipped; `>` inside quoted
/// attribute values is not a tag's end). Markup that does not close ends
/// the scan: the parser then refuses the text with its own message.
pub fn check_depth(text: &str) -> Result<(), QifReadError> {
    let b = text.as_bytes();
    let mut depth = 0usize;
    let mut at = 0usize;
    while let Some(k) = find(b, at, b"<") {
        let tag = k + 1;
        let rest = &b[tag..];
        let end = if rest.starts_with(b"!--") {
            find(b, tag + 3, b"-->").map(|e| e + 3)
        } else if rest.starts_with(b"![CDATA[") {
            find(b, tag + 8, b"]]>").map(|e| e + 3)
        } else if rest.starts_with(b"?") {
            find(b, tag + 1, b"?>").map(|e| e + 2)
        } else if rest.starts_with(b"!") {
            find(b, tag, b">").map(|e| e + 1)
        } else if rest.starts_with(b"/") {
            depth = depth.saturating_sub(1);
            find(b, tag, b">").map(|e| e + 1)
        } else {
            let close = start_tag_end(b, tag);
            if let Some(e) = close {
                if depth >= MAX_XML_DEPTH {
                    let line = b[..k].iter().filter(|&&c| c == b'\n').count() + 1;
                    return Err(QifReadError::TooDeep { line });
                }
                // An empty element (`<a/>`) is as deep, but closes at once.
                if b[e - 1] != b'/' {
                    depth += 1;
                }
            }
            close.map(|e| e + 1)
        };
        match end {
            Some(e) => at = e,
            None => return Ok(()),
        }
    }
    Ok(())
}

/// Where `needle` starts in `b` at or after `from`.
fn find(b: &[u8], from: usize, needle: &[u8]) -> Option<usize> {
    let hay = b.get(from..)?;
    if let [one] = needle {
        return hay.iter().position(|c| c == one).map(|p| p + from);
    }
    hay.windows(needle.len())
        .position(|w| w == needle)
        .map(|p| p + from)
}

/// The `>` that ends the start tag whose name begins at `from`, outside
/// quoted attribute values.
fn start_tag_end(b: &[u8], from: usize) -> Option<usize> {
    let mut quote = None;
    for (k, &c) in b.iter().enumerate().skip(from) {
        match (quote, c) {
            (Some(q), c) if c == q => quote = None,
            (Some(_), _) => {}
            (None, b'"' | b'\'') => quote = Some(c),
            (None, b'>') => return Some(k),
            (None, _) => {}
        }
    }
    None
}

/// An element of the QIF namespace named `name`.
fn is(n: Node, name: &str) -> bool {
    n.is_element() && n.tag_name().name() == name && n.tag_name().namespace() == Some(NAMESPACE)
}

fn child<'a, 'i>(n: Node<'a, 'i>, name: &str) -> Option<Node<'a, 'i>> {
    n.children().find(|c| is(*c, name))
}

fn line_of(n: Node) -> u32 {
    n.document().text_pos_at(n.range().start).row
}

/// The length units a document declares.
struct Units {
    /// mm per file unit (`FileUnits/PrimaryUnits/LinearUnit`).
    primary: Option<f64>,
    /// Every `LinearUnit` by its `UnitName` (for a `linearUnit` token).
    named: Vec<(String, f64)>,
}

impl Units {
    fn of(root: Node) -> Result<Units, QifReadError> {
        let primary = child(root, "FileUnits")
            .and_then(|u| child(u, "PrimaryUnits"))
            .and_then(|u| child(u, "LinearUnit"))
            .map(mm_per_unit)
            .transpose()?;
        let mut named = Vec::new();
        for u in root.descendants().filter(|n| is(*n, "LinearUnit")) {
            if let Some(name) = child(u, "UnitName").and_then(|n| n.text()) {
                named.push((name.trim().to_string(), mm_per_unit(u)?));
            }
        }
        Ok(Units { primary, named })
    }

    /// mm per unit of the point (or point set) `n`, whose own unit is
    /// `local` (a `linearUnit` token or a point set's `Units`).
    fn mm(&self, local: Option<Local>) -> Result<f64, QifReadError> {
        match local {
            Some(Local::Token(t)) => match self.named.iter().find(|(n, _)| n == t) {
                Some((_, mm)) => Ok(*mm),
                None => known_unit(t).ok_or_else(|| QifReadError::UnknownUnit { name: t.into() }),
            },
            Some(Local::Mm(mm)) => Ok(mm),
            None => self.primary.ok_or(QifReadError::NoUnit),
        }
    }
}

/// A unit given where the points are.
enum Local<'a> {
    Token(&'a str),
    Mm(f64),
}

/// mm per unit of a `LinearUnitType` element: its `UnitConversion` (the
/// factor to its SI unit, the metre) or its known name; a factor that
/// contradicts a known name is refused.
fn mm_per_unit(u: Node) -> Result<f64, QifReadError> {
    let name = child(u, "UnitName")
        .and_then(|n| n.text())
        .unwrap_or("")
        .trim()
        .to_string();
    let bad = |why: String| QifReadError::BadUnit {
        name: name.clone(),
        why,
    };
    let si = child(u, "SIUnitName").and_then(|n| n.text()).map(str::trim);
    let Some(conversion) = child(u, "UnitConversion") else {
        return known_unit(&name).ok_or_else(|| QifReadError::UnknownUnit { name: name.clone() });
    };
    if let Some(si) = si.filter(|s| !matches!(*s, "meter" | "metre" | "m")) {
        return Err(bad(format!(
            "converts to {si:?}, which is not a length in metres"
        )));
    }
    let number = |tag: &str| -> Result<Option<f64>, QifReadError> {
        child(conversion, tag)
            .and_then(|n| n.text())
            .map(|t| {
                t.trim()
                    .parse::<f64>()
                    .map_err(|_| bad(format!("has {tag} {t:?}, not a number")))
            })
            .transpose()
    };
    if number("Offset")?.is_some_and(|o| o != 0.0) {
        return Err(bad("has an offset; a length unit cannot".into()));
    }
    let factor =
        number("Factor")?.ok_or_else(|| bad("has a UnitConversion without a Factor".into()))?;
    if !(factor.is_finite() && factor > 0.0) {
        return Err(bad(format!(
            "has the factor {factor}, not a positive number"
        )));
    }
    let mm = factor * 1000.0;
    if let Some(k) = known_unit(&name).filter(|k| ((k - mm) / k).abs() > 1e-9) {
        return Err(bad(format!(
            "converts by the factor {factor} m, but that name is {} m",
            k / 1000.0
        )));
    }
    Ok(mm)
}

/// mm per unit of a unit freeformd knows by name.
fn known_unit(name: &str) -> Option<f64> {
    Some(match name.to_ascii_lowercase().as_str() {
        "mm" | "millimeter" | "millimetre" | "millimeters" | "millimetres" => 1.0,
        "cm" | "centimeter" | "centimetre" => 10.0,
        "m" | "meter" | "metre" | "meters" | "metres" => 1000.0,
        "um" | "µm" | "μm" | "micrometer" | "micrometre" | "micron" => 1e-3,
        "in" | "inch" | "inches" => 25.4,
        "ft" | "foot" | "feet" => 304.8,
        _ => return None,
    })
}

/// The points of a document, in mm, and what it says about their lattice.
struct Found {
    points: Vec<[f64; 3]>,
    source: PointSource,
    /// The freeformd attributes of the one point set.
    declared: Option<Declared>,
}

/// What freeformd records on its point set: the lattice, and the ranges of
/// nodes (`i * nv + j`) not measured.
struct Declared {
    lattice: [usize; 2],
    missing: Vec<(usize, usize)>,
}

fn collect_points(doc: &Document, units: &Units) -> Result<Found, QifReadError> {
    let mut points = Vec::new();
    let sets: Vec<Node> = doc
        .descendants()
        .filter(|n| is(*n, "MeasuredPointSet"))
        .collect();
    if !sets.is_empty() {
        for set in &sets {
            read_point_set(*set, units, &mut points)?;
        }
        let declared = match sets.as_slice() {
            [one] => declared_lattice(*one)?,
            _ => None,
        };
        return Ok(Found {
            points,
            source: PointSource::PointSets,
            declared,
        });
    }
    for m in doc
        .descendants()
        .filter(|n| is(*n, "PointFeatureMeasurement"))
    {
        let location = child(m, "Location").ok_or(QifReadError::NoLocation { line: line_of(m) })?;
        let local = location.attribute("linearUnit").map(Local::Token);
        let mm = units.mm(local)?;
        if points.len() >= MAX_NODES {
            return Err(QifReadError::TooManyPoints {
                points: points.len() + 1,
            });
        }
        let (mut xyz, words) = numbers(location, 3)?;
        if words != 3 {
            return Err(QifReadError::NotAPoint {
                line: line_of(location),
                numbers: words,
            });
        }
        xyz.iter_mut().for_each(|c| *c *= mm);
        points.push([xyz[0], xyz[1], xyz[2]]);
    }
    if points.is_empty() {
        return Err(QifReadError::NoPoints);
    }
    Ok(Found {
        points,
        source: PointSource::PointFeatures,
        declared: None,
    })
}

/// Appends the points of one `MeasuredPointSet`, in mm.
fn read_point_set(set: Node, units: &Units, out: &mut Vec<[f64; 3]>) -> Result<(), QifReadError> {
    let line = line_of(set);
    let count: usize = set
        .attribute("count")
        .and_then(|c| c.trim().parse().ok())
        .ok_or(QifReadError::NoCount { line })?;
    if count > MAX_NODES - out.len() {
        return Err(QifReadError::TooManyPoints {
            points: out.len().saturating_add(count),
        });
    }
    let Some(list) = child(set, "Points") else {
        return Err(match child(set, "BinaryPoints") {
            Some(_) => QifReadError::BinaryPoints { line },
            None => QifReadError::CountMismatch {
                line,
                count,
                numbers: 0,
            },
        });
    };
    let local = child(set, "Units")
        .and_then(|u| child(u, "LinearUnit"))
        .map(mm_per_unit)
        .transpose()?
        .map(Local::Mm);
    let mm = units.mm(local)?;
    let (values, words) = numbers(list, 3 * count)?;
    if words != 3 * count {
        return Err(QifReadError::CountMismatch {
            line,
            count,
            numbers: words,
        });
    }
    out.extend(
        values
            .chunks_exact(3)
            .map(|c| [c[0] * mm, c[1] * mm, c[2] * mm]),
    );
    Ok(())
}

/// The whitespace-separated finite doubles of an element's text, parsed up
/// to `expected`, and how many words it has in all (counted, not parsed or
/// stored, past `expected`). Memory follows the text, never a count the
/// document declares.
fn numbers(n: Node, expected: usize) -> Result<(Vec<f64>, usize), QifReadError> {
    let text = n.text().unwrap_or("");
    let mut out = Vec::with_capacity(expected.min(text.len() / 2 + 1));
    let mut words = 0usize;
    for word in text.split_ascii_whitespace() {
        words += 1;
        if out.len() >= expected {
            continue;
        }
        let v: f64 = word.parse().map_err(|_| QifReadError::BadNumber {
            line: line_of(n),
            text: word.chars().take(40).collect(),
        })?;
        if !v.is_finite() {
            return Err(QifReadError::NotFinite { line: line_of(n) });
        }
        out.push(v);
    }
    Ok((out, words))
}

/// The lattice and missing nodes freeformd recorded on a point set.
fn declared_lattice(set: Node) -> Result<Option<Declared>, QifReadError> {
    let Some(attrs) = child(set, "Attributes") else {
        return Ok(None);
    };
    let named = |tag: &str, name: &str| {
        attrs
            .children()
            .find(|a| is(*a, tag) && a.attribute("name") == Some(name))
            .and_then(|a| a.attribute("value"))
    };
    let Some(value) = named("AttributeI2", LATTICE_ATTRIBUTE) else {
        return Ok(None);
    };
    let bad = |name: &'static str, value: &str| QifReadError::BadAttribute {
        name,
        value: value.chars().take(80).collect(),
    };
    let sides: Vec<usize> = value
        .split_ascii_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()
        .map_err(|_| bad(LATTICE_ATTRIBUTE, value))?;
    let [nu, nv] = sides[..] else {
        return Err(bad(LATTICE_ATTRIBUTE, value));
    };
    let total = lattice_size(nu, nv)?;
    let missing = match named("AttributeStr", MISSING_ATTRIBUTE) {
        Some(m) => parse_ranges(m, total).ok_or_else(|| bad(MISSING_ATTRIBUTE, m))?,
        None => Vec::new(),
    };
    Ok(Some(Declared {
        lattice: [nu, nv],
        missing,
    }))
}

/// `a-b c ...`: ascending, disjoint, inclusive ranges below `total`.
fn parse_ranges(text: &str, total: usize) -> Option<Vec<(usize, usize)>> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    for word in text.split_ascii_whitespace() {
        let (a, b) = match word.split_once('-') {
            Some((a, b)) => (a.parse().ok()?, b.parse().ok()?),
            None => {
                let a = word.parse().ok()?;
                (a, a)
            }
        };
        let after_last = out.last().is_none_or(|&(_, last)| a > last);
        if a > b || b >= total || !after_last {
            return None;
        }
        out.push((a, b));
    }
    Some(out)
}

/// Unparses [`parse_ranges`]: the ranges of the ascending `missing`.
pub fn format_ranges(missing: &[usize]) -> String {
    let mut out = String::new();
    let mut k = 0;
    while k < missing.len() {
        let start = missing[k];
        while k + 1 < missing.len() && missing[k + 1] == missing[k] + 1 {
            k += 1;
        }
        if !out.is_empty() {
            out.push(' ');
        }
        match missing[k] {
            end if end == start => out.push_str(&start.to_string()),
            end => out.push_str(&format!("{start}-{end}")),
        }
        k += 1;
    }
    out
}

fn lattice_size(nu: usize, nv: usize) -> Result<usize, QifReadError> {
    match nu.checked_mul(nv) {
        Some(n) if nu >= 1 && nv >= 1 && n <= MAX_NODES => Ok(n),
        _ => Err(QifReadError::BadLattice { nu, nv }),
    }
}

/// The points on their lattice.
fn place(
    found: Found,
    lattice: Option<[usize; 2]>,
    order: ScanOrder,
) -> Result<Scan, QifReadError> {
    let points = found.points.len();
    if let (Some(given), Some(d)) = (lattice, &found.declared) {
        if given != d.lattice {
            return Err(QifReadError::ConflictingLattice {
                given,
                declared: d.lattice,
            });
        }
    }
    if let Some(Declared {
        lattice: [nu, nv],
        missing,
    }) = found.declared
    {
        let skipped: usize = missing.iter().map(|(a, b)| b - a + 1).sum();
        if points + skipped != nu * nv {
            return Err(QifReadError::LatticeMismatch {
                points,
                nu,
                nv,
                missing: skipped,
            });
        }
        let mut scan = Scan::new(nu, nv);
        let mut holes = missing.iter().peekable();
        let mut next = found.points.into_iter();
        for k in 0..nu * nv {
            while holes.peek().is_some_and(|&&(_, b)| b < k) {
                holes.next();
            }
            if holes.peek().is_some_and(|&&(a, _)| a <= k) {
                continue;
            }
            if let Some(p) = next.next() {
                scan.nodes[k] = Some(p);
            }
        }
        return Ok(scan);
    }
    let Some([nu, nv]) = lattice else {
        return Err(QifReadError::NoLattice {
            points,
            source: found.source,
        });
    };
    let total = lattice_size(nu, nv)?;
    if points != total {
        return Err(QifReadError::LatticeMismatch {
            points,
            nu,
            nv,
            missing: 0,
        });
    }
    let mut scan = Scan::new(nu, nv);
    for (k, p) in found.points.into_iter().enumerate() {
        let (i, j) = order.node(k, nv);
        scan.set(i, j, p);
    }
    Ok(scan)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn doc(units: &str, body: &str) -> String {
        format!(
            "<?xml version=\"1.0\"?>\n<QIFDocument xmlns=\"{NAMESPACE}\" versionQIF=\"3.0.0\">\n{units}\n{body}\n</QIFDocument>\n"
        )
    }

    fn file_units(name: &str, factor: Option<&str>) -> String {
        let conversion = factor
            .map(|f| format!("<UnitConversion><Factor>{f}</Factor></UnitConversion>"))
            .unwrap_or_default();
        format!(
            "<FileUnits><PrimaryUnits><LinearUnit><SIUnitName>meter</SIUnitName><UnitName>{name}</UnitName>{conversion}</LinearUnit></PrimaryUnits></FileUnits>"
        )
    }

    fn set(count: usize, points: &str) -> String {
        format!("<MeasuredPointSet id=\"1\" count=\"{count}\"><Points>{points}</Points></MeasuredPointSet>")
    }

    #[test]
    fn ranges_round_trip_and_refuse_disorder() {
        let missing = [0, 1, 2, 5, 7, 8];
        let text = format_ranges(&missing);
        assert_eq!(text, "0-2 5 7-8");
        assert_eq!(parse_ranges(&text, 9), Some(vec![(0, 2), (5, 5), (7, 8)]));
        assert_eq!(parse_ranges("5 3", 9), None);
        assert_eq!(parse_ranges("3-2", 9), None);
        assert_eq!(parse_ranges("0-9", 9), None);
        assert_eq!(parse_ranges("1-2 2", 9), None);
        assert_eq!(format_ranges(&[]), "");
    }

    #[test]
    fn serpentine_points_land_on_their_nodes() {
        let text = doc(
            &file_units("mm", None),
            &set(4, "0 0 0  0 1 0  1 1 0  1 0 0"),
        );
        let s = scan_from_qif(&text, Some([2, 2]), ScanOrder::Serpentine).unwrap();
        assert_eq!(s.get(1, 0), Some([1.0, 0.0, 0.0]));
        assert_eq!(s.get(1, 1), Some([1.0, 1.0, 0.0]));
        let r = scan_from_qif(&text, Some([2, 2]), ScanOrder::Raster).unwrap();
        assert_eq!(r.get(1, 0), Some([1.0, 1.0, 0.0]));
    }

    #[test]
    fn a_point_set_unit_overrides_the_file_unit() {
        let body = "<MeasuredPointSet id=\"1\" count=\"1\"><Units><LinearUnit><UnitName>inch</UnitName></LinearUnit></Units><Points>1 2 0.5</Points></MeasuredPointSet>";
        let text = doc(&file_units("mm", Some("0.001")), body);
        let s = scan_from_qif(&text, Some([1, 1]), ScanOrder::Raster).unwrap();
        assert_eq!(s.get(0, 0), Some([25.4, 50.8, 12.7]));
    }

    #[test]
    fn units_that_cannot_be_converted_are_refused_with_their_name() {
        let pts = set(1, "1 2 3");
        for (units, want) in [
            (String::new(), "declares no length unit"),
            (
                file_units("furlong", None),
                "\"furlong\" has no UnitConversion",
            ),
            (
                file_units("inch", Some("0.001")),
                "but that name is 0.0254 m",
            ),
            (file_units("mm", Some("-1")), "not a positive number"),
            (file_units("mm", Some("x")), "not a number"),
        ] {
            let e = scan_from_qif(&doc(&units, &pts), Some([1, 1]), ScanOrder::Raster).unwrap_err();
            assert!(e.to_string().contains(want), "{e}");
        }
    }

    #[test]
    fn a_declared_count_is_checked_against_the_text_not_allocated() {
        let text = doc(&file_units("mm", None), &set(MAX_NODES, "1 2 3"));
        let e = scan_from_qif(&text, Some([1, 1]), ScanOrder::Raster).unwrap_err();
        assert!(
            matches!(e, QifReadError::CountMismatch { numbers: 3, .. }),
            "{e}"
        );
    }

    fn nested(depth: usize) -> String {
        format!(
            "{}{}",
            "<Attributes>".repeat(depth),
            "</Attributes>".repeat(depth)
        )
    }

    #[test]
    fn a_hundred_thousand_nested_elements_are_refused_at_their_line() {
        let body = format!("<Deep>\n{}", nested(100_000));
        let text = doc(&file_units("mm", None), &body);
        let e = scan_from_qif(&text, Some([1, 1]), ScanOrder::Raster).unwrap_err();
        assert_eq!(e, QifReadError::TooDeep { line: 5 });
        assert!(
            e.to_string()
                .starts_with("line 5: the elements nest more than 256 deep"),
            "{e}"
        );
    }

    #[test]
    fn the_deepest_document_allowed_parses_on_a_small_stack() {
        // The root is level 1, so MAX_XML_DEPTH - 1 more levels are allowed.
        let text = doc(&file_units("mm", None), &nested(MAX_XML_DEPTH - 1));
        let over = doc(&file_units("mm", None), &nested(MAX_XML_DEPTH));
        let outcome = std::thread::Builder::new()
            .stack_size(256 << 10)
            .spawn(move || scan_from_qif(&text, Some([1, 1]), ScanOrder::Raster))
            .unwrap()
            .join()
            .unwrap();
        assert_eq!(outcome.unwrap_err(), QifReadError::NoPoints);
        assert!(matches!(
            check_depth(&over),
            Err(QifReadError::TooDeep { .. })
        ));
    }

    #[test]
    fn only_elements_count_towards_the_depth() {
        let deep = MAX_XML_DEPTH + 10;
        let hidden = [
            format!("<!-- {} -->", "<a>".repeat(deep)),
            format!("<![CDATA[{}]]>", "<a>".repeat(deep)),
            format!("<?pi {} ?>", "<a>".repeat(deep)),
            "<a/>".repeat(deep),
            "<a b=\"x>y\" c='/>'></a>".repeat(deep),
        ];
        for h in hidden {
            assert_eq!(check_depth(&format!("<r>{h}</r>")), Ok(()), "{h}");
        }
        let quoted = format!("{}{}", "<a b='>'>".repeat(deep), "</a>".repeat(deep));
        assert!(check_depth(&quoted).is_err());
        // Unclosed markup ends the scan; the parser names the fault.
        for t in ["<a", "<!-- x", "<![CDATA[", "<?x", "<a b='>", "<", ""] {
            assert_eq!(check_depth(t), Ok(()), "{t}");
        }
    }

    #[test]
    fn a_location_must_be_three_numbers() {
        let body = "<PointFeatureMeasurement id=\"1\"><FeatureItemId>9</FeatureItemId><Location>1 2</Location></PointFeatureMeasurement>";
        let e = scan_from_qif(
            &doc(&file_units("mm", None), body),
            Some([1, 1]),
            ScanOrder::Raster,
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "line 4: the Location holds 2 numbers, not the 3 of a point (x y z)"
        );
    }
}
