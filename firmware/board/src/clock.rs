//! Boot-relative time in microseconds, from TIM2 counting at 1 MHz.
//!
//! Owns TIM2 and nothing else. On the board TIM2's prescaler divides the timer clock down to
//! 1 MHz. Under QEMU (the `qemu` build) TIM2 counts at 1 GHz / (PSC + 1) of wall time whatever
//! the clock tree says, so the counter is asked for 16 kHz of the 16 MHz HSI: PSC = 999, which
//! QEMU counts at 1 MHz. TIM2 is 32 bits wide, so it wraps after about 71.6 minutes;
//! [`MicrosClock::now`] extends it to the controller's 64-bit [`Instant`]. The extension is exact
//! as long as `now` runs at least once per wrap, which the main loop does on every pass.

use fugit::TimerDurationU32;
use stm32f4xx_hal::{
    pac::TIM2,
    prelude::*,
    rcc::Rcc,
    timer::{Counter, Error as TimerError},
};
use zfocus_firmware::Instant;

/// Ticks in one turn of the counter. The HAL loads the auto-reload register with
/// `timeout - 1`, and the longest timeout a `u32` holds is `u32::MAX` ticks, so the counter runs
/// `0..=u32::MAX - 1` and one turn is `u32::MAX` ticks, one short of 2^32.
const WRAP_TICKS: u32 = u32::MAX;

/// The counter frequency asked of the HAL, Hz (see the module doc).
#[cfg(not(feature = "qemu"))]
const TIMER_HZ: u32 = 1_000_000;
#[cfg(feature = "qemu")]
const TIMER_HZ: u32 = 16_000;

/// TIM2 as a free-running 1 MHz counter, extended to 64 bits.
pub struct MicrosClock {
    counter: Counter<TIM2, TIMER_HZ>,
    last_ticks: u32,
    elapsed_us: u64,
}

impl MicrosClock {
    /// Enables TIM2 at 1 MHz (prescaler from the APB1 timer clock) and starts it from 0.
    pub fn start(tim: TIM2, rcc: &mut Rcc) -> Result<Self, TimerError> {
        let mut counter = tim.counter::<TIMER_HZ>(rcc);
        counter.start(TimerDurationU32::<TIMER_HZ>::from_ticks(WRAP_TICKS))?;
        Ok(MicrosClock {
            counter,
            last_ticks: 0,
            elapsed_us: 0,
        })
    }

    /// Microseconds since [`MicrosClock::start`].
    pub fn now(&mut self) -> Instant {
        let ticks = self.counter.now().ticks();
        let delta_ticks = if ticks >= self.last_ticks {
            ticks - self.last_ticks
        } else {
            // Wrapped once: the rest of the old turn, then `ticks` into the new one.
            // `last_ticks < WRAP_TICKS` and `ticks < last_ticks`, so the sum stays below WRAP_TICKS.
            (WRAP_TICKS - self.last_ticks) + ticks
        };
        self.last_ticks = ticks;
        self.elapsed_us = self.elapsed_us.saturating_add(u64::from(delta_ticks));
        Instant::from_micros(self.elapsed_us)
    }
}
