//! The I++ DME line codec (specification 1.4.3, sections 6.1 and 6.2),
//! shared by the daemon's client (`sources::ipp`) and the simulated server
//! (`cmm_sim::ipp`). Pure: no I/O.
//!
//! A line is ASCII 32–126 ended by CR LF, at most [`MAX_LINE`] characters.
//! A client line is a 5-character tag, a space and a method call; a server
//! line is a tag, a space and one of `&` (acknowledged), `%` (complete),
//! `# data` and `! Error(F1, F2, F3, "text")`. What real servers send is
//! wider than the grammar: `#` without the space after it, spaces around
//! commas and parentheses, F3 quoted or not. The parser takes all of these;
//! the formatter writes the grammar's form, so what this side sends is what
//! the specification's examples show.

use std::fmt;

pub mod scan;

/// Longest line either side accepts, CR LF excluded (the specification's
/// "should not exceed 65536").
pub const MAX_LINE: usize = 65536;

/// A line's tag: `00001`–`99999` for commands, `E0001`–`E9999` for event
/// commands (names ending in `E`), `E0000` for what the server sends
/// unsolicited.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Tag {
    Command(u32),
    Event(u16),
    Unsolicited,
}

impl Tag {
    pub fn parse(s: &str) -> Result<Tag, LineError> {
        let b = s.as_bytes();
        if b.len() != 5 {
            return Err(LineError::BadTag(s.to_string()));
        }
        let digits = |d: &[u8]| d.iter().all(u8::is_ascii_digit);
        let value = |d: &str| d.parse::<u32>().map_err(|_| LineError::BadTag(s.into()));
        match b[0] {
            b'E' if digits(&b[1..]) => match value(&s[1..])? {
                0 => Ok(Tag::Unsolicited),
                n => Ok(Tag::Event(n as u16)),
            },
            _ if digits(b) => match value(s)? {
                0 => Err(LineError::BadTag(s.to_string())),
                n => Ok(Tag::Command(n)),
            },
            _ => Err(LineError::BadTag(s.to_string())),
        }
    }
}

impl fmt::Display for Tag {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Tag::Command(n) => write!(f, "{n:05}"),
            Tag::Event(n) => write!(f, "E{n:04}"),
            Tag::Unsolicited => f.write_str("E0000"),
        }
    }
}

/// Hands out tags in order, wrapping 99999 → 00001 (commands) and
/// E9999 → E0001 (events); never `00000` or `E0000`.
#[derive(Clone, Debug, Default)]
pub(crate) struct Tags {
    command: u32,
    event: u16,
}

impl Tags {
    /// Starts after `last` (a command tag number), so a restarted client does
    /// not reuse the tags of a transaction the server may still hold.
    pub fn after(last: u32) -> Tags {
        Tags {
            command: last % 99_999,
            event: 0,
        }
    }

    /// The tag for `method`: an event tag when its name ends in `E`.
    pub(crate) fn for_method(&mut self, method: &str) -> Tag {
        if method_name(method).ends_with('E') {
            self.event = self.event % 9_999 + 1;
            Tag::Event(self.event)
        } else {
            self.command = self.command % 99_999 + 1;
            Tag::Command(self.command)
        }
    }
}

/// `Name` of `Name(...)`.
fn method_name(method: &str) -> &str {
    method.split('(').next().unwrap_or("").trim()
}

/// Why a line was refused.
#[derive(Clone, Debug, PartialEq)]
pub enum LineError {
    TooLong(usize),
    IllegalCharacter(u8, usize),
    BadTag(String),
    NoSpaceAfterTag,
    UnknownKind(char),
    Syntax(String),
    Empty,
}

impl fmt::Display for LineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LineError::TooLong(n) => {
                write!(f, "line of {n} characters is over the {MAX_LINE} limit")
            }
            LineError::IllegalCharacter(c, at) => {
                write!(
                    f,
                    "byte {c:#04x} at column {} is not printable ASCII",
                    at + 1
                )
            }
            LineError::BadTag(t) => write!(f, "{t:?} is not a tag (00001-99999, E0000-E9999)"),
            LineError::NoSpaceAfterTag => f.write_str("no space at column 6"),
            LineError::UnknownKind(c) => write!(f, "{c:?} at column 7 is none of & % # !"),
            LineError::Syntax(s) => write!(f, "syntax error: {s}"),
            LineError::Empty => f.write_str("empty line"),
        }
    }
}

