//! The rig's two clocks: wall-clock real time and a stepped virtual clock.
//!
//! This module owns the mapping from the outside world's time to controller time
//! ([`zfocus_firmware::Instant`]). It must not drive the controller or the plant:
//! the rig loop asks it what time it is and advances the simulation to that time.

use std::time::Instant as WallInstant;

use zfocus_firmware::{Duration, Instant};

/// How controller time moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ClockMode {
    /// Controller time follows the wall clock (for `serve`, demos and the CLI's `--sim`).
    #[default]
    RealTime,
    /// Controller time moves only in [`crate::SimRig::advance`]: deterministic and
    /// faster than real time, for tests.
    Stepped,
}

/// The rig thread's clock: what controller time it should have simulated up to.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Clock {
    /// `base` (time already simulated, e.g. by boot) plus wall time since `start`.
    RealTime {
        /// Wall-clock instant at which controller time was `base`.
        start: WallInstant,
        /// Controller time at `start`.
        base: Instant,
    },
    /// Controller time set only by [`Clock::advance`].
    Stepped {
        /// Present controller time.
        now: Instant,
    },
}

impl Clock {
    /// A clock of `mode` that reads `base` now.
    pub(crate) fn new(mode: ClockMode, base: Instant) -> Self {
        match mode {
            ClockMode::RealTime => Clock::RealTime {
                start: WallInstant::now(),
                base,
            },
            ClockMode::Stepped => Clock::Stepped { now: base },
        }
    }

    /// Present controller time.
    pub(crate) fn now(&self) -> Instant {
        match *self {
            Clock::RealTime { start, base } => {
                let elapsed_us = u64::try_from(start.elapsed().as_micros()).unwrap_or(u64::MAX);
                base + Duration::from_micros(elapsed_us)
            }
            Clock::Stepped { now } => now,
        }
    }

    /// Moves a stepped clock forward by `by` and returns the new time; a real-time
    /// clock is not moved (wall time does that) and returns its present reading.
    pub(crate) fn advance(&mut self, by: Duration) -> Instant {
        match self {
            Clock::RealTime { .. } => self.now(),
            Clock::Stepped { now } => {
                *now = *now + by;
                *now
            }
        }
    }

    /// Whether this is the stepped clock.
    pub(crate) fn is_stepped(&self) -> bool {
        matches!(self, Clock::Stepped { .. })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stepped_clock_moves_only_when_advanced() {
        let mut c = Clock::new(ClockMode::Stepped, Instant::from_micros(500));
        assert_eq!(c.now(), Instant::from_micros(500));
        std::thread::sleep(std::time::Duration::from_millis(2));
        assert_eq!(c.now(), Instant::from_micros(500));
        assert_eq!(
            c.advance(Duration::from_micros(1_250)),
            Instant::from_micros(1_750)
        );
        assert_eq!(c.now(), Instant::from_micros(1_750));
        assert!(c.is_stepped());
    }

    #[test]
    fn real_time_clock_starts_at_its_base_and_follows_the_wall() {
        let mut c = Clock::new(ClockMode::RealTime, Instant::from_micros(7_000_000));
        let t0 = c.now();
        assert!(t0 >= Instant::from_micros(7_000_000));
        std::thread::sleep(std::time::Duration::from_millis(5));
        let t1 = c.now();
        assert!((t1 - t0).as_micros() >= 5_000, "{t0} -> {t1}");
        // Advancing a real-time clock does not jump it.
        let t2 = c.advance(Duration::from_millis(1_000));
        assert!((t2 - t1).as_micros() < 1_000_000);
        assert!(!c.is_stepped());
    }
}
