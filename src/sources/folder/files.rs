//! The folder's file-system shell: looks at names without following
//! links, opens candidates with `O_NOFOLLOW` and checks the opened
//! descriptor, and writes what is set aside with the results' mode.
//!
//! Nothing here follows a symbolic link: a link in the folder (to a token
//! file, to a CSV elsewhere) is seen as a link, fails to open, and is
//! never read; a name whose file is elsewhere (a hard link, another file
//! system mounted on it) is not read either.

use super::settle::{Kind, Look};
use std::fs::{File, Metadata};
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::Path;

/// The mode of what the folder sets aside (rejected files and their
/// reasons): readable by the owner's group, as the results are meant to
/// be, and not by everyone.
pub const SET_ASIDE_MODE: u32 = 0o640;

/// The folder's device: a file on another file system (mounted on a name
/// in the folder) is not one of the folder's files.
pub fn device_of(dir: &Path) -> Option<u64> {
    std::fs::metadata(dir).ok().map(|m| m.dev())
}

fn kind_of(m: &Metadata, folder_dev: Option<u64>) -> Kind {
    let t = m.file_type();
    if t.is_symlink() {
        Kind::Link
    } else if !t.is_file() || folder_dev.is_some_and(|d| d != m.dev()) {
        Kind::Other
    } else if m.nlink() > 1 {
        Kind::ManyNames
    } else {
        Kind::Regular
    }
}

fn look_of(m: &Metadata, folder_dev: Option<u64>) -> Look {
    Look {
        kind: kind_of(m, folder_dev),
        ino: m.ino(),
        bytes: m.len(),
        mtime: m.modified().ok(),
    }
}

/// A look at the name `path` (`lstat`: a link is seen as a link); `None`
/// when the name is gone.
pub fn look_at(path: &Path, folder_dev: Option<u64>) -> Option<Look> {
    std::fs::symlink_metadata(path)
        .ok()
        .map(|m| look_of(&m, folder_dev))
}

/// A candidate opened to be read, and the look of the opened descriptor.
pub struct Opened {
    pub file: File,
    pub look: Look,
}

/// Opens `path` for reading without following a link (`O_NOFOLLOW`: a
/// link put in its place since it was looked at fails here), without
/// blocking on a FIFO (`O_NONBLOCK`), and checks what was opened
/// (`fstat`): a regular file with one name on the folder's file system.
/// `Ok(Err(kind))` names what it was instead.
pub fn open_candidate(
    path: &Path,
    folder_dev: Option<u64>,
) -> std::io::Result<Result<Opened, Kind>> {
    use rustix::fs::{open, Mode, OFlags};
    let flags = OFlags::RDONLY | OFlags::NOFOLLOW | OFlags::NONBLOCK | OFlags::CLOEXEC;
    let fd = match open(path, flags, Mode::empty()) {
        Ok(fd) => fd,
        Err(rustix::io::Errno::LOOP) => return Ok(Err(Kind::Link)),
        Err(e) => return Err(e.into()),
    };
    let file = File::from(fd);
    let look = look_of(&file.metadata()?, folder_dev);
    if look.kind != Kind::Regular {
        return Ok(Err(look.kind));
    }
    Ok(Ok(Opened { file, look }))
}

/// The look of an opened candidate now (after its bytes were read).
pub fn look_again(opened: &Opened, folder_dev: Option<u64>) -> std::io::Result<Look> {
    Ok(look_of(&opened.file.metadata()?, folder_dev))
}

/// Writes `bytes` to `path` atomically and durably, created with
/// [`SET_ASIDE_MODE`] (never readable by everyone, not even for a moment).
pub fn write_set_aside(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    crate::util::fs::write_atomic_mode(path, bytes, SET_ASIDE_MODE)
}

/// Gives the regular file `path` (just set aside) [`SET_ASIDE_MODE`],
/// through a descriptor opened without following a link.
pub fn restrict(path: &Path) -> std::io::Result<()> {
    if let Ok(opened) = open_candidate(path, None)? {
        opened
            .file
            .set_permissions(std::fs::Permissions::from_mode(SET_ASIDE_MODE))?;
    }
    Ok(())
}

/// Whether `e` says the disk (or the quota) is full: a condition that
/// passes, so what it stopped is tried again.
pub fn is_full(e: &std::io::Error) -> bool {
    use rustix::io::Errno;
    matches!(
        Errno::from_io_error(e),
        Some(Errno::NOSPC) | Some(Errno::DQUOT)
    )
}
