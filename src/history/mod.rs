//! Layer 4: the result history, an SQLite index of every result and failure
//! in `<state>/<instrument>/history.sqlite`.
//!
//! The result directories stay the source of truth; the index is derived
//! from their `result.json` / `failure.json` and can always be rebuilt from
//! them (`freeformd reindex`). The worker indexes a result after its files
//! are durable, so a crash in between leaves a result the index does not
//! know yet: [`History::catch_up`] (at daemon start, and before
//! `freeformd history` reads) adds what is on disk and missing, and drops
//! what is gone. Each result is one transaction in WAL mode, so a `kill -9`
//! leaves the database either with or without that result, never half of
//! it; a database of another schema version is rebuilt, and so is a
//! damaged one (SQLite's `quick_check` at open).
//!
//! Retention (`daemon/retention.rs`) deletes a result's directory only
//! after it is indexed, and marks its key retired first: catch-up keeps a
//! retired entry whose directory is gone, so trends and Cp/Cpk still count
//! it. `reindex` starts from the directories alone and forgets them.

pub mod cli;
pub mod stats;

use crate::areal::{Parameter, Unit};
use crate::output::record::Record;
use crate::pipeline::Warning;
use crate::protocol::part::{PartId, PartSource, Serial};
use crate::util::fs::{move_aside, visible_entries};
use crate::verdict::{Component, Status};
use rusqlite::{params, Connection, OptionalExtension};
use serde::Serialize;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Bumped when the tables change: an older database is rebuilt, except
/// versions 2 and 3, which are migrated in place ([`MIGRATE_2_TO_3`],
/// [`MIGRATE_3_TO_4`]): a rebuild would forget the retired results.
const SCHEMA_VERSION: i64 = 4;

/// Version 3 added the part (`part_serial`, `part_source`, indexed by
/// serial). Results indexed under version 2 predate parts: NULL is right.
const MIGRATE_2_TO_3: &str = "
ALTER TABLE results ADD COLUMN part_serial TEXT;
ALTER TABLE results ADD COLUMN part_source TEXT;
CREATE INDEX IF NOT EXISTS results_by_part ON results (part_serial, ended);
PRAGMA user_version = 3;
";

/// Version 4 added the verdict's warnings. Results indexed under version 3
/// predate them (their result.json has no `verdict.warnings`): `[]` is
/// what a reindex would store too.
const MIGRATE_3_TO_4: &str = "
ALTER TABLE results ADD COLUMN warnings TEXT NOT NULL DEFAULT '[]';
PRAGMA user_version = 4;
";

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS results (
    key TEXT PRIMARY KEY,
    instrument TEXT NOT NULL,
    grid_id INTEGER NOT NULL,
    device_id TEXT NOT NULL,
    started TEXT NOT NULL,
    ended TEXT NOT NULL,
    verdict TEXT NOT NULL,
    coverage REAL NOT NULL,
    points INTEGER,
    fit_rms REAL,
    form_max_abs REAL,
    failure TEXT,
    dir TEXT NOT NULL,
    part_serial TEXT,
    part_source TEXT,
    warnings TEXT NOT NULL DEFAULT '[]'
);
CREATE INDEX IF NOT EXISTS results_by_end ON results (ended, key);
CREATE INDEX IF NOT EXISTS results_by_part ON results (part_serial, ended);
CREATE TABLE IF NOT EXISTS params (
    key TEXT NOT NULL REFERENCES results (key) ON DELETE CASCADE,
    component TEXT NOT NULL,
    cutoff_mm REAL NOT NULL,
    parameter TEXT NOT NULL,
    value REAL NOT NULL,
    PRIMARY KEY (key, component, cutoff_mm, parameter)
);
CREATE INDEX IF NOT EXISTS params_by_series ON params (component, parameter, cutoff_mm);
";

/// Keys whose directories retention deleted (their entries stay). Added
/// without a schema version: a database without it is the same schema
/// with nothing retired.
const RETIRED: &str = "CREATE TABLE IF NOT EXISTS retired (key TEXT PRIMARY KEY);";

