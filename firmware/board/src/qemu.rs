//! The plant inside the firmware, for the `qemu` build (issue 24): QEMU's `netduinoplus2`
//! (an STM32F405) models the USARTs, SPI and TIM2 but not GPIO, the DAC's analogue output or
//! the ADC's input, so the image itself stands in for the rig around the board.
//!
//! - **Piezo:** [`DacTap`] forwards every SPI transaction to SPI1 (QEMU models it) and
//!   decodes the AD5791 DAC-register writes on the way; [`TapSensor`] reports the position
//!   the last code commands (`code * 100 um / (2^20 - 1)`, as the simulated rig's 20-bit DAC
//!   over 100 um, settled at once).
//! - **Manipulator:** [`StepTap`], [`DirTap`] and [`EnableTap`] count the controller's
//!   STEP edges (while enabled, in the DIR's direction) into a position; [`LimitTap`]s read
//!   closed at the ends of the 25 mm travel, 40 nm a microstep, the simulated rig's, so
//!   homing finds its switch. The axis starts unhomed at mid-travel and stops at hard stops
//!   5 um beyond each switch.
//!
//! State is in atomics (the one core is the only writer), so nothing here needs `unsafe`.
//! The controller core (`zfocus-firmware`) does not know any of this exists.

use core::convert::Infallible;
use core::sync::atomic::{AtomicBool, AtomicI32, AtomicU32, Ordering};

use stm32f4xx_hal::hal::digital::{ErrorType, InputPin, OutputPin};
use stm32f4xx_hal::hal::spi::{ErrorType as SpiErrorType, Operation, SpiDevice};
use zfocus_firmware::{PositionSensor, DAC_BITS, DAC_MAX_CODE, DAC_REG_DAC};

/// The piezo's travel at full-scale code, nm (the simulated rig's).
const PIEZO_RANGE_NM: i64 = 100_000;
/// Microsteps between the two limit switches: 25 mm at 40 nm a microstep.
const TRAVEL_STEPS: i32 = 625_000;
/// Hard stops 5 um (125 microsteps) beyond each switch: the carriage goes no further.
const OVERTRAVEL_STEPS: i32 = 125;

/// The last code written to the DAC register.
static DAC_CODE: AtomicU32 = AtomicU32::new(0);
/// The manipulator's position, microsteps from the low switch; starts at mid-travel.
static STEPS: AtomicI32 = AtomicI32::new(TRAVEL_STEPS / 2);
/// DIR's level (high = positive) and ENABLE's.
static DIR_UP: AtomicBool = AtomicBool::new(false);
static ENABLED: AtomicBool = AtomicBool::new(false);

/// The DAC's SPI device with a tap that records DAC-register writes.
pub struct DacTap<S> {
    inner: S,
}

impl<S> DacTap<S> {
    /// Taps `inner`.
    pub fn new(inner: S) -> Self {
        DacTap { inner }
    }
}

impl<S: SpiDevice> SpiErrorType for DacTap<S> {
    type Error = S::Error;
}

impl<S: SpiDevice> SpiDevice for DacTap<S> {
    fn transaction(&mut self, operations: &mut [Operation<'_, u8>]) -> Result<(), Self::Error> {
        self.inner.transaction(operations)?;
        for op in operations.iter() {
            if let Operation::Write(&[b2, b1, b0]) = op {
                let word = u32::from_be_bytes([0, b2, b1, b0]);
                let register = (word >> DAC_BITS) & 0b0111;
                let write = word & (1 << 23) == 0;
                if write && register == u32::from(DAC_REG_DAC) {
                    DAC_CODE.store(word & DAC_MAX_CODE, Ordering::Relaxed);
                }
            }
        }
        Ok(())
    }
}

/// The piezo's position sensor: where the last DAC code puts the stage.
pub struct TapSensor;

impl PositionSensor for TapSensor {
    type Error = Infallible;

    fn read_position_nm(&mut self) -> Result<i32, Self::Error> {
        let code = i64::from(DAC_CODE.load(Ordering::Relaxed));
        let max = i64::from(DAC_MAX_CODE);
        // In 0..=100_000 nm: the narrowing is exact.
        Ok(((code * PIEZO_RANGE_NM + max / 2) / max) as i32)
    }
}

/// STEP: each rising edge moves the carriage a microstep while the driver is enabled.
pub struct StepTap {
    high: bool,
}

impl StepTap {
    /// STEP, low.
    pub fn new() -> Self {
        StepTap { high: false }
    }
}

impl ErrorType for StepTap {
    type Error = Infallible;
}

impl OutputPin for StepTap {
    fn set_high(&mut self) -> Result<(), Self::Error> {
        if !self.high && ENABLED.load(Ordering::Relaxed) {
            let step = if DIR_UP.load(Ordering::Relaxed) {
                1
            } else {
                -1
            };
            let at = STEPS.load(Ordering::Relaxed).saturating_add(step);
            STEPS.store(
                at.clamp(-OVERTRAVEL_STEPS, TRAVEL_STEPS + OVERTRAVEL_STEPS),
                Ordering::Relaxed,
            );
        }
        self.high = true;
        Ok(())
    }

    fn set_low(&mut self) -> Result<(), Self::Error> {
        self.high = false;
        Ok(())
    }
}

/// DIR: high = positive.
pub struct DirTap;

impl ErrorType for DirTap {
    type Error = Infallible;
}

impl OutputPin for DirTap {
    fn set_high(&mut self) -> Result<(), Self::Error> {
        DIR_UP.store(true, Ordering::Relaxed);
        Ok(())
    }

    fn set_low(&mut self) -> Result<(), Self::Error> {
        DIR_UP.store(false, Ordering::Relaxed);
        Ok(())
    }
}

/// ENABLE: high = driver enabled.
pub struct EnableTap;

impl ErrorType for EnableTap {
    type Error = Infallible;
}

impl OutputPin for EnableTap {
    fn set_high(&mut self) -> Result<(), Self::Error> {
        ENABLED.store(true, Ordering::Relaxed);
        Ok(())
    }

    fn set_low(&mut self) -> Result<(), Self::Error> {
        ENABLED.store(false, Ordering::Relaxed);
        Ok(())
    }
}

/// A limit switch: high (closed) at or beyond its end of the travel.
pub struct LimitTap {
    high_end: bool,
}

impl LimitTap {
    /// The switch at the low end (the home reference).
    pub fn low() -> Self {
        LimitTap { high_end: false }
    }

    /// The switch at the high end.
    pub fn high() -> Self {
        LimitTap { high_end: true }
    }
}

impl ErrorType for LimitTap {
    type Error = Infallible;
}

impl InputPin for LimitTap {
    fn is_high(&mut self) -> Result<bool, Self::Error> {
        let at = STEPS.load(Ordering::Relaxed);
        Ok(if self.high_end {
            at >= TRAVEL_STEPS
        } else {
            at <= 0
        })
    }

    fn is_low(&mut self) -> Result<bool, Self::Error> {
        self.is_high().map(|h| !h)
    }
}
