//! Durable file I/O: the one place that writes a file atomically, syncs a
//! directory and lists a directory's visible entries.
//!
//! Atomic means temporary file, fsync, rename, fsync of the directory: a
//! reader never sees half a file, and a crash leaves either the old or the
//! new one.

use std::io::Write as _;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` atomically and durably.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_as(path, |f| f.write_all(bytes), None)
}

/// Writes what `fill` writes to `path` atomically and durably: for a file
/// made piece by piece that should not be held whole in memory.
pub(crate) fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>,
) -> std::io::Result<()> {
    write_atomic_as(path, fill, None)
}

/// Writes `bytes` to `path` atomically and durably with the permission
/// bits `mode` exactly (not masked by the umask), from the moment the
/// temporary file exists: a file that must never be readable by everyone
/// is not, not even for a moment.
pub(crate) fn write_atomic_mode(path: &Path, bytes: &[u8], mode: u32) -> std::io::Result<()> {
    write_atomic_as(path, |f| f.write_all(bytes), Some(mode))
}

fn write_atomic_as(
    path: &Path,
    fill: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>,
    mode: Option<u32>,
) -> std::io::Result<()> {
    use std::os::unix::fs::{OpenOptionsExt as _, PermissionsExt as _};
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let written = (|| {
        let mut options = std::fs::OpenOptions::new();
        options.write(true).create(true).truncate(true);
        if let Some(mode) = mode {
            options.mode(mode);
        }
        let mut f = options.open(&tmp)?;
        if let Some(mode) = mode {
            // The mode given at creation passes through the umask; this
            // one does not.
            f.set_permissions(std::fs::Permissions::from_mode(mode))?;
        }
        fill(&mut f)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written?;
    sync_dir(dir)
}

/// Pretty JSON and a newline, written atomically and durably.
pub(crate) fn write_json_atomic(path: &Path, v: &impl serde::Serialize) -> std::io::Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(std::io::Error::other)?;
    write_atomic(path, (text + "\n").as_bytes())
}

/// Makes the directory's entries (creations, renames, removals) durable.
pub(crate) fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

/// The entries of `dir` whose names do not start with `.` (temporaries and
/// set-aside files are dot files), sorted by name. A missing directory has
/// none.
pub fn visible_entries(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    let mut v: Vec<PathBuf> = rd
        .filter_map(|e| e.ok())
        .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
        .map(|e| e.path())
        .collect();
    v.sort();
    Ok(v)
}

/// Writes a snapshot (a file rewritten often, whose loss costs nothing but
/// a moment of staleness) atomically, without the fsyncs.
pub(crate) fn write_snapshot(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    let tmp = dir.join(format!(".{name}.tmp"));
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}

/// Moves `path` aside as `<base>.<ext>`, or `<base>.2.<ext>`, `.3.` ... the
/// first name not taken, and returns it: a second damaged copy never
/// replaces the first (the one an operator may still want to look at).
/// The rename itself refuses an existing target (`RENAME_NOREPLACE`), so
/// two processes cannot pick the same name; where the file system does
/// not support that, the name is checked first.
pub(crate) fn move_aside(path: &Path, base: &Path, ext: &str) -> std::io::Result<PathBuf> {
    use rustix::fs::{renameat_with, RenameFlags, CWD};
    let name = base
        .file_name()
        .map(|n| n.to_string_lossy())
        .unwrap_or_default();
    for n in 1u32.. {
        let target = match n {
            1 => base.with_file_name(format!("{name}.{ext}")),
            n => base.with_file_name(format!("{name}.{n}.{ext}")),
        };
        match renameat_with(CWD, path, CWD, &target, RenameFlags::NOREPLACE) {
            Ok(()) => return Ok(target),
            Err(rustix::io::Errno::EXIST) => continue,
            Err(rustix::io::Errno::INVAL | rustix::io::Errno::NOSYS) if !target.exists() => {
                std::fs::rename(path, &target)?;
                return Ok(target);
            }
            Err(rustix::io::Errno::INVAL | rustix::io::Errno::NOSYS) => continue,
            Err(e) => return Err(e.into()),
        }
    }
    Err(std::io::Error::other("no free name to move the file aside"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_file_moved_aside_keeps_the_first() {
        let dir = std::env::temp_dir().join(format!("freeformd-aside-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let db = dir.join("history.sqlite");
        let mut aside = Vec::new();
        for text in ["first", "second", "third"] {
            std::fs::write(&db, text).unwrap();
            aside.push(move_aside(&db, &db, "corrupt").unwrap());
        }
        let names: Vec<_> = aside
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            [
                "history.sqlite.corrupt",
                "history.sqlite.2.corrupt",
                "history.sqlite.3.corrupt"
            ]
        );
        for (p, text) in aside.iter().zip(["first", "second", "third"]) {
            assert_eq!(std::fs::read_to_string(p).unwrap(), text);
            assert_eq!(p.extension().unwrap(), "corrupt");
        }
        assert!(!db.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_atomic_write_leaves_only_the_file_and_listing_hides_dot_files() {
        let dir = std::env::temp_dir().join(format!("freeformd-fs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        write_atomic_with(&dir.join("b.txt"), |f| {
            f.write_all(b"he")?;
            f.write_all(b"llo")
        })
        .unwrap();
        write_json_atomic(&dir.join("a.json"), &[1, 2]).unwrap();
        std::fs::write(dir.join(".hidden"), "x").unwrap();
        assert_eq!(std::fs::read_to_string(dir.join("b.txt")).unwrap(), "hello");
        assert_eq!(
            std::fs::read_to_string(dir.join("a.json")).unwrap(),
            "[\n  1,\n  2\n]\n"
        );
        let names: Vec<_> = visible_entries(&dir)
            .unwrap()
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["a.json", "b.txt"]);
        assert!(visible_entries(&dir.join("missing")).unwrap().is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
