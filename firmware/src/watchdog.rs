//! The link watchdog: how long the host has been silent.
//!
//! It only measures silence; the controller decides that silence matters
//! (only while an axis moves) and what to stop. It must not touch an axis.

use crate::time::{Duration, Instant};

/// Time since the last frame from the host, against a timeout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Watchdog {
    timeout: Duration,
    last_fed: Instant,
}

impl Watchdog {
    /// A watchdog fed at `now`.
    pub(crate) fn new(timeout_us: u32, now: Instant) -> Self {
        Watchdog {
            timeout: Duration::from_micros(u64::from(timeout_us)),
            last_fed: now,
        }
    }

    /// The host spoke at `now`.
    pub(crate) fn feed(&mut self, now: Instant) {
        // A timestamp from the past must not push the deadline back.
        self.last_fed = self.last_fed.max(now);
    }

    /// Whether the host has been silent for more than the timeout at `now`.
    pub(crate) fn expired(&self, now: Instant) -> bool {
        now - self.last_fed > self.timeout
    }

    /// First instant at which [`Watchdog::expired`] is true.
    pub(crate) fn deadline(&self) -> Instant {
        self.last_fed + self.timeout + Duration::from_micros(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expires_strictly_after_the_timeout() {
        let mut w = Watchdog::new(1_000_000, Instant::from_micros(0));
        assert!(!w.expired(Instant::from_micros(1_000_000)));
        assert!(w.expired(Instant::from_micros(1_000_001)));
        assert_eq!(w.deadline(), Instant::from_micros(1_000_001));
        w.feed(Instant::from_micros(500_000));
        assert!(!w.expired(Instant::from_micros(1_500_000)));
        assert!(w.expired(Instant::from_micros(1_500_001)));
        // Feeding with an older timestamp keeps the later one.
        w.feed(Instant::from_micros(10));
        assert_eq!(w.deadline(), Instant::from_micros(1_500_001));
    }
}
