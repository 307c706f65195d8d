//! Standard output of the command-line tools. `print!` panics ("failed
//! printing to stdout: Broken pipe", exit 101) when the reader has gone, as
//! `freeformd status | head -1` does after one line: Rust ignores SIGPIPE,
//! so the write fails instead of ending the process. [`out!`](crate::out)
//! and [`outln!`](crate::outln) end it quietly with exit status 0 then,
//! which is what `ls | head` does (killed by SIGPIPE, which a shell's
//! `pipefail` does not count against the reader either). Any other write
//! error is a sentence on standard error and exit status 1.

use std::io::Write;

/// Writes `args` to standard output; a closed pipe ends the process
/// quietly with 0.
pub fn write(args: std::fmt::Arguments<'_>) {
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_fmt(args) {
        gone(&e);
    }
}

/// Flushes standard output (what a [`write`] without a newline left in the
/// line buffer), with the same rule for a closed pipe.
pub fn flush() {
    if let Err(e) = std::io::stdout().lock().flush() {
        gone(&e);
    }
}

fn gone(e: &std::io::Error) -> ! {
    if e.kind() == std::io::ErrorKind::BrokenPipe {
        std::process::exit(0);
    }
    eprintln!("freeformd: cannot write to standard output: {e}");
    std::process::exit(1);
}

/// `print!` that survives a closed pipe ([`write`]).
#[macro_export]
macro_rules! out {
    ($($arg:tt)*) => { $crate::util::stdout::write(format_args!($($arg)*)) };
}

/// `println!` that survives a closed pipe ([`write`]).
#[macro_export]
macro_rules! outln {
    () => { $crate::util::stdout::write(format_args!("\n")) };
    ($($arg:tt)*) => {
        $crate::util::stdout::write(format_args!("{}\n", format_args!($($arg)*)))
    };
}
