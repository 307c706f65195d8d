//! The ISO 10303-21 (Part 21) tokenizer: bytes to tokens, each with the
//! line it starts on, so every later error can say where.
//!
//! What it knows of the exchange structure: comments `/* … */` anywhere
//! between tokens; strings in apostrophes with `''` for one apostrophe
//! (the control directives `\X\hh`, `\X2\…\X0\`, `\S\` and `\\` are
//! decoded where they are well formed and otherwise passed through as
//! written: a name or a description is never geometry); enumerations
//! `.NAME.`; binaries `"…"`; entity names `#123`; keywords (a `!` prefix for
//! user-defined ones); integers and reals (a real has a `.`); the
//! punctuation `( ) , ; = $ *`; and the `-` of `ISO-10303-21` and
//! `END-ISO-10303-21`, which are tokens of their own. Anything else is a
//! located error, never a panic: the lexer only indexes bytes it has
//! checked are there.

use std::fmt;

/// One token and the line (1-based) it starts on.
#[derive(Clone, Debug, PartialEq)]
pub struct Token {
    pub line: usize,
    pub kind: Kind,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Kind {
    /// `ISO-10303-21` (the start of the exchange structure).
    Start,
    /// `END-ISO-10303-21`.
    End,
    Keyword(String),
    /// `#n`.
    Instance(u64),
    Integer(i64),
    Real(f64),
    Str(String),
    Enumeration(String),
    Binary(String),
    Open,
    Close,
    Comma,
    Semicolon,
    Equals,
    /// `$`: no value.
    Dollar,
    /// `*`: a value derived from others.
    Star,
}

/// A byte sequence the tokenizer cannot read.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct LexError {
    pub line: usize,
    pub message: String,
}

impl fmt::Display for LexError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "line {}: {}", self.line, self.message)
    }
}

/// The longest string, keyword or number the tokenizer takes (a string of
/// a megabyte is not a name: the file is damaged or hostile).
pub(crate) const MAX_TOKEN_BYTES: usize = 1 << 20;

/// The tokens of `text`, in order.
pub(crate) fn tokenize(text: &[u8]) -> Result<Vec<Token>, LexError> {
    let mut lexer = Lexer {
        text,
        at: 0,
        line: 1,
    };
    let mut tokens = Vec::with_capacity(text.len() / 6);
    while let Some(token) = lexer.next()? {
        tokens.push(token);
    }
    Ok(tokens)
}

struct Lexer<'a> {
    text: &'a [u8],
    at: usize,
    line: usize,
}

impl<'a> Lexer<'a> {
    fn peek(&self, offset: usize) -> Option<u8> {
        self.text.get(self.at + offset).copied()
    }

    fn error(&self, line: usize, message: impl Into<String>) -> LexError {
        LexError {
            line,
            message: message.into(),
        }
    }

    /// Skips blanks and comments, counting lines.
    fn skip_space(&mut self) -> Result<(), LexError> {
        loop {
            match self.peek(0) {
                Some(b'\n') => {
                    self.line += 1;
                    self.at += 1;
                }
                Some(b' ' | b'\t' | b'\r' | 0x0c) => self.at += 1,
                Some(b'/') if self.peek(1) == Some(b'*') => {
                    let start = self.line;
                    self.at += 2;
                    loop {
                        match self.peek(0) {
                            None => return Err(self.error(start, "a comment /* is never closed")),
                            Some(b'*') if self.peek(1) == Some(b'/') => {
                                self.at += 2;
                                break;
                            }
                            Some(b'\n') => {
                                self.line += 1;
                                self.at += 1;
                            }
                            Some(_) => self.at += 1,
                        }
                    }
                }
                _ => return Ok(()),
            }
        }
    }

    fn next(&mut self) -> Result<Option<Token>, LexError> {
        self.skip_space()?;
        let line = self.line;
        let Some(c) = self.peek(0) else {
            return Ok(None);
        };
        let kind = match c {
            b'(' => self.punct(Kind::Open),
            b')' => self.punct(Kind::Close),
            b',' => self.punct(Kind::Comma),
            b';' => self.punct(Kind::Semicolon),
            b'=' => self.punct(Kind::Equals),
            b'$' => self.punct(Kind::Dollar),
            b'*' => self.punct(Kind::Star),
            b'\'' => self.string()?,
            b'"' => self.binary()?,
            b'#' => self.instance()?,
            b'.' if self
                .peek(1)
                .is_some_and(|b| b.is_ascii_alphabetic() || b == b'_') =>
            {
                self.enumeration()?
            }
            b'0'..=b'9' | b'+' | b'-' | b'.' => self.number()?,
            b'A'..=b'Z' | b'a'..=b'z' | b'_' | b'!' => self.keyword()?,
            other => {
                return Err(self.error(line, format!("unexpected {}", describe(other))));
            }
        };
        Ok(Some(Token { line, kind }))
    }

