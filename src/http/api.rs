//! The JSON documents of `/api/`: typed views of the shared state, the
//! history and a result directory (schemas in `schemas/http-*.schema.json`).

use crate::config::Config;
use crate::history::cli::limit_of;
use crate::history::stats::{capability, Capability};
use crate::history::{Entry, History, SeriesKey};
use crate::output::record::{Files, Record, Summary};
use crate::runtime::{DaemonState, DiskWarning, LastResult, Progress, Shared, SinkState};
use crate::verdict::{CheckKey, Component};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;

pub(crate) const STATUS_SCHEMA: &str = "freeformd.http-status/1";
pub(crate) const RESULTS_SCHEMA: &str = "freeformd.http-results/1";
pub(crate) const TRENDS_SCHEMA: &str = "freeformd.http-trends/1";

/// `/api/status`: what the daemon is doing now.
#[derive(Clone, Debug, Serialize)]
pub(crate) struct StatusView {
    pub schema: &'static str,
    pub instrument: String,
    pub state: DaemonState,
    pub status: String,
    pub progress: Progress,
    pub grids_closed: usize,
    pub results: usize,
    pub last_result: Option<LastResult>,
    pub sinks: BTreeMap<String, SinkState>,
    /// The state and output file systems over 90 % full.
    pub disk_warnings: Vec<DiskWarning>,
    pub(crate) trend_parts: usize,
}

impl StatusView {
    pub fn of(shared: &Shared, trend_parts: usize) -> StatusView {
        StatusView {
            schema: STATUS_SCHEMA,
            instrument: shared.instrument.clone(),
            state: shared.state(),
            status: shared.status(),
            progress: shared.progress(),
            grids_closed: shared.grids_closed.load(Ordering::SeqCst),
            results: shared.results.load(Ordering::SeqCst),
            last_result: shared.last_result(),
            sinks: shared.sink_states(),
            disk_warnings: shared.disk_warnings(),
            trend_parts,
        }
    }
}

/// `/api/results?last=N[&part=SERIAL]`: the newest N indexed results (of
/// that part), oldest first.
#[derive(Clone, Debug, Serialize)]
pub(crate) struct ResultsView {
    pub schema: &'static str,
    /// Results in the history.
    pub total: usize,
    /// Of those, the ones whose directories `[retention]` deleted: they
    /// count in trends and Cp/Cpk, and have no files (`retired` entries).
    pub retired: usize,
    pub results: Vec<EntryView>,
}

/// One entry of `/api/results`: the history's, and the files its
/// directory holds (what the page's files column links; absent for a
/// retired result, whose directory is gone).
#[derive(Clone, Debug, Serialize)]
pub(crate) struct EntryView {
    #[serde(flatten)]
    pub entry: Entry,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub files: Option<Files>,
}

impl ResultsView {
    /// The newest `last` results, or of those of the part `part`, with
    /// the files of each in `results_dir`.
    pub fn of(
        h: &History,
        last: usize,
        part: Option<&str>,
        results_dir: &Path,
        cfg: &Config,
    ) -> Result<ResultsView, String> {
        let entries = match part {
            Some(serial) => h.of_part(serial, last)?,
            None => h.last(last)?,
        };
        Ok(ResultsView {
            schema: RESULTS_SCHEMA,
            total: h.count()?,
            retired: h.retired_count()?,
            results: entries
                .into_iter()
                .map(|entry| EntryView {
                    files: match entry.retired {
                        true => None,
                        false => result_dir(results_dir, &entry.key).map(|d| files_of(&d, cfg)),
                    },
                    entry,
                })
                .collect(),
        })
    }
}

/// Why a key has no result directory to serve.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Missing {
    /// `[retention]` deleted it; the history keeps its entry.
    Retired,
    /// Never indexed, or gone without retention (a request for it is 404).
    Unknown,
}

impl Missing {
    /// Looks `key` up in the history's retired list.
    pub fn of(h: &History, key: &str) -> Result<Missing, String> {
        Ok(if h.is_retired(key)? {
            Missing::Retired
        } else {
            Missing::Unknown
        })
    }

    /// The sentence a request for the result (or one of its files) is
    /// answered with.
    pub fn why(self, key: &str) -> String {
        match self {
            Missing::Retired => format!(
                "the result {key} was retired: [retention] deleted its files; its values stay in the history and still count in the trends and Cp/Cpk (freeformd history)"
            ),
            Missing::Unknown => format!("no result {key:?}"),
        }
    }
}

/// One point of a trend: the part's key and the value (in the trend's
/// `unit`).
#[derive(Clone, Debug, Serialize)]
pub(crate) struct TrendPoint {
    pub key: String,
    pub value: f64,
}

