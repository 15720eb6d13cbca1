//! The time a stage driver waits in: [`Clock`], with the wall clock ([`WallClock`]) for
//! hardware and the simulated rig's stepped clock for tests (`zfocus::sim`).
//!
//! This module owns "how long has it been" and "let this much time pass" for every wait
//! of [`crate::SerialStage`] (settling, coming to rest after a stop), so that there is one
//! stage driver over the link whichever clock the controller runs on: on a stepped rig
//! nothing moves unless the host lets simulated time pass, and a wall-clock sleep there
//! would wait for ever for a move to end. It uses nothing else of the crate.

use std::time::{Duration, Instant};

/// How often a wall-clock wait polls the controller's status by default. Each
/// `GetStatus` also feeds the controller's watchdog, which stops moving axes when the
/// host falls silent.
pub const DEFAULT_POLL_PERIOD: Duration = Duration::from_millis(10);

/// A clock failed to let time pass (the simulated rig behind it has stopped).
#[derive(Debug, thiserror::Error)]
#[error("{clock}: {why}")]
pub struct ClockError {
    /// Which clock, e.g. "the simulated rig's clock".
    pub clock: &'static str,
    /// What went wrong.
    pub why: String,
}

/// Time as a stage driver sees it.
pub trait Clock: Send + std::fmt::Debug {
    /// Time since this clock's origin.
    fn elapsed(&self) -> Duration;
    /// Lets `d` pass: sleeps (wall clock) or runs the simulation for `d` (stepped clock).
    fn sleep(&mut self, d: Duration) -> Result<(), ClockError>;
    /// Extra time to let pass once the controller says a move has ended, for the plant
    /// to settle after its profile (none on hardware, whose controller reports the
    /// settled position; the simulated piezo lags its drive by a 1 ms time constant).
    fn settle_margin(&self) -> Duration {
        Duration::ZERO
    }
    /// How often a wait polls the controller's status.
    fn poll_period(&self) -> Duration;
}

/// Wall time, for a controller on hardware (or a simulated rig on its real-time clock).
#[derive(Debug, Clone, Copy)]
pub struct WallClock {
    origin: Instant,
    poll: Duration,
}

impl WallClock {
    /// A wall clock that polls every `poll`.
    pub fn new(poll: Duration) -> WallClock {
        WallClock {
            origin: Instant::now(),
            poll,
        }
    }
}

impl Default for WallClock {
    /// Polls every [`DEFAULT_POLL_PERIOD`].
    fn default() -> WallClock {
        WallClock::new(DEFAULT_POLL_PERIOD)
    }
}

impl Clock for WallClock {
    fn elapsed(&self) -> Duration {
        self.origin.elapsed()
    }
    fn sleep(&mut self, d: Duration) -> Result<(), ClockError> {
        std::thread::sleep(d);
        Ok(())
    }
    fn poll_period(&self) -> Duration {
        self.poll
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_wall_clock_advances_by_at_least_what_it_slept() {
        let mut c = WallClock::new(Duration::from_millis(3));
        let before = c.elapsed();
        c.sleep(Duration::from_millis(5)).unwrap();
        assert!(c.elapsed() - before >= Duration::from_millis(5));
        assert_eq!(c.poll_period(), Duration::from_millis(3));
        assert_eq!(c.settle_margin(), Duration::ZERO);
    }
}