impl std::error::Error for LineError {}

/// Splits a byte stream into lines at LF (a CR before it is dropped; a
/// bare LF is taken too). A line over [`MAX_LINE`] is skipped whole and
/// reported once; its bytes are never kept beyond the limit.
#[derive(Debug, Default)]
pub struct LineSplitter {
    buf: Vec<u8>,
    overlong: Option<usize>,
}

impl LineSplitter {
    /// Every line completed by `bytes`, in order.
    pub fn push(&mut self, bytes: &[u8]) -> Vec<Result<String, LineError>> {
        let mut out = Vec::new();
        for &b in bytes {
            if b == b'\n' {
                out.push(self.take());
                continue;
            }
            match &mut self.overlong {
                Some(n) => *n += 1,
                None if self.buf.len() > MAX_LINE => self.overlong = Some(self.buf.len() + 1),
                None => self.buf.push(b),
            }
        }
        out
    }

    fn take(&mut self) -> Result<String, LineError> {
        let mut line = std::mem::take(&mut self.buf);
        if let Some(n) = self.overlong.take() {
            return Err(LineError::TooLong(n));
        }
        if line.last() == Some(&b'\r') {
            line.pop();
        }
        if line.len() > MAX_LINE {
            return Err(LineError::TooLong(line.len()));
        }
        check_ascii(&line)?;
        // Checked: every byte is printable ASCII.
        Ok(String::from_utf8(line).unwrap_or_default())
    }
}

/// Every byte printable ASCII (32–126).
pub(crate) fn check_ascii(line: &[u8]) -> Result<(), LineError> {
    match line.iter().position(|b| !(32..=126).contains(b)) {
        Some(at) => Err(LineError::IllegalCharacter(line[at], at)),
        None => Ok(()),
    }
}

/// `tag method` + CR LF.
pub fn format_command(tag: Tag, method: &str) -> String {
    format!("{tag} {method}\r\n")
}

/// A client line as the server reads it.
#[derive(Clone, Debug, PartialEq)]
pub struct CommandLine {
    pub tag: Tag,
    /// The method's name (`PtMeas`).
    pub name: String,
    /// The method's arguments, parsed.
    pub args: Vec<Item>,
}

/// Parses a client line (CR LF already removed).
pub fn parse_command(line: &str) -> Result<CommandLine, LineError> {
    let (tag, rest) = split_tag(line)?;
    let item = Parser::new(rest).whole_item()?;
    match item {
        Item::Call(name, args) => Ok(CommandLine { tag, name, args }),
        // The NIST files and some clients send `StartSession` bare.
        Item::Name(name) => Ok(CommandLine {
            tag,
            name,
            args: Vec::new(),
        }),
        other => Err(LineError::Syntax(format!("{other:?} is not a method call"))),
    }
}

fn split_tag(line: &str) -> Result<(Tag, &str), LineError> {
    if line.is_empty() {
        return Err(LineError::Empty);
    }
    check_ascii(line.as_bytes())?;
    let tag = Tag::parse(line.get(..5).unwrap_or(line))?;
    match line.as_bytes().get(5) {
        Some(b' ') => Ok((tag, &line[6..])),
        _ => Err(LineError::NoSpaceAfterTag),
    }
}

/// An error a server reports: `Error(F1, F2, F3, "text")`.
#[derive(Clone, Debug, PartialEq)]
pub struct ErrorReply {
    /// F1: 0 info, 1 warning, 2 repairable, 3 needs the operator, 9 fatal.
    pub severity: u8,
    /// F2: the four-digit error number.
    pub code: u16,
    /// F3: the method that reported it.
    pub method: String,
    pub text: String,
}

impl ErrorReply {
    pub fn new(severity: u8, code: u16, method: &str, text: &str) -> ErrorReply {
        ErrorReply {
            severity,
            code,
            method: method.into(),
            text: text.into(),
        }
    }
}

impl fmt::Display for ErrorReply {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "error {:04} of severity {} from {}: {}",
            self.code, self.severity, self.method, self.text
        )
    }
}

/// What follows a server line's tag.
#[derive(Clone, Debug, PartialEq)]
pub enum Reply {
    Ack,
    Done,
    /// The data as sent (parse it with [`parse_items`]).
    Data(String),
    Error(ErrorReply),
}

