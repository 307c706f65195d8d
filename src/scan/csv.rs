//! The CSV dialects measuring programs write, read into a [`Scan`].
//!
//! What varies between programs: a byte-order mark, the separator (`,`, `;`
//! where the decimal mark is a comma, tab), quoting, the case and spelling
//! of the header (`I;J;X;Y;Z`, `"x (mm)"`), extra columns, line endings.
//! What must never happen: a file read as other numbers than it holds. So
//! the separator is the one that makes the header name the five columns, a
//! row with more data than the header has columns is refused (a decimal
//! comma under a `,` separator splits one number into two fields), and one
//! file uses one decimal mark.
//!
//! A file without `i, j` columns (x, y, z in scan order, as CMM programs
//! export a lattice) is read with the lattice size and scan order given
//! from outside ([`CsvOptions::lattice`], `order`, the same meaning as for
//! the xyz point lists); its row count must then be exactly `nu × nv`, as a
//! missing row would shift every later point onto another node.
//!
//! Memory: the rows read are at most [`MAX_NODES`] (40 bytes each); the
//! lattice is allocated only after its size ([`MAX_NODES`]) and its coverage
//! ([`MIN_COVERAGE`]) are checked against the rows actually read.

use super::{Scan, MAX_LINE_BYTES, MAX_NODES, MIN_COVERAGE};
use crate::protocol::cmml::ScanOrder;
use std::borrow::Cow;
use std::fmt;

/// Candidate separators, in the order a tie is broken.
const SEPARATORS: [char; 3] = [',', ';', '\t'];
/// The columns a scan needs, in the order of [`Layout::cols`].
const REQUIRED: [&str; 5] = ["i", "j", "x", "y", "z"];
/// How much of a header line or field an error message quotes.
const QUOTE_CHARS: usize = 120;

/// How to read a CSV beyond what the file says of itself. The default
/// detects everything and needs `i, j` columns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CsvOptions {
    /// The field separator; `None` detects it among `,` `;` tab.
    pub separator: Option<char>,
    /// The decimal mark (`'.'` or `','`); `None` takes the one the first
    /// number with a fraction uses (a comma needs `;`, tab or quotes).
    pub decimal: Option<char>,
    /// `(nu, nv)` for a file of x, y, z rows without `i, j` columns.
    pub lattice: Option<(usize, usize)>,
    /// The order of those rows in the lattice.
    pub order: ScanOrder,
}

impl Default for CsvOptions {
    fn default() -> Self {
        CsvOptions {
            separator: None,
            decimal: None,
            lattice: None,
            order: ScanOrder::Raster,
        }
    }
}

/// Why a scan CSV could not be read. Every variant displays as a sentence.
#[derive(Debug, Clone, PartialEq)]
pub enum CsvError {
    /// No header line (nothing but blank lines and `#` comments).
    Empty,
    /// No separator makes the header name every required column.
    MissingColumn {
        missing: Vec<&'static str>,
        line: usize,
        header: String,
    },
    /// A required column is named twice.
    DuplicateColumn {
        name: &'static str,
        first: usize,
        second: usize,
        line: usize,
    },
    NoRows,
    Row {
        line: usize,
        reason: String,
    },
    Conflict {
        i: usize,
        j: usize,
        first: usize,
        second: usize,
    },
    /// The indices describe more than [`MAX_NODES`] nodes (`line_i`,
    /// `line_j`: where the largest `i` and `j` are).
    TooLarge {
        nu: usize,
        nv: usize,
        line_i: usize,
        line_j: usize,
    },
    /// More than [`MAX_NODES`] data rows.
    TooManyRows,
    /// `points` distinct nodes cover less than [`MIN_COVERAGE`] of the
    /// `nu × nv` lattice their indices describe.
    LowCoverage {
        points: usize,
        nu: usize,
        nv: usize,
        line_i: usize,
        line_j: usize,
    },
    LineTooLong {
        line: usize,
        bytes: usize,
    },
    /// A file without `i, j` columns holds another number of rows than
    /// the given lattice has nodes.
    LatticeCount {
        rows: usize,
        nu: usize,
        nv: usize,
    },
}

