//! The shapes of a point line that controllers print, as data: parsed once
//! from `[xyz] format` (with `separator`, `decimal` and `scale`)
//! into a [`PointFormat`], then applied to every line of an xyz list.
//!
//! - `"x,y,z"` (the default): three numbers split by `separator` (auto:
//!   commas, semicolons or whitespace); `"x,y,z,w"` the same with an
//!   optional fourth number (a deviation, a probe radius), read and ignored.
//! - A template such as `"X{x},Y{y},Z{z}"` or `"P {x} {y} {z} {w}"`:
//!   literal text matched exactly (a space matches any run of blanks),
//!   `{x}`, `{y}`, `{z}` once each, `{w}` at most once and last, where the
//!   line may also end.
//!
//! `decimal = ","` reads decimal commas; `scale` multiplies what is read
//! into mm (`0.001` for integer micrometres). A scale whose inverse is a
//! whole number divides by it instead, so `X100123` with `scale = 0.001`
//! is bit for bit the number `100.123` (one correctly rounded division).

/// What one line of a point list is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum XyzLine {
    Point([f64; 3]),
    /// Three numbers, not all finite.
    NonFinite([f64; 3]),
    NotAPoint,
}

/// A value in a template.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Field {
    X,
    Y,
    Z,
    /// The optional fourth value.
    W,
}

/// A part of a template: text to match, or a value.
#[derive(Clone, Debug, PartialEq)]
pub enum Piece {
    Literal(String),
    Field(Field),
}

/// `format = ...` as written, checked: the default split form or a
/// template.
#[derive(Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(try_from = "String", into = "String")]
pub enum Template {
    /// `"x,y,z"` or, with `fourth`, `"x,y,z,w"`.
    Split {
        fourth: bool,
    },
    Pieces(Vec<Piece>),
}

impl Template {
    /// Reads `format`; the error says what is wrong with it.
    pub fn parse(s: &str) -> Result<Template, String> {
        match s {
            "x,y,z" => return Ok(Template::Split { fourth: false }),
            "x,y,z,w" => return Ok(Template::Split { fourth: true }),
            _ => {}
        }
        let pieces = pieces(s)?;
        check_fields(s, &pieces)?;
        Ok(Template::Pieces(pieces))
    }

    /// The template as written (what `check-config` prints back).
    pub fn text(&self) -> String {
        match self {
            Template::Split { fourth: false } => "x,y,z".into(),
            Template::Split { fourth: true } => "x,y,z,w".into(),
            Template::Pieces(p) => p
                .iter()
                .map(|p| match p {
                    Piece::Literal(l) => l.replace('{', "{{").replace('}', "}}"),
                    Piece::Field(f) => format!("{{{}}}", f.name()),
                })
                .collect(),
        }
    }
}

impl TryFrom<String> for Template {
    type Error = String;
    fn try_from(s: String) -> Result<Template, String> {
        Template::parse(&s)
    }
}

impl From<Template> for String {
    fn from(t: Template) -> String {
        t.text()
    }
}

impl Default for Template {
    fn default() -> Template {
        Template::Split { fourth: false }
    }
}

impl Field {
    fn name(self) -> char {
        match self {
            Field::X => 'x',
            Field::Y => 'y',
            Field::Z => 'z',
            Field::W => 'w',
        }
    }
}

/// Splits a template into literals and `{name}` fields (`{{`, `}}` are
/// literal braces).
fn pieces(s: &str) -> Result<Vec<Piece>, String> {
    let mut out = Vec::new();
    let mut lit = String::new();
    let mut chars = s.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '{' if chars.peek() == Some(&'{') => {
                chars.next();
                lit.push('{');
            }
            '}' if chars.peek() == Some(&'}') => {
                chars.next();
                lit.push('}');
            }
            '{' => {
                let name: String = chars.by_ref().take_while(|&c| c != '}').collect();
                let field = match name.as_str() {
                    "x" => Field::X,
                    "y" => Field::Y,
                    "z" => Field::Z,
                    "w" => Field::W,
                    _ => return Err(format!("{s:?}: {{{name}}} is not a field; use {{x}}, {{y}}, {{z}} and an optional {{w}}")),
                };
                if !lit.is_empty() {
                    out.push(Piece::Literal(std::mem::take(&mut lit)));
                }
                out.push(Piece::Field(field));
            }
            '}' => {
                return Err(format!(
                    "{s:?}: a '}}' closes no field (write '}}}}' for a brace)"
                ))
            }
            c => lit.push(c),
        }
    }
    if !lit.is_empty() {
        out.push(Piece::Literal(lit));
    }
    Ok(out)
}