/// A server line.
#[derive(Clone, Debug, PartialEq)]
pub struct ResponseLine {
    pub tag: Tag,
    pub reply: Reply,
}

/// Parses a server line (CR LF already removed).
pub fn parse_response(line: &str) -> Result<ResponseLine, LineError> {
    let (tag, rest) = split_tag(line)?;
    // Some servers put more than one space after the tag.
    let rest = rest.trim_start();
    let mut chars = rest.chars();
    let kind = chars.next().ok_or(LineError::UnknownKind(' '))?;
    let body = chars.as_str();
    let reply = match kind {
        '&' if body.trim().is_empty() => Reply::Ack,
        '%' if body.trim().is_empty() => Reply::Done,
        '&' | '%' => return Err(LineError::Syntax(format!("{kind} followed by {body:?}"))),
        '#' => Reply::Data(body.trim().to_string()),
        '!' => Reply::Error(parse_error(body)?),
        c => return Err(LineError::UnknownKind(c)),
    };
    Ok(ResponseLine { tag, reply })
}

fn parse_error(body: &str) -> Result<ErrorReply, LineError> {
    let bad = || LineError::Syntax(format!("{body:?} is not Error(F1, F2, F3, text)"));
    let Item::Call(name, args) = Parser::new(body).whole_item()? else {
        return Err(bad());
    };
    if name != "Error" || args.len() != 4 {
        return Err(bad());
    }
    let severity = match &args[0] {
        Item::Number(n) if n.fract() == 0.0 && (0.0..=9.0).contains(n) => *n as u8,
        _ => return Err(bad()),
    };
    let code = match &args[1] {
        Item::Number(n) if n.fract() == 0.0 && (0.0..=9999.0).contains(n) => *n as u16,
        _ => return Err(bad()),
    };
    let method = match &args[2] {
        Item::Str(s) | Item::Name(s) => s.clone(),
        Item::Call(n, _) => n.clone(),
        Item::Number(_) => return Err(bad()),
    };
    let text = match &args[3] {
        Item::Str(s) | Item::Name(s) => s.clone(),
        _ => return Err(bad()),
    };
    Ok(ErrorReply {
        severity,
        code,
        method,
        text,
    })
}

/// Formats a server line (with CR LF).
pub fn format_response(tag: Tag, reply: &Reply) -> String {
    match reply {
        Reply::Ack => format!("{tag} &\r\n"),
        Reply::Done => format!("{tag} %\r\n"),
        Reply::Data(d) => format!("{tag} # {d}\r\n"),
        Reply::Error(e) => format!(
            "{tag} ! Error({}, {:04}, \"{}\", \"{}\")\r\n",
            e.severity, e.code, e.method, e.text
        ),
    }
}

/// One element of an argument or data list.
#[derive(Clone, Debug, PartialEq)]
pub enum Item {
    Number(f64),
    /// `"text"` (without the quotes).
    Str(String),
    /// A bare name: `PartCsy`, `E0553`, an unquoted F3.
    Name(String),
    /// `Name(args)`, with dotted names (`Tool.PtMeasPar.Approach(2)`).
    Call(String, Vec<Item>),
}

impl Item {
    pub fn number(&self) -> Option<f64> {
        match self {
            Item::Number(n) => Some(*n),
            _ => None,
        }
    }
}

/// Parses a comma-separated list (a data line, a method's arguments).
pub fn parse_items(text: &str) -> Result<Vec<Item>, LineError> {
    let mut p = Parser::new(text);
    let items = p.list(None)?;
    p.end()?;
    Ok(items)
}

/// Items nest at most this deep (a hostile line cannot exhaust the stack).
const MAX_DEPTH: usize = 16;

struct Parser<'a> {
    s: &'a [u8],
    at: usize,
    depth: usize,
}

