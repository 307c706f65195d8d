//! The sync/ack watermark: points are journaled in batches (`[state]
//! sync_points`, `sync_ms`); after each fsync the durable token advances,
//! and a source acknowledges only tokens at or below it.

use super::Accumulator;
use std::time::Instant;

impl Accumulator {
    pub(super) fn sync(&mut self) -> std::io::Result<()> {
        let token = self.last_token;
        if let Some(g) = self.grid.as_mut() {
            g.journal.mark(token, &g.counters, g.rejected);
        }
        let t0 = std::time::Instant::now();
        self.durably("sync the journal", |acc| match acc.grid.as_mut() {
            Some(g) => g.journal.sync(),
            None => Ok(()),
        })?;
        let m = &self.shared.metrics;
        crate::runtime::Metrics::observe(&m.journal_sync, t0.elapsed().as_secs_f64());
        self.unsynced = 0;
        self.first_unsynced = None;
        self.durable.advance(token);
        Ok(())
    }

    pub(super) fn stored(&mut self) -> std::io::Result<()> {
        self.unsynced += 1;
        if self.first_unsynced.is_none() {
            self.first_unsynced = Some(Instant::now());
        }
        if self.unsynced >= self.shared.config().state.sync_points {
            self.sync()?;
        }
        Ok(())
    }

    pub(super) fn note_token(&mut self, token: u64) {
        self.last_token = self.last_token.max(token);
        // Nothing pending on disk: the token is durable as it stands.
        if self.unsynced == 0 {
            self.durable.advance(self.last_token);
        }
    }
}
