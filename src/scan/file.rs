//! A scan file from the disk, under a size bound: what `freeformd process`
//! and the watched folder read.
//!
//! A CSV is read as a stream ([`read_scan_stream`], [`read_csv_stream`]):
//! each line is parsed as it arrives and the bytes are hashed on the way,
//! so memory follows the rows, not the bytes. A file of a gigabyte of
//! comments, or an endless FIFO, costs a chunk and a line, and is refused
//! when it ends (no header) or passes [`MAX_INPUT_BYTES`]. A QIF document
//! is a tree and is read whole (its bytes are its points), under the same
//! bound.

use super::csv::{parse_lines, NumberedLine};
use super::{CsvError, CsvOptions, QifReadError, Scan, MAX_INPUT_BYTES, MAX_LINE_BYTES};
use sha2::{Digest, Sha256};
use std::borrow::Cow;
use std::fmt;
use std::io::Read;
use std::path::Path;

/// Bytes read from a file at a time.
const CHUNK: usize = 1 << 16;

/// Why a scan file could not be read. Displays as a sentence (the caller
/// adds the path).
#[derive(Debug)]
pub enum ScanFileError {
    Io(std::io::Error),
    /// A regular file larger than [`MAX_INPUT_BYTES`] (refused unread).
    TooLarge {
        bytes: u64,
    },
    /// A stream or device that gave more than [`MAX_INPUT_BYTES`].
    Endless,
    /// The file starts with a UTF-16 byte-order mark.
    Utf16,
    /// A NUL byte at this offset: not a text file.
    Binary {
        offset: u64,
    },
    Csv(CsvError),
    Qif(QifReadError),
}

impl fmt::Display for ScanFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ScanFileError::Io(e) => write!(f, "cannot read the file: {e}"),
            ScanFileError::TooLarge { bytes } => write!(
                f,
                "the file is {bytes} bytes, more than the {MAX_INPUT_BYTES} bytes ({}) a scan \
                 file may have",
                size_name(MAX_INPUT_BYTES)
            ),
            ScanFileError::Endless => write!(
                f,
                "the file goes on past {MAX_INPUT_BYTES} bytes ({}), the most a scan file may have",
                size_name(MAX_INPUT_BYTES)
            ),
            ScanFileError::Utf16 => write!(
                f,
                "the file is UTF-16 text (it starts with a UTF-16 byte-order mark); save it as UTF-8"
            ),
            ScanFileError::Binary { offset } => write!(
                f,
                "byte {offset} is a NUL byte: this is not a text file (a scan is a CSV or QIF text file)"
            ),
            ScanFileError::Csv(e) => e.fmt(f),
            ScanFileError::Qif(e) => e.fmt(f),
        }
    }
}

impl std::error::Error for ScanFileError {}

impl From<CsvError> for ScanFileError {
    fn from(e: CsvError) -> Self {
        ScanFileError::Csv(e)
    }
}

impl From<QifReadError> for ScanFileError {
    fn from(e: QifReadError) -> Self {
        ScanFileError::Qif(e)
    }
}

/// `1 GiB`, `64 MiB`, or the bytes.
fn size_name(bytes: u64) -> String {
    match bytes {
        b if b >= 1 << 30 && b % (1 << 30) == 0 => format!("{} GiB", b >> 30),
        b if b >= 1 << 20 && b % (1 << 20) == 0 => format!("{} MiB", b >> 20),
        b => format!("{b} bytes"),
    }
}

/// Reads a scan CSV file: at most [`MAX_INPUT_BYTES`] (a larger regular
/// file is refused from its size, a stream when it passes the bound), no NUL
/// bytes (binary files, `/dev/zero` and UTF-16 are refused at their first
/// bytes), then [`Scan::from_csv`]. Bytes that are not UTF-8 (a
/// Windows-1252 `°` in a comment) read as U+FFFD: harmless in comments and
/// extra columns, and a number holding one is refused with its line.
///
/// Returns the scan and the file's bytes (for its hash).
pub fn read_scan_file(path: &Path) -> Result<(Scan, Vec<u8>), ScanFileError> {
    read_scan_file_with(path, &CsvOptions::default())
}