impl<'a> Parser<'a> {
    fn new(s: &'a str) -> Parser<'a> {
        Parser {
            s: s.as_bytes(),
            at: 0,
            depth: 0,
        }
    }

    fn err(&self, what: &str) -> LineError {
        LineError::Syntax(format!("{what} at column {}", self.at + 1))
    }

    fn skip_spaces(&mut self) {
        while self.s.get(self.at) == Some(&b' ') {
            self.at += 1;
        }
    }

    fn peek(&mut self) -> Option<u8> {
        self.skip_spaces();
        self.s.get(self.at).copied()
    }

    fn end(&mut self) -> Result<(), LineError> {
        match self.peek() {
            None => Ok(()),
            Some(_) => Err(self.err("unexpected text")),
        }
    }

    fn whole_item(&mut self) -> Result<Item, LineError> {
        let item = self.item()?;
        self.end()?;
        Ok(item)
    }

    /// Items separated by commas, up to `close` (or the end).
    fn list(&mut self, close: Option<u8>) -> Result<Vec<Item>, LineError> {
        let mut items = Vec::new();
        if self.peek() == close {
            return Ok(items);
        }
        loop {
            items.push(self.item()?);
            match self.peek() {
                Some(b',') => self.at += 1,
                c if c == close => return Ok(items),
                _ => return Err(self.err("expected ',' or the end of the list")),
            }
        }
    }

    fn item(&mut self) -> Result<Item, LineError> {
        match self.peek() {
            Some(b'"') => self.string(),
            // A bare tuple, `(1.0, 0.0, 0.0)`, as some data lines carry.
            Some(b'(') => self.call(String::new()),
            Some(c) if c.is_ascii_alphabetic() => self.named(),
            Some(c) if c.is_ascii_digit() || matches!(c, b'+' | b'-' | b'.') => self.number(),
            _ => Err(self.err("expected a value")),
        }
    }

    fn string(&mut self) -> Result<Item, LineError> {
        let start = self.at + 1;
        let len = self.s[start..]
            .iter()
            .position(|&b| b == b'"')
            .ok_or_else(|| self.err("unterminated string"))?;
        self.at = start + len + 1;
        Ok(Item::Str(
            String::from_utf8_lossy(&self.s[start..start + len]).into_owned(),
        ))
    }

    fn named(&mut self) -> Result<Item, LineError> {
        let start = self.at;
        while self
            .s
            .get(self.at)
            .is_some_and(|b| b.is_ascii_alphanumeric() || *b == b'.' || *b == b'_')
        {
            self.at += 1;
        }
        let name = String::from_utf8_lossy(&self.s[start..self.at]).into_owned();
        if self.peek() != Some(b'(') {
            return Ok(Item::Name(name));
        }
        self.call(name)
    }

    fn call(&mut self, name: String) -> Result<Item, LineError> {
        if self.depth >= MAX_DEPTH {
            return Err(self.err("nesting too deep"));
        }
        self.at += 1;
        self.depth += 1;
        let args = self.list(Some(b')'))?;
        self.depth -= 1;
        self.at += 1;
        Ok(Item::Call(name, args))
    }

    fn number(&mut self) -> Result<Item, LineError> {
        let start = self.at;
        while self
            .s
            .get(self.at)
            .is_some_and(|b| b.is_ascii_digit() || matches!(b, b'+' | b'-' | b'.' | b'e' | b'E'))
        {
            self.at += 1;
        }
        let text = std::str::from_utf8(&self.s[start..self.at]).unwrap_or("");
        match text.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(Item::Number(v)),
            _ => Err(LineError::Syntax(format!("{text:?} is not a number"))),
        }
    }
}

/// A number as the grammar allows it: plain decimal, at most 16 digits.
pub fn fmt_number(v: f64) -> String {
    let plain = format!("{v}");
    if plain.bytes().filter(u8::is_ascii_digit).count() <= 16 {
        return plain;
    }
    let int_digits = format!("{:.0}", v.abs().trunc()).len();
    let decimals = 16usize.saturating_sub(int_digits);
    let s = format!("{v:.decimals$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    };
    if s == "-0" {
        "0".into()
    } else {
        s
    }
}

/// The fields of a `PtMeas` reply (and of `Get(X(), Y(), Z())`) that this
/// project uses; absent ones are `None`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PtReport {
    pub x: Option<f64>,
    pub y: Option<f64>,
    pub z: Option<f64>,
    pub ijk: Option<[f64; 3]>,
    pub er: Option<f64>,
}

