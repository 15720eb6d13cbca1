//! Link fault injection: drop, corrupt or delay bytes at given rates, from a seeded RNG.
//!
//! A [`FaultInjector`] sits on one direction of the serial link, like smoltcp's
//! `phy::FaultInjector` on a network device: bytes go in with the time they were
//! sent and come out, possibly altered, at the time they arrive. It owns only the
//! byte stream and its RNG; it must not know frames, the controller or the pty.
//!
//! A serial line cannot reorder bytes, so a delayed byte stalls the bytes behind it:
//! release times never decrease. For a given seed and input the output (bytes and
//! release times) is always the same.

use std::collections::VecDeque;

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use zfocus_firmware::{Duration, Instant};

use crate::error::SimError;

/// Per-byte fault probabilities for one direction of the link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultRates {
    /// Probability that a byte is lost.
    pub drop: f64,
    /// Probability that a (not dropped) byte has one random bit flipped.
    pub corrupt: f64,
    /// Probability that a (not dropped) byte is held back by up to `max_delay_us`,
    /// stalling the bytes behind it.
    pub delay: f64,
    /// Longest delay of a delayed byte, us.
    pub max_delay_us: u64,
}

impl FaultRates {
    /// A perfect link.
    pub const NONE: FaultRates = FaultRates {
        drop: 0.0,
        corrupt: 0.0,
        delay: 0.0,
        max_delay_us: 0,
    };

    /// Whether no fault can ever happen.
    pub fn is_none(&self) -> bool {
        self.drop <= 0.0 && self.corrupt <= 0.0 && (self.delay <= 0.0 || self.max_delay_us == 0)
    }

    /// Checks every rate is a probability, and that delays have a length.
    /// `direction` names the direction in errors (`"to_host"`).
    pub fn validate(&self, direction: &'static str) -> Result<(), SimError> {
        for (rate, value) in [
            ("drop", self.drop),
            ("corrupt", self.corrupt),
            ("delay", self.delay),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(SimError::InvalidRate {
                    direction,
                    rate,
                    value,
                });
            }
        }
        if self.delay > 0.0 && self.max_delay_us == 0 {
            return Err(SimError::ZeroDelay {
                name: direction,
                rate: self.delay,
            });
        }
        Ok(())
    }
}

impl Default for FaultRates {
    fn default() -> Self {
        FaultRates::NONE
    }
}

/// Fault rates for both directions of the link.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LinkFaults {
    /// Host -> controller bytes.
    pub to_controller: FaultRates,
    /// Controller -> host bytes.
    pub to_host: FaultRates,
}

impl LinkFaults {
    /// A perfect link in both directions.
    pub const NONE: LinkFaults = LinkFaults {
        to_controller: FaultRates::NONE,
        to_host: FaultRates::NONE,
    };

    /// The same rates in both directions.
    pub const fn both(rates: FaultRates) -> Self {
        LinkFaults {
            to_controller: rates,
            to_host: rates,
        }
    }

    /// Checks both directions' rates.
    pub fn validate(&self) -> Result<(), SimError> {
        self.to_controller.validate("to_controller")?;
        self.to_host.validate("to_host")
    }
}

/// What a [`FaultInjector`] did, since it was created.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FaultStats {
    /// Bytes pushed in.
    pub bytes_in: u64,
    /// Bytes released (corrupted ones included).
    pub bytes_out: u64,
    /// Bytes dropped.
    pub dropped: u64,
    /// Bytes with a flipped bit.
    pub corrupted: u64,
    /// Bytes held back by a delay.
    pub delayed: u64,
}

/// One direction of the link with faults: bytes in at send time, out at arrival time.
#[derive(Debug, Clone)]
pub struct FaultInjector {
    rates: FaultRates,
    /// Skips the RNG entirely on a perfect link.
    perfect: bool,
    rng: SmallRng,
    /// Bytes in flight with their release times, non-decreasing.
    queue: VecDeque<(Instant, u8)>,
    /// Release time of the last byte queued: a later byte never overtakes it.
    last_release: Instant,
    stats: FaultStats,
}