/// One indexed result or failure (the part id is its key: the result
/// directory's name, as in the AQDEF file and the MQTT summary).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Entry {
    pub key: String,
    pub instrument: String,
    pub grid_id: u32,
    pub device_id: String,
    pub started: String,
    pub ended: String,
    pub verdict: Status,
    pub coverage: f64,
    pub points: Option<usize>,
    pub fit_rms: Option<f64>,
    pub(crate) form_max_abs: Option<f64>,
    pub failure: Option<String>,
    /// The part (result.json's `part`), absent when unknown.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub part: Option<PartId>,
    /// Retention deleted its directory: its values still count in trends
    /// and Cp/Cpk, but it has no files to show or link to.
    pub retired: bool,
    /// The verdict's warnings (the filters' and the fit's).
    pub warnings: Vec<Warning>,
    pub values: Vec<Value>,
}

/// One areal parameter of one component at one cut-off, in its unit
/// (`unit`: the parameter's, [`Parameter::unit`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Value {
    pub component: Component,
    pub cutoff_mm: f64,
    pub parameter: Parameter,
    pub value: f64,
    pub unit: Unit,
}

/// Which series a trend or a capability is of.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SeriesKey {
    pub component: Component,
    pub parameter: Parameter,
    pub cutoff_mm: f64,
}

/// What [`History::catch_up`] changed.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CatchUp {
    pub added: usize,
    pub removed: usize,
    /// Directories whose record cannot be read, with the reason.
    pub unreadable: Vec<String>,
}

/// An open history database.
pub struct History {
    conn: Connection,
}

/// `<state>/<instrument>/history.sqlite`.
pub fn path(instrument_state_dir: &Path) -> PathBuf {
    instrument_state_dir.join("history.sqlite")
}

fn sql(what: &str, e: rusqlite::Error) -> String {
    format!("the result history cannot {what}: {e}")
}

impl History {
    /// Opens (creating) the database at `path`; one of another schema
    /// version is emptied, to be rebuilt by [`History::catch_up`]. A file
    /// that is not an SQLite database (or a damaged one: a bad header, or
    /// any page `quick_check` refuses) is moved aside to
    /// `history.sqlite.corrupt` (`history.sqlite.2.corrupt` and on when
    /// that is taken: a second damage keeps the first copy) and a new one
    /// started: the index is
    /// derived data, the result directories hold everything.
    pub fn open(path: &Path) -> Result<History, String> {
        let cannot =
            |e: rusqlite::Error| format!("cannot open the result history {}: {e}", path.display());
        match open_once(path) {
            Err(e) if is_damage(&e) => {
                let aside = move_aside(path, path, "corrupt").map_err(|e| {
                    format!(
                        "the result history {} is damaged and cannot be moved aside: {e}",
                        path.display()
                    )
                })?;
                tracing::warn!(path = %path.display(), moved_to = %aside.display(), error = %e, "the result history is damaged; rebuilding it from the result directories");
                for side in ["-wal", "-shm"] {
                    let _ = std::fs::remove_file(format!("{}{side}", path.display()));
                }
                open_once(path).map_err(cannot)
            }
            other => other.map_err(cannot),
        }
    }

    /// Indexes the record in the result directory `dir` (replacing an
    /// earlier entry of the same key), in one transaction.
    pub(crate) fn index_dir(&mut self, dir: &Path) -> Result<(), String> {
        let record = Record::load(dir)?;
        let tx = self
            .conn
            .transaction()
            .map_err(|e| sql("start a transaction", e))?;
        insert(&tx, dir, &record).map_err(|e| sql("store a result", e))?;
        tx.commit().map_err(|e| sql("commit a result", e))
    }

