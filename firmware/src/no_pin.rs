//! [`NoPin`]: the pin type of a rig without a manipulator.
//!
//! `Controller` names its stepper pin types even when it is built with
//! `stepper: None`; this type fills them. It owns nothing and touches nothing.

use core::convert::Infallible;

use embedded_hal::digital::{ErrorType, InputPin, OutputPin};

/// A pin that does nothing: writes are ignored, reads are low (switch open).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct NoPin;

impl ErrorType for NoPin {
    type Error = Infallible;
}

impl OutputPin for NoPin {
    fn set_low(&mut self) -> Result<(), Infallible> {
        Ok(())
    }

    fn set_high(&mut self) -> Result<(), Infallible> {
        Ok(())
    }
}

impl InputPin for NoPin {
    fn is_high(&mut self) -> Result<bool, Infallible> {
        Ok(false)
    }

    fn is_low(&mut self) -> Result<bool, Infallible> {
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_open_and_ignores_writes() {
        let mut p = NoPin;
        assert_eq!(p.set_high(), Ok(()));
        assert_eq!(p.is_high(), Ok(false));
        assert_eq!(p.is_low(), Ok(true));
    }
}
