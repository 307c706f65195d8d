//! The pseudo-terminal pair a simulated device writes to: the device holds
//! the master, the host opens the slave by its path (or by a stable
//! symlink to it). Shared by the built-in device and `cmm-sim`'s serial
//! and Modbus RTU devices.

use serialport::{SerialPort, TTYPort};
use std::io;
use std::path::{Path, PathBuf};

/// A pty pair, close-on-exec, with `link` (if given) pointing at the slave.
pub fn open_pair(link: Option<&Path>) -> io::Result<(TTYPort, TTYPort)> {
    let (master, slave) = TTYPort::pair().map_err(io::Error::other)?;
    set_cloexec(&master)?;
    set_cloexec(&slave)?;
    if let (Some(link), Some(name)) = (link, slave.name()) {
        let tmp = link.with_extension("tmp-link");
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(&name, &tmp)?;
        std::fs::rename(&tmp, link)?;
    }
    Ok((master, slave))
}

/// `TTYPort::pair` opens both ends without `O_CLOEXEC`: a child process
/// (a daemon under test, spawned by the process hosting the simulator) would
/// inherit the master and keep the pty alive after a simulated hang-up.
fn set_cloexec(port: &TTYPort) -> io::Result<()> {
    crate::util::unix::add_fd_flag(port, crate::util::unix::FdFlag::CloseOnExec)
}

/// The path the host opens: the link if there is one, else the slave's
/// own name.
pub fn port_path(slave: &TTYPort, link: Option<&Path>) -> PathBuf {
    match link {
        Some(l) => l.to_path_buf(),
        None => PathBuf::from(slave.name().unwrap_or_default()),
    }
}