impl FaultInjector {
    /// An injector with `rates` (assumed validated; out-of-range rates act as 0 or 1)
    /// whose faults are drawn from an RNG seeded with `seed`.
    pub fn new(rates: FaultRates, seed: u64) -> Self {
        FaultInjector {
            rates,
            perfect: rates.is_none(),
            rng: SmallRng::seed_from_u64(seed),
            queue: VecDeque::new(),
            last_release: Instant::from_micros(0),
            stats: FaultStats::default(),
        }
    }

    /// The rates in force.
    pub fn rates(&self) -> FaultRates {
        self.rates
    }

    /// Sends `bytes` at `now`: each may be dropped, corrupted or delayed.
    pub fn push(&mut self, bytes: &[u8], now: Instant) {
        self.stats.bytes_in += bytes.len() as u64;
        let floor = now.max(self.last_release);
        if self.perfect {
            self.queue.extend(bytes.iter().map(|&b| (floor, b)));
            self.last_release = floor;
            return;
        }
        for &byte in bytes {
            if self.rng.random::<f64>() < self.rates.drop {
                self.stats.dropped += 1;
                continue;
            }
            let mut out = byte;
            if self.rng.random::<f64>() < self.rates.corrupt {
                out ^= 1 << self.rng.random_range(0..8u32);
                self.stats.corrupted += 1;
            }
            let mut release = now.max(self.last_release);
            if self.rates.max_delay_us > 0 && self.rng.random::<f64>() < self.rates.delay {
                let delay_us = self.rng.random_range(1..=self.rates.max_delay_us);
                release = release.max(now + Duration::from_micros(delay_us));
                self.stats.delayed += 1;
            }
            self.last_release = release;
            self.queue.push_back((release, out));
        }
    }

    /// When the next byte in flight arrives, if any.
    pub fn next_release(&self) -> Option<Instant> {
        self.queue.front().map(|&(at, _)| at)
    }

    /// Appends to `out` every byte that has arrived by `now`; returns how many.
    pub fn release_into(&mut self, now: Instant, out: &mut Vec<u8>) -> usize {
        let mut n = 0;
        while let Some(&(at, byte)) = self.queue.front() {
            if at > now {
                break;
            }
            out.push(byte);
            self.queue.pop_front();
            n += 1;
        }
        self.stats.bytes_out += n as u64;
        n
    }

    /// Bytes still in flight.
    pub fn in_flight(&self) -> usize {
        self.queue.len()
    }

    /// Counters since creation.
    pub fn stats(&self) -> FaultStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(n: usize) -> Vec<u8> {
        (0..n).map(|i| (i * 7 + i / 256) as u8).collect()
    }

    fn run(rates: FaultRates, seed: u64, input: &[u8]) -> (Vec<u8>, FaultStats) {
        let mut inj = FaultInjector::new(rates, seed);
        let mut out = Vec::new();
        // Chunks of 64 bytes, 100 us apart, as a host would write frames.
        for (i, chunk) in input.chunks(64).enumerate() {
            let now = Instant::from_micros(i as u64 * 100);
            inj.push(chunk, now);
            inj.release_into(now, &mut out);
        }
        inj.release_into(Instant::from_micros(u64::MAX), &mut out);
        (out, inj.stats())
    }

    #[test]
    fn perfect_link_passes_everything_at_once() {
        let input = pattern(1_000);
        let mut inj = FaultInjector::new(FaultRates::NONE, 9);
        inj.push(&input, Instant::from_micros(42));
        assert_eq!(inj.next_release(), Some(Instant::from_micros(42)));
        let mut out = Vec::new();
        assert_eq!(inj.release_into(Instant::from_micros(41), &mut out), 0);
        assert_eq!(inj.release_into(Instant::from_micros(42), &mut out), 1_000);
        assert_eq!(out, input);
        assert_eq!(inj.next_release(), None);
    }