/// [`read_scan_file`] with the reading options of [`Scan::from_csv_with`];
/// a QIF 3.0 document (a `.qif` name, or text starting like XML) is read
/// with [`super::scan_from_qif`], on the options' lattice and order when the
/// document does not say its lattice.
pub fn read_scan_file_with(
    path: &Path,
    opts: &CsvOptions,
) -> Result<(Scan, Vec<u8>), ScanFileError> {
    let bytes = read_scan_bytes(path)?;
    let qif_name = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("qif"));
    let text = String::from_utf8_lossy(&bytes);
    let scan = if qif_name || super::looks_like_xml(&text) {
        scan_of_qif(&text, opts)?
    } else {
        Scan::from_csv_with(&text, opts)?
    };
    Ok((scan, bytes))
}

/// The CSV in `bytes` (as [`read_scan_bytes`] returned them).
pub fn scan_of_bytes(bytes: &[u8], opts: &CsvOptions) -> Result<Scan, ScanFileError> {
    Ok(Scan::from_csv_with(&String::from_utf8_lossy(bytes), opts)?)
}

/// The QIF 3.0 document in `bytes`, on the options' lattice and order when
/// it does not say its own.
pub fn qif_scan_of_bytes(bytes: &[u8], opts: &CsvOptions) -> Result<Scan, ScanFileError> {
    scan_of_qif(&String::from_utf8_lossy(bytes), opts)
}

fn scan_of_qif(text: &str, opts: &CsvOptions) -> Result<Scan, ScanFileError> {
    let lattice = opts.lattice.map(|(nu, nv)| [nu, nv]);
    Ok(super::scan_from_qif(text, lattice, opts.order)?)
}

/// What a scan file was, for its record: its size and SHA-256.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FileDigest {
    pub bytes: u64,
    pub sha256: [u8; 32],
}

impl FileDigest {
    /// The digest of bytes in memory.
    pub fn of(bytes: &[u8]) -> FileDigest {
        FileDigest {
            bytes: bytes.len() as u64,
            sha256: Sha256::digest(bytes).into(),
        }
    }