    fn punct(&mut self, kind: Kind) -> Kind {
        self.at += 1;
        kind
    }

    fn take_while(&mut self, keep: impl Fn(u8) -> bool) -> Result<&'a [u8], LexError> {
        let start = self.at;
        while self.peek(0).is_some_and(&keep) {
            self.at += 1;
            if self.at - start > MAX_TOKEN_BYTES {
                return Err(self.error(self.line, "a token longer than 1 MiB"));
            }
        }
        let text: &'a [u8] = self.text;
        Ok(&text[start..self.at])
    }

    fn keyword(&mut self) -> Result<Kind, LexError> {
        let line = self.line;
        let word = self
            .take_while(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'!' || b == b'-')?
            .to_ascii_uppercase();
        let word = String::from_utf8_lossy(&word).into_owned();
        Ok(match word.as_str() {
            "ISO-10303-21" => Kind::Start,
            "END-ISO-10303-21" => Kind::End,
            w if w.contains('-') => {
                return Err(self.error(line, format!("{w:?} is not a keyword")));
            }
            _ => Kind::Keyword(word),
        })
    }

    fn instance(&mut self) -> Result<Kind, LexError> {
        let line = self.line;
        self.at += 1;
        let digits = self.take_while(|b| b.is_ascii_digit())?;
        let text = std::str::from_utf8(digits).unwrap_or("");
        text.parse::<u64>()
            .map(Kind::Instance)
            .map_err(|_| self.error(line, "# is not followed by an instance number"))
    }

    fn enumeration(&mut self) -> Result<Kind, LexError> {
        let line = self.line;
        self.at += 1;
        let name = self.take_while(|b| b.is_ascii_alphanumeric() || b == b'_')?;
        let name = String::from_utf8_lossy(name).to_ascii_uppercase();
        if self.peek(0) != Some(b'.') {
            return Err(self.error(line, format!("the enumeration .{name} has no closing dot")));
        }
        self.at += 1;
        Ok(Kind::Enumeration(name))
    }

    fn number(&mut self) -> Result<Kind, LexError> {
        let line = self.line;
        let word = self
            .take_while(|b| b.is_ascii_digit() || matches!(b, b'+' | b'-' | b'.' | b'E' | b'e'))?;
        let text = std::str::from_utf8(word).unwrap_or("");
        // A real of Part 21 always has its point: "1." or "1.E-8".
        let real = text.contains('.');
        let parsed = match real {
            true => text.parse::<f64>().ok().map(Kind::Real),
            false => text.parse::<i64>().ok().map(Kind::Integer),
        };
        match parsed {
            Some(Kind::Real(x)) if !x.is_finite() => {
                Err(self.error(line, format!("the number {text} is out of range")))
            }
            Some(k) => Ok(k),
            None => Err(self.error(line, format!("{text:?} is not a number"))),
        }
    }

    fn string(&mut self) -> Result<Kind, LexError> {
        let start = self.line;
        self.at += 1;
        let mut raw = Vec::new();
        loop {
            match self.peek(0) {
                None => return Err(self.error(start, "a string is never closed (truncated file?)")),
                Some(b'\'') if self.peek(1) == Some(b'\'') => {
                    raw.push(b'\'');
                    self.at += 2;
                }
                Some(b'\'') => {
                    self.at += 1;
                    break;
                }
                // Part 21 strings may be wrapped over lines; the line break is
                // not part of the value.
                Some(b'\n') => {
                    self.line += 1;
                    self.at += 1;
                }
                Some(b'\r') => self.at += 1,
                Some(b) => {
                    raw.push(b);
                    self.at += 1;
                }
            }
            if raw.len() > MAX_TOKEN_BYTES {
                return Err(self.error(start, "a string longer than 1 MiB"));
            }
        }
        Ok(Kind::Str(decode(&raw)))
    }

    fn binary(&mut self) -> Result<Kind, LexError> {
        let line = self.line;
        self.at += 1;
        let digits = self.take_while(|b| b.is_ascii_hexdigit())?;
        let value = String::from_utf8_lossy(digits).into_owned();
        if self.peek(0) != Some(b'"') {
            return Err(self.error(line, "a binary \"...\" is not closed"));
        }
        self.at += 1;
        Ok(Kind::Binary(value))
    }
}