/// x, y and z once each, `{w}` at most once and after them, and text
/// between every two fields (or a number could not end).
fn check_fields(s: &str, pieces: &[Piece]) -> Result<(), String> {
    let fields: Vec<Field> = pieces
        .iter()
        .filter_map(|p| match p {
            Piece::Field(f) => Some(*f),
            Piece::Literal(_) => None,
        })
        .collect();
    for f in [Field::X, Field::Y, Field::Z] {
        let n = fields.iter().filter(|&&g| g == f).count();
        if n != 1 {
            return Err(format!(
                "{s:?} has {{{}}} {n} times; a point format has {{x}}, {{y}} and {{z}} once each, like \"X{{x}},Y{{y}},Z{{z}}\"",
                f.name()
            ));
        }
    }
    match fields.iter().position(|&f| f == Field::W) {
        Some(k) if k != fields.len() - 1 || fields.len() != 4 => {
            return Err(format!(
                "{s:?}: {{w}} may appear once, after {{x}}, {{y}} and {{z}}"
            ))
        }
        _ => {}
    }
    let adjacent = pieces
        .windows(2)
        .any(|w| matches!(w, [Piece::Field(_), Piece::Field(_)]));
    if adjacent {
        return Err(format!(
            "{s:?}: two fields with nothing between them cannot be told apart"
        ));
    }
    Ok(())
}

/// How numbers are written and scaled.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Numbers {
    /// `'.'` or `','`.
    pub decimal: char,
    /// mm per unit read.
    pub scale: f64,
}

impl Numbers {
    /// The number `text` in mm, or `None` when it is not one.
    fn read(&self, text: &str) -> Option<f64> {
        let t = text.trim();
        if t.is_empty() || t.contains(|c: char| c == '_' || c.is_whitespace()) {
            return None;
        }
        let v = if self.decimal == '.' {
            t.parse::<f64>().ok()?
        } else if t.contains('.') {
            return None;
        } else {
            t.replace(self.decimal, ".").parse::<f64>().ok()?
        };
        Some(self.apply(v))
    }

    fn apply(&self, v: f64) -> f64 {
        if self.scale == 1.0 {
            return v;
        }
        let inverse = 1.0 / self.scale;
        let whole = inverse.round();
        if whole >= 1.0 && (inverse - whole).abs() <= 1e-9 * whole {
            v / whole
        } else {
            v * self.scale
        }
    }
}

/// A checked format: the template with its separator and numbers.
#[derive(Clone, Debug, PartialEq)]
pub struct PointFormat {
    pub template: Template,
    /// Split form only: the one separator, or `None` for auto.
    pub separator: Option<char>,
    pub numbers: Numbers,
}

impl Default for PointFormat {
    fn default() -> PointFormat {
        PointFormat {
            template: Template::default(),
            separator: None,
            numbers: Numbers {
                decimal: '.',
                scale: 1.0,
            },
        }
    }
}

impl PointFormat {
    /// Reads one line (without its end of line).
    pub fn parse(&self, line: &str) -> XyzLine {
        let values = match &self.template {
            Template::Split { fourth } => self.split(line.trim(), *fourth),
            Template::Pieces(p) => self.matched(line.trim(), p),
        };
        match values {
            Some(p) if p.iter().all(|x| x.is_finite()) => XyzLine::Point(p),
            Some(p) => XyzLine::NonFinite(p),
            None => XyzLine::NotAPoint,
        }
    }

    fn split(&self, line: &str, fourth: bool) -> Option<[f64; 3]> {
        let decimal_comma = self.numbers.decimal == ',';
        let fields: Vec<&str> = match self.separator {
            Some(c) => line.split(c).map(str::trim).collect(),
            None => line
                .split(|c: char| (c == ',' && !decimal_comma) || c == ';' || c.is_whitespace())
                .filter(|f| !f.is_empty())
                .collect(),
        };
        let n = fields.len();
        if !(n == 3 || (fourth && n == 4)) {
            return None;
        }
        if n == 4 {
            self.numbers.read(fields[3])?;
        }
        Some([
            self.numbers.read(fields[0])?,
            self.numbers.read(fields[1])?,
            self.numbers.read(fields[2])?,
        ])
    }

    /// Matches the template piece by piece; a field ends where the next
    /// literal first occurs after it.
    fn matched(&self, line: &str, pieces: &[Piece]) -> Option<[f64; 3]> {
        let mut rest = line;
        let mut p = [0.0; 3];
        let mut k = 0;
        while k < pieces.len() {
            if rest.is_empty() && optional_tail(&pieces[k..]) {
                return Some(p);
            }
            match &pieces[k] {
                Piece::Literal(l) => rest = strip_literal(rest, l)?,
                Piece::Field(f) => {
                    let next = match pieces.get(k + 1) {
                        Some(Piece::Literal(l)) => Some(l),
                        _ => None,
                    };
                    let (text, after) = match next.map(|l| split_at_literal(rest, l)) {
                        None => (rest, ""),
                        Some(Some(split)) => split,
                        Some(None) if optional_tail(&pieces[k + 1..]) => (rest, ""),
                        Some(None) => return None,
                    };
                    let v = self.numbers.read(text)?;
                    match f {
                        Field::X => p[0] = v,
                        Field::Y => p[1] = v,
                        Field::Z => p[2] = v,
                        Field::W => {}
                    }
                    rest = after;
                }
            }
            k += 1;
        }
        rest.is_empty().then_some(p)
    }
}

