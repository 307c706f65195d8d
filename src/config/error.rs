//! Located configuration errors: file, line, column and `table.key`.

use std::fmt;
use std::path::{Path, PathBuf};

/// A configuration problem, located.
#[derive(Clone, Debug, PartialEq)]
pub struct ConfigError {
    pub file: PathBuf,
    pub line: Option<usize>,
    pub column: Option<usize>,
    /// `table.key` where known.
    pub key: Option<String>,
    pub message: String,
}

impl ConfigError {
    /// A problem in a data file the configuration names (a plan, a
    /// nominal), at a line of it where there is one.
    pub(super) fn in_file(path: &Path, line: Option<usize>, message: String) -> ConfigError {
        ConfigError {
            file: path.to_path_buf(),
            line,
            column: None,
            key: None,
            message,
        }
    }

    pub(super) fn from_toml(e: &toml::de::Error, text: &str, origin: &Path) -> ConfigError {
        let (line, column, key) = match e.span() {
            Some(span) => {
                let (line, column) = line_col(text, span.start);
                (Some(line), Some(column), key_at(text, span.start))
            }
            None => (None, None, None),
        };
        ConfigError {
            file: origin.to_path_buf(),
            line,
            column,
            key,
            message: super::wording::sentence(e.message()),
        }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(l) = self.line {
            write!(f, ":{l}")?;
            if let Some(c) = self.column {
                write!(f, ":{c}")?;
            }
        }
        if let Some(k) = &self.key {
            write!(f, ": key {k}")?;
        }
        write!(f, ": {}", self.message)
    }
}

impl std::error::Error for ConfigError {}

fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

/// `table.key` of the assignment containing byte `offset`, found from the
/// nearest `[table]` header above it and the text before `=` on its line.
fn key_at(text: &str, offset: usize) -> Option<String> {
    let offset = offset.min(text.len());
    let line_start = text[..offset].rfind('\n').map_or(0, |p| p + 1);
    let line_end = text[offset..].find('\n').map_or(text.len(), |p| offset + p);
    let line = &text[line_start..line_end];
    let table = text[..line_start]
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .map(|l| l.trim_matches(|c| c == '[' || c == ']').trim().to_string());
    let trimmed = line.trim();
    if trimmed.starts_with('[') {
        return Some(
            trimmed
                .trim_matches(|c| c == '[' || c == ']')
                .trim()
                .to_string(),
        );
    }
    let key = line.split('=').next()?.trim();
    if key.is_empty() {
        return table;
    }
    Some(match table {
        Some(t) => format!("{t}.{key}"),
        None => key.to_string(),
    })
}

/// The text of a configuration file, at most [`super::MAX_CONFIG_BYTES`].
pub(super) fn read_config_text(path: &Path) -> Result<String, ConfigError> {
    use std::io::Read;
    let max = super::MAX_CONFIG_BYTES;
    let refuse = |message: String| ConfigError::in_file(path, None, message);
    let cannot = |e: std::io::Error| refuse(format!("cannot read the file: {e}"));
    let file = std::fs::File::open(path).map_err(cannot)?;
    let size = file.metadata().map_err(cannot)?;
    if size.is_file() && size.len() > max {
        return Err(refuse(format!(
            "the file is {} bytes, more than the {max} bytes (1 MiB) a configuration file may have; it was not read",
            size.len()
        )));
    }
    let mut text = String::new();
    file.take(max + 1)
        .read_to_string(&mut text)
        .map_err(cannot)?;
    if text.len() as u64 > max {
        return Err(refuse(format!(
            "the file goes on past {max} bytes (1 MiB), more than a configuration file may have"
        )));
    }
    Ok(text)
}

pub(super) fn find_table_line(text: &str, table: &str) -> Option<usize> {
    text.lines()
        .position(|l| {
            l.trim().starts_with('[')
                && l.trim().trim_matches(|c| c == '[' || c == ']').trim() == table
        })
        .map(|n| n + 1)
}

pub(super) fn find_key_line(text: &str, table: &str, key: &str) -> Option<usize> {
    let mut current = String::new();
    for (n, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.starts_with('[') {
            current = t.trim_matches(|c| c == '[' || c == ']').trim().to_string();
        } else if current == table && t.split('=').next().map(str::trim) == Some(key) {
            return Some(n + 1);
        }
    }
    None
}

/// Makes located errors for one configuration text: a key left out (a
/// default) is located at its table.
pub(super) struct Locator<'a> {
    pub text: &'a str,
    pub origin: &'a Path,
}

impl Locator<'_> {
    pub fn error(&self, table: &str, key: &str, message: String) -> ConfigError {
        // `a.b`, a key of an inline table, is found at the line of `a`.
        let head = key.split('.').next().unwrap_or(key);
        let line = find_key_line(self.text, table, key)
            .or_else(|| find_key_line(self.text, table, head))
            .or_else(|| find_table_line(self.text, table));
        ConfigError {
            file: self.origin.to_path_buf(),
            line,
            column: line.map(|_| 1),
            key: Some(format!("{table}.{key}")),
            message,
        }
    }
}
