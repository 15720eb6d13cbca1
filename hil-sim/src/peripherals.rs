//! Simulated peripherals: the embedded-hal (and `PositionSensor`) implementations the
//! real controller drives, wired to the plant.
//!
//! Each peripheral holds a [`SharedPlant`] handle and acts at the plant's present time
//! (the rig sets it before every controller call). This module owns the electrical
//! meaning of the lines and the SPI word; it must not hold physics (see `plant`) or
//! know the controller's logic.

use core::convert::Infallible;

use embedded_hal::digital::{self, InputPin, OutputPin};
use embedded_hal::spi::{self, Operation, SpiDevice};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use zfocus_firmware::{PositionSensor, DAC_BITS, DAC_REG_DAC};

use crate::plant::SharedPlant;

/// Bytes in one AD5791 SPI word.
const DAC_WORD_BYTES: usize = 3;

/// Collects the first three bytes clocked out in a transaction and counts them all.
#[derive(Default)]
struct WordCollector {
    word: [u8; DAC_WORD_BYTES],
    n: usize,
}

impl WordCollector {
    fn take(&mut self, bytes: &[u8]) {
        for &b in bytes {
            if let Some(slot) = self.word.get_mut(self.n) {
                *slot = b;
            }
            self.n = self.n.saturating_add(1);
        }
    }

    fn take_zeros(&mut self, count: usize) {
        for _ in 0..count.min(DAC_WORD_BYTES + 1) {
            self.take(&[0]);
        }
        self.n = self
            .n
            .saturating_add(count.saturating_sub(DAC_WORD_BYTES + 1));
    }
}

/// Why a simulated SPI transaction failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimSpiError {
    /// The transaction clocked out a number of bytes other than one 24-bit word.
    BadLength {
        /// Bytes clocked out (counted up to 255).
        bytes: usize,
    },
    /// An injected bus failure.
    BusFailure,
}

impl core::fmt::Display for SimSpiError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            SimSpiError::BadLength { bytes } => {
                write!(
                    f,
                    "SPI transaction of {bytes} bytes; the DAC takes 3-byte words"
                )
            }
            SimSpiError::BusFailure => f.write_str("injected SPI bus failure"),
        }
    }
}

impl core::error::Error for SimSpiError {}

impl spi::Error for SimSpiError {
    fn kind(&self) -> spi::ErrorKind {
        spi::ErrorKind::Other
    }
}

/// The piezo DAC (AD5791-style) on its SPI device: one 24-bit word per transaction,
/// MSB first, bits 23..20 the register (`0b0001` = DAC output), bits 19..0 the code.
/// Writes to other registers are accepted and ignored; reads return zeros.
#[derive(Debug, Clone)]
pub struct SimSpi {
    plant: SharedPlant,
}

impl SimSpi {
    /// The DAC of `plant`.
    pub fn new(plant: SharedPlant) -> Self {
        SimSpi { plant }
    }
}

impl spi::ErrorType for SimSpi {
    type Error = SimSpiError;
}

impl SpiDevice for SimSpi {
    fn transaction(&mut self, operations: &mut [Operation<'_, u8>]) -> Result<(), SimSpiError> {
        // Everything clocked out while CS is low, without allocating.
        let mut word = WordCollector::default();
        for op in operations.iter_mut() {
            match op {
                Operation::Write(bytes) => word.take(bytes),
                Operation::Transfer(read, write) => {
                    word.take(write);
                    read.fill(0);
                }
                Operation::TransferInPlace(buf) => {
                    word.take(buf);
                    buf.fill(0);
                }
                Operation::Read(buf) => {
                    // The controller clocks out zeros while it reads; SDO reads back zeros.
                    word.take_zeros(buf.len());
                    buf.fill(0);
                }
                Operation::DelayNs(_) => {}
            }
        }
        let WordCollector { word, n } = word;
        let mut plant = self.plant.borrow_mut();
        if plant.bus_faults.dac {
            plant.spi_errors += 1;
            return Err(SimSpiError::BusFailure);
        }
        if n != DAC_WORD_BYTES {
            plant.spi_errors += 1;
            return Err(SimSpiError::BadLength { bytes: n.min(255) });
        }
        let raw = u32::from_be_bytes([0, word[0], word[1], word[2]]);
        if raw >> DAC_BITS == u32::from(DAC_REG_DAC) {
            let now_us = plant.now().as_micros();
            plant.piezo.set_code(raw & ((1 << DAC_BITS) - 1), now_us);
        }
        Ok(())
    }
}

/// Why a simulated sensor read failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimSensorError {
    /// An injected bus failure.
    BusFailure,
}

impl core::fmt::Display for SimSensorError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            SimSensorError::BusFailure => f.write_str("injected position sensor bus failure"),
        }
    }
}

impl core::error::Error for SimSensorError {}