impl fmt::Display for CsvError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CsvError::Empty => write!(
                f,
                "the file is empty (expected a header line naming the columns i, j, x, y, z)"
            ),
            CsvError::MissingColumn {
                missing,
                line,
                header,
            } => write!(
                f,
                "the header has no column for {} (expected a header line naming i, j, x, y, z \
                 in any order, separated by \",\", \";\" or a tab{}; found line {line}: {})",
                missing.join(", "),
                if missing.as_slice() == ["i", "j"] {
                    ", or x, y, z in scan order with the lattice size given: lattice = [nu, nv] \
                     in the configuration, --lattice NU,NV for process"
                } else {
                    ""
                },
                quoted(header)
            ),
            CsvError::DuplicateColumn {
                name,
                first,
                second,
                line,
            } => write!(
                f,
                "the header names column {name} twice (columns {first} and {second} of line \
                 {line}), so which one holds {name} is not clear"
            ),
            CsvError::NoRows => write!(f, "the file has a header but no data rows"),
            CsvError::Row { line, reason } => write!(f, "line {line}: {reason}"),
            CsvError::Conflict { i, j, first, second } => write!(
                f,
                "node ({i}, {j}) appears twice with different coordinates (lines {first} and {second})"
            ),
            CsvError::TooLarge {
                nu,
                nv,
                line_i,
                line_j,
            } => write!(
                f,
                "the lattice indices describe a {nu} x {nv} lattice ({} nodes), more than the \
                 {MAX_NODES} nodes a scan may have (i = {} on line {line_i}, j = {} on line {line_j})",
                *nu as u128 * *nv as u128,
                nu - 1,
                nv - 1
            ),
            CsvError::TooManyRows => write!(
                f,
                "the file has more than {MAX_NODES} data rows, more than the largest lattice a \
                 scan may have"
            ),
            CsvError::LowCoverage {
                points,
                nu,
                nv,
                line_i,
                line_j,
            } => write!(
                f,
                "{points} point{} on the {nu} x {nv} lattice the indices describe is a coverage \
                 of {} %, below the {} % a scan must cover (i = {} on line {line_i}, j = {} on \
                 line {line_j}): the indices are probably wrong",
                if *points == 1 { "" } else { "s" },
                two_digits(100.0 * *points as f64 / (*nu as f64 * *nv as f64)),
                100.0 * MIN_COVERAGE,
                nu - 1,
                nv - 1
            ),
            CsvError::LineTooLong { line, bytes } => write!(
                f,
                "line {line} is {bytes} bytes long, more than the {MAX_LINE_BYTES} a header or \
                 data line may have"
            ),
            CsvError::LatticeCount { rows, nu, nv } => write!(
                f,
                "the file has {rows} point rows without i, j columns, but the lattice \
                 {nu} x {nv} has {} nodes (a missing or extra row would put every later \
                 point on another node)",
                nu * nv
            ),
        }
    }
}

impl std::error::Error for CsvError {}

/// `s` in quotes, cut to [`QUOTE_CHARS`] characters.
fn quoted(s: &str) -> String {
    match s.char_indices().nth(QUOTE_CHARS) {
        None => format!("{s:?}"),
        Some((k, _)) => format!("{:?}...", &s[..k]),
    }
}

/// A positive number with two significant digits (`0.0012`, `0.50`, `37`).
fn two_digits(x: f64) -> String {
    if !(x > 0.0 && x.is_finite()) {
        return format!("{x}");
    }
    let decimals = (1 - x.log10().floor() as i64).clamp(0, 20) as usize;
    format!("{x:.decimals$}")
}

/// Lines with their 1-based numbers; `\n`, `\r\n` and a lone `\r` end one.
fn lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    let mut rest = text;
    let mut number = 0;
    std::iter::from_fn(move || {
        if rest.is_empty() {
            return None;
        }
        number += 1;
        let bytes = rest.as_bytes();
        let end = bytes
            .iter()
            .position(|&b| b == b'\n' || b == b'\r')
            .unwrap_or(bytes.len());
        let line = &rest[..end];
        let next = match &bytes[end..] {
            [b'\r', b'\n', ..] => end + 2,
            [] => end,
            _ => end + 1,
        };
        rest = &rest[next..];
        Some((number, line))
    })
}

