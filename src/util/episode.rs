//! One log line per episode of a repeated fault, not one per event.
//!
//! A connection flood, an emergency-stop storm or an accept that fails for
//! want of descriptors can happen thousands of times a second; a line each
//! would fill the journal and hide everything else. An [`Episode`] says
//! when a run of events begins (log it) and, once none has come for its
//! quiet time, that it ended and how many there were (log that, with the
//! count).

use std::time::{Duration, Instant};

/// A run of one kind of event; it ends after `quiet` without one.
#[derive(Debug)]
pub(crate) struct Episode {
    quiet: Duration,
    last: Option<Instant>,
    count: u64,
}

impl Episode {
    pub fn new(quiet: Duration) -> Episode {
        Episode {
            quiet,
            last: None,
            count: 0,
        }
    }

    /// The event happened; true if it begins an episode (the caller logs).
    pub(crate) fn begins(&mut self) -> bool {
        self.count += 1;
        self.last.replace(Instant::now()).is_none()
    }

    /// The count of an episode that is over (quiet for its time), once;
    /// the caller logs it. None while it goes on or when there was none.
    pub fn ends(&mut self) -> Option<u64> {
        let over = self.last.is_some_and(|t| t.elapsed() >= self.quiet);
        if over {
            self.last = None;
        }
        over.then(|| std::mem::take(&mut self.count))
    }

    /// Ends the episode going on now (the condition is known to be over),
    /// returning its count; None when there was none.
    pub fn end(&mut self) -> Option<u64> {
        self.last.take().map(|_| std::mem::take(&mut self.count))
    }

    #[cfg(test)]
    /// The events of the episode going on (0 when none is).
    pub fn count(&self) -> u64 {
        self.count
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_of_events_is_one_beginning_and_one_end_with_its_count() {
        let mut e = Episode::new(Duration::from_millis(30));
        assert_eq!(e.ends(), None);
        assert!(e.begins());
        for _ in 0..999 {
            assert!(!e.begins());
        }
        assert_eq!(e.ends(), None, "still going on");
        assert_eq!(e.count(), 1000);
        std::thread::sleep(Duration::from_millis(40));
        assert_eq!(e.ends(), Some(1000));
        assert_eq!(e.ends(), None);
        assert!(e.begins(), "a new episode");
        assert!(!e.begins());
        assert_eq!(e.end(), Some(2), "ended at once");
        assert_eq!(e.end(), None);
    }
}
