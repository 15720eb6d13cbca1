//! The physical rig: piezo and manipulator plants, and the state their peripherals share.
//!
//! This layer owns the true positions and the physics. It may use only `std` and
//! the crate's error type; the controller reaches it only through `peripherals`.

mod piezo;
mod stepper;

use std::cell::RefCell;
use std::rc::Rc;

pub use piezo::{PiezoPlant, PiezoPlantConfig};
pub use stepper::{StepCounters, StepperPlant, StepperPlantConfig};

use zfocus_firmware::Instant;

use crate::error::SimError;

/// Parameters of the whole plant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantConfig {
    /// The piezo and its DAC.
    pub piezo: PiezoPlantConfig,
    /// The manipulator's stepper axis.
    pub stepper: StepperPlantConfig,
    /// RMS of the gaussian noise on the piezo position sensor, nm.
    pub sensor_noise_nm_rms: f64,
}

impl PlantConfig {
    /// The rig: 1 ms piezo on a 20-bit DAC over 100 um, 0.5 nm RMS sensor noise,
    /// 40 nm/step manipulator over 25 mm, no backlash.
    pub const fn default_rig() -> Self {
        PlantConfig {
            piezo: PiezoPlantConfig::default_rig(),
            stepper: StepperPlantConfig::default_rig(),
            sensor_noise_nm_rms: 0.5,
        }
    }

    /// Checks every parameter can be simulated.
    pub fn validate(&self) -> Result<(), SimError> {
        self.piezo.validate()?;
        self.stepper.validate()?;
        if !(self.sensor_noise_nm_rms.is_finite() && self.sensor_noise_nm_rms >= 0.0) {
            return Err(SimError::InvalidPlant {
                field: "sensor_noise_nm_rms",
                value: self.sensor_noise_nm_rms,
                expected: "a finite number >= 0",
            });
        }
        Ok(())
    }
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self::default_rig()
    }
}

/// Bus failures to inject: while set, the peripheral's every access fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BusFaults {
    /// The DAC's SPI device returns an error.
    pub dac: bool,
    /// The position sensor returns an error.
    pub sensor: bool,
}

/// True state of the plant, for tests and reports (the controller never sees this).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantTruth {
    /// Controller time of the snapshot.
    pub now: Instant,
    /// True piezo position, nm.
    pub piezo_nm: f64,
    /// DAC code in force.
    pub piezo_dac_code: u32,
    /// Where that code drives the piezo once settled, nm.
    pub piezo_drive_nm: f64,
    /// DAC writes received.
    pub dac_writes: u64,
    /// True manipulator (carriage) position, nm, 0 at the low limit switch's edge.
    pub manipulator_nm: f64,
    /// Net microsteps the motor turned since power-up (+ = up).
    pub motor_steps: i64,
    /// Step counters (executed, lost, ignored, overspeed).
    pub steps: StepCounters,
    /// Whether the stepper driver is enabled.
    pub driver_enabled: bool,
    /// Whether the low limit switch is closed.
    pub limit_low_closed: bool,
    /// Whether the high limit switch is closed.
    pub limit_high_closed: bool,
    /// SPI transactions refused (bad length or an injected bus fault).
    pub spi_errors: u64,
    /// Sensor reads refused (an injected bus fault).
    pub sensor_errors: u64,
}

/// The plant and the time the controller is at, shared by the simulated peripherals.
#[derive(Debug)]
pub struct Plant {
    /// The piezo.
    pub piezo: PiezoPlant,
    /// The manipulator.
    pub stepper: StepperPlant,
    /// Injected bus failures.
    pub bus_faults: BusFaults,
    /// SPI transactions refused.
    pub spi_errors: u64,
    /// Sensor reads refused.
    pub sensor_errors: u64,
    now: Instant,
}

/// The plant as the peripherals hold it: one thread, many handles.
pub type SharedPlant = Rc<RefCell<Plant>>;

impl Plant {
    /// A plant at power-up, at time 0.
    pub fn new(config: &PlantConfig) -> Self {
        Plant {
            piezo: PiezoPlant::new(config.piezo, 0),
            stepper: StepperPlant::new(config.stepper),
            bus_faults: BusFaults::default(),
            spi_errors: 0,
            sensor_errors: 0,
            now: Instant::from_micros(0),
        }
    }

    /// The same, behind a shared handle.
    pub fn shared(config: &PlantConfig) -> SharedPlant {
        Rc::new(RefCell::new(Plant::new(config)))
    }

    /// Time at which the controller now acts; peripherals stamp their effects with it.
    pub fn now(&self) -> Instant {
        self.now
    }

    /// Moves the plant's time to `now` (the piezo is integrated lazily, when looked at).
    pub fn set_now(&mut self, now: Instant) {
        self.now = self.now.max(now);
    }

    /// The piezo's true position now, nm.
    pub fn piezo_now_nm(&mut self) -> f64 {
        self.piezo.advance_to(self.now.as_micros());
        self.piezo.position_nm()
    }

    /// A snapshot of the true state now.
    pub fn truth(&mut self) -> PlantTruth {
        let piezo_nm = self.piezo_now_nm();
        PlantTruth {
            now: self.now,
            piezo_nm,
            piezo_dac_code: self.piezo.code(),
            piezo_drive_nm: self.piezo.drive_nm(),
            dac_writes: self.piezo.writes(),
            manipulator_nm: self.stepper.position_nm(),
            motor_steps: self.stepper.motor_steps(),
            steps: self.stepper.counters(),
            driver_enabled: self.stepper.enabled(),
            limit_low_closed: self.stepper.limit_low_closed(),
            limit_high_closed: self.stepper.limit_high_closed(),
            spi_errors: self.spi_errors,
            sensor_errors: self.sensor_errors,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_integrates_the_piezo_to_now() {
        let mut plant = Plant::new(&PlantConfig::default_rig());
        plant.piezo.set_code(524_288, 0);
        plant.set_now(Instant::from_micros(1_000));
        let t = plant.truth();
        assert_eq!(t.now.as_micros(), 1_000);
        let expected = t.piezo_drive_nm * (1.0 - (-1.0f64).exp());
        assert!((t.piezo_nm - expected).abs() < 1e-6);
        // Time never runs back.
        plant.set_now(Instant::from_micros(10));
        assert_eq!(plant.now().as_micros(), 1_000);
        assert_eq!(t.manipulator_nm, 3_000_000.0);
        assert!(!t.limit_low_closed && !t.limit_high_closed && !t.driver_enabled);
    }

    #[test]
    fn sensor_noise_must_be_finite_and_non_negative() {
        let bad = PlantConfig {
            sensor_noise_nm_rms: -0.1,
            ..PlantConfig::default_rig()
        };
        assert!(bad.validate().is_err());
        assert!(PlantConfig::default_rig().validate().is_ok());
    }
}