/// Splits `line` at `sep` outside quotes into `out`: fields trimmed of
/// white space, quotes removed, `""` inside quotes read as `"`.
fn split<'a>(line: &'a str, sep: char, out: &mut Vec<Cow<'a, str>>) -> Result<(), String> {
    out.clear();
    let blank = |c: char| c.is_whitespace() && c != sep;
    let mut rest = line;
    loop {
        let t = rest.trim_start_matches(blank);
        let Some(q) = t.strip_prefix('"') else {
            match t.find(sep) {
                Some(p) => {
                    out.push(Cow::Borrowed(t[..p].trim_end_matches(blank)));
                    rest = &t[p + sep.len_utf8()..];
                    continue;
                }
                None => {
                    out.push(Cow::Borrowed(t.trim_end_matches(blank)));
                    return Ok(());
                }
            }
        };
        // A quoted field: up to the quote not followed by another.
        let mut owned: Option<String> = None;
        let mut from = 0;
        let close = loop {
            let Some(p) = q[from..].find('"') else {
                return Err(format!(
                    "field {} opens a quote that the line does not close",
                    out.len() + 1
                ));
            };
            let at = from + p;
            if q[at + 1..].starts_with('"') {
                owned
                    .get_or_insert_with(String::new)
                    .push_str(&q[from..=at]);
                from = at + 2;
            } else {
                break at;
            }
        };
        out.push(match owned {
            None => Cow::Borrowed(q[..close].trim_matches(blank)),
            Some(mut s) => {
                s.push_str(&q[from..close]);
                Cow::Owned(s.trim_matches(blank).to_string())
            }
        });
        let after = q[close + 1..].trim_start_matches(blank);
        if after.is_empty() {
            return Ok(());
        }
        match after.strip_prefix(sep) {
            Some(r) => rest = r,
            None => {
                return Err(format!(
                    "field {} has text after its closing quote",
                    out.len()
                ))
            }
        }
    }
}