    /// The SHA-256 in lower-case hex.
    pub fn hex(&self) -> String {
        self.sha256.iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// [`read_scan_file_with`] as a stream: a CSV is parsed line by line as
/// it is read (memory follows its rows); a QIF document (a `.qif` name,
/// or first bytes like XML) is read whole. Returns the scan and the
/// file's size and SHA-256.
pub fn read_scan_stream(
    path: &Path,
    opts: &CsvOptions,
) -> Result<(Scan, FileDigest), ScanFileError> {
    let qif_name = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("qif"));
    let mut source = Bounded::open(path)?;
    source.fill()?;
    if qif_name || super::looks_like_xml(&String::from_utf8_lossy(source.pending())) {
        let bytes = source.into_bytes()?;
        let scan = scan_of_qif(&String::from_utf8_lossy(&bytes), opts)?;
        return Ok((scan, FileDigest::of(&bytes)));
    }
    csv_of(source, opts)
}

/// A CSV file read as a stream, whatever its name or first bytes (the
/// watched folder's `format = "csv"`).
pub fn read_csv_stream(
    path: &Path,
    opts: &CsvOptions,
) -> Result<(Scan, FileDigest), ScanFileError> {
    csv_of(Bounded::open(path)?, opts)
}

/// [`read_csv_stream`] of a file already open (the watched folder opens
/// its candidates itself, without following links).
pub fn read_csv_stream_of(
    file: std::fs::File,
    opts: &CsvOptions,
) -> Result<(Scan, FileDigest), ScanFileError> {
    csv_of(Bounded::of(file)?, opts)
}

fn csv_of(source: Bounded, opts: &CsvOptions) -> Result<(Scan, FileDigest), ScanFileError> {
    let big = source.size.is_some_and(|s| s >= THREADED_FROM_BYTES);
    let mut lines = Lines {
        source,
        number: 0,
        after_cr: false,
        done: false,
    };
    let scan = match big {
        true => parse_beside_reading(&mut lines, opts)?,
        false => parse_lines(&mut lines, opts)?,
    };
    // What the parser did not need (none: it reads to the end) still
    // counts towards the digest.
    while lines.source.fill()? > 0 {
        lines.source.pos = lines.source.len;
    }
    Ok((scan, lines.source.digest()))
}

/// From this size on a CSV's lines are cut, decoded and hashed on one
/// thread while the rows are parsed on another (a thread costs tens of
/// microseconds; at 10⁶ rows each half takes a quarter of a second).
const THREADED_FROM_BYTES: u64 = 4 << 20;
/// Lines handed from the reading thread to the parser at a time, and
/// batches in flight: a few megabytes at most, so memory still follows
/// the rows.
const LINE_BATCH: usize = 4096;
const BATCHES_IN_FLIGHT: usize = 4;

/// [`parse_lines`] of `lines` read on a second thread: the same rows and
/// the same first error (the lines arrive in order, and a parser that
/// stops early stops the reader by dropping its end of the channel).
fn parse_beside_reading(lines: &mut Lines, opts: &CsvOptions) -> Result<Scan, ScanFileError> {
    type Batch = Vec<Result<NumberedLine<'static>, ScanFileError>>;
    let (tx, rx) = std::sync::mpsc::sync_channel::<Batch>(BATCHES_IN_FLIGHT);
    std::thread::scope(|scope| {
        scope.spawn(move || {
            let mut batch = Vec::with_capacity(LINE_BATCH);
            for line in lines.by_ref() {
                batch.push(line);
                if batch.len() == LINE_BATCH {
                    let full = std::mem::replace(&mut batch, Vec::with_capacity(LINE_BATCH));
                    if tx.send(full).is_err() {
                        return;
                    }
                }
            }
            let _ = tx.send(batch);
        });
        let mut received = rx.into_iter().flatten();
        parse_lines(&mut received, opts)
    })
}

/// A file read in chunks under the bounds of [`read_scan_file`] (size, no
/// NUL byte, not UTF-16), hashed as it goes.
struct Bounded {
    /// A regular file's size (streams and devices have none).
    size: Option<u64>,
    reader: std::io::Take<std::fs::File>,
    chunk: Vec<u8>,
    pos: usize,
    len: usize,
    /// Bytes read so far.
    read: u64,
    hasher: Sha256,
}

impl Bounded {
    fn open(path: &Path) -> Result<Bounded, ScanFileError> {
        Bounded::of(std::fs::File::open(path).map_err(ScanFileError::Io)?)
    }

    fn of(file: std::fs::File) -> Result<Bounded, ScanFileError> {
        let meta = file.metadata().map_err(ScanFileError::Io)?;
        if meta.is_file() && meta.len() > MAX_INPUT_BYTES {
            return Err(ScanFileError::TooLarge { bytes: meta.len() });
        }
        Ok(Bounded {
            size: meta.is_file().then_some(meta.len()),
            reader: file.take(MAX_INPUT_BYTES + 1),
            chunk: vec![0; CHUNK],
            pos: 0,
            len: 0,
            read: 0,
            hasher: Sha256::new(),
        })
    }

    /// The bytes read and not yet consumed.
    fn pending(&self) -> &[u8] {
        &self.chunk[self.pos..self.len]
    }

