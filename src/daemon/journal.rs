//! Per-grid append-only journal: every accepted point is a CRC-protected
//! record, synced in batches; acknowledgements to the device are sent only
//! after the sync, so `kill -9` at any moment loses no acknowledged point.
//!
//! Record: `len: u32 LE` (of kind + payload), `kind: u8`, payload,
//! `crc32: u32 LE` of kind + payload. A damaged record costs that record
//! only: replay looks for the next intact record after it (a length, kind
//! and payload size that fit, and a matching checksum) and goes on from
//! there, noting what was skipped; when no intact record follows, the file
//! was torn by a crash and is truncated at the damage. Only a journal whose
//! header is unreadable (the grid's lattice is unknown) is quarantined.
//!
//! A write that fails (a full or read-only file system) is redone whole:
//! the file is cut back to the length last written in full, so a partial
//! write never leaves half a record in front of the retried ones.

use std::fs::{File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

const HEADER: u8 = 1;
const POINT: u8 = 2;
const END: u8 = 3;
const ABORT: u8 = 4;
const MARK: u8 = 5;
/// The part the grid measured ([`PartId::to_bytes`]), right after the header.
const PART: u8 = 6;

/// Counters carried in MARK records (replayed after a restart).
pub use crate::output::record::Counters;
use crate::protocol::part::PartId;

/// What a journal holds.
#[derive(Clone, Debug, PartialEq)]
pub struct GridRecord {
    pub grid_id: u32,
    pub nu: u32,
    pub nv: u32,
    pub device_id: String,
    pub started_ms: u64,
    /// The part (absent from a journal written before parts were recorded).
    pub part: Option<PartId>,
    /// `(token, i, j, xyz)` in arrival order.
    pub points: Vec<(u64, u32, u32, [f64; 3])>,
    pub end: Option<u32>,
    pub abort: Option<String>,
    /// Highest source token known durable (points and other messages).
    pub mark: u64,
    pub counters: Counters,
    /// Points of the grid rejected on arrival (non-finite coordinates).
    pub rejected: u64,
    /// What replay had to skip, for the grid's reason.
    pub damage: Vec<String>,
    /// The highest token of the intact records before the first damaged
    /// stretch (`None` without damage, or with none before it): what was
    /// lost came after it, so a device that can resend is asked from there.
    pub damaged_after: Option<u64>,
}

/// Appends records to a grid journal.
pub struct JournalWriter {
    file: File,
    path: PathBuf,
    buf: Vec<u8>,
    /// File length up to the last record written and synced in full.
    written: u64,
    /// A write or sync failed since: cut back to `written` before retrying.
    dirty: bool,
}

fn push_record(buf: &mut Vec<u8>, kind: u8, payload: &[u8]) {
    let len = (payload.len() + 1) as u32;
    buf.extend_from_slice(&len.to_le_bytes());
    let start = buf.len();
    buf.push(kind);
    buf.extend_from_slice(payload);
    let crc = crc32fast::hash(&buf[start..]);
    buf.extend_from_slice(&crc.to_le_bytes());
}

impl JournalWriter {
    /// Creates a new journal with its header record, durably.
    pub fn create(
        path: &Path,
        grid_id: u32,
        nu: u32,
        nv: u32,
        device_id: &str,
        started_ms: u64,
        part: &PartId,
    ) -> io::Result<JournalWriter> {
        let file = OpenOptions::new()
            .create(true)
            .write(true)
            .truncate(true)
            .open(path)?;
        let mut w = JournalWriter {
            file,
            path: path.to_path_buf(),
            buf: Vec::with_capacity(64 * 1024),
            written: 0,
            dirty: false,
        };
        let mut p = Vec::new();
        p.extend_from_slice(&grid_id.to_le_bytes());
        p.extend_from_slice(&nu.to_le_bytes());
        p.extend_from_slice(&nv.to_le_bytes());
        p.extend_from_slice(&started_ms.to_le_bytes());
        p.extend_from_slice(device_id.as_bytes());
        push_record(&mut w.buf, HEADER, &p);
        push_record(&mut w.buf, PART, &part.to_bytes());
        w.sync()?;
        if let Some(dir) = path.parent() {
            File::open(dir)?.sync_all()?;
        }
        Ok(w)
    }

    /// Reopens an existing (replayed, possibly truncated) journal for append.
    pub(crate) fn append_to(path: &Path) -> io::Result<JournalWriter> {
        let file = OpenOptions::new().append(true).open(path)?;
        let written = file.metadata()?.len();
        Ok(JournalWriter {
            file,
            path: path.to_path_buf(),
            buf: Vec::with_capacity(64 * 1024),
            written,
            dirty: false,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn point(&mut self, token: u64, i: u32, j: u32, xyz: [f64; 3]) {
        let mut p = [0u8; 8 + 4 + 4 + 24];
        p[0..8].copy_from_slice(&token.to_le_bytes());
        p[8..12].copy_from_slice(&i.to_le_bytes());
        p[12..16].copy_from_slice(&j.to_le_bytes());
        for d in 0..3 {
            p[16 + 8 * d..24 + 8 * d].copy_from_slice(&xyz[d].to_le_bytes());
        }
        push_record(&mut self.buf, POINT, &p);
    }

    pub fn end(&mut self, n_points: u32) {
        push_record(&mut self.buf, END, &n_points.to_le_bytes());
    }

    pub fn abort(&mut self, code: &str) {
        push_record(&mut self.buf, ABORT, code.as_bytes());
    }

    /// Records the durable token, the counters and the number of points
    /// rejected on arrival; written before each sync.
    pub fn mark(&mut self, token: u64, c: &Counters, rejected: u64) {
        let mut p = Vec::with_capacity(64);
        p.extend_from_slice(&token.to_le_bytes());
        for v in [
            c.rejected_lines,
            c.duplicates,
            c.conflicts,
            c.out_of_range,
            c.gaps,
            rejected,
            c.misses,
        ] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        push_record(&mut self.buf, MARK, &p);
    }

    /// Writes buffered records and fsyncs (fdatasync). On an error the
    /// records stay buffered and the next call writes them again, after
    /// cutting off whatever part of them reached the file.
    pub fn sync(&mut self) -> io::Result<()> {
        if self.dirty {
            self.file.set_len(self.written)?;
        }
        self.dirty = true;
        if !self.buf.is_empty() {
            self.file.write_all(&self.buf)?;
        }
        self.file.sync_data()?;
        self.written += self.buf.len() as u64;
        self.buf.clear();
        self.dirty = false;
        Ok(())
    }
}

/// Outcome of replaying a journal file.
#[derive(Debug)]
pub enum Replay {
    /// Intact (possibly after truncating a torn tail of `truncated` bytes).
    Grid { record: GridRecord, truncated: u64 },
    /// Unreadable: moved aside to `to`.
    Quarantined { to: PathBuf, reason: String },
}

fn read_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn read_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

fn read_f64(b: &[u8], at: usize) -> f64 {
    f64::from_bits(read_u64(b, at))
}

/// An intact record at `off`: its kind, payload and the offset after it;
/// or why there is none.
fn record_at(bytes: &[u8], off: usize) -> Result<(u8, &[u8], usize), String> {
    if bytes.len() - off < 4 {
        return Err(format!("partial record length at byte {off}"));
    }
    let len = read_u32(bytes, off) as usize;
    if len == 0 || len > 1 << 20 || off + 4 + len + 4 > bytes.len() {
        return Err(format!(
            "record at byte {off} runs past the end of the file"
        ));
    }
    let body = &bytes[off + 4..off + 4 + len];
    if crc32fast::hash(body) != read_u32(bytes, off + 4 + len) {
        return Err(format!("record at byte {off} fails its checksum"));
    }
    Ok((body[0], &body[1..], off + 4 + len + 4))
}

/// Whether a record of `kind` can have a payload of `len` bytes after the
/// header (the shapes [`JournalWriter`] writes).
fn fits(kind: u8, len: usize) -> bool {
    match kind {
        POINT => len == 40,
        END => len == 4,
        ABORT => (1..=256).contains(&len),
        MARK => len == 48 || len == 56 || len == 64,
        PART => (1..=1 + crate::protocol::part::MAX_SERIAL).contains(&len),
        _ => false,
    }
}

/// The first offset after `from` where an intact record that can follow
/// the header begins (the shape is checked before the checksum, so the
/// scan costs little).
fn resync(bytes: &[u8], from: usize) -> Option<usize> {
    (from..bytes.len().saturating_sub(9)).find(|&p| {
        let len = read_u32(bytes, p) as usize;
        len >= 1 && fits(bytes[p + 4], len - 1) && record_at(bytes, p).is_ok()
    })
}

/// The grid a header payload describes.
fn header(p: &[u8]) -> Option<GridRecord> {
    (p.len() >= 20).then(|| GridRecord {
        grid_id: read_u32(p, 0),
        nu: read_u32(p, 4),
        nv: read_u32(p, 8),
        started_ms: read_u64(p, 12),
        device_id: String::from_utf8_lossy(&p[20..]).into_owned(),
        part: None,
        points: Vec::new(),
        end: None,
        abort: None,
        mark: 0,
        counters: Counters::default(),
        rejected: 0,
        damage: Vec::new(),
        damaged_after: None,
    })
}

/// Applies one intact record; `false` if it does not belong after a
/// header (an unknown kind, a second header, a wrong payload size).
fn apply(r: &mut GridRecord, kind: u8, p: &[u8]) -> bool {
    match kind {
        POINT if p.len() == 40 => r.points.push((
            read_u64(p, 0),
            read_u32(p, 8),
            read_u32(p, 12),
            [read_f64(p, 16), read_f64(p, 24), read_f64(p, 32)],
        )),
        END if p.len() == 4 => r.end = Some(read_u32(p, 0)),
        ABORT => r.abort = Some(String::from_utf8_lossy(p).into_owned()),
        PART if r.part.is_none() => match PartId::from_bytes(p) {
            Some(part) => r.part = Some(part),
            None => return false,
        },
        MARK if p.len() == 48 || p.len() == 56 || p.len() == 64 => {
            r.mark = r.mark.max(read_u64(p, 0));
            r.counters = Counters {
                rejected_lines: read_u64(p, 8),
                duplicates: read_u64(p, 16),
                conflicts: read_u64(p, 24),
                out_of_range: read_u64(p, 32),
                gaps: read_u64(p, 40),
                misses: if p.len() == 64 { read_u64(p, 56) } else { 0 },
            };
            if p.len() >= 56 {
                r.rejected = read_u64(p, 48);
            }
        }
        _ => return false,
    }
    true
}

/// Replays a journal: the header, then every intact record. A damaged
/// stretch is skipped up to the next intact record (and noted in
/// `damage`); damage with nothing intact after it is a torn tail and is
/// truncated; an unreadable header quarantines the file.
pub fn replay(path: &Path) -> io::Result<Replay> {
    let mut bytes = Vec::new();
    File::open(path)?.read_to_end(&mut bytes)?;
    let name = path
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    let (mut record, mut off) = match record_at(&bytes, 0) {
        Ok((HEADER, p, next)) => match header(p) {
            Some(r) => (r, next),
            None => return quarantine(path, "the header record is damaged (too short)".into()),
        },
        Ok((kind, _, _)) => {
            return quarantine(
                path,
                format!("the header record is damaged (a record of kind {kind} comes first)"),
            )
        }
        Err(why) => return quarantine(path, format!("the header record is damaged ({why})")),
    };
    while off < bytes.len() {
        let why = match record_at(&bytes, off) {
            Ok((kind, p, next)) if apply(&mut record, kind, p) => {
                off = next;
                continue;
            }
            Ok((kind, _, _)) => format!("a record of kind {kind} that has no place here"),
            Err(why) => why,
        };
        match resync(&bytes, off + 1) {
            Some(next) => {
                if record.damage.is_empty() {
                    let before = record.points.iter().map(|p| p.0).max().unwrap_or(0);
                    record.damaged_after = Some(before.max(record.mark)).filter(|&t| t > 0);
                }
                let lost = next - off;
                record.damage.push(format!(
                    "journal {name}: {lost} bytes from byte {off} failed their checksum and were skipped (about {} points lost; {why})",
                    lost.div_ceil(4 + 1 + 40 + 4)
                ));
                off = next;
            }
            None => return truncate_tail(path, record, off, bytes.len()),
        }
    }
    Ok(Replay::Grid {
        record,
        truncated: 0,
    })
}

/// Cuts a torn tail off at `off` (of `len` bytes).
fn truncate_tail(path: &Path, record: GridRecord, off: usize, len: usize) -> io::Result<Replay> {
    let f = OpenOptions::new().write(true).open(path)?;
    f.set_len(off as u64)?;
    f.sync_all()?;
    let mut f = f;
    f.seek(SeekFrom::End(0))?;
    Ok(Replay::Grid {
        record,
        truncated: (len - off) as u64,
    })
}

/// Moves an unreadable journal aside as `<name>.corrupt` (`<name>.2.corrupt`
/// and on when a journal of the same grid id was quarantined before).
fn quarantine(path: &Path, reason: String) -> io::Result<Replay> {
    let to = crate::util::fs::move_aside(path, &path.with_extension(""), "corrupt")?;
    Ok(Replay::Quarantined { to, reason })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("freeformd-journal-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d.join("grid-7.journal")
    }

    fn part() -> PartId {
        use crate::protocol::part::{PartSource, Serial};
        PartId::new(Some(Serial::parse("SN-7", "t").unwrap()), PartSource::Plc)
    }

    fn write_sample(path: &Path) {
        let mut w = JournalWriter::create(path, 7, 3, 2, "CMM01", 1234, &part()).unwrap();
        for k in 0..6u32 {
            w.point(
                10 + k as u64,
                k / 2,
                k % 2,
                [k as f64, -0.5, 1e-9 * k as f64],
            );
        }
        w.mark(
            15,
            &Counters {
                rejected_lines: 2,
                gaps: 1,
                misses: 3,
                ..Counters::default()
            },
            1,
        );
        w.end(6);
        w.sync().unwrap();
    }

    #[test]
    fn replays_what_was_written() {
        let p = tmp("ok");
        write_sample(&p);
        match replay(&p).unwrap() {
            Replay::Grid { record, truncated } => {
                assert_eq!(truncated, 0);
                assert_eq!(
                    (
                        record.grid_id,
                        record.nu,
                        record.nv,
                        record.device_id.as_str()
                    ),
                    (7, 3, 2, "CMM01")
                );
                assert_eq!(record.part, Some(part()));
                assert_eq!(record.counters.misses, 3);
                assert_eq!(record.points.len(), 6);
                assert_eq!(record.points[5], (15, 2, 1, [5.0, -0.5, 5e-9]));
                assert_eq!(record.mark, 15);
                assert_eq!(record.counters.rejected_lines, 2);
                assert_eq!(record.rejected, 1);
                assert_eq!(record.end, Some(6));
                assert!(record.damage.is_empty());
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_torn_tail_is_truncated_at_every_cut() {
        let p = tmp("torn");
        write_sample(&p);
        let full = std::fs::read(&p).unwrap();
        // Cut the file at every byte after the header: replay never fails
        // and never invents a point.
        for cut in 40..full.len() {
            std::fs::write(&p, &full[..cut]).unwrap();
            match replay(&p).unwrap() {
                Replay::Grid { record, .. } => {
                    assert!(record.points.len() <= 6);
                    for (k, pt) in record.points.iter().enumerate() {
                        assert_eq!(pt.3[0], k as f64);
                    }
                    // The truncated file replays cleanly again.
                    assert!(matches!(
                        replay(&p).unwrap(),
                        Replay::Grid { truncated: 0, .. }
                    ));
                }
                other => panic!("cut {cut}: {other:?}"),
            }
        }
    }

    #[test]
    fn corruption_in_the_middle_loses_only_the_damaged_record() {
        let p = tmp("corrupt");
        write_sample(&p);
        let clean = std::fs::read(&p).unwrap();
        // A flipped coordinate byte of point 1, then a damaged length
        // field of point 3: each costs that point only.
        // The header is 34 bytes, the PART record 14.
        for (at, lost) in [(48 + 49 + 30, 1usize), (48 + 3 * 49, 3)] {
            let mut b = clean.clone();
            b[at] ^= 0xFF;
            std::fs::write(&p, &b).unwrap();
            match replay(&p).unwrap() {
                Replay::Grid { record, truncated } => {
                    assert_eq!(truncated, 0);
                    let ks: Vec<f64> = record.points.iter().map(|pt| pt.3[0]).collect();
                    let expected: Vec<f64> =
                        (0..6).filter(|&k| k != lost).map(|k| k as f64).collect();
                    assert_eq!(ks, expected, "damage at byte {at}");
                    // What comes after the damage is kept too.
                    assert_eq!((record.mark, record.end), (15, Some(6)));
                    assert_eq!(record.damage.len(), 1, "{:?}", record.damage);
                    assert!(
                        record.damage[0].contains("49 bytes")
                            && record.damage[0].contains("checksum"),
                        "{}",
                        record.damage[0]
                    );
                }
                other => panic!("damage at byte {at}: {other:?}"),
            }
            assert!(p.exists());
        }
    }

    #[test]
    fn a_damaged_header_is_quarantined() {
        let p = tmp("header");
        write_sample(&p);
        let mut b = std::fs::read(&p).unwrap();
        b[8] ^= 0xFF;
        std::fs::write(&p, &b).unwrap();
        match replay(&p).unwrap() {
            Replay::Quarantined { to, reason } => {
                assert!(to.exists() && !p.exists());
                assert!(reason.contains("header"), "{reason}");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_sync_after_a_failed_one_writes_every_record_once() {
        let p = tmp("retry");
        let mut w = JournalWriter::create(&p, 7, 3, 2, "CMM01", 1234, &part()).unwrap();
        w.point(10, 0, 0, [0.0, -0.5, 0.0]);
        w.sync().unwrap();
        // As after a write that reached the file only in part.
        w.point(11, 0, 1, [1.0, -0.5, 0.0]);
        w.point(12, 1, 0, [2.0, -0.5, 0.0]);
        std::fs::OpenOptions::new()
            .append(true)
            .open(&p)
            .unwrap()
            .write_all(&w.buf[..30])
            .unwrap();
        w.dirty = true;
        w.sync().unwrap();
        match replay(&p).unwrap() {
            Replay::Grid { record, truncated } => {
                assert_eq!(truncated, 0);
                assert!(record.damage.is_empty(), "{:?}", record.damage);
                let tokens: Vec<u64> = record.points.iter().map(|pt| pt.0).collect();
                assert_eq!(tokens, [10, 11, 12]);
            }
            other => panic!("{other:?}"),
        }
    }
}