/// Fields up to the last non-empty one.
fn width(fields: &[Cow<'_, str>]) -> usize {
    fields
        .iter()
        .rposition(|f| !f.is_empty())
        .map_or(0, |k| k + 1)
}

/// A header name as compared: trimmed, lower case, without a trailing unit
/// in parentheses or brackets (`X (mm)`, `z[mm]`).
fn column_name(raw: &str) -> String {
    let mut s = raw.trim().to_lowercase();
    for (open, close) in [('(', ')'), ('[', ']')] {
        if s.ends_with(close) {
            if let Some(p) = s.rfind(open) {
                s.truncate(p);
                s.truncate(s.trim_end().len());
            }
        }
    }
    s
}

/// Where the columns are, as the header names them.
#[derive(Debug)]
struct Layout {
    sep: char,
    /// Field index of i, j, x, y, z (i and j: 0 when the lattice is given).
    cols: [usize; 5],
    /// `(nu, nv)` when the rows have no `i, j` and take their nodes in order.
    lattice: Option<(usize, usize)>,
    /// Header fields (without trailing empty ones): a row may not have more.
    width: usize,
    /// A row must reach the last required column.
    needed: usize,
    /// The header also has a `k` column: `I, J, K` may be a direction.
    has_k: bool,
}

/// What one candidate separator makes of the header.
enum Candidate {
    Fits(Layout),
    Missing(Vec<&'static str>, usize),
    Duplicate(CsvError),
    Broken(String),
}

fn try_separator(header: &str, line: usize, sep: char, opts: &CsvOptions) -> Candidate {
    let mut fields = Vec::new();
    if let Err(reason) = split(header, sep, &mut fields) {
        return Candidate::Broken(reason);
    }
    let names: Vec<String> = fields.iter().map(|f| column_name(f)).collect();
    let mut cols = [0usize; 5];
    let mut missing = Vec::new();
    for (c, name) in REQUIRED.iter().enumerate() {
        let mut at = names.iter().enumerate().filter(|(_, n)| n == name);
        match (at.next(), at.next()) {
            (None, _) => missing.push(*name),
            (Some((a, _)), Some((b, _))) => {
                return Candidate::Duplicate(CsvError::DuplicateColumn {
                    name,
                    first: a + 1,
                    second: b + 1,
                    line,
                })
            }
            (Some((a, _)), None) => cols[c] = a,
        }
    }
    let lattice = match (missing.as_slice(), opts.lattice) {
        ([], _) => None,
        (["i", "j"], Some(l)) => Some(l),
        _ => return Candidate::Missing(missing, fields.len()),
    };
    let needed = match lattice {
        Some(_) => cols[2..].iter().max(),
        None => cols.iter().max(),
    };
    Candidate::Fits(Layout {
        sep,
        cols,
        lattice,
        width: width(&fields),
        needed: needed.map_or(0, |m| m + 1),
        has_k: names.iter().any(|n| n == "k"),
    })
}

/// The separator that makes `header` name every required column (the one
/// giving most fields if several do), or why none does.
fn layout(header: &str, line: usize, opts: &CsvOptions) -> Result<Layout, CsvError> {
    let mut best: Option<Layout> = None;
    let mut duplicate = None;
    let mut missing: Option<(Vec<&'static str>, usize)> = None;
    let mut broken = None;
    let given = opts.separator.map(|c| [c]);
    let separators: &[char] = given.as_ref().map_or(&SEPARATORS, |g| g.as_slice());
    for &sep in separators {
        match try_separator(header, line, sep, opts) {
            Candidate::Fits(l) => {
                if best.as_ref().is_none_or(|b| l.width > b.width) {
                    best = Some(l);
                }
            }
            Candidate::Duplicate(e) => duplicate = duplicate.or(Some(e)),
            Candidate::Missing(m, n) => {
                if missing.as_ref().is_none_or(|(_, k)| n > *k) {
                    missing = Some((m, n));
                }
            }
            Candidate::Broken(r) => broken = broken.or(Some(r)),
        }
    }
    if let Some(l) = best {
        return Ok(l);
    }
    if let Some(e) = duplicate {
        return Err(e);
    }
    match (missing, broken) {
        (Some((missing, _)), _) => Err(CsvError::MissingColumn {
            missing,
            line,
            header: header.to_string(),
        }),
        (None, Some(reason)) => Err(CsvError::Row { line, reason }),
        (None, None) => Err(CsvError::Empty),
    }
}

/// One data row.
struct Row {
    i: u32,
    j: u32,
    p: [f64; 3],
    line: usize,
}

/// Reads the data rows after the header.
struct Rows {
    layout: Layout,
    rows: Vec<Row>,
    /// The decimal mark seen first: `(comma, line)`.
    mark: Option<(bool, usize)>,
    /// The decimal mark the options fix (`true`: comma).
    decimal: Option<bool>,
    /// Scan order of rows without `i, j`.
    order: ScanOrder,
    /// Largest i and j with the line each was first seen on.
    max_i: (u32, usize),
    max_j: (u32, usize),
}

impl Rows {
    fn read<'a>(
        &mut self,
        line: usize,
        text: &'a str,
        fields: &mut Vec<Cow<'a, str>>,
    ) -> Result<(), CsvError> {
        let row_error = |reason: String| CsvError::Row { line, reason };
        split(text, self.layout.sep, fields).map_err(row_error)?;
        let n = width(fields);
        if n == 0 {
            // Only separators (what spreadsheets write for empty rows).
            return Ok(());
        }
        if n > self.layout.width {
            let hint = if self.layout.sep == ',' {
                " (a decimal comma in a file separated by \",\"? such a file needs \";\" or a tab as separator, or quoted numbers)"
            } else {
                ""
            };
            return Err(row_error(format!(
                "{n} fields, but the header has {} columns{hint}",
                self.layout.width
            )));
        }
        if n < self.layout.needed {
            let c = self.layout.cols;
            let first = if self.layout.lattice.is_some() { 2 } else { 0 };
            let last = (first..5)
                .max_by_key(|&k| c[k])
                .map_or("z", |k| REQUIRED[k]);
            return Err(row_error(format!(
                "{n} field{}, but the header puts {last} in column {}",
                if n == 1 { "" } else { "s" },
                self.layout.needed
            )));
        }
        if self.rows.len() >= MAX_NODES {
            return Err(CsvError::TooManyRows);
        }
        let c = self.layout.cols;
        let (i, j) = match self.layout.lattice {
            Some(l) => self.node_in_order(l, line)?,
            None => (
                self.index(&fields[c[0]], "i", line)?,
                self.index(&fields[c[1]], "j", line)?,
            ),
        };
        let p = [
            self.coordinate(&fields[c[2]], "x", line)?,
            self.coordinate(&fields[c[3]], "y", line)?,
            self.coordinate(&fields[c[4]], "z", line)?,
        ];
        if self.rows.is_empty() || i > self.max_i.0 {
            self.max_i = (i, line);
        }
        if self.rows.is_empty() || j > self.max_j.0 {
            self.max_j = (j, line);
        }
        self.rows.push(Row { i, j, p, line });
        Ok(())
    }

    /// The node of the next row of a file without `i, j` columns.
    fn node_in_order(&self, (nu, nv): (usize, usize), line: usize) -> Result<(u32, u32), CsvError> {
        let k = self.rows.len();
        if k >= nu.saturating_mul(nv) {
            return Err(CsvError::Row {
                line,
                reason: format!(
                    "point row {} is one more than the lattice {nu} x {nv} has nodes",
                    k + 1
                ),
            });
        }
        let (i, j) = self.order.node(k, nv);
        Ok((i as u32, j as u32))
    }

    fn index(&self, s: &str, name: &str, line: usize) -> Result<u32, CsvError> {
        let reason = match s.parse::<usize>() {
            Ok(v) if v < MAX_NODES => return Ok(v as u32),
            Ok(v) => format!(
                "{name} = {v} makes the lattice larger than the {MAX_NODES} nodes a scan may have"
            ),
            Err(_) if self.layout.has_k => format!(
                "{name} = {} is not a non-negative integer (with columns I, J and K this looks \
                 like a probe direction vector; freeformd needs the lattice indices i and j)",
                quoted(s)
            ),
            Err(_) => format!("{name} = {} is not a non-negative integer", quoted(s)),
        };
        Err(CsvError::Row { line, reason })
    }

    fn coordinate(&mut self, s: &str, name: &str, line: usize) -> Result<f64, CsvError> {
        let row_error = |reason: String| CsvError::Row { line, reason };
        let (comma, point) = (s.contains(','), s.contains('.'));
        if comma && point {
            return Err(row_error(format!(
                "{name} = {} is not a number (it has both a decimal point and a comma)",
                quoted(s)
            )));
        }
        if let Some(want) = self
            .decimal
            .filter(|&want| (comma || point) && want != comma)
        {
            let (mark, set) = if want { ("point", ",") } else { ("comma", ".") };
            return Err(row_error(format!(
                "{name} = {} has a decimal {mark}, but the decimal mark is set to \"{set}\"",
                quoted(s)
            )));
        }
        if comma || point {
            match self.mark {
                None => self.mark = Some((comma, line)),
                Some((c, first)) if c != comma => {
                    let mark = |c: bool| if c { "comma" } else { "point" };
                    return Err(row_error(format!(
                        "{name} = {} has a decimal {} but line {first} has a decimal {}; \
                         one file uses one decimal mark",
                        quoted(s),
                        mark(comma),
                        mark(c)
                    )));
                }
                Some(_) => {}
            }
        }
        let text: Cow<'_, str> = if comma {
            Cow::Owned(s.replacen(',', ".", 1))
        } else {
            Cow::Borrowed(s)
        };
        match text.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(_) => Err(row_error(format!("{name} = {} is not finite", quoted(s)))),
            Err(_) => Err(row_error(format!("{name} = {} is not a number", quoted(s)))),
        }
    }

    /// The lattice, after checking its size and coverage against the rows.
    fn into_scan(mut self) -> Result<Scan, CsvError> {
        if self.rows.is_empty() {
            return Err(CsvError::NoRows);
        }
        if let Some((nu, nv)) = self.layout.lattice {
            if self.rows.len() != nu.saturating_mul(nv) {
                return Err(CsvError::LatticeCount {
                    rows: self.rows.len(),
                    nu,
                    nv,
                });
            }
        }
        let (nu, nv) = (self.max_i.0 as usize + 1, self.max_j.0 as usize + 1);
        let (line_i, line_j) = (self.max_i.1, self.max_j.1);
        let cells = match nu.checked_mul(nv) {
            Some(c) if c <= MAX_NODES => c,
            _ => {
                return Err(CsvError::TooLarge {
                    nu,
                    nv,
                    line_i,
                    line_j,
                })
            }
        };
        // Stable: rows of one node stay in file order.
        self.rows.sort_by_key(|r| (r.i, r.j));
        let mut distinct = 0;
        let mut conflict: Option<CsvError> = None;
        let mut earliest = usize::MAX;
        for group in self.rows.chunk_by(|a, b| (a.i, a.j) == (b.i, b.j)) {
            distinct += 1;
            let first = &group[0];
            if let Some(r) = group[1..].iter().find(|r| r.p != first.p) {
                // The one met first reading the file, as a reader in file
                // order would report it.
                if r.line < earliest {
                    earliest = r.line;
                    conflict = Some(CsvError::Conflict {
                        i: r.i as usize,
                        j: r.j as usize,
                        first: first.line,
                        second: r.line,
                    });
                }
            }
        }
        if let Some(e) = conflict {
            return Err(e);
        }
        if (distinct as f64) < MIN_COVERAGE * cells as f64 {
            return Err(CsvError::LowCoverage {
                points: distinct,
                nu,
                nv,
                line_i,
                line_j,
            });
        }
        let mut nodes = vec![None; cells];
        for r in &self.rows {
            let k = r.i as usize * nv + r.j as usize;
            if nodes[k].is_none() {
                nodes[k] = Some(r.p);
            }
        }
        Ok(Scan { nu, nv, nodes })
    }
}

