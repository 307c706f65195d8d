//! The one place that changes descriptor flags (`fcntl` through rustix).

use std::io;
use std::os::fd::{AsRawFd, BorrowedFd};

/// Which flag word to change.
#[derive(Clone, Copy, Debug)]
pub(crate) enum FdFlag {
    /// `FD_CLOEXEC` (descriptor flags): not inherited by child processes.
    CloseOnExec,
    /// `O_NONBLOCK` (file status flags).
    NonBlocking,
}

/// Adds `flag` to the descriptor that `owner` holds, keeping its other
/// flags. It takes the owner, not a bare number, so the descriptor is open
/// for the whole call (serialport's `TTYPort` offers only `AsRawFd`).
pub(crate) fn add_fd_flag(owner: &impl AsRawFd, flag: FdFlag) -> io::Result<()> {
    // SAFETY: `borrow_raw` needs the descriptor to stay open while the
    // `BorrowedFd` lives. `owner` owns it and is borrowed for this whole
    // call, and `fd` does not escape the call, so it cannot be closed
    // while `fd` is in use.
    let fd = unsafe { BorrowedFd::borrow_raw(owner.as_raw_fd()) };
    match flag {
        FdFlag::CloseOnExec => {
            let flags = rustix::io::fcntl_getfd(fd)?;
            rustix::io::fcntl_setfd(fd, flags | rustix::io::FdFlags::CLOEXEC)?;
        }
        FdFlag::NonBlocking => {
            let flags = rustix::fs::fcntl_getfl(fd)?;
            rustix::fs::fcntl_setfl(fd, flags | rustix::fs::OFlags::NONBLOCK)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flag_added_is_set_and_the_others_are_kept() {
        let (r, _w) = std::io::pipe().unwrap();
        let fd = r.as_raw_fd();
        // SAFETY: `r` owns the descriptor and outlives every use below.
        let b = unsafe { BorrowedFd::borrow_raw(fd) };
        let before = rustix::fs::fcntl_getfl(b).unwrap();
        add_fd_flag(&r, FdFlag::NonBlocking).unwrap();
        let after = rustix::fs::fcntl_getfl(b).unwrap();
        assert!(after.contains(rustix::fs::OFlags::NONBLOCK));
        assert_eq!(
            after - rustix::fs::OFlags::NONBLOCK,
            before - rustix::fs::OFlags::NONBLOCK
        );
        add_fd_flag(&r, FdFlag::CloseOnExec).unwrap();
        assert!(rustix::io::fcntl_getfd(b)
            .unwrap()
            .contains(rustix::io::FdFlags::CLOEXEC));
    }
}
