//! The piezo nanopositioner: a first-order lag from the DAC output to position.
//!
//! Owns the piezo's true position. It speaks DAC codes and nanometres; it must not
//! know SPI framing (see `peripherals.rs`) or anything of the controller.
//!
//! Between DAC writes the drive is constant, so the lag is integrated exactly:
//! `x(t + dt) = u + (x(t) - u) * exp(-dt / tau)`. The result does not depend on how
//! often the position is looked at.

use crate::error::SimError;

/// Parameters of the piezo plant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PiezoPlantConfig {
    /// Time constant of the lag from drive to position, us (0 = follows at once).
    pub tau_us: f64,
    /// Position at the full-scale DAC code, nm (code 0 is 0 nm).
    pub range_nm: f64,
    /// DAC resolution, bits.
    pub dac_bits: u32,
    /// DAC code at power-up (the position starts settled there).
    pub start_code: u32,
}

impl PiezoPlantConfig {
    /// The rig's piezo: 1 ms lag, 100 um on a 20-bit DAC, starting at 0 nm.
    pub const fn default_rig() -> Self {
        PiezoPlantConfig {
            tau_us: 1_000.0,
            range_nm: 100_000.0,
            dac_bits: 20,
            start_code: 0,
        }
    }

    /// Largest DAC code, `2^dac_bits - 1`.
    pub fn max_code(&self) -> u32 {
        u32::try_from((1u64 << self.dac_bits.min(32)) - 1).unwrap_or(u32::MAX)
    }

    /// One DAC step, nm: `range_nm / (2^dac_bits - 1)`.
    pub fn lsb_nm(&self) -> f64 {
        self.range_nm / f64::from(self.max_code().max(1))
    }

    /// Steady-state position for `code`, nm (codes above full scale act as full scale).
    pub fn code_to_nm(&self, code: u32) -> f64 {
        f64::from(code.min(self.max_code())) * self.lsb_nm()
    }

    /// Checks the parameters can be simulated.
    pub fn validate(&self) -> Result<(), SimError> {
        if !(self.tau_us.is_finite() && self.tau_us >= 0.0) {
            return Err(SimError::InvalidPlant {
                field: "piezo.tau_us",
                value: self.tau_us,
                expected: "a finite number >= 0",
            });
        }
        if !(self.range_nm.is_finite() && self.range_nm > 0.0) {
            return Err(SimError::InvalidPlant {
                field: "piezo.range_nm",
                value: self.range_nm,
                expected: "a finite number > 0",
            });
        }
        if !(1..=24).contains(&self.dac_bits) {
            return Err(SimError::InvalidPlant {
                field: "piezo.dac_bits",
                value: f64::from(self.dac_bits),
                expected: "1..=24 (the DAC word has 20 code bits on the rig)",
            });
        }
        if self.start_code > self.max_code() {
            return Err(SimError::InvalidPlant {
                field: "piezo.start_code",
                value: f64::from(self.start_code),
                expected: "at most 2^dac_bits - 1",
            });
        }
        Ok(())
    }
}

impl Default for PiezoPlantConfig {
    fn default() -> Self {
        Self::default_rig()
    }
}

/// The piezo's true state.
#[derive(Debug, Clone)]
pub struct PiezoPlant {
    config: PiezoPlantConfig,
    /// DAC code in force.
    code: u32,
    /// Position the drive pulls towards (the code's steady state), nm.
    drive_nm: f64,
    /// Position at `at_us`, nm.
    position_nm: f64,
    /// Time of `position_nm`, us.
    at_us: u64,
    /// DAC writes received.
    writes: u64,
}

impl PiezoPlant {
    /// A piezo settled at its start code at `now_us`.
    pub fn new(config: PiezoPlantConfig, now_us: u64) -> Self {
        let drive_nm = config.code_to_nm(config.start_code);
        PiezoPlant {
            config,
            code: config.start_code.min(config.max_code()),
            drive_nm,
            position_nm: drive_nm,
            at_us: now_us,
            writes: 0,
        }
    }