/// [`Scan::from_csv_with`].
pub(super) fn parse(text: &str, opts: &CsvOptions) -> Result<Scan, CsvError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = lines(text).map(|(n, l)| Ok::<_, CsvError>((n, Cow::Borrowed(l))));
    parse_lines(&mut lines, opts)
}

/// A line of a CSV: its 1-based number and its text (without the end).
pub(super) type NumberedLine<'t> = (usize, Cow<'t, str>);

/// [`parse`] of lines as they come (from a file being read, so that
/// memory follows the rows, not the bytes): blank and `#` lines skipped,
/// the first other one the header. A line the source cannot give ends
/// the reading with its error.
pub(super) fn parse_lines<'t, E: From<CsvError>>(
    lines: &mut dyn Iterator<Item = Result<NumberedLine<'t>, E>>,
    opts: &CsvOptions,
) -> Result<Scan, E> {
    let mut content = lines.filter(|r| match r {
        Ok((_, l)) => {
            let t = l.trim();
            !t.is_empty() && !t.starts_with('#')
        }
        Err(_) => true,
    });
    let (header_line, header) = content.next().ok_or(CsvError::Empty)??;
    if header.len() > MAX_LINE_BYTES {
        return Err(CsvError::LineTooLong {
            line: header_line,
            bytes: header.len(),
        }
        .into());
    }
    let mut rows = Rows {
        layout: layout(&header, header_line, opts)?,
        rows: Vec::new(),
        mark: None,
        decimal: opts.decimal.map(|d| d == ','),
        order: opts.order,
        max_i: (0, 0),
        max_j: (0, 0),
    };
    let mut spare: Vec<Cow<'static, str>> = Vec::new();
    for item in content {
        let (line, text) = item?;
        if text.len() > MAX_LINE_BYTES {
            return Err(CsvError::LineTooLong {
                line,
                bytes: text.len(),
            }
            .into());
        }
        let mut fields = recycle(std::mem::take(&mut spare));
        rows.read(line, &text, &mut fields)?;
        spare = recycle(fields);
    }
    Ok(rows.into_scan()?)
}

