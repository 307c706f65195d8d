//! External text made safe to log.
//!
//! A file name, a device's HELLO string or an I++ server's error text is
//! chosen by someone else. Written raw into a text or journald log, a
//! newline in it starts a line that looks like the daemon's own (a forged
//! `<3>` error, a fake "file taken"), and an escape sequence rewrites the
//! terminal. [`escaped`] writes such text so that it stays on its line and
//! reads back unambiguously: control characters as `\n`, `\r`, `\t`,
//! `\x1b`, `\u{85}`; the Unicode line separators and bidirectional
//! overrides (which reorder what a reader sees) as `\u{..}`; a backslash
//! as `\\`. Everything else, including non-ASCII letters, is kept.

use std::fmt;

/// `text` for a log field or message: see the module doc.
pub(crate) fn escaped<T: fmt::Display + ?Sized>(text: &T) -> Escaped<'_, T> {
    Escaped(text)
}

/// The [`fmt::Display`] of [`escaped`].
pub(crate) struct Escaped<'a, T: ?Sized>(&'a T);

impl<T: fmt::Display + ?Sized> fmt::Display for Escaped<'_, T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use fmt::Write;
        write!(Escaper(f), "{}", self.0)
    }
}

impl<T: fmt::Display + ?Sized> fmt::Debug for Escaped<'_, T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "\"{self}\"")
    }
}

/// Escapes what passes through it on the way to the formatter.
struct Escaper<'a, 'b>(&'a mut fmt::Formatter<'b>);

impl fmt::Write for Escaper<'_, '_> {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        let mut plain = 0;
        for (at, c) in s.char_indices() {
            if !needs_escape(c) {
                continue;
            }
            self.0.write_str(&s[plain..at])?;
            write_escape(self.0, c)?;
            plain = at + c.len_utf8();
        }
        self.0.write_str(&s[plain..])
    }
}

/// Control characters (C0, DEL, C1), the backslash, the Unicode line and
/// paragraph separators and the bidirectional embeddings, overrides and
/// isolates.
fn needs_escape(c: char) -> bool {
    c.is_control()
        || c == '\\'
        || matches!(c, '\u{2028}' | '\u{2029}' | '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}')
}

fn write_escape(f: &mut fmt::Formatter<'_>, c: char) -> fmt::Result {
    match c {
        '\n' => f.write_str("\\n"),
        '\r' => f.write_str("\\r"),
        '\t' => f.write_str("\\t"),
        '\\' => f.write_str("\\\\"),
        c if (c as u32) < 0x80 => write!(f, "\\x{:02x}", c as u32),
        c => write!(f, "\\u{{{:x}}}", c as u32),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_characters_are_written_as_escapes_and_letters_kept() {
        let name = "part 1\n<3>freeformd: forged\r\x1b[2J\u{7f}\u{85}\tµm ü.csv";
        assert_eq!(
            escaped(name).to_string(),
            "part 1\\n<3>freeformd: forged\\r\\x1b[2J\\x7f\\u{85}\\tµm ü.csv"
        );
    }

    #[test]
    fn a_backslash_and_bidirectional_overrides_are_unambiguous() {
        assert_eq!(escaped("a\\nb").to_string(), "a\\\\nb");
        assert_eq!(
            escaped("x\u{202e}vsc.exe\u{2028}").to_string(),
            "x\\u{202e}vsc.exe\\u{2028}"
        );
        assert_eq!(escaped("plain text").to_string(), "plain text");
    }

    #[test]
    fn any_display_is_escaped_and_debug_is_quoted() {
        let e = std::io::Error::other("bad\nline");
        assert_eq!(escaped(&e).to_string(), "bad\\nline");
        assert_eq!(format!("{:?}", escaped("a\nb")), "\"a\\nb\"");
        let p = std::path::Path::new("/in/a\nb.csv");
        assert_eq!(escaped(&p.display()).to_string(), "/in/a\\nb.csv");
    }
}