    /// Reads the next chunk once the last is consumed; how many bytes are
    /// pending (0 at the end).
    fn fill(&mut self) -> Result<usize, ScanFileError> {
        if self.pos < self.len {
            return Ok(self.len - self.pos);
        }
        let n = loop {
            match self.reader.read(&mut self.chunk) {
                Ok(n) => break n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(ScanFileError::Io(e)),
            }
        };
        let got = &self.chunk[..n];
        if self.read == 0 && (got.starts_with(&[0xFF, 0xFE]) || got.starts_with(&[0xFE, 0xFF])) {
            return Err(ScanFileError::Utf16);
        }
        if let Some(k) = got.iter().position(|&b| b == 0) {
            return Err(ScanFileError::Binary {
                offset: self.read + k as u64,
            });
        }
        self.hasher.update(got);
        self.read += n as u64;
        if self.read > MAX_INPUT_BYTES {
            return Err(ScanFileError::Endless);
        }
        (self.pos, self.len) = (0, n);
        Ok(n)
    }

    /// Everything from the pending bytes to the end, in memory.
    fn into_bytes(mut self) -> Result<Vec<u8>, ScanFileError> {
        let mut bytes = Vec::new();
        while self.fill()? > 0 {
            bytes.extend_from_slice(self.pending());
            self.pos = self.len;
        }
        Ok(bytes)
    }

    fn digest(self) -> FileDigest {
        FileDigest {
            bytes: self.read,
            sha256: self.hasher.finalize().into(),
        }
    }
}

/// What is kept of the line being read.
enum Kept {
    /// Its bytes (at most about [`MAX_LINE_BYTES`] plus a chunk).
    Bytes,
    /// A comment, or blanks, too long to keep: skipped.
    Skipped,
    /// Blanks too long to keep so far: skipped if only blanks follow.
    Blank,
    /// Text too long: refused with its length.
    Long,
}

/// The lines of a [`Bounded`] file as [`csv::parse`](super::csv) reads
/// them: `\n`, `\r\n` or a lone `\r` ends one, a UTF-8 byte-order mark is
/// dropped, bytes that are not UTF-8 read as U+FFFD.
struct Lines {
    source: Bounded,
    number: usize,
    /// The last line ended in `\r`: a `\n` right after it belongs to it.
    after_cr: bool,
    done: bool,
}

impl Lines {
    /// The next line, None at the end of the file.
    fn line(&mut self) -> Result<Option<NumberedLine<'static>>, ScanFileError> {
        let mut bytes = Vec::new();
        let (mut kept, mut length) = (Kept::Bytes, 0usize);
        let mut ended = false;
        while !ended {
            if self.source.fill()? == 0 {
                self.done = true;
                if bytes.is_empty() && length == 0 {
                    return Ok(None);
                }
                break;
            }
            let at_start = self.source.read as usize == self.source.len && self.source.pos == 0;
            if at_start && self.source.pending().starts_with(b"\xEF\xBB\xBF") {
                self.source.pos = 3;
                continue;
            }
            let pending = self.source.pending();
            if std::mem::take(&mut self.after_cr) && pending[0] == b'\n' {
                self.source.pos += 1;
                continue;
            }
            let end = pending.iter().position(|&b| b == b'\n' || b == b'\r');
            let piece = &pending[..end.unwrap_or(pending.len())];
            length += piece.len();
            kept = keep(kept, &mut bytes, piece);
            if let Some(k) = end {
                self.after_cr = pending[k] == b'\r';
                ended = true;
            }
            self.source.pos += end.map_or(pending.len(), |k| k + 1);
        }
        self.number += 1;
        let text = match kept {
            Kept::Bytes => match String::from_utf8(bytes) {
                Ok(t) => t,
                Err(e) => String::from_utf8_lossy(e.as_bytes()).into_owned(),
            },
            Kept::Skipped | Kept::Blank => String::new(),
            Kept::Long => {
                return Err(CsvError::LineTooLong {
                    line: self.number,
                    bytes: length,
                }
                .into())
            }
        };
        Ok(Some((self.number, Cow::Owned(text))))
    }
}

