//! Timing guards between the controller and the stepper driver's STEP and DIR inputs.
//!
//! The controller emits a step as `set_high` then `set_low` in the same `poll`, and may emit
//! several steps back to back when a poll runs late. At 180 MHz those edges would be tens of
//! nanoseconds apart, shorter than step/direction drivers accept (DRV8825: 1.9 us high and low,
//! 650 ns DIR setup; A4988: 1 us). These wrappers stretch the edges to the driver's minimum; they
//! own only their pin and read the free-running DWT cycle counter, which `main` enables.

use cortex_m::peripheral::DWT;
use stm32f4xx_hal::hal::digital::{ErrorType, OutputPin};

/// A STEP output whose high and low levels each last at least `min_level_cycles` core cycles.
pub struct StepOutput<P> {
    pin: P,
    min_level_cycles: u32,
    last_edge_cycles: u32,
}

impl<P: OutputPin> StepOutput<P> {
    /// Wraps `pin`, which must already be low.
    pub fn new(pin: P, min_level_cycles: u32) -> Self {
        StepOutput {
            pin,
            min_level_cycles,
            // Pretend the last edge is long past, so the first one is not held back.
            last_edge_cycles: DWT::cycle_count().wrapping_sub(min_level_cycles),
        }
    }

    /// Busy-waits until the present level has lasted `min_level_cycles`. The wrapping difference
    /// is right for gaps under 2^32 cycles (23.8 s); after a longer idle gap it may, rarely, wait
    /// up to `min_level_cycles` more than needed, never less.
    fn hold_level(&mut self) {
        while DWT::cycle_count().wrapping_sub(self.last_edge_cycles) < self.min_level_cycles {}
    }
}

impl<P: OutputPin> ErrorType for StepOutput<P> {
    type Error = P::Error;
}

impl<P: OutputPin> OutputPin for StepOutput<P> {
    fn set_high(&mut self) -> Result<(), Self::Error> {
        self.hold_level();
        self.pin.set_high()?;
        self.last_edge_cycles = DWT::cycle_count();
        Ok(())
    }

    fn set_low(&mut self) -> Result<(), Self::Error> {
        self.hold_level();
        self.pin.set_low()?;
        self.last_edge_cycles = DWT::cycle_count();
        Ok(())
    }
}

/// A DIR output that waits `setup_cycles` after each change of level, so the next STEP edge
/// sees a settled direction.
pub struct DirOutput<P> {
    pin: P,
    setup_cycles: u32,
    is_high: bool,
}

impl<P: OutputPin> DirOutput<P> {
    /// Wraps `pin`, which must already be low.
    pub fn new(pin: P, setup_cycles: u32) -> Self {
        DirOutput {
            pin,
            setup_cycles,
            is_high: false,
        }
    }
}

impl<P: OutputPin> ErrorType for DirOutput<P> {
    type Error = P::Error;
}

impl<P: OutputPin> OutputPin for DirOutput<P> {
    fn set_high(&mut self) -> Result<(), Self::Error> {
        self.pin.set_high()?;
        if !self.is_high {
            self.is_high = true;
            cortex_m::asm::delay(self.setup_cycles);
        }
        Ok(())
    }

    fn set_low(&mut self) -> Result<(), Self::Error> {
        self.pin.set_low()?;
        if self.is_high {
            self.is_high = false;
            cortex_m::asm::delay(self.setup_cycles);
        }
        Ok(())
    }
}