    #[test]
    fn same_seed_same_corrupted_stream_other_seed_differs() {
        let rates = FaultRates {
            drop: 0.01,
            corrupt: 0.01,
            delay: 0.01,
            max_delay_us: 500,
        };
        let input = pattern(20_000);
        let (a, sa) = run(rates, 1234, &input);
        let (b, sb) = run(rates, 1234, &input);
        let (c, _) = run(rates, 1235, &input);
        assert_eq!(a, b);
        assert_eq!(sa, sb);
        assert_ne!(a, c);
        assert_ne!(a, input);
    }

    #[test]
    fn corrupt_rate_is_one_percent_of_100k_bytes_one_bit_each() {
        let rates = FaultRates {
            corrupt: 0.01,
            ..FaultRates::NONE
        };
        let input = pattern(100_000);
        let (out, stats) = run(rates, 7, &input);
        assert_eq!(out.len(), input.len());
        let mut differing = 0u64;
        for (a, b) in input.iter().zip(&out) {
            if a != b {
                differing += 1;
                assert_eq!((a ^ b).count_ones(), 1, "exactly one bit flips");
            }
        }
        assert_eq!(differing, stats.corrupted);
        let rate = differing as f64 / input.len() as f64;
        assert!((0.008..=0.012).contains(&rate), "corrupt rate {rate}");
    }

    #[test]
    fn drop_rate_is_two_percent_and_order_is_kept() {
        let rates = FaultRates {
            drop: 0.02,
            ..FaultRates::NONE
        };
        // Distinct, increasing values so the survivors' order can be checked.
        let input: Vec<u32> = (0..100_000).collect();
        let bytes: Vec<u8> = input.iter().flat_map(|v| v.to_le_bytes()).collect();
        let (out, stats) = run(rates, 3, &bytes);
        let rate = stats.dropped as f64 / bytes.len() as f64;
        assert!((0.018..=0.022).contains(&rate), "drop rate {rate}");
        assert_eq!(out.len() as u64, bytes.len() as u64 - stats.dropped);
        // `out` is a subsequence of `bytes`.
        let mut it = bytes.iter();
        assert!(out.iter().all(|b| it.any(|x| x == b)));
    }

    #[test]
    fn delays_stall_the_stream_but_never_reorder_it() {
        let rates = FaultRates {
            delay: 0.05,
            max_delay_us: 2_000,
            ..FaultRates::NONE
        };
        let input = pattern(10_000);
        let mut inj = FaultInjector::new(rates, 11);
        inj.push(&input, Instant::from_micros(1_000));
        let mut last = Instant::from_micros(0);
        let mut out = Vec::new();
        while let Some(at) = inj.next_release() {
            assert!(at >= last, "release times never decrease");
            assert!(at <= Instant::from_micros(3_000));
            last = at;
            inj.release_into(at, &mut out);
        }
        assert_eq!(out, input);
        let stats = inj.stats();
        assert!(stats.delayed > 400 && stats.delayed < 600, "{stats:?}");
        assert!(last > Instant::from_micros(1_000));
    }

    #[test]
    fn rates_are_validated_with_their_names() {
        let bad = FaultRates {
            corrupt: 1.5,
            ..FaultRates::NONE
        };
        let err = LinkFaults {
            to_controller: FaultRates::NONE,
            to_host: bad,
        }
        .validate()
        .unwrap_err();
        assert!(matches!(
            err,
            SimError::InvalidRate { direction: "to_host", rate: "corrupt", value } if value == 1.5
        ));
        let nan = FaultRates {
            drop: f64::NAN,
            ..FaultRates::NONE
        };
        assert!(nan.validate("to_controller").is_err());
        let no_len = FaultRates {
            delay: 0.1,
            ..FaultRates::NONE
        };
        assert!(matches!(
            no_len.validate("to_host"),
            Err(SimError::ZeroDelay { .. })
        ));
        assert!(LinkFaults::both(FaultRates {
            drop: 1.0,
            corrupt: 0.0,
            delay: 1.0,
            max_delay_us: 1
        })
        .validate()
        .is_ok());
    }
}
