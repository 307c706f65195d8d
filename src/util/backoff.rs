//! Exponential backoff with jitter, for every reconnect loop.

use std::time::Duration;

/// Exponential backoff with jitter (±20 %).
pub(crate) struct Backoff {
    min: Duration,
    max: Duration,
    cur: Duration,
    seed: u64,
}

impl Backoff {
    pub fn new(min: Duration, max: Duration) -> Backoff {
        Backoff {
            min,
            max,
            cur: min,
            seed: super::time::now_ms() | 1,
        }
    }

    pub(crate) fn next_delay(&mut self) -> Duration {
        self.seed ^= self.seed << 13;
        self.seed ^= self.seed >> 7;
        self.seed ^= self.seed << 17;
        let jitter = 0.8 + 0.4 * ((self.seed >> 11) as f64 / (1u64 << 53) as f64);
        let d = self.cur.mul_f64(jitter);
        self.cur = (self.cur * 2).min(self.max);
        d
    }

    pub fn reset(&mut self) {
        self.cur = self.min;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delays_double_up_to_the_maximum_within_the_jitter() {
        let mut b = Backoff::new(Duration::from_millis(500), Duration::from_secs(30));
        let mut nominal = 0.5f64;
        for _ in 0..12 {
            let d = b.next_delay().as_secs_f64();
            assert!(
                d >= 0.8 * nominal - 1e-9 && d <= 1.2 * nominal + 1e-9,
                "{d} vs {nominal}"
            );
            nominal = (nominal * 2.0).min(30.0);
        }
        b.reset();
        assert!(b.next_delay() <= Duration::from_millis(600));
    }
}
