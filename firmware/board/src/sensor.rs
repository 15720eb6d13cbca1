//! The piezo position sensor: its amplifier's output read by ADC1 on PA0.
//!
//! Owns ADC1 and PA0. The scaling is the sensor amplifier's, not the ADC's: the amplifier maps
//! the stage's 0..=100_000 nm range onto 0..=3.3 V, and the ADC's reference is the board's
//! 3.3 V VDDA, so a 12-bit code `c` (one LSB = 3.3 V / 4096) reads `c * 100_000 / 4096` nm,
//! about 24.4 nm per LSB. Change [`SENSOR_RANGE_NM`] if the amplifier is set up differently.

use core::convert::Infallible;

use stm32f4xx_hal::{
    adc::{config::SampleTime, Adc},
    gpio::{Analog, PA0},
    pac::ADC1,
};
use zfocus_firmware::PositionSensor;

/// Travel, nm, that the amplifier maps onto the ADC's full 0..3.3 V input span.
pub const SENSOR_RANGE_NM: i32 = 100_000;

/// Codes in the ADC's 12-bit span; code 4096 would be exactly the 3.3 V reference.
const ADC_SPAN_CODES: i64 = 1 << 12;

/// 112 ADC cycles of sampling (5 us at the 22.5 MHz ADC clock): ample for a low-impedance
/// amplifier output, short enough that a read never holds the main loop near a UART byte time.
const SAMPLE_TIME: SampleTime = SampleTime::Cycles_112;

/// The ADC1 + PA0 position readback.
pub struct AdcPositionSensor {
    adc: Adc<ADC1>,
    pin: PA0<Analog>,
}

impl AdcPositionSensor {
    /// Wraps an ADC configured for 12-bit, right-aligned single conversions.
    pub fn new(adc: Adc<ADC1>, pin: PA0<Analog>) -> Self {
        AdcPositionSensor { adc, pin }
    }
}

impl PositionSensor for AdcPositionSensor {
    /// A blocking single conversion cannot fail on this part.
    type Error = Infallible;

    fn read_position_nm(&mut self) -> Result<i32, Self::Error> {
        let code = self.adc.convert(&self.pin, SAMPLE_TIME);
        Ok(code_to_nm(code))
    }
}

/// Position, nm, for a 12-bit ADC code, rounded to the nearest nm.
///
/// Codes above 4095 cannot come from a 12-bit conversion; they are clamped, so the result always
/// lies in `0..SENSOR_RANGE_NM`.
pub const fn code_to_nm(code: u16) -> i32 {
    let code = if code > 4095 { 4095 } else { code as i64 };
    let nm = (code * SENSOR_RANGE_NM as i64 + ADC_SPAN_CODES / 2) / ADC_SPAN_CODES;
    // In 0..=99_976 by the clamp above, so the narrowing is exact.
    nm as i32
}

// The board has no host test harness (it only builds for thumbv7em), so the scaling is checked
// at compile time instead.
const _: () = assert!(code_to_nm(0) == 0);
const _: () = assert!(code_to_nm(1) == 24); // 24.41 nm
const _: () = assert!(code_to_nm(2048) == 50_000); // mid-scale, 1.65 V
const _: () = assert!(code_to_nm(4095) == 99_976); // 99_975.6 nm: full scale is one LSB short
const _: () = assert!(code_to_nm(u16::MAX) == 99_976);
