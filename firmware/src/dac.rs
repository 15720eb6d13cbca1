//! Driver for the piezo's 20-bit DAC (AD5791-style) on an [`SpiDevice`].
//!
//! One write is one 24-bit SPI word, MSB first: bit 23 is R/W (0 = write),
//! bits 22..20 the register address (together `0b0001` = the DAC register),
//! bits 19..0 the code. This module owns the wire format of the DAC; it does
//! not know nanometres (the piezo axis scales positions to codes) and must not
//! touch chip select timing (the `SpiDevice` owns CS).

use embedded_hal::spi::SpiDevice;

/// Resolution of the DAC, bits.
pub const DAC_BITS: u32 = 20;

/// Register address nibble (R/W bit included) of the DAC output register.
pub const DAC_REG_DAC: u8 = 0b0001;

/// Largest code the DAC accepts: `2^20 - 1`.
pub const DAC_MAX_CODE: u32 = (1 << DAC_BITS) - 1;

/// Why a DAC write failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DacError<E> {
    /// The SPI bus failed.
    Spi(E),
    /// The code does not fit in [`DAC_BITS`] bits; nothing was written.
    OutOfRange,
}

impl<E: core::fmt::Debug> core::fmt::Display for DacError<E> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            DacError::Spi(e) => write!(f, "DAC SPI error: {e:?}"),
            DacError::OutOfRange => write!(f, "DAC code above {DAC_MAX_CODE}"),
        }
    }
}

impl<E: core::fmt::Debug> core::error::Error for DacError<E> {}

/// A 20-bit DAC behind an SPI device.
#[derive(Debug)]
pub struct Dac20<SPI> {
    spi: SPI,
}

impl<SPI: SpiDevice> Dac20<SPI> {
    /// Wraps the SPI device (mode 1, MSB first, CS owned by the device).
    pub fn new(spi: SPI) -> Self {
        Dac20 { spi }
    }

    /// Writes `code` (`0..=2^20-1`) to the DAC register; the output updates at CS rising.
    pub fn write_code(&mut self, code: u32) -> Result<(), DacError<SPI::Error>> {
        let word = dac_word(code).ok_or(DacError::OutOfRange)?;
        self.spi.write(&word).map_err(DacError::Spi)
    }

    /// Gives the SPI device back.
    pub fn release(self) -> SPI {
        self.spi
    }
}

/// The three SPI bytes that write `code` to the DAC register, or `None` if it does not fit.
pub(crate) fn dac_word(code: u32) -> Option<[u8; 3]> {
    if code > DAC_MAX_CODE {
        return None;
    }
    let word = (u32::from(DAC_REG_DAC) << DAC_BITS) | code;
    let [_, b2, b1, b0] = word.to_be_bytes();
    Some([b2, b1, b0])
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_hal::spi::ErrorKind;
    use embedded_hal_mock::eh1::spi::{Mock, Transaction};

    fn write_tx(bytes: [u8; 3]) -> [Transaction<u8>; 3] {
        [
            Transaction::transaction_start(),
            Transaction::write_vec(bytes.to_vec()),
            Transaction::transaction_end(),
        ]
    }

    #[test]
    fn zero_mid_and_full_scale_words() {
        let mut expected = Vec::new();
        expected.extend(write_tx([0x10, 0x00, 0x00]));
        expected.extend(write_tx([0x18, 0x00, 0x00]));
        expected.extend(write_tx([0x1F, 0xFF, 0xFF]));
        let mut dac = Dac20::new(Mock::new(&expected));
        dac.write_code(0).unwrap();
        dac.write_code(1 << 19).unwrap();
        dac.write_code(DAC_MAX_CODE).unwrap();
        dac.release().done();
    }

    #[test]
    fn code_above_20_bits_is_refused_without_a_write() {
        let mut dac = Dac20::new(Mock::new(&[]));
        assert_eq!(dac.write_code(1 << 20), Err(DacError::OutOfRange));
        assert_eq!(dac.write_code(u32::MAX), Err(DacError::OutOfRange));
        dac.release().done();
    }

    /// An SPI device whose every transaction fails.
    struct BrokenSpi;

    impl embedded_hal::spi::ErrorType for BrokenSpi {
        type Error = ErrorKind;
    }

    impl SpiDevice for BrokenSpi {
        fn transaction(
            &mut self,
            _operations: &mut [embedded_hal::spi::Operation<'_, u8>],
        ) -> Result<(), ErrorKind> {
            Err(ErrorKind::Other)
        }
    }

    #[test]
    fn spi_error_is_wrapped() {
        let mut dac = Dac20::new(BrokenSpi);
        assert_eq!(dac.write_code(42), Err(DacError::Spi(ErrorKind::Other)));
    }

    #[test]
    fn word_layout() {
        assert_eq!(dac_word(0x0A_BCDE), Some([0x1A, 0xBC, 0xDE]));
        assert_eq!(dac_word(DAC_MAX_CODE + 1), None);
    }
}