    /// Brings the index in line with the result directories below
    /// `results_dir` (`<output>/<instrument>`): adds what is missing,
    /// removes entries whose directory is gone.
    pub fn catch_up(&mut self, results_dir: &Path) -> Result<CatchUp, String> {
        let on_disk = result_dirs(results_dir);
        let known = self.keys()?;
        let retired = self.retired()?;
        let mut done = CatchUp::default();
        let tx = self
            .conn
            .transaction()
            .map_err(|e| sql("start a transaction", e))?;
        for (key, dir) in &on_disk {
            if known.contains(key) {
                continue;
            }
            match Record::load(dir) {
                Ok(r) => {
                    insert(&tx, dir, &r).map_err(|e| sql("store a result", e))?;
                    done.added += 1;
                }
                Err(e) => done.unreadable.push(e),
            }
        }
        let present: BTreeSet<&String> = on_disk.iter().map(|(k, _)| k).collect();
        let gone = known
            .iter()
            .filter(|k| !present.contains(k) && !retired.contains(*k));
        for key in gone {
            tx.execute("DELETE FROM results WHERE key = ?1", [key])
                .map_err(|e| sql("remove a result", e))?;
            done.removed += 1;
        }
        tx.commit().map_err(|e| sql("commit", e))?;
        Ok(done)
    }

    /// Empties the index and rebuilds it from `results_dir`.
    pub fn reindex(&mut self, results_dir: &Path) -> Result<CatchUp, String> {
        self.conn
            .execute_batch("DELETE FROM params; DELETE FROM results; DELETE FROM retired;")
            .map_err(|e| sql("be emptied", e))?;
        self.catch_up(results_dir)
    }

    /// Marks the indexed result `key` as deleted by retention: its entry
    /// stays when its directory goes. Fails for a key not indexed (the
    /// caller then keeps the directory).
    pub(crate) fn retire(&mut self, key: &str) -> Result<(), String> {
        if !self.contains(key)? {
            return Err(format!("the result {key} is not in the history"));
        }
        self.conn
            .execute("INSERT OR IGNORE INTO retired (key) VALUES (?1)", [key])
            .map(|_| ())
            .map_err(|e| sql("retire a result", e))
    }

    /// Whether retention deleted the directory of `key`.
    pub(crate) fn is_retired(&self, key: &str) -> Result<bool, String> {
        self.conn
            .query_row("SELECT 1 FROM retired WHERE key = ?1", [key], |_| Ok(()))
            .optional()
            .map(|o| o.is_some())
            .map_err(|e| sql("look a retired result up", e))
    }

    /// How many indexed results retention deleted the directory of.
    pub(crate) fn retired_count(&self) -> Result<usize, String> {
        self.conn
            .query_row(
                "SELECT count(*) FROM retired JOIN results USING (key)",
                [],
                |r| r.get::<_, i64>(0),
            )
            .map(|n| n as usize)
            .map_err(|e| sql("count its retired results", e))
    }

    fn retired(&self) -> Result<BTreeSet<String>, String> {
        self.key_set("SELECT key FROM retired")
    }

    /// The keys of every indexed result.
    pub fn keys(&self) -> Result<BTreeSet<String>, String> {
        self.key_set("SELECT key FROM results")
    }

    fn key_set(&self, query: &str) -> Result<BTreeSet<String>, String> {
        let mut st = self
            .conn
            .prepare(query)
            .map_err(|e| sql("list its keys", e))?;
        let keys = st
            .query_map([], |r| r.get::<_, String>(0))
            .and_then(|rows| rows.collect())
            .map_err(|e| sql("list its keys", e))?;
        Ok(keys)
    }

    pub fn count(&self) -> Result<usize, String> {
        self.conn
            .query_row("SELECT count(*) FROM results", [], |r| r.get::<_, i64>(0))
            .map(|n| n as usize)
            .map_err(|e| sql("count its results", e))
    }

    /// The newest `n` entries (by end time), oldest first.
    pub fn last(&self, n: usize) -> Result<Vec<Entry>, String> {
        let mut entries = self.entries("1 = ?1", &1, n)?;
        self.attach_values(&mut entries)?;
        Ok(entries)
    }

    /// The newest `n` entries of the part `serial`, oldest first.
    pub fn of_part(&self, serial: &str, n: usize) -> Result<Vec<Entry>, String> {
        let mut entries = self.entries("part_serial = ?1", &serial, n)?;
        self.attach_values(&mut entries)?;
        Ok(entries)
    }