/// One parameter's series with its limit and statistics.
#[derive(Clone, Debug, Serialize)]
pub(crate) struct Trend {
    pub component: Component,
    pub parameter: crate::areal::Parameter,
    pub cutoff_mm: f64,
    /// Upper limit from `[tolerance]`; the lower one is 0.
    pub limit: Option<f64>,
    pub points: Vec<TrendPoint>,
    pub(crate) capability: Option<Capability>,
    /// The unit of the values, the limit and the statistics (the page
    /// scales and labels by it).
    pub unit: crate::areal::Unit,
}

/// `/api/trends?last=N`: every limited parameter (or, without limits,
/// roughness Sq at each cut-off) over the newest N parts.
#[derive(Clone, Debug, Serialize)]
pub(crate) struct TrendsView {
    pub schema: &'static str,
    pub trends: Vec<Trend>,
}

impl TrendsView {
    pub fn of(h: &History, cfg: &Config, last: usize) -> Result<TrendsView, String> {
        let mut trends = Vec::new();
        for s in trend_series(h, cfg)? {
            let points: Vec<TrendPoint> = h
                .series(s, last)?
                .into_iter()
                .map(|(key, value)| TrendPoint { key, value })
                .collect();
            let values: Vec<f64> = points.iter().map(|p| p.value).collect();
            let limit = limit_of(cfg, s);
            trends.push(Trend {
                component: s.component,
                parameter: s.parameter,
                cutoff_mm: s.cutoff_mm,
                limit,
                capability: capability(&values, limit),
                points,
                unit: s.parameter.unit(),
            });
        }
        Ok(TrendsView {
            schema: TRENDS_SCHEMA,
            trends,
        })
    }
}

/// The limited areal parameters of `[tolerance]`, or roughness Sq at
/// every cut-off in the history when none is limited.
fn trend_series(h: &History, cfg: &Config) -> Result<Vec<SeriesKey>, String> {
    let limited: Vec<SeriesKey> = CheckKey::all(&cfg.filter.cutoffs_mm)
        .into_iter()
        .filter(|k| cfg.tolerance.limit(*k).is_some())
        .filter_map(|k| match k {
            CheckKey::Areal {
                component,
                parameter,
                cutoff_mm,
            } => Some(SeriesKey {
                component,
                parameter,
                cutoff_mm,
            }),
            _ => None,
        })
        .collect();
    if !limited.is_empty() {
        return Ok(limited);
    }
    Ok(h.cutoffs()?
        .into_iter()
        .map(|cutoff_mm| SeriesKey {
            component: Component::Roughness,
            parameter: crate::areal::Parameter::Sq,
            cutoff_mm,
        })
        .collect())
}

/// The result directory of `key` below `results_dir`, only when `key` is
/// the name of one of its entries (so no path can lead elsewhere) and that
/// entry is a directory itself, not a link to one.
pub fn result_dir(results_dir: &Path, key: &str) -> Option<PathBuf> {
    crate::util::fs::visible_entries(results_dir)
        .ok()?
        .into_iter()
        .find(|d| {
            d.file_name().is_some_and(|n| n == key)
                && std::fs::symlink_metadata(d).is_ok_and(|m| m.is_dir())
        })
}

/// The bytes of the file `name` of a result directory, read only when it
/// is a regular file reached without a link (`O_NOFOLLOW`, then `fstat`
/// of what was opened): a link in the results tree serves nothing.
pub fn read_result_file(dir: &Path, name: &str) -> std::io::Result<Vec<u8>> {
    use rustix::fs::{open, Mode, OFlags};
    use std::io::Read;
    let flags = OFlags::RDONLY | OFlags::NOFOLLOW | OFlags::NONBLOCK | OFlags::CLOEXEC;
    let mut file = std::fs::File::from(open(dir.join(name), flags, Mode::empty()).map_err(
        |e| match e {
            rustix::io::Errno::LOOP => std::io::Error::other("a link, not a file of the result"),
            e => e.into(),
        },
    )?);
    if !file.metadata()?.is_file() {
        return Err(std::io::Error::other("not a regular file"));
    }
    let mut bytes = Vec::new();
    file.read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// `/api/results/<key>`: the result's summary (`freeformd.result/2`) with
/// its checks and files.
pub(crate) fn summary_of(dir: &Path, key: &str, cfg: &Config) -> Result<Summary, String> {
    for name in [crate::config::RESULT_JSON, crate::config::FAILURE_JSON] {
        let link = std::fs::symlink_metadata(dir.join(name)).is_ok_and(|m| m.is_symlink());
        if link {
            return Err(format!("{key}/{name} is a link, not a record: not read"));
        }
    }
    let record = Record::load(dir)?;
    Ok(Summary::new(&record, key, files_of(dir, cfg)))
}

/// The files of the result in `dir` that `cfg`'s formats name: what the
/// page links to and the only files served.
pub(crate) fn files_of(dir: &Path, cfg: &Config) -> Files {
    Files::of(dir, cfg)
}

/// Whether `name` is one of the files a result's page links to.
pub(crate) fn is_listed(files: &Files, name: &str) -> bool {
    files.names().any(|n| n == name)
}