/// The value of a string's bytes: `\X2\hhhh…\X0\` (UTF-16 code units),
/// `\X\hh` (ISO 8859-1) and `\\` decoded; other directives and bytes that
/// are not UTF-8 kept as they are (lossily).
fn decode(raw: &[u8]) -> String {
    let text = String::from_utf8_lossy(raw);
    if !text.contains('\\') {
        return text.into_owned();
    }
    let mut out = String::with_capacity(text.len());
    let mut rest: &str = &text;
    while let Some(k) = rest.find('\\') {
        out.push_str(&rest[..k]);
        rest = &rest[k..];
        if let Some(after) = rest.strip_prefix("\\X2\\") {
            if let Some(end) = after.find("\\X0\\") {
                let hex = &after[..end];
                let units: Option<Vec<u16>> = (hex.len() % 4 == 0)
                    .then(|| {
                        (0..hex.len() / 4)
                            .map(|i| u16::from_str_radix(hex.get(4 * i..4 * i + 4)?, 16).ok())
                            .collect()
                    })
                    .flatten();
                if let Some(units) = units {
                    out.push_str(&String::from_utf16_lossy(&units));
                    rest = &after[end + 4..];
                    continue;
                }
            }
        } else if let Some(after) = rest.strip_prefix("\\X\\") {
            if let Some(byte) = after.get(..2).and_then(|h| u8::from_str_radix(h, 16).ok()) {
                out.push(char::from(byte));
                rest = &after[2..];
                continue;
            }
        } else if let Some(after) = rest.strip_prefix("\\\\") {
            out.push('\\');
            rest = after;
            continue;
        }
        out.push('\\');
        rest = &rest[1..];
    }
    out.push_str(rest);
    out
}

fn describe(b: u8) -> String {
    match b {
        0x20..=0x7e => format!("character {:?}", char::from(b)),
        _ => format!("byte 0x{b:02x}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kinds(text: &str) -> Vec<Kind> {
        tokenize(text.as_bytes())
            .unwrap()
            .into_iter()
            .map(|t| t.kind)
            .collect()
    }

    #[test]
    fn strings_escapes_comments_and_numbers_are_read_as_part_21_writes_them() {
        let k = kinds("#12=X('it''s',/* c */ .T.,1.E-08,-3,$,*,\"0F\") ;");
        assert_eq!(
            k,
            vec![
                Kind::Instance(12),
                Kind::Equals,
                Kind::Keyword("X".into()),
                Kind::Open,
                Kind::Str("it's".into()),
                Kind::Comma,
                Kind::Enumeration("T".into()),
                Kind::Comma,
                Kind::Real(1e-8),
                Kind::Comma,
                Kind::Integer(-3),
                Kind::Comma,
                Kind::Dollar,
                Kind::Comma,
                Kind::Star,
                Kind::Comma,
                Kind::Binary("0F".into()),
                Kind::Close,
                Kind::Semicolon,
            ]
        );
        assert_eq!(
            kinds("'\\X2\\00E9\\X0\\t\\X\\E9'"),
            vec![Kind::Str("ét\u{e9}".into())]
        );
        assert_eq!(kinds("ISO-10303-21;")[0], Kind::Start);
    }

    #[test]
    fn lines_are_counted_through_strings_and_comments() {
        let t = tokenize(b"/* a\nb */ 'x\ny'\n#3").unwrap();
        assert_eq!((t[0].line, t[1].line), (2, 4));
    }

    #[test]
    fn an_unclosed_string_or_comment_names_the_line_it_starts_on() {
        let e = tokenize(b"\n\n'abc").unwrap_err();
        assert_eq!(
            e.to_string(),
            "line 3: a string is never closed (truncated file?)"
        );
        let e = tokenize(b"\n/* abc").unwrap_err();
        assert_eq!(e.line, 2);
        assert!(tokenize(b"#1=A(\x01)").is_err());
        assert!(tokenize(b"1.5.5").is_err());
    }
}