    /// The entry of `key`, if indexed.
    pub fn get(&self, key: &str) -> Result<Option<Entry>, String> {
        let mut e = self.entries("key = ?1", &key, 1)?;
        self.attach_values(&mut e)?;
        Ok(e.pop())
    }

    fn entries(
        &self,
        filter: &str,
        arg: &dyn rusqlite::ToSql,
        n: usize,
    ) -> Result<Vec<Entry>, String> {
        let q = format!(
            "SELECT key, instrument, grid_id, device_id, started, ended, verdict, coverage,
                    points, fit_rms, form_max_abs, failure,
                    EXISTS (SELECT 1 FROM retired WHERE retired.key = newest.key),
                    part_serial, part_source, warnings
             FROM (SELECT * FROM results WHERE {filter} ORDER BY ended DESC, key DESC LIMIT ?2)
                  AS newest
             ORDER BY ended, key"
        );
        let mut st = self
            .conn
            .prepare_cached(&q)
            .map_err(|e| sql("read results", e))?;
        let rows = st
            .query_map(params![arg, n as i64], entry_of_row)
            .and_then(|rows| rows.collect::<Result<Vec<_>, _>>())
            .map_err(|e| sql("read results", e))?;
        Ok(rows)
    }

    fn attach_values(&self, entries: &mut [Entry]) -> Result<(), String> {
        let mut st = self
            .conn
            .prepare_cached(
                "SELECT component, cutoff_mm, parameter, value FROM params
                 WHERE key = ?1 ORDER BY cutoff_mm, component, rowid",
            )
            .map_err(|e| sql("read parameters", e))?;
        for e in entries.iter_mut() {
            e.values = st
                .query_map([&e.key], value_of_row)
                .and_then(|rows| rows.collect::<Result<Vec<_>, _>>())
                .map_err(|e| sql("read parameters", e))?
                .into_iter()
                .flatten()
                .collect();
        }
        Ok(())
    }

    /// The values of one parameter over the newest `n` results that have
    /// it, oldest first: (key, value).
    pub fn series(&self, s: SeriesKey, n: usize) -> Result<Vec<(String, f64)>, String> {
        let mut st = self
            .conn
            .prepare_cached(
                "SELECT key, value FROM (
                   SELECT p.key, p.value, r.ended FROM params p JOIN results r ON r.key = p.key
                   WHERE p.component = ?1 AND p.parameter = ?2 AND p.cutoff_mm = ?3
                   ORDER BY r.ended DESC, r.key DESC LIMIT ?4)
                 ORDER BY ended, key",
            )
            .map_err(|e| sql("read a series", e))?;
        let rows = st
            .query_map(
                params![
                    s.component.as_str(),
                    s.parameter.as_str(),
                    s.cutoff_mm,
                    n as i64
                ],
                |r| Ok((r.get::<_, String>(0)?, r.get::<_, f64>(1)?)),
            )
            .and_then(|rows| rows.collect::<Result<Vec<_>, _>>())
            .map_err(|e| sql("read a series", e))?;
        Ok(rows)
    }

    /// The cut-offs that have parameters in the index, ascending.
    pub fn cutoffs(&self) -> Result<Vec<f64>, String> {
        let mut st = self
            .conn
            .prepare_cached("SELECT DISTINCT cutoff_mm FROM params ORDER BY cutoff_mm")
            .map_err(|e| sql("list cut-offs", e))?;
        let rows = st
            .query_map([], |r| r.get::<_, f64>(0))
            .and_then(|rows| rows.collect::<Result<Vec<_>, _>>())
            .map_err(|e| sql("list cut-offs", e))?;
        Ok(rows)
    }

    /// Whether an entry for `key` exists.
    pub fn contains(&self, key: &str) -> Result<bool, String> {
        self.conn
            .query_row("SELECT 1 FROM results WHERE key = ?1", [key], |_| Ok(()))
            .optional()
            .map(|o| o.is_some())
            .map_err(|e| sql("look a result up", e))
    }
}

