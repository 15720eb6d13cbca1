//! The piezo position readback, as a trait of our own.
//!
//! embedded-hal 1.0 has no ADC trait, so the controller sees the sensor
//! (a capacitive or strain-gauge readback behind an ADC) only through
//! [`PositionSensor`]. Implementations own the ADC and its calibration; the
//! controller owns what the reading means.

/// A source of the piezo's measured position.
pub trait PositionSensor {
    /// Bus or converter error.
    type Error: core::fmt::Debug;

    /// Reads the present position, nm (same frame as the DAC: 0 nm at code 0).
    fn read_position_nm(&mut self) -> Result<i32, Self::Error>;
}

impl<T: PositionSensor + ?Sized> PositionSensor for &mut T {
    type Error = T::Error;

    fn read_position_nm(&mut self) -> Result<i32, Self::Error> {
        T::read_position_nm(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Fixed(i32);

    impl PositionSensor for Fixed {
        type Error = core::convert::Infallible;
        fn read_position_nm(&mut self) -> Result<i32, Self::Error> {
            Ok(self.0)
        }
    }

    #[test]
    fn reads_through_a_mutable_reference() {
        let mut s = Fixed(1234);
        let r = &mut s;
        assert_eq!(r.read_position_nm(), Ok(1234));
    }
}