/// What is left of a template may be left out of a line: `{w}` and the
/// text around it.
fn optional_tail(pieces: &[Piece]) -> bool {
    pieces.contains(&Piece::Field(Field::W))
        && pieces
            .iter()
            .all(|p| matches!(p, Piece::Literal(_) | Piece::Field(Field::W)))
}

/// `rest` after the literal `l` at its start; a blank in `l` matches any
/// run of blanks.
fn strip_literal<'a>(rest: &'a str, l: &str) -> Option<&'a str> {
    let mut rest = rest;
    for c in l.chars() {
        if c == ' ' {
            let t = rest.trim_start_matches([' ', '\t']);
            if t.len() == rest.len() {
                return None;
            }
            rest = t;
        } else {
            rest = rest.strip_prefix(c)?;
        }
    }
    Some(rest)
}

/// The text before the first place where `l` matches, and from there on.
fn split_at_literal<'a>(rest: &'a str, l: &str) -> Option<(&'a str, &'a str)> {
    let first = l.chars().next()?;
    let lead = if first == ' ' {
        &[' ', '\t'][..]
    } else {
        &[first][..]
    };
    let mut from = 0;
    while let Some(off) = rest[from..].find(lead) {
        let at = from + off;
        if strip_literal(&rest[at..], l).is_some() {
            return Some((&rest[..at], &rest[at..]));
        }
        from = at + rest[at..].chars().next().map_or(1, char::len_utf8);
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn format(t: &str, decimal: char, scale: f64) -> PointFormat {
        PointFormat {
            template: Template::parse(t).unwrap(),
            separator: None,
            numbers: Numbers { decimal, scale },
        }
    }

    #[test]
    fn templates_with_prefixes_read_the_three_coordinates() {
        let f = format("X{x},Y{y},Z{z}", '.', 1.0);
        assert_eq!(
            f.parse("X1.5,Y-2,Z3e-3"),
            XyzLine::Point([1.5, -2.0, 0.003])
        );
        assert_eq!(f.parse("X1.5;Y-2,Z3"), XyzLine::NotAPoint);
        assert_eq!(f.parse("X1.5,Y-2,Z3,"), XyzLine::NotAPoint);
        let f = format("PT {y} {x} {z}", '.', 1.0);
        assert_eq!(f.parse("PT  2\t1   3"), XyzLine::Point([1.0, 2.0, 3.0]));
    }

    #[test]
    fn integer_micrometres_scale_to_exactly_the_decimal_millimetres() {
        let f = format("X{x},Y{y},Z{z}", '.', 0.001);
        assert_eq!(
            f.parse("X100000,Y200000,Z300000"),
            XyzLine::Point([100.0, 200.0, 300.0])
        );
        assert_eq!(
            f.parse("X100123,Y-7,Z1"),
            XyzLine::Point(["100.123".parse().unwrap(), -0.007, 0.001])
        );
    }

    #[test]
    fn decimal_commas_and_an_optional_fourth_value() {
        let f = format("{x};{y};{z};{w}", ',', 1.0);
        assert_eq!(
            f.parse("1,5;2;-3,25;0,01"),
            XyzLine::Point([1.5, 2.0, -3.25])
        );
        assert_eq!(f.parse("1,5;2;-3,25"), XyzLine::Point([1.5, 2.0, -3.25]));
        assert_eq!(f.parse("1.5;2;3"), XyzLine::NotAPoint);
        let f = format("x,y,z,w", ',', 1.0);
        assert_eq!(f.parse("1,5 2 3 9"), XyzLine::Point([1.5, 2.0, 3.0]));
        assert_eq!(f.parse("1,5 2 3"), XyzLine::Point([1.5, 2.0, 3.0]));
        assert_eq!(f.parse("1,5 2 3 x"), XyzLine::NotAPoint);
        let f = format("X{x},Y{y},Z{z}", ',', 1.0);
        assert_eq!(f.parse("X1,5,Y2,Z3,75"), XyzLine::Point([1.5, 2.0, 3.75]));
    }

    #[test]
    fn bad_templates_say_what_is_wrong() {
        for (t, needle) in [
            ("X{x},Y{y}", "{z} 0 times"),
            ("{x}{y},{z}", "nothing between"),
            ("{x},{w},{y},{z}", "{w} may appear once"),
            ("{x},{y},{z},{v}", "{v} is not a field"),
            ("{x},{y},{z}}", "closes no field"),
            ("{x},{x},{y},{z}", "{x} 2 times"),
        ] {
            let e = Template::parse(t).unwrap_err();
            assert!(e.contains(needle), "{t}: {e}");
        }
        let t = Template::parse("A{{{x}}},{y},{z}").unwrap();
        assert_eq!(t.text(), "A{{{x}}},{y},{z}");
    }

    #[test]
    fn non_finite_numbers_are_points_that_cannot_be_used() {
        let f = format("X{x},Y{y},Z{z}", '.', 1.0);
        assert!(matches!(f.parse("X1,Ynan,Z3"), XyzLine::NonFinite(p) if p[1].is_nan()));
    }
}
