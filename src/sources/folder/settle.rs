//! When a file in the watched folder is finished: a pure state machine fed
//! by what inotify heard, what a look at the file (lstat, or fstat of the
//! opened descriptor) saw, and the time. The I/O shell is `mod.rs`; here
//! are only the rules, so that they can be tested case by case and by
//! property without a file system.
//!
//! The rules (issue 25, class 6):
//! - on a local file system a file is finished when its writer closed it
//!   (`IN_CLOSE_WRITE`) and it then stayed still for `settle_ms`, or at
//!   once when it was renamed in; a writer that pauses longer than
//!   `settle_ms` holding the file open is waited for;
//! - where no such event can come (NFS, SMB: the file is only found by a
//!   listing) it is finished when its size and mtime have been still for
//!   `settle_ms`;
//! - an empty file is never finished;
//! - a file heard written whose close never comes (a close lost with an
//!   overflowing event queue, a name made by `link(2)`) is taken after
//!   [`WRITER_SILENT_MS`] of stillness, with a warning;
//! - a symbolic link, or a file with other names (hard links), is never
//!   read: it is set aside unread; anything else that is not a regular
//!   file (a directory, a FIFO, another file system mounted on the name)
//!   is left alone.

use std::time::SystemTime;

/// How long a file heard written, and never heard closed, must stay still
/// before it is taken all the same (the close was lost: an event queue
/// overflow, a name made with `link(2)`). Long, because a measuring
/// program may hold its result open between two features for minutes.
pub const WRITER_SILENT_MS: u64 = 10 * 60 * 1000;

/// What the kernel or a listing said of a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Heard {
    /// Created or written to (`IN_CREATE`, `IN_MODIFY`): a writer has it.
    Written,
    /// Closed after writing (`IN_CLOSE_WRITE`).
    Closed,
    /// Renamed into the folder (`IN_MOVED_TO`): written whole elsewhere.
    RenamedIn,
    /// Found by a listing with nothing heard of it: present at start, or
    /// on a file system whose writers send no events (NFS, SMB).
    Listed,
    /// The event queue overflowed: what was heard may be incomplete, so
    /// stillness decides from now on.
    Lost,
}

/// What a name in the folder is, by `lstat` or `fstat`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// A regular file with one name, on the folder's file system.
    Regular,
    /// A symbolic link: never followed.
    Link,
    /// A regular file with other names (a hard link to a file elsewhere).
    ManyNames,
    /// A directory, a FIFO, a device, a socket, or another file system
    /// mounted on the name.
    Other,
}

/// One look at a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Look {
    pub kind: Kind,
    /// The inode: a name renamed over is another file.
    pub ino: u64,
    pub bytes: u64,
    pub mtime: Option<SystemTime>,
}

/// What the source does with a candidate now.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Next {
    /// Not finished yet.
    Wait,
    /// Finished: read it.
    Take,
    /// Finished, though its close was never heard (see [`WRITER_SILENT_MS`]).
    TakeUnclosed,
    /// Never read: moved to `rejected` unread, with the kind as reason.
    SetAside(Kind),
    /// Not a file: left where it is, unread.
    Ignore,
    /// The name is gone.
    Forget,
}

/// A file seen in the folder, not yet taken.
#[derive(Clone, Debug, PartialEq)]
pub struct Candidate {
    /// Heard written and not heard closed since.
    writing: bool,
    /// Renamed in, and unchanged since.
    renamed: bool,
    /// The last look.
    look: Option<Look>,
    /// When the last look or event that changed anything came (ms).
    since_ms: u64,
}

impl Candidate {
    pub fn new(heard: Heard, now_ms: u64) -> Candidate {
        let mut c = Candidate {
            writing: false,
            renamed: false,
            look: None,
            since_ms: now_ms,
        };
        c.heard(heard, now_ms);
        c
    }

    /// An event about the file.
    pub fn heard(&mut self, heard: Heard, now_ms: u64) {
        match heard {
            Heard::Written => {
                self.writing = true;
                self.renamed = false;
                self.since_ms = now_ms;
            }
            Heard::Closed => {
                self.writing = false;
                self.since_ms = now_ms;
            }
            Heard::RenamedIn => {
                self.writing = false;
                self.renamed = true;
                self.look = None;
                self.since_ms = now_ms;
            }
            Heard::Listed => {}
            Heard::Lost => self.writing = false,
        }
    }

    /// A look at the file (`None`: it is gone); what to do now.
    pub fn looked(&mut self, look: Option<Look>, now_ms: u64, settle_ms: u64) -> Next {
        let Some(look) = look else {
            return Next::Forget;
        };
        if self.look != Some(look) {
            if self.look.is_some() {
                // Changed after the first look: being written after all.
                self.renamed = false;
            }
            self.look = Some(look);
            self.since_ms = now_ms;
        }
        match look.kind {
            Kind::Regular => {}
            Kind::Link | Kind::ManyNames => return Next::SetAside(look.kind),
            Kind::Other => return Next::Ignore,
        }
        let still = now_ms.saturating_sub(self.since_ms);
        if look.bytes == 0 {
            Next::Wait
        } else if self.writing {
            if still >= WRITER_SILENT_MS.max(settle_ms) {
                Next::TakeUnclosed
            } else {
                Next::Wait
            }
        } else if self.renamed || still >= settle_ms {
            Next::Take
        } else {
            Next::Wait
        }
    }

    /// Taking it failed for a reason that may pass (a full disk): tried
    /// again once it has been still for `settle_ms` more.
    pub fn retry(&mut self, now_ms: u64) {
        self.renamed = false;
        self.since_ms = now_ms;
    }

    /// It changed while it was read (or after its claim): the next
    /// version is read once it is finished in its turn.
    pub fn changed(&mut self, now_ms: u64) {
        self.renamed = false;
        self.look = None;
        self.since_ms = now_ms;
    }
}

/// Whether two looks at a file, before and after its bytes were read, say
/// it is the same version (same size and mtime).
pub fn same_version(before: &Look, after: &Look) -> bool {
    before == after
}

#[cfg(test)]
mod tests;