/// The piezo's position readback: true position plus gaussian noise, rounded to nm.
#[derive(Debug, Clone)]
pub struct SimSensor {
    plant: SharedPlant,
    rng: SmallRng,
    noise_nm_rms: f64,
}

impl SimSensor {
    /// The sensor of `plant`, with `noise_nm_rms` of noise drawn from an RNG seeded by `seed`.
    pub fn new(plant: SharedPlant, noise_nm_rms: f64, seed: u64) -> Self {
        SimSensor {
            plant,
            rng: SmallRng::seed_from_u64(seed),
            // A bad value would make every reading NaN; validated configs never get here.
            noise_nm_rms: if noise_nm_rms.is_finite() {
                noise_nm_rms.max(0.0)
            } else {
                0.0
            },
        }
    }

    /// One reading before the ADC's rounding, nm.
    pub fn sample_nm(&mut self) -> f64 {
        let z: f64 = self.rng.sample(StandardNormal);
        self.plant.borrow_mut().piezo_now_nm() + z * self.noise_nm_rms
    }
}

impl PositionSensor for SimSensor {
    type Error = SimSensorError;

    fn read_position_nm(&mut self) -> Result<i32, SimSensorError> {
        {
            let mut plant = self.plant.borrow_mut();
            if plant.bus_faults.sensor {
                plant.sensor_errors += 1;
                return Err(SimSensorError::BusFailure);
            }
        }
        // `as` saturates: a reading can never wrap.
        Ok(self.sample_nm().round() as i32)
    }
}

/// Which stepper-driver input an output pin drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriverLine {
    /// STEP: a rising edge takes one microstep.
    Step,
    /// DIR: high = +nm.
    Dir,
    /// ENABLE: high = driver enabled.
    Enable,
}

/// A controller output wired to the stepper driver.
#[derive(Debug, Clone)]
pub struct SimPin {
    plant: SharedPlant,
    line: DriverLine,
}

impl SimPin {
    /// The pin driving `line` of `plant`'s stepper driver.
    pub fn new(plant: SharedPlant, line: DriverLine) -> Self {
        SimPin { plant, line }
    }

    fn set(&mut self, high: bool) {
        let mut plant = self.plant.borrow_mut();
        let now_us = plant.now().as_micros();
        match self.line {
            DriverLine::Step => plant.stepper.set_step(high, now_us),
            DriverLine::Dir => plant.stepper.set_dir(high),
            DriverLine::Enable => plant.stepper.set_enable(high),
        }
    }
}

impl digital::ErrorType for SimPin {
    type Error = Infallible;
}

impl OutputPin for SimPin {
    fn set_low(&mut self) -> Result<(), Infallible> {
        self.set(false);
        Ok(())
    }

    fn set_high(&mut self) -> Result<(), Infallible> {
        self.set(true);
        Ok(())
    }
}

/// Which limit switch an input pin reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LimitSwitch {
    /// At the low end of travel (the home reference).
    Low,
    /// At the high end of travel.
    High,
}

/// A limit switch as the controller reads it: high = closed = at the limit.
#[derive(Debug, Clone)]
pub struct SimSwitch {
    plant: SharedPlant,
    which: LimitSwitch,
}

impl SimSwitch {
    /// The input reading `which` switch of `plant`.
    pub fn new(plant: SharedPlant, which: LimitSwitch) -> Self {
        SimSwitch { plant, which }
    }

    fn closed(&self) -> bool {
        let plant = self.plant.borrow();
        match self.which {
            LimitSwitch::Low => plant.stepper.limit_low_closed(),
            LimitSwitch::High => plant.stepper.limit_high_closed(),
        }
    }
}

impl digital::ErrorType for SimSwitch {
    type Error = Infallible;
}

impl InputPin for SimSwitch {
    fn is_high(&mut self) -> Result<bool, Infallible> {
        Ok(self.closed())
    }