fn open_once(path: &Path) -> rusqlite::Result<History> {
    let conn = Connection::open(path)?;
    conn.busy_timeout(Duration::from_secs(5))?;
    conn.execute_batch("PRAGMA journal_mode = WAL; PRAGMA foreign_keys = ON;")?;
    check_pages(&conn)?;
    let version: i64 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
    if version == 2 || version == 3 {
        if version == 2 {
            conn.execute_batch(MIGRATE_2_TO_3)?;
        }
        conn.execute_batch(MIGRATE_3_TO_4)?;
    } else if version != SCHEMA_VERSION {
        conn.execute_batch(&format!(
            "DROP TABLE IF EXISTS params; DROP TABLE IF EXISTS results;
             DROP TABLE IF EXISTS retired;
             {SCHEMA} PRAGMA user_version = {SCHEMA_VERSION};"
        ))?;
    }
    conn.execute_batch(RETIRED)?;
    Ok(History { conn })
}

/// SQLite's `quick_check`: every page of every table and index read once
/// (0.3 s for 10 000 results of three cut-offs, 135 MB, from the page
/// cache; 2.3 s from a cold disk; paid at daemon start and by each
/// `freeformd history`). Damage past the header would otherwise surface
/// only when a query reaches it, as an error on every page view until
/// someone runs `reindex`; found here it is [`is_damage`], and
/// [`History::open`] rebuilds the index.
fn check_pages(conn: &Connection) -> rusqlite::Result<()> {
    let verdict: String = conn.query_row("PRAGMA quick_check(1)", [], |r| r.get(0))?;
    if verdict == "ok" {
        return Ok(());
    }
    Err(rusqlite::Error::SqliteFailure(
        rusqlite::ffi::Error::new(rusqlite::ffi::SQLITE_CORRUPT),
        Some(format!("quick_check found damage: {verdict}")),
    ))
}

/// Whether `e` says the file is no database or a damaged one.
fn is_damage(e: &rusqlite::Error) -> bool {
    use rusqlite::ErrorCode::{DatabaseCorrupt, NotADatabase};
    matches!(e.sqlite_error_code(), Some(NotADatabase | DatabaseCorrupt))
}

/// The result directories below `results_dir` that hold a record, by key:
/// directories and records reached without a link (a link in the results
/// tree indexes nothing).
fn result_dirs(results_dir: &Path) -> Vec<(String, PathBuf)> {
    visible_entries(results_dir)
        .unwrap_or_default()
        .into_iter()
        .filter(|d| std::fs::symlink_metadata(d).is_ok_and(|m| m.is_dir()))
        .filter(|d| has_plain_record(d))
        .filter_map(|d| Some((d.file_name()?.to_str()?.to_string(), d)))
        .collect()
}

