//! `freeformd.toml(5)`: the configuration reference as a man page,
//! generated from `config/reference.toml` (every table, every key with its
//! type, its default as the reference gives it, its range from
//! [`BOUNDS`](super::BOUNDS) and the comment above it), so the installed
//! manual cannot drift from the file the package installs as
//! `/etc/freeformd/example.toml`.

use super::bounds::{Bound, BOUNDS};

/// The reference, compiled in.
pub const REFERENCE: &str = include_str!("../../config/reference.toml");

/// One key of the reference: its table, name, the value as written,
/// whether the line is commented out (unset by default) and the comment
/// above it.
#[derive(Clone, Debug, PartialEq)]
pub struct ReferenceKey {
    pub table: String,
    pub key: String,
    pub value: String,
    pub commented: bool,
    pub comment: Vec<String>,
}

/// Every `key = value` line of `text` (commented out or not) with the
/// table it is under: the keys `freeformd.toml(5)` documents.
pub fn reference_keys(text: &str) -> Vec<ReferenceKey> {
    let mut table = String::new();
    let mut comment: Vec<String> = Vec::new();
    let mut out = Vec::new();
    for raw in text.lines() {
        let commented = raw.trim_start().starts_with('#');
        let line = raw.trim_start().trim_start_matches('#').trim();
        if line.starts_with('[') && line.ends_with(']') && !line.contains(' ') {
            table = line.trim_matches(|c| c == '[' || c == ']').to_string();
            comment.clear();
            continue;
        }
        match key_value(line) {
            Some((key, value)) => out.push(ReferenceKey {
                table: table.clone(),
                key,
                value,
                commented,
                comment: std::mem::take(&mut comment),
            }),
            None if commented => comment.push(line.to_string()),
            None => comment.clear(),
        }
    }
    out
}

/// `key = value` with a bare key and a value TOML reads.
fn key_value(line: &str) -> Option<(String, String)> {
    let (key, value) = line.split_once('=')?;
    let key = key.trim();
    let bare = !key.is_empty() && key.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
    let value = value.split(" #").next().unwrap_or("").trim();
    let doc: toml::Table = toml::from_str(&format!("{key} = {value}")).ok()?;
    (bare && doc.contains_key(key)).then(|| (key.to_string(), value.to_string()))
}

/// The TOML type of a value as written.
fn type_of(value: &str) -> &'static str {
    match toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|t| t.get("v").cloned())
    {
        Some(toml::Value::String(_)) => "string",
        Some(toml::Value::Integer(_)) => "integer",
        Some(toml::Value::Float(_)) => "number",
        Some(toml::Value::Boolean(_)) => "boolean",
        Some(toml::Value::Array(_)) => "array",
        Some(toml::Value::Table(_)) => "inline table",
        Some(toml::Value::Datetime(_)) | None => "value",
    }
}

/// The bound of `table.key`, if the key has one.
fn bound_of(table: &str, key: &str) -> Option<&'static Bound> {
    BOUNDS.iter().find(|b| {
        b.tables.contains(&table) && (b.key == key || b.key.split('.').next() == Some(key))
    })
}

/// Text for roff: backslashes doubled, a leading dot or quote escaped.
fn roff(s: &str) -> String {
    let s = s.replace('\\', "\\e");
    match s.starts_with('.') || s.starts_with('\'') {
        true => format!("\\&{s}"),
        false => s,
    }
}

/// The man page `freeformd.toml.5` of the reference `text`.
pub fn man_page(text: &str, version: &str) -> String {
    let mut m = format!(
        ".TH FREEFORMD.TOML 5 \"\" \"freeformd {version}\" \"File Formats\"\n\
         .SH NAME\nfreeformd.toml \\- configuration of a freeformd instance\n\
         .SH SYNOPSIS\n/etc/freeformd/\\fIINSTANCE\\fR.toml\n\
         .SH DESCRIPTION\nOne TOML file per instrument: the unit freeformd@\\fIINSTANCE\\fR.service \
         reads /etc/freeformd/\\fIINSTANCE\\fR.toml. Unknown keys are errors; \
         \\fBfreeformd check-config\\fR \\fIFILE\\fR reports every problem of a file. \
         Lengths are in mm. Below, every key of the reference \
         (/etc/freeformd/example.toml) by table: its type, its default (\"unset\" for a key \
         the reference shows commented out, with its example), its range where the value \
         is bounded, and what it does.\n"
    );
    let mut table = None;
    for k in reference_keys(text) {
        if table.as_deref() != Some(k.table.as_str()) {
            m.push_str(&format!(".SH [{}]\n", roff(&k.table)));
            table = Some(k.table.clone());
        }
        let default = match k.commented {
            true => format!("unset (example: {})", k.value),
            false => format!("default {}", k.value),
        };
        let range =
            bound_of(&k.table, &k.key).map_or(String::new(), |b| format!("; {}", b.describe()));
        m.push_str(&format!(
            ".TP\n\\fB{}\\fR ({}; {}{})\n",
            roff(&k.key),
            type_of(&k.value),
            roff(&default),
            roff(&range)
        ));
        for line in &k.comment {
            m.push_str(&roff(line));
            m.push('\n');
        }
    }
    m.push_str(".SH SEE ALSO\n\\fBfreeformd\\fR(8), \\fBfreeformd-check-config\\fR(1)\n");
    m
}