    fn is_low(&mut self) -> Result<bool, Infallible> {
        Ok(!self.closed())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::{Plant, PlantConfig};
    use zfocus_firmware::{Dac20, Instant};

    fn plant() -> SharedPlant {
        Plant::shared(&PlantConfig::default_rig())
    }

    #[test]
    fn the_firmware_dac_driver_sets_the_piezo_code() {
        let p = plant();
        let mut dac = Dac20::new(SimSpi::new(p.clone()));
        dac.write_code(0x0A_BCDE).unwrap();
        assert_eq!(p.borrow().piezo.code(), 0x0A_BCDE);
        dac.write_code((1 << 20) - 1).unwrap();
        assert_eq!(p.borrow().piezo.code(), (1 << 20) - 1);
        assert_eq!(p.borrow().piezo.drive_nm(), 100_000.0);
        assert_eq!(p.borrow().piezo.writes(), 2);
    }

    #[test]
    fn spi_words_are_decoded_per_the_ad5791_layout() {
        let p = plant();
        let mut spi = SimSpi::new(p.clone());
        // Split across operations, still one word.
        spi.transaction(&mut [Operation::Write(&[0x18]), Operation::Write(&[0x00, 0x01])])
            .unwrap();
        assert_eq!(p.borrow().piezo.code(), 0x8_0001);
        // Another register (control, 0b0010) is accepted and does not move the piezo.
        spi.write(&[0x20, 0x00, 0x12]).unwrap();
        assert_eq!(p.borrow().piezo.code(), 0x8_0001);
        // Wrong lengths are refused and counted.
        assert_eq!(
            spi.write(&[0x10, 0x00]),
            Err(SimSpiError::BadLength { bytes: 2 })
        );
        let mut rx = [0xFFu8; 4];
        assert_eq!(spi.read(&mut rx), Err(SimSpiError::BadLength { bytes: 4 }));
        assert_eq!(rx, [0; 4]);
        assert_eq!(p.borrow().spi_errors, 2);
        p.borrow_mut().bus_faults.dac = true;
        assert_eq!(spi.write(&[0x10, 0x00, 0x00]), Err(SimSpiError::BusFailure));
        assert_eq!(p.borrow().piezo.code(), 0x8_0001);
    }

    #[test]
    fn dac_writes_act_at_the_plant_time() {
        let p = plant();
        let mut dac = Dac20::new(SimSpi::new(p.clone()));
        p.borrow_mut().set_now(Instant::from_micros(5_000));
        dac.write_code(524_288).unwrap();
        p.borrow_mut().set_now(Instant::from_micros(6_000));
        let t = p.borrow_mut().truth();
        let expected = t.piezo_drive_nm * (1.0 - (-1.0f64).exp());
        assert!((t.piezo_nm - expected).abs() < 1e-6, "{t:?}");
    }

    #[test]
    fn sensor_noise_is_half_a_nanometre_rms() {
        let p = plant();
        Dac20::new(SimSpi::new(p.clone()))
            .write_code(262_147)
            .unwrap();
        p.borrow_mut().set_now(Instant::from_micros(100_000));
        let truth = p.borrow_mut().piezo_now_nm();
        let mut sensor = SimSensor::new(p.clone(), 0.5, 42);
        let n = 10_000;
        let (mut sum, mut sum_sq) = (0.0, 0.0);
        for _ in 0..n {
            let e = sensor.sample_nm() - truth;
            sum += e;
            sum_sq += e * e;
        }
        let mean = sum / n as f64;
        let rms = (sum_sq / n as f64).sqrt();
        assert!((rms - 0.5).abs() < 0.05, "rms {rms}");
        assert!(mean.abs() < 0.02, "mean {mean}");

        // The integer readback adds the ADC's 1 nm rounding on top (about 1/12 nm^2).
        let (mut sum, mut sum_sq) = (0.0, 0.0);
        for _ in 0..n {
            let e = f64::from(sensor.read_position_nm().unwrap()) - truth;
            sum += e;
            sum_sq += e * e;
        }
        let rms = (sum_sq / n as f64).sqrt();
        assert!((0.5..0.7).contains(&rms), "readback rms {rms}");
        assert!((sum / n as f64).abs() < 0.05);
    }

    #[test]
    fn sensor_is_deterministic_for_a_seed_and_can_fail() {
        let p = plant();
        let mut a = SimSensor::new(p.clone(), 0.5, 7);
        let mut b = SimSensor::new(p.clone(), 0.5, 7);
        let ra: Vec<f64> = (0..100).map(|_| a.sample_nm()).collect();
        let rb: Vec<f64> = (0..100).map(|_| b.sample_nm()).collect();
        assert_eq!(ra, rb);
        p.borrow_mut().bus_faults.sensor = true;
        assert_eq!(a.read_position_nm(), Err(SimSensorError::BusFailure));
        assert_eq!(p.borrow().sensor_errors, 1);
    }

    #[test]
    fn pins_drive_the_stepper_and_switches_read_it() {
        let p = plant();
        let mut step = SimPin::new(p.clone(), DriverLine::Step);
        let mut dir = SimPin::new(p.clone(), DriverLine::Dir);
        let mut en = SimPin::new(p.clone(), DriverLine::Enable);
        let mut low = SimSwitch::new(p.clone(), LimitSwitch::Low);
        let mut high = SimSwitch::new(p.clone(), LimitSwitch::High);
        en.set_high().unwrap();
        dir.set_low().unwrap();
        for i in 0..75_001u64 {
            p.borrow_mut().set_now(Instant::from_micros(i * 20));
            step.set_high().unwrap();
            step.set_low().unwrap();
        }
        assert_eq!(p.borrow().stepper.position_nm(), -40.0);
        assert_eq!(low.is_high(), Ok(true));
        assert_eq!(low.is_low(), Ok(false));
        assert_eq!(high.is_high(), Ok(false));
        dir.set_high().unwrap();
        step.set_high().unwrap();
        assert_eq!(low.is_high(), Ok(false));
        assert_eq!(p.borrow().stepper.counters().executed, 75_002);
    }
}