/// Adds `piece` of the current line to what is kept of it.
fn keep(kept: Kept, bytes: &mut Vec<u8>, piece: &[u8]) -> Kept {
    match kept {
        Kept::Bytes => {
            bytes.extend_from_slice(piece);
            if bytes.len() <= MAX_LINE_BYTES {
                return Kept::Bytes;
            }
            let text = String::from_utf8_lossy(bytes);
            let t = text.trim_start();
            let next = match t.chars().next() {
                None => Kept::Blank,
                Some('#') => Kept::Skipped,
                Some(_) => Kept::Long,
            };
            *bytes = Vec::new();
            next
        }
        Kept::Blank if piece.iter().all(u8::is_ascii_whitespace) => Kept::Blank,
        Kept::Blank => Kept::Long,
        other => other,
    }
}

impl Iterator for Lines {
    type Item = Result<NumberedLine<'static>, ScanFileError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        let line = self.line();
        if line.is_err() {
            self.done = true;
        }
        line.transpose()
    }
}

/// The bytes of a text file, under the bounds of [`read_scan_file`]
/// (size, no NUL byte, not UTF-16), for a reader of any text format.
pub fn read_scan_bytes(path: &Path) -> Result<Vec<u8>, ScanFileError> {
    read_scan_bytes_of(std::fs::File::open(path).map_err(ScanFileError::Io)?)
}