/// The bash function `--cutoff` completes from (`cli_docs::bash_values_from`):
/// the `cutoffs_mm` of the file `--config` names on the command line, read
/// with awk (one line or several, comments dropped), else `defaults`, the
/// cut-offs freeformd takes without a `[filter]` table.
pub fn bash_cutoffs_function(defaults: &[f64]) -> String {
    let defaults: Vec<String> = defaults.iter().map(f64::to_string).collect();
    format!(
        r#"
# The cut-offs --cutoff offers: [filter] cutoffs_mm of the file --config
# names on this command line, else freeformd's default ones.
_freeformd_cutoffs() {{
    local i file="" found=""
    for ((i = 1; i < ${{#COMP_WORDS[@]}}; i++)); do
        if [[ "${{COMP_WORDS[i]}}" == --config ]]; then
            file="${{COMP_WORDS[i+1]}}"
            [[ "$file" == "=" ]] && file="${{COMP_WORDS[i+2]}}"
        fi
    done
    file="${{file/#\~/$HOME}}"
    if [[ -n "$file" && -r "$file" ]]; then
        found=$(awk '/^[[:space:]]*cutoffs_mm[[:space:]]*=/ {{ on = 1; sub(/^[^=]*=/, "") }}
            on {{ sub(/#.*/, ""); last = /\]/; gsub(/[][,]/, " "); printf "%s ", $0; if (last) exit }}' "$file" 2>/dev/null)
    fi
    if [[ -n "${{found// /}}" ]]; then echo $found; else echo "{}"; fi
}}
"#,
        defaults.join(" ")
    )
}

/// The sections of `freeformd(8)` an administrator reads that clap does
/// not write: EXIT STATUS, FILES, ENVIRONMENT and SIGNALS.
pub const ADMIN_SECTIONS: &str = r#".SH "EXIT STATUS"
.TP
\fB0\fR
success (\fBstatus\fR: the instance is running; a closed standard output, as in \fBfreeformd status | head -1\fR, is also 0).
.TP
\fB1\fR
the data could not be processed, an environment check of \fBcheck-config\fR failed, an unwritable state directory at start, or \fBreplay\fR could not deliver everything.
.TP
\fB2\fR
bad usage or configuration (every problem of the file on standard error), or a second daemon on the same state directory; the unit does not restart after it (RestartPreventExitStatus=2).
.TP
\fB3\fR
\fBstatus\fR: the instance is not running; \fBtrigger\fR: no daemon answers.
.SH FILES
.TP
/etc/freeformd/\fIINSTANCE\fR.toml
the configuration of freeformd@\fIINSTANCE\fR.service (\fBfreeformd.toml\fR(5)); /etc/freeformd/example.toml is the reference with every key.
.TP
/var/lib/freeformd/\fIINSTANCE\fR/state/\fIINSTRUMENT\fR/
journals, the pending-grid queue, the sinks' outboxes, status.json, history.sqlite, the lock and trigger.sock (the default [state] dir; the unit's StateDirectory).
.TP
/var/lib/freeformd/\fIINSTANCE\fR/results/\fIINSTRUMENT\fR/\fIGRID\fR/
result.json or failure.json, points.csv, scan.csv, the figures, QIF and DFQ of each grid (the default [output] dir).
.PP
Commands that read an instance (\fBstatus\fR, \fBhistory\fR, \fBreindex\fR, \fBreplay\fR, \fBtrigger\fR, \fBcheck-config\fR) resolve the same directories from a shell; run as root they run as the owner of the instance's state directory.
.SH ENVIRONMENT
.TP
\fBSTATE_DIRECTORY\fR
set by systemd (StateDirectory=freeformd/%i): the default [state] and [output] dirs are under it.
.TP
\fBCREDENTIALS_DIRECTORY\fR
set by systemd (LoadCredential=): the MQTT password, CA, client certificate and key are read from it.
.TP
\fBRUST_LOG\fR
the log filter when [log] level is not set (tracing's env-filter syntax).
.TP
\fBNOTIFY_SOCKET\fR, \fBWATCHDOG_USEC\fR
set by systemd for Type=notify: READY=1 after journal recovery, WATCHDOG=1 from the supervising loop.
.SH SIGNALS
.TP
\fBSIGTERM\fR, \fBSIGINT\fR
stop reading, sync the journal and exit 0 within seconds; an unfinished grid resumes from its journal at the next start.
.TP
\fBSIGHUP\fR
read the configuration again; an invalid file is logged and the old one kept ([state] and [output] changes need a restart).
.SH "SEE ALSO"
\fBfreeformd.toml\fR(5), \fBfreeformd-run\fR(1), \fBsystemd.exec\fR(5)
"#;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_read_with_their_table_comment_and_state() {
        let keys = reference_keys(
            "[a]\n# What b is.\nb = 3\n# c's text.\n# c = \"x\"\n# [t]\n# d = [1, 2]\n",
        );
        assert_eq!(keys.len(), 3);
        assert_eq!((keys[0].table.as_str(), keys[0].key.as_str()), ("a", "b"));
        assert_eq!(keys[0].comment, ["What b is."]);
        assert!(!keys[0].commented && keys[1].commented);
        assert_eq!(keys[1].comment, ["c's text."]);
        assert_eq!(
            (keys[2].table.as_str(), type_of(&keys[2].value)),
            ("t", "array")
        );
    }
}
