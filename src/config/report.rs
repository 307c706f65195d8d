//! Every problem of a configuration file in one run (`check-config`), in
//! sentences: the loader stops at the first problem, so after each one the
//! key it names is taken out of the document and the rest read again, each
//! problem located in the file as written. Serde's wording ("invalid type:
//! string \"115200\", expected u32", "unknown field `baudrate`, expected one
//! of …") becomes a sentence a person reads, with "did you mean" for a key
//! or value close to a valid one (`wording.rs`, which `error.rs` uses).

use super::error::{find_key_line, find_table_line, read_config_text};
use super::{ConfigError, DaemonConfig};
use std::path::Path;

/// At most this many problems are reported; a file with more has a
/// bigger problem than any list shows.
const MAX_PROBLEMS: usize = 20;

impl DaemonConfig {
    /// [`DaemonConfig::load`], reporting every problem it finds instead
    /// of the first: after each, the key it names is left out and the file
    /// read again, until it loads, a problem names no key that can be left
    /// out, or [`MAX_PROBLEMS`] are found. Problems are in file order.
    pub fn load_reporting_all(path: &Path) -> Result<DaemonConfig, Vec<ConfigError>> {
        let text = read_config_text(path).map_err(|e| vec![e])?;
        let mut doc: toml::Table = match toml::from_str(&text) {
            Ok(d) => d,
            // A syntax error: nothing after it can be read reliably.
            Err(e) => return Err(vec![ConfigError::from_toml(&e, &text, path)]),
        };
        let mut problems: Vec<ConfigError> = Vec::new();
        let mut current = text.clone();
        while problems.len() < MAX_PROBLEMS {
            let e = match DaemonConfig::load_text(&current, path) {
                Ok(cfg) if problems.is_empty() => return Ok(cfg),
                Ok(_) => break,
                Err(e) => e,
            };
            let e = match current == text {
                true => e,
                false => located_in(e, &text),
            };
            let left_out = e.key.as_deref().is_some_and(|k| leave_out(&mut doc, k));
            let repeated = problems.contains(&e);
            if !repeated {
                problems.push(e);
            }
            if !left_out || repeated {
                break;
            }
            current = match toml::to_string(&doc) {
                Ok(t) => t,
                Err(_) => break,
            };
        }
        problems.sort_by_key(|p| p.line.unwrap_or(usize::MAX));
        Err(problems)
    }
}

/// `e`, found in a rewritten document, at its key's line in the file as
/// written (`text`).
fn located_in(mut e: ConfigError, text: &str) -> ConfigError {
    let Some(key) = e.key.clone() else {
        return e;
    };
    let (table, name) = key.rsplit_once('.').unwrap_or(("", key.as_str()));
    let line = find_key_line(text, table, name).or_else(|| find_table_line(text, &key));
    e.line = line.or_else(|| find_table_line(text, table));
    e.column = e.line.map(|_| 1);
    e
}

/// Takes the key `path` (`table.key`, `table`, `table.inline.key`) out
/// of `doc`; false when there is no such key to take out (a key inside an
/// array of tables, or one that is missing rather than wrong).
fn leave_out(doc: &mut toml::Table, path: &str) -> bool {
    let mut parts: Vec<&str> = path.split('.').collect();
    let Some(last) = parts.pop() else {
        return false;
    };
    let mut table = doc;
    for p in parts {
        match table.get_mut(p) {
            Some(toml::Value::Table(t)) => table = t,
            _ => return false,
        }
    }
    table.remove(last).is_some()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_key_is_left_out_of_tables_not_of_arrays() {
        let mut doc: toml::Table =
            toml::from_str("a = 1\n[t]\nb = 2\nc = { d = 3 }\n[[f]]\ne = 4\n").unwrap();
        assert!(leave_out(&mut doc, "t.b"));
        assert!(leave_out(&mut doc, "t.c.d"));
        assert!(!leave_out(&mut doc, "f.e"));
        assert!(!leave_out(&mut doc, "t.missing"));
        assert!(leave_out(&mut doc, "a"));
        assert!(!doc.contains_key("a") && doc["t"].get("b").is_none());
        assert!(doc["t"]["c"].as_table().unwrap().is_empty());
    }
}