/// Whether the record [`Record::load`] reads in `dir` (`result.json`, else
/// `failure.json`) is a regular file, not a link.
fn has_plain_record(dir: &Path) -> bool {
    for name in ["result.json", "failure.json"] {
        match std::fs::symlink_metadata(dir.join(name)) {
            Ok(m) => return m.is_file(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(_) => return false,
        }
    }
    false
}

fn insert(tx: &rusqlite::Transaction, dir: &Path, record: &Record) -> rusqlite::Result<()> {
    let key = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let grid = record.grid();
    let (points, fit_rms, form, failure) = match record {
        Record::Result(r) => (
            Some(r.points as i64),
            Some(r.fit.rms),
            Some(r.fit.max_abs),
            None,
        ),
        Record::Failure(f) => (None, None, None, Some(f.failure.clone())),
    };
    tx.execute("DELETE FROM results WHERE key = ?1", [&key])?;
    // A new result under a retired key (a grid id reused) is on disk again.
    tx.execute("DELETE FROM retired WHERE key = ?1", [&key])?;
    tx.execute(
        "INSERT INTO results (key, instrument, grid_id, device_id, started, ended, verdict,
                              coverage, points, fit_rms, form_max_abs, failure, dir,
                              part_serial, part_source, warnings)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16)",
        params![
            key,
            grid.map_or("", |g| g.instrument.as_str()),
            grid.map_or(0, |g| g.grid_id),
            grid.map_or("", |g| g.device_id.as_str()),
            grid.map_or("", |g| g.started.as_str()),
            grid.map_or("", |g| g.ended.as_str()),
            record.verdict().status.as_str(),
            grid.map_or(1.0, |g| g.coverage),
            points,
            fit_rms,
            form,
            failure,
            dir.display().to_string(),
            record.part().and_then(|p| p.serial_str()),
            record.part().map(|p| p.source.as_str()),
            serde_json::to_string(&record.verdict().warnings).unwrap_or_else(|_| "[]".into()),
        ],
    )?;
    let Record::Result(r) = record else {
        return Ok(());
    };
    let mut st = tx.prepare_cached(
        "INSERT INTO params (key, component, cutoff_mm, parameter, value) VALUES (?1, ?2, ?3, ?4, ?5)",
    )?;
    for f in &r.filters {
        for (component, params) in [
            (Component::Roughness, &f.roughness),
            (Component::Waviness, &f.waviness),
        ] {
            let Some(p) = params else { continue };
            for parameter in Parameter::ALL {
                let v = p.get(parameter);
                if v.is_finite() {
                    st.execute(params![
                        key,
                        component.as_str(),
                        f.cutoff_mm,
                        parameter.as_str(),
                        v
                    ])?;
                }
            }
        }
    }
    Ok(())
}

fn entry_of_row(r: &rusqlite::Row) -> rusqlite::Result<Entry> {
    let verdict: String = r.get(6)?;
    Ok(Entry {
        key: r.get(0)?,
        instrument: r.get(1)?,
        grid_id: r.get(2)?,
        device_id: r.get(3)?,
        started: r.get(4)?,
        ended: r.get(5)?,
        verdict: status_named(&verdict),
        coverage: r.get(7)?,
        points: r
            .get::<_, Option<i64>>(8)?
            .and_then(|p| usize::try_from(p).ok()),
        fit_rms: r.get(9)?,
        form_max_abs: r.get(10)?,
        failure: r.get(11)?,
        retired: r.get(12)?,
        part: part_of(r.get(13)?, r.get(14)?),
        // Written by `insert` from typed warnings; unreadable text (a
        // hand-edited database) is no warnings rather than no page.
        warnings: serde_json::from_str(&r.get::<_, String>(15)?).unwrap_or_default(),
        values: Vec::new(),
    })
}

/// The part of a row (`None` for a source this version does not know).
fn part_of(serial: Option<String>, source: Option<String>) -> Option<PartId> {
    let source = PartSource::ALL
        .into_iter()
        .find(|s| Some(s.as_str()) == source.as_deref())?;
    let serial = serial.and_then(|s| Serial::parse(&s, "the history").ok());
    Some(PartId::new(serial, source))
}

/// A row of `params`; `None` for a name this version does not know.
fn value_of_row(r: &rusqlite::Row) -> rusqlite::Result<Option<Value>> {
    let component: String = r.get(0)?;
    let parameter: String = r.get(2)?;
    Ok(component_named(&component)
        .zip(parameter_named(&parameter))
        .map(|(component, parameter)| Value {
            component,
            cutoff_mm: r.get(1).unwrap_or(f64::NAN),
            parameter,
            value: r.get(3).unwrap_or(f64::NAN),
            unit: parameter.unit(),
        }))
}

fn status_named(s: &str) -> Status {
    [Status::Pass, Status::Fail]
        .into_iter()
        .find(|st| st.as_str() == s)
        .unwrap_or(Status::NotEvaluated)
}

pub fn parameter_named(s: &str) -> Option<Parameter> {
    Parameter::ALL.into_iter().find(|p| p.as_str() == s)
}

pub(crate) fn component_named(s: &str) -> Option<Component> {
    [Component::Roughness, Component::Waviness]
        .into_iter()
        .find(|c| c.as_str() == s)
}