    /// Integrates the lag up to `now_us` (earlier times are ignored: time never runs back).
    pub fn advance_to(&mut self, now_us: u64) {
        if now_us <= self.at_us {
            return;
        }
        let dt_us = (now_us - self.at_us) as f64;
        self.position_nm = if self.config.tau_us > 0.0 {
            self.drive_nm + (self.position_nm - self.drive_nm) * (-dt_us / self.config.tau_us).exp()
        } else {
            self.drive_nm
        };
        self.at_us = now_us;
    }

    /// The DAC output changes to `code` at `now_us`.
    pub fn set_code(&mut self, code: u32, now_us: u64) {
        self.advance_to(now_us);
        self.code = code.min(self.config.max_code());
        self.drive_nm = self.config.code_to_nm(self.code);
        self.writes += 1;
    }

    /// True position at the last time advanced to, nm.
    pub fn position_nm(&self) -> f64 {
        self.position_nm
    }

    /// DAC code in force.
    pub fn code(&self) -> u32 {
        self.code
    }

    /// Where the present code drives the piezo, nm.
    pub fn drive_nm(&self) -> f64 {
        self.drive_nm
    }

    /// DAC writes received.
    pub fn writes(&self) -> u64 {
        self.writes
    }

    /// The parameters.
    pub fn config(&self) -> &PiezoPlantConfig {
        &self.config
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CFG: PiezoPlantConfig = PiezoPlantConfig::default_rig();

    #[test]
    fn step_response_reaches_63_2_percent_at_tau() {
        let mut p = PiezoPlant::new(CFG, 0);
        let code = CFG.max_code() / 2;
        p.set_code(code, 0);
        let target = p.drive_nm();
        assert!((target - 50_000.0).abs() < 0.1, "{target}");
        p.advance_to(1_000);
        let frac = p.position_nm() / target;
        let expected = 1.0 - (-1.0f64).exp(); // 0.632..
        assert!(
            (frac - expected).abs() / expected < 0.01,
            "fraction {frac} at tau"
        );
        assert!((frac - 0.632).abs() < 0.001);
        // Settled after 20 tau to far better than a nanometre.
        p.advance_to(20_000);
        assert!((p.position_nm() - target).abs() < 1e-3);
    }

    #[test]
    fn integration_does_not_depend_on_step_size() {
        let mut coarse = PiezoPlant::new(CFG, 0);
        let mut fine = PiezoPlant::new(CFG, 0);
        coarse.set_code(700_000, 10);
        fine.set_code(700_000, 10);
        coarse.advance_to(2_345);
        for t in 11..=2_345 {
            fine.advance_to(t);
        }
        assert!((coarse.position_nm() - fine.position_nm()).abs() < 1e-6);
        // Going back in time changes nothing.
        fine.advance_to(100);
        assert!((coarse.position_nm() - fine.position_nm()).abs() < 1e-6);
    }

    #[test]
    fn dac_quantisation_is_range_over_2_pow_20() {
        let lsb = CFG.lsb_nm();
        assert!((lsb - 100_000.0 / 1_048_575.0).abs() < 1e-12);
        assert!((lsb - 0.095_367).abs() < 1e-5, "{lsb}");
        let mut p = PiezoPlant::new(CFG, 0);
        p.set_code(524_288, 0);
        let a = p.drive_nm();
        p.set_code(524_289, 0);
        let b = p.drive_nm();
        assert!(((b - a) - lsb).abs() < 1e-9);
        assert_eq!(CFG.code_to_nm(CFG.max_code()), 100_000.0);
        // Codes above full scale are clamped, not wrapped.
        p.set_code(u32::MAX, 5);
        assert_eq!(p.code(), 1_048_575);
        assert_eq!(p.writes(), 3);
    }

    #[test]
    fn zero_tau_follows_at_once_and_bad_parameters_are_refused() {
        let mut p = PiezoPlant::new(PiezoPlantConfig { tau_us: 0.0, ..CFG }, 0);
        p.set_code(1_000, 0);
        p.advance_to(1);
        assert_eq!(p.position_nm(), CFG.code_to_nm(1_000));
        for bad in [
            PiezoPlantConfig {
                tau_us: -1.0,
                ..CFG
            },
            PiezoPlantConfig {
                range_nm: f64::INFINITY,
                ..CFG
            },
            PiezoPlantConfig { dac_bits: 0, ..CFG },
            PiezoPlantConfig {
                start_code: 1 << 20,
                ..CFG
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        assert!(CFG.validate().is_ok());
    }
}