impl PtReport {
    /// Reads `X(..), Y(..), Z(..), IJK(..), ER(..)` in any order; other
    /// properties (`Tool.A(45)`, `R(..)`) are ignored.
    pub fn parse(data: &str) -> Result<PtReport, LineError> {
        let mut r = PtReport::default();
        for item in parse_items(data)? {
            let Item::Call(name, args) = item else {
                continue;
            };
            let nums: Option<Vec<f64>> = args.iter().map(Item::number).collect();
            let nums = nums.ok_or_else(|| LineError::Syntax(format!("{name}(..) not numbers")))?;
            match (name.as_str(), nums.as_slice()) {
                ("X", [v]) => r.x = Some(*v),
                ("Y", [v]) => r.y = Some(*v),
                ("Z", [v]) => r.z = Some(*v),
                ("ER", [v]) => r.er = Some(*v),
                ("IJK", [i, j, k]) => r.ijk = Some([*i, *j, *k]),
                ("X" | "Y" | "Z" | "ER" | "IJK", _) => {
                    return Err(LineError::Syntax(format!(
                        "{name} with {} values",
                        nums.len()
                    )))
                }
                _ => {}
            }
        }
        Ok(r)
    }

    pub fn xyz(&self) -> Option<[f64; 3]> {
        Some([self.x?, self.y?, self.z?])
    }

    /// `X(x), Y(y), Z(z)[, IJK(i, j, k)][, ER(r)]` as a server sends it.
    pub fn format(&self) -> String {
        let mut parts = Vec::new();
        for (name, v) in [("X", self.x), ("Y", self.y), ("Z", self.z)] {
            if let Some(v) = v {
                parts.push(format!("{name}({})", fmt_number(v)));
            }
        }
        if let Some([i, j, k]) = self.ijk {
            parts.push(format!(
                "IJK({}, {}, {})",
                fmt_number(i),
                fmt_number(j),
                fmt_number(k)
            ));
        }
        if let Some(r) = self.er {
            parts.push(format!("ER({})", fmt_number(r)));
        }
        parts.join(", ")
    }
}

/// `PtMeas(X(x), Y(y), Z(z), IJK(i, j, k))`.
pub fn pt_meas(p: [f64; 3], n: [f64; 3]) -> String {
    format!(
        "PtMeas({}, IJK({}, {}, {}))",
        xyz_args(p),
        fmt_number(n[0]),
        fmt_number(n[1]),
        fmt_number(n[2])
    )
}

/// `GoTo(X(x), Y(y), Z(z))`.
pub fn go_to(p: [f64; 3]) -> String {
    format!("GoTo({})", xyz_args(p))
}

fn xyz_args(p: [f64; 3]) -> String {
    format!(
        "X({}), Y({}), Z({})",
        fmt_number(p[0]),
        fmt_number(p[1]),
        fmt_number(p[2])
    )
}

/// The numbers of `Name(..)` items in `args` by name (`X`, `Y`, `Z`, `IJK`,
/// `Tool.PtMeasPar.Approach`, ...), as the server reads a command.
pub fn calls(args: &[Item]) -> Vec<(&str, Vec<f64>)> {
    args.iter()
        .filter_map(|a| match a {
            Item::Call(n, inner) => {
                Some((n.as_str(), inner.iter().filter_map(Item::number).collect()))
            }
            _ => None,
        })
        .collect()
}

/// A coordinate system transformation as `SetCsyTransformation(PartCsy,
/// X0, Y0, Z0, Theta, Psi, Phi)` states it: Euler angles in degrees, the
/// rotation the specification's `R33::Create` builds (its transpose maps
/// part to machine), p_machine = Rz(Psi)·Rx(Theta)·Rz(Phi)·p_part + (X0, Y0, Z0).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Csy {
    pub origin: [f64; 3],
    /// Theta, Psi, Phi in degrees.
    pub(crate) angles: [f64; 3],
}

impl Csy {
    pub fn new(v: [f64; 6]) -> Csy {
        Csy {
            origin: [v[0], v[1], v[2]],
            angles: [v[3], v[4], v[5]],
        }
    }

    /// The specification's matrix (rows), from machine to part directions.
    pub fn matrix(&self) -> [[f64; 3]; 3] {
        let [t, p, f] = self.angles.map(f64::to_radians);
        let (c1, s1, c2, s2, c3, s3) = (t.cos(), t.sin(), p.cos(), p.sin(), f.cos(), f.sin());
        [
            [c2 * c3 - c1 * s2 * s3, s2 * c3 + c1 * c2 * s3, s1 * s3],
            [-c2 * s3 - c1 * s2 * c3, -s2 * s3 + c1 * c2 * c3, s1 * c3],
            [s1 * s2, -s1 * c2, c1],
        ]
    }

