//! Integer-microsecond time: [`Instant`] since boot and [`Duration`].
//!
//! The controller never reads a clock: every entry point takes `now: Instant`.
//! Arithmetic saturates, so a wrong or hostile timestamp cannot panic.

use core::ops::{Add, Sub};

/// A point in controller time, microseconds since boot.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Instant(u64);

impl Instant {
    /// The instant `us` microseconds after boot.
    pub const fn from_micros(us: u64) -> Self {
        Instant(us)
    }

    /// Microseconds since boot.
    pub const fn as_micros(self) -> u64 {
        self.0
    }
}

/// A span of time, microseconds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Duration(u64);

impl Duration {
    /// A duration of `us` microseconds.
    pub const fn from_micros(us: u64) -> Self {
        Duration(us)
    }

    /// A duration of `ms` milliseconds (saturating).
    pub const fn from_millis(ms: u64) -> Self {
        Duration(ms.saturating_mul(1_000))
    }

    /// Length in microseconds.
    pub const fn as_micros(self) -> u64 {
        self.0
    }
}

impl Add<Duration> for Instant {
    type Output = Instant;

    /// Saturates at the end of time instead of wrapping.
    fn add(self, rhs: Duration) -> Instant {
        Instant(self.0.saturating_add(rhs.0))
    }
}

impl Sub<Instant> for Instant {
    type Output = Duration;

    /// Saturates at zero when `rhs` is later than `self`.
    fn sub(self, rhs: Instant) -> Duration {
        Duration(self.0.saturating_sub(rhs.0))
    }
}

impl Add for Duration {
    type Output = Duration;

    fn add(self, rhs: Duration) -> Duration {
        Duration(self.0.saturating_add(rhs.0))
    }
}

impl core::fmt::Display for Instant {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{} us", self.0)
    }
}

impl core::fmt::Display for Duration {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{} us", self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arithmetic_saturates() {
        let t = Instant::from_micros(u64::MAX - 5);
        assert_eq!((t + Duration::from_micros(10)).as_micros(), u64::MAX);
        let a = Instant::from_micros(100);
        let b = Instant::from_micros(250);
        assert_eq!((b - a).as_micros(), 150);
        assert_eq!((a - b).as_micros(), 0);
        assert_eq!(Duration::from_millis(3).as_micros(), 3_000);
        assert_eq!(Duration::from_millis(u64::MAX).as_micros(), u64::MAX);
    }

    #[test]
    fn ordering_follows_micros() {
        assert!(Instant::from_micros(1) < Instant::from_micros(2));
        assert_eq!(Instant::default().as_micros(), 0);
    }
}