/// The (emptied) allocation of a field list, for the next line's fields.
fn recycle<'b>(mut v: Vec<Cow<'_, str>>) -> Vec<Cow<'b, str>> {
    v.clear();
    v.into_iter().map(|_| Cow::Borrowed("")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fields(line: &str, sep: char) -> Result<Vec<String>, String> {
        let mut out = Vec::new();
        split(line, sep, &mut out)?;
        Ok(out.into_iter().map(|c| c.into_owned()).collect())
    }

    #[test]
    fn fields_split_outside_quotes() {
        assert_eq!(fields("a, b ,c", ',').unwrap(), ["a", "b", "c"]);
        assert_eq!(
            fields("\"a,1\";\"say \"\"hi\"\"\";;x", ';').unwrap(),
            ["a,1", "say \"hi\"", "", "x"]
        );
        assert_eq!(fields(" 1\t 2 \t", '\t').unwrap(), ["1", "2", ""]);
        assert_eq!(fields("", ',').unwrap(), [""]);
        assert!(fields("1,\"2", ',').unwrap_err().contains("does not close"));
        assert!(fields("\"1\"2,3", ',')
            .unwrap_err()
            .contains("after its closing quote"));
    }

    #[test]
    fn line_endings_of_all_kinds_count_lines() {
        let got: Vec<(usize, &str)> = lines("a\r\nb\rc\n\nd").collect();
        assert_eq!(got, [(1, "a"), (2, "b"), (3, "c"), (4, ""), (5, "d")]);
    }

    #[test]
    fn header_names_compare_without_case_quotes_or_units() {
        assert_eq!(column_name(" X (mm) "), "x");
        assert_eq!(column_name("z[mm]"), "z");
        assert_eq!(column_name("Probe"), "probe");
        assert_eq!(two_digits(0.001_231_8), "0.0012");
        assert_eq!(two_digits(0.5), "0.50");
        assert_eq!(two_digits(37.2), "37");
    }
}