    /// A direction from part to machine coordinates.
    pub fn dir_to_machine(&self, d: [f64; 3]) -> [f64; 3] {
        let m = self.matrix();
        [0, 1, 2].map(|c| m[0][c] * d[0] + m[1][c] * d[1] + m[2][c] * d[2])
    }

    /// A direction from machine to part coordinates.
    pub fn dir_to_part(&self, d: [f64; 3]) -> [f64; 3] {
        let m = self.matrix();
        [0, 1, 2].map(|r| m[r][0] * d[0] + m[r][1] * d[1] + m[r][2] * d[2])
    }

    pub fn to_machine(&self, p: [f64; 3]) -> [f64; 3] {
        let d = self.dir_to_machine(p);
        [0, 1, 2].map(|c| d[c] + self.origin[c])
    }

    pub fn to_part(&self, p: [f64; 3]) -> [f64; 3] {
        self.dir_to_part([0, 1, 2].map(|c| p[c] - self.origin[c]))
    }

    /// `SetCsyTransformation(PartCsy, ...)`.
    pub fn command(&self) -> String {
        let v = [self.origin, self.angles].concat();
        let args: Vec<String> = v.iter().map(|x| fmt_number(*x)).collect();
        format!("SetCsyTransformation(PartCsy, {})", args.join(", "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tags_wrap_and_never_use_zero() {
        let mut t = Tags::after(99_998);
        assert_eq!(t.for_method("Home()"), Tag::Command(99_999));
        assert_eq!(t.for_method("Home()"), Tag::Command(1));
        assert_eq!(t.for_method("GetErrStatusE()").to_string(), "E0001");
        assert_eq!(Tag::Command(12).to_string(), "00012");
        assert!(Tag::parse("00000").is_err());
        assert_eq!(Tag::parse("E0000"), Ok(Tag::Unsolicited));
        assert!(Tag::parse("A4711").is_err());
        assert!(Tag::parse("E20").is_err());
    }

    #[test]
    fn the_event_tag_counter_wraps_after_e9999() {
        let mut t = Tags {
            event: 9_999,
            ..Tags::default()
        };
        assert_eq!(t.for_method("AbortE()"), Tag::Event(1));
    }

    #[test]
    fn server_lines_of_every_kind_parse() {
        let ok = |l: &str| parse_response(l).unwrap();
        assert_eq!(ok("00001 &").reply, Reply::Ack);
        assert_eq!(ok("00001 %").reply, Reply::Done);
        assert_eq!(
            ok("00005 # X(99.93), Y(17.148)").reply,
            Reply::Data("X(99.93), Y(17.148)".into())
        );
        assert_eq!(
            ok("00005 #X(1)").reply,
            Reply::Data("X(1)".into()),
            "data without the space after #"
        );
        let e = ok("00003 ! Error(3, 2500, GoTo, \"Machine limit encountered\")");
        assert_eq!(
            e.reply,
            Reply::Error(ErrorReply::new(
                3,
                2500,
                "GoTo",
                "Machine limit encountered"
            ))
        );
        let e = ok("E0000 ! Error ( 3 , 0500 , \"HealthCheck\" , \"Emergency stop\" )");
        assert_eq!(e.tag, Tag::Unsolicited);
        assert_eq!(
            e.reply,
            Reply::Error(ErrorReply::new(3, 500, "HealthCheck", "Emergency stop"))
        );
        let e = ok("00051 ! Error(2,0006,GoTo,\"Transaction aborted\")");
        assert!(matches!(e.reply, Reply::Error(ErrorReply { code: 6, .. })));
    }

    #[test]
    fn malformed_server_lines_are_errors_naming_the_fault() {
        assert!(matches!(
            parse_response("0001 &"),
            Err(LineError::BadTag(_))
        ));
        assert_eq!(parse_response("00001&"), Err(LineError::NoSpaceAfterTag));
        assert!(matches!(
            parse_response("00001 $"),
            Err(LineError::UnknownKind('$'))
        ));
        assert!(parse_response("00001 ! Error(3, 2500)").is_err());
        assert!(parse_response("00001 ! Error(3, 2500, GoTo, \"x)").is_err());
        assert!(matches!(
            parse_response("00001 \u{7f}"),
            Err(LineError::IllegalCharacter(0x7f, 6))
        ));
    }

    #[test]
    fn the_splitter_takes_crlf_and_lf_and_skips_an_overlong_line_once() {
        let mut s = LineSplitter::default();
        assert_eq!(
            s.push(b"00001 &\r\n00001 %\n0000"),
            vec![Ok("00001 &".into()), Ok("00001 %".into())]
        );
        assert_eq!(s.push(b"2 &\r\n"), vec![Ok("00002 &".into())]);
        let long = vec![b'a'; MAX_LINE + 10];
        let out = s.push(&long);
        assert!(out.is_empty());
        let out = s.push(b"\r\n00003 %\r\n");
        assert!(matches!(out[0], Err(LineError::TooLong(_))));
        assert_eq!(out[1], Ok("00003 %".into()));
        let exact = vec![b'a'; MAX_LINE];
        let mut s = LineSplitter::default();
        let mut line = exact.clone();
        line.extend_from_slice(b"\r\n");
        assert_eq!(s.push(&line), vec![Ok(String::from_utf8(exact).unwrap())]);
    }

    #[test]
    fn pt_meas_reports_parse_in_any_order_with_other_fields_ignored() {
        let r = PtReport::parse("X(199.998),Y(250.123),Z(300.002),Tool.A(45)").unwrap();
        assert_eq!(r.xyz(), Some([199.998, 250.123, 300.002]));
        let r = PtReport::parse(" ER(2) , IJK( 0 , 0.6 , 0.8 ), X(1), Y(2), Z(-3e-1)").unwrap();
        assert_eq!(r.ijk, Some([0.0, 0.6, 0.8]));
        assert_eq!(r.er, Some(2.0));
        assert_eq!(r.z, Some(-0.3));
        assert!(PtReport::parse("IJK(1, 2)").is_err());
    }

    #[test]
    fn commands_format_as_the_specification_writes_them() {
        assert_eq!(
            format_command(
                Tag::Command(15),
                &pt_meas([200.0, 250.0, 300.0], [0.0, 0.0, 1.0])
            ),
            "00015 PtMeas(X(200), Y(250), Z(300), IJK(0, 0, 1))\r\n"
        );
        let c = parse_command("00009 SetCsyTransformation(PartCsy,10, 20,30, 0, 0, 0)").unwrap();
        assert_eq!(c.name, "SetCsyTransformation");
        assert_eq!(c.args[0], Item::Name("PartCsy".into()));
        assert_eq!(c.args.len(), 7);
        assert_eq!(
            parse_command("00001 StartSession").unwrap().name,
            "StartSession"
        );
    }

    #[test]
    fn numbers_keep_at_most_sixteen_digits_and_round_trip_when_they_fit() {
        assert_eq!(fmt_number(0.1 + 0.2), "0.3");
        assert_eq!(fmt_number(-1.5), "-1.5");
        assert_eq!(fmt_number(1e-7), "0.0000001");
        for v in [12.345678901234, -0.000123, 250.0] {
            assert_eq!(fmt_number(v).parse::<f64>().unwrap(), v);
        }
    }
    #[test]
    fn the_part_frame_follows_the_euler_angles_of_the_specification() {
        // Theta = 90: part z is machine -y... checked against Rz(psi) Rx(theta) Rz(phi).
        let c = Csy::new([10.0, 20.0, 30.0, 90.0, 0.0, 0.0]);
        let m = c.to_machine([0.0, 0.0, 1.0]);
        let want = [10.0, 19.0, 30.0];
        for k in 0..3 {
            assert!((m[k] - want[k]).abs() < 1e-12, "{m:?}");
        }
        let c = Csy::new([1.0, -2.0, 3.0, 25.0, 40.0, -70.0]);
        let p = [3.5, -1.25, 8.0];
        let back = c.to_part(c.to_machine(p));
        for k in 0..3 {
            assert!((back[k] - p[k]).abs() < 1e-12);
        }
        // Rz(psi) first column, with theta = phi = 0: (cos psi, sin psi, 0).
        let c = Csy::new([0.0, 0.0, 0.0, 0.0, 30.0, 0.0]);
        let x = c.dir_to_machine([1.0, 0.0, 0.0]);
        assert!((x[0] - 30f64.to_radians().cos()).abs() < 1e-12);
        assert!((x[1] - 30f64.to_radians().sin()).abs() < 1e-12);
    }
}