/// [`read_scan_bytes`] of a file already open.
pub fn read_scan_bytes_of(file: std::fs::File) -> Result<Vec<u8>, ScanFileError> {
    let meta = file.metadata().map_err(ScanFileError::Io)?;
    if meta.is_file() && meta.len() > MAX_INPUT_BYTES {
        return Err(ScanFileError::TooLarge { bytes: meta.len() });
    }
    let hint = if meta.is_file() {
        meta.len() + 1
    } else {
        1 << 16
    };
    let mut bytes = Vec::with_capacity(hint as usize);
    let mut reader = file.take(MAX_INPUT_BYTES + 1);
    let mut chunk = vec![0u8; 1 << 16];
    loop {
        let n = match reader.read(&mut chunk) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(ScanFileError::Io(e)),
        };
        let start = bytes.len() as u64;
        bytes.extend_from_slice(&chunk[..n]);
        if bytes.starts_with(&[0xFF, 0xFE]) || bytes.starts_with(&[0xFE, 0xFF]) {
            return Err(ScanFileError::Utf16);
        }
        if let Some(k) = chunk[..n].iter().position(|&b| b == 0) {
            return Err(ScanFileError::Binary {
                offset: start + k as u64,
            });
        }
        if bytes.len() as u64 > MAX_INPUT_BYTES {
            return Err(ScanFileError::Endless);
        }
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> std::path::PathBuf {
        let d =
            std::env::temp_dir().join(format!("freeformd-stream-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// The streamed reading of `bytes` is the whole-file one, digest too.
    fn same_as_whole(bytes: &[u8]) -> Result<Scan, String> {
        static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        let d = dir(&format!("same-{n}"));
        let path = d.join("s.csv");
        std::fs::write(&path, bytes).unwrap();
        let whole = read_scan_file(&path);
        let stream = read_scan_stream(&path, &CsvOptions::default());
        std::fs::remove_dir_all(&d).unwrap();
        match (whole, stream) {
            (Ok((a, raw)), Ok((b, digest))) => {
                assert_eq!(a, b);
                assert_eq!(digest, FileDigest::of(&raw));
                Ok(b)
            }
            (Err(a), Err(b)) => {
                assert_eq!(a.to_string(), b.to_string());
                Err(b.to_string())
            }
            (a, b) => panic!("whole {:?}, stream {:?}", a.map(|r| r.0), b.map(|r| r.0)),
        }
    }

    #[test]
    fn a_streamed_csv_is_the_whole_files_scan_with_every_line_end_at_every_chunk_edge() {
        let rows = "0,0,1,2,3|0,1,1,3,3|1,0,2,2,3|1,1,2,3,3";
        for end in ["\n", "\r\n", "\r"] {
            let body = format!("# µm\n\ni,j,x,y,z{end}{}{end}", rows.replace('|', end));
            for pad in 0..6 {
                // The comment pushes the line ends across the chunk edge.
                let text = format!("\u{feff}#{}\n{body}", "c".repeat(CHUNK - 7 + pad));
                assert_eq!(same_as_whole(text.as_bytes()).unwrap().measured(), 4);
            }
        }
    }

    /// Past [`THREADED_FROM_BYTES`] the lines are read on a second thread:
    /// the same scan and digest, and the same first error, whether it is
    /// a bad row, a line the reader refuses or a binary byte late in the
    /// file.
    #[test]
    fn a_large_csv_read_beside_its_parsing_is_the_whole_files_scan_and_error() {
        let (nu, nv) = (300, 400);
        let mut text = String::from("i,j,x,y,z\n");
        for i in 0..nu {
            for j in 0..nv {
                let z = 0.001 * ((i * 7 + j * 13) % 29) as f64 + 0.123_456_789;
                text.push_str(&format!(
                    "{i},{j},{:.9},{:.9},{z:.12}\n",
                    i as f64 * 0.5,
                    j as f64 * 0.5
                ));
            }
        }
        assert!(
            text.len() as u64 > THREADED_FROM_BYTES,
            "{} bytes",
            text.len()
        );
        assert_eq!(same_as_whole(text.as_bytes()).unwrap().measured(), nu * nv);
        let line_of = |k: usize| text.match_indices('\n').nth(k).unwrap().0 + 1;
        let mut bad = text.clone();
        bad.insert_str(line_of(100_000), "3,4,x,5,6\n");
        let e = same_as_whole(bad.as_bytes()).unwrap_err();
        assert!(e.contains("line 100002"), "{e}");
        let mut long = text.clone();
        long.insert_str(
            line_of(90_000),
            &format!("1,2,{},3\n", "9".repeat(2 * MAX_LINE_BYTES)),
        );
        let e = same_as_whole(long.as_bytes()).unwrap_err();
        assert!(e.starts_with("line 90002 is "), "{e}");
        let mut binary = text.into_bytes();
        let at = binary.len() - 1000;
        binary[at] = 0;
        let e = same_as_whole(&binary).unwrap_err();
        assert!(e.contains(&at.to_string()), "{e}");
    }

    #[test]
    fn long_comments_are_skipped_unkept_and_long_data_refused_with_its_line() {
        let comment = format!("  # {}\n", "x".repeat(5 * MAX_LINE_BYTES));
        let blank = format!("{}\n", " ".repeat(3 * MAX_LINE_BYTES));
        let text = format!("{comment}{blank}i,j,x,y,z\n{comment}0,0,1,2,3\n0,1,1,3,3\n");
        assert_eq!(same_as_whole(text.as_bytes()).unwrap().measured(), 2);
        let long = format!("i,j,x,y,z\n0,0,1,2,3{}\n", "0".repeat(2 * MAX_LINE_BYTES));
        let e = same_as_whole(long.as_bytes()).unwrap_err();
        assert!(e.starts_with("line 2 is "), "{e}");
        let hidden = format!("{}0,0,1,2,3\n", " ".repeat(2 * MAX_LINE_BYTES));
        let e = same_as_whole(format!("i,j,x,y,z\n{hidden}").as_bytes()).unwrap_err();
        assert!(e.starts_with("line 2 is "), "{e}");
    }

    #[test]
    fn binary_utf16_empty_and_non_utf8_files_read_as_the_whole_file_reads_them() {
        for bytes in [
            &b"i,j,x,y,z\n\0"[..],
            b"\xff\xfei\0,\0",
            b"",
            b"# only a comment",
            b"# \xb0C\ni,j,x,y,z\n0,0,1,2,3\n0,1,1,3,3",
            b"i,j,x,y,z\n0,0,1,2,\xb03\n",
        ] {
            let _ = same_as_whole(bytes);
        }
    }
}
