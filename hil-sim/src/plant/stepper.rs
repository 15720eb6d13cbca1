//! The manipulator's z-axis: a microstepping motor on a lead screw with limit switches.
//!
//! Owns the carriage's true position, the motor's step count, and what the STEP,
//! DIR and ENABLE lines and the two limit switches mean. It must not know about
//! embedded-hal (see `peripherals.rs`) or the controller.
//!
//! Coordinates: nanometres with 0 at the low limit switch's edge, so a controller that
//! homes on that switch reads the same positions as the plant (to within one microstep
//! and the backlash). The low switch is closed below `limit_low_nm`, the high one above
//! `limit_high_nm` (the edge position itself reads open: it is the first open position
//! a controller finds when it backs off the switch); the hard stops lie beyond.
//!
//! One STEP rising edge moves the motor one microstep in the DIR direction (DIR high =
//! +nm), if the driver is enabled. The carriage follows the motor through a backlash
//! dead band of `backlash_nm`. A step that would push the carriage through a hard stop
//! is lost (the motor stalls). Steps closer together than the motor's top speed allows
//! are executed but counted as overspeed: on a real motor they would stall it.

use crate::error::SimError;

/// Parameters of the stepper plant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepperPlantConfig {
    /// Carriage travel per microstep, nm.
    pub nm_per_step: f64,
    /// Low hard stop, nm.
    pub hard_stop_low_nm: f64,
    /// High hard stop, nm.
    pub hard_stop_high_nm: f64,
    /// The low limit switch is closed while the carriage is below this, nm.
    pub limit_low_nm: f64,
    /// The high limit switch is closed while the carriage is above this, nm.
    pub limit_high_nm: f64,
    /// Dead band between motor and carriage on a reversal, nm.
    pub backlash_nm: f64,
    /// Fastest the motor follows, nm/s (its shortest step interval is `nm_per_step / this`).
    pub max_speed_nm_per_s: f64,
    /// Carriage position at power-up, nm.
    pub start_nm: f64,
}

impl StepperPlantConfig {
    /// The rig's manipulator (MP-285-like): 40 nm microsteps, 2.9 mm/s, 25 mm of travel
    /// between the limit switches' edges (plus 5 um to each hard stop), no backlash,
    /// starting unreferenced 3 mm above the low switch.
    pub const fn default_rig() -> Self {
        StepperPlantConfig {
            nm_per_step: 40.0,
            hard_stop_low_nm: -5_000.0,
            hard_stop_high_nm: 25_010_000.0,
            limit_low_nm: 0.0,
            limit_high_nm: 25_005_000.0,
            backlash_nm: 0.0,
            max_speed_nm_per_s: 2_900_000.0,
            start_nm: 3_000_000.0,
        }
    }

    /// Shortest interval between steps the motor follows, us.
    pub fn min_step_interval_us(&self) -> f64 {
        self.nm_per_step / self.max_speed_nm_per_s * 1e6
    }

    /// Checks the parameters can be simulated.
    pub fn validate(&self) -> Result<(), SimError> {
        let positive = |field, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(SimError::InvalidPlant {
                    field,
                    value,
                    expected: "a finite number > 0",
                })
            }
        };
        positive("stepper.nm_per_step", self.nm_per_step)?;
        positive("stepper.max_speed_nm_per_s", self.max_speed_nm_per_s)?;
        if !(self.backlash_nm.is_finite() && self.backlash_nm >= 0.0) {
            return Err(SimError::InvalidPlant {
                field: "stepper.backlash_nm",
                value: self.backlash_nm,
                expected: "a finite number >= 0",
            });
        }
        let ordered = [
            ("stepper.hard_stop_low_nm", self.hard_stop_low_nm),
            ("stepper.limit_low_nm", self.limit_low_nm),
            ("stepper.limit_high_nm", self.limit_high_nm),
            ("stepper.hard_stop_high_nm", self.hard_stop_high_nm),
        ];
        for pair in ordered.windows(2) {
            let (_, low) = pair[0];
            let (field, value) = pair[1];
            if !(value.is_finite() && value > low) {
                return Err(SimError::InvalidPlant {
                    field,
                    value,
                    expected: "finite and above the previous of hard_stop_low < limit_low < limit_high < hard_stop_high",
                });
            }
        }
        if !(self.start_nm >= self.hard_stop_low_nm && self.start_nm <= self.hard_stop_high_nm) {
            return Err(SimError::InvalidPlant {
                field: "stepper.start_nm",
                value: self.start_nm,
                expected: "between the hard stops",
            });
        }
        Ok(())
    }
}

impl Default for StepperPlantConfig {
    fn default() -> Self {
        Self::default_rig()
    }
}

/// Counters of what the motor was asked to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StepCounters {
    /// Step pulses that moved the motor.
    pub executed: u64,
    /// Step pulses lost against a hard stop.
    pub lost: u64,
    /// Step pulses ignored because the driver was disabled.
    pub while_disabled: u64,
    /// Step pulses that came faster than the motor follows.
    pub overspeed: u64,
    /// Shortest interval seen between two step pulses, us.
    pub min_interval_us: Option<u64>,
}

/// The manipulator's true state and its control lines.
#[derive(Debug, Clone)]
pub struct StepperPlant {
    config: StepperPlantConfig,
    /// Shortest step interval the motor follows, less 1 us of slack for the
    /// controller's integer-microsecond step times.
    overspeed_below_us: f64,
    /// Net microsteps turned since power-up (+ = DIR high).
    motor_steps: i64,
    /// Carriage position, nm.
    carriage_nm: f64,
    dir_high: bool,
    enabled: bool,
    step_high: bool,
    last_step_us: Option<u64>,
    counters: StepCounters,
}

impl StepperPlant {
    /// A stepper at `config.start_nm`, driver disabled, all lines low.
    pub fn new(config: StepperPlantConfig) -> Self {
        StepperPlant {
            config,
            overspeed_below_us: config.min_step_interval_us() - 1.0,
            motor_steps: 0,
            carriage_nm: config.start_nm,
            dir_high: false,
            enabled: false,
            step_high: false,
            last_step_us: None,
            counters: StepCounters::default(),
        }
    }

    fn motor_nm(&self) -> f64 {
        self.config.start_nm + self.motor_steps as f64 * self.config.nm_per_step
    }

    /// The STEP line goes to `high` at `now_us`; a rising edge takes one microstep.
    pub fn set_step(&mut self, high: bool, now_us: u64) {
        let rising = high && !self.step_high;
        self.step_high = high;
        if rising {
            self.step(now_us);
        }
    }

    /// The DIR line goes to `high` (high = +nm).
    pub fn set_dir(&mut self, high: bool) {
        self.dir_high = high;
    }

    /// The ENABLE line goes to `high` (high = driver enabled).
    pub fn set_enable(&mut self, high: bool) {
        self.enabled = high;
    }

    fn step(&mut self, now_us: u64) {
        if !self.enabled {
            self.counters.while_disabled += 1;
            return;
        }
        if let Some(last) = self.last_step_us {
            let dt_us = now_us.saturating_sub(last);
            if (dt_us as f64) < self.overspeed_below_us {
                self.counters.overspeed += 1;
            }
            self.counters.min_interval_us = Some(
                self.counters
                    .min_interval_us
                    .map_or(dt_us, |m| m.min(dt_us)),
            );
        }
        self.last_step_us = Some(now_us);
        let delta: i64 = if self.dir_high { 1 } else { -1 };
        let motor_nm = self.motor_nm() + delta as f64 * self.config.nm_per_step;
        let half = self.config.backlash_nm / 2.0;
        let carriage_nm = self.carriage_nm.clamp(motor_nm - half, motor_nm + half);
        if carriage_nm < self.config.hard_stop_low_nm || carriage_nm > self.config.hard_stop_high_nm
        {
            self.counters.lost += 1;
            return;
        }
        self.motor_steps += delta;
        self.carriage_nm = carriage_nm;
        self.counters.executed += 1;
    }

    /// Whether the low limit switch is closed.
    pub fn limit_low_closed(&self) -> bool {
        self.carriage_nm < self.config.limit_low_nm
    }

    /// Whether the high limit switch is closed.
    pub fn limit_high_closed(&self) -> bool {
        self.carriage_nm > self.config.limit_high_nm
    }

    /// True carriage position, nm.
    pub fn position_nm(&self) -> f64 {
        self.carriage_nm
    }

    /// Net microsteps turned since power-up.
    pub fn motor_steps(&self) -> i64 {
        self.motor_steps
    }

    /// Whether the driver is enabled.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Step counters since power-up.
    pub fn counters(&self) -> StepCounters {
        self.counters
    }

    /// The parameters.
    pub fn config(&self) -> &StepperPlantConfig {
        &self.config
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CFG: StepperPlantConfig = StepperPlantConfig::default_rig();

    /// `n` steps in direction `up`, `interval_us` apart, from `t0`; returns the next time.
    fn pulses(p: &mut StepperPlant, up: bool, n: u64, t0: u64, interval_us: u64) -> u64 {
        p.set_dir(up);
        let mut t = t0;
        for _ in 0..n {
            p.set_step(true, t);
            p.set_step(false, t);
            t += interval_us;
        }
        t
    }

    #[test]
    fn forty_nm_per_rising_edge_in_the_dir_direction() {
        let mut p = StepperPlant::new(CFG);
        p.set_enable(true);
        let t = pulses(&mut p, true, 1_000, 0, 20);
        assert_eq!(p.position_nm(), 3_040_000.0);
        pulses(&mut p, false, 250, t, 20);
        assert_eq!(p.position_nm(), 3_030_000.0);
        assert_eq!(p.motor_steps(), 750);
        // Holding STEP high, or lowering it, is not a step.
        p.set_step(true, 100_000);
        p.set_step(true, 100_100);
        p.set_step(false, 100_200);
        assert_eq!(p.counters().executed, 1_251);
        assert_eq!(p.counters().overspeed, 0);
        assert_eq!(p.counters().min_interval_us, Some(20));
    }

    #[test]
    fn disabled_driver_ignores_steps() {
        let mut p = StepperPlant::new(CFG);
        pulses(&mut p, true, 10, 0, 100);
        assert_eq!(p.position_nm(), CFG.start_nm);
        assert_eq!(p.counters().while_disabled, 10);
        assert_eq!(p.counters().executed, 0);
    }

    #[test]
    fn overspeed_is_recorded_above_2_9_mm_per_s() {
        // 40 nm / 2.9 mm/s = 13.79 us per step; the controller's integer-us
        // step times alternate 13 and 14 us at full speed and must not count.
        assert!((CFG.min_step_interval_us() - 13.793).abs() < 1e-3);
        let mut p = StepperPlant::new(CFG);
        p.set_enable(true);
        let t = pulses(&mut p, true, 100, 0, 13);
        assert_eq!(p.counters().overspeed, 0);
        // The first of these comes 13 us after the last slow one; the other 99 are 10 us apart.
        pulses(&mut p, true, 100, t, 10);
        assert_eq!(p.counters().overspeed, 99);
        assert_eq!(p.counters().min_interval_us, Some(10));
    }

    #[test]
    fn limit_switches_close_at_the_ends_and_hard_stops_lose_steps() {
        let mut p = StepperPlant::new(StepperPlantConfig {
            start_nm: 400.0,
            ..CFG
        });
        p.set_enable(true);
        assert!(!p.limit_low_closed());
        let t = pulses(&mut p, false, 9, 0, 20);
        assert_eq!(p.position_nm(), 40.0);
        assert!(!p.limit_low_closed());
        let t = pulses(&mut p, false, 1, t, 20);
        assert_eq!(p.position_nm(), 0.0);
        assert!(!p.limit_low_closed(), "the edge itself reads open");
        let t = pulses(&mut p, false, 1, t, 20);
        assert!(p.limit_low_closed(), "closed one step past the edge");
        // 5 um of overtravel to the hard stop = 125 steps, then steps are lost.
        pulses(&mut p, false, 199, t, 20);
        assert_eq!(p.position_nm(), -5_000.0);
        assert_eq!(p.counters().lost, 75);
        assert!(p.limit_low_closed());

        let mut p = StepperPlant::new(StepperPlantConfig {
            start_nm: 25_004_960.0,
            ..CFG
        });
        p.set_enable(true);
        let t = pulses(&mut p, true, 1, 0, 20);
        assert!(!p.limit_high_closed());
        pulses(&mut p, true, 1, t, 20);
        assert!(p.limit_high_closed());
    }

    #[test]
    fn backlash_dead_band_on_reversal() {
        let mut p = StepperPlant::new(StepperPlantConfig {
            backlash_nm: 2_000.0,
            ..CFG
        });
        p.set_enable(true);
        // Going up, the carriage trails the motor by half the band once engaged.
        let t = pulses(&mut p, true, 100, 0, 20);
        assert_eq!(p.position_nm(), 3_000_000.0 + 4_000.0 - 1_000.0);
        // Reversing: the first 2 um (50 steps) of motor travel do not move it.
        let t = pulses(&mut p, false, 50, t, 20);
        assert_eq!(p.position_nm(), 3_003_000.0);
        pulses(&mut p, false, 10, t, 20);
        assert_eq!(p.position_nm(), 3_002_600.0);
    }

    #[test]
    fn bad_geometry_is_refused() {
        assert!(CFG.validate().is_ok());
        let swapped = StepperPlantConfig {
            limit_high_nm: -1.0,
            ..CFG
        };
        assert!(matches!(
            swapped.validate(),
            Err(SimError::InvalidPlant {
                field: "stepper.limit_high_nm",
                ..
            })
        ));
        let outside = StepperPlantConfig {
            start_nm: 30_000_000.0,
            ..CFG
        };
        assert!(outside.validate().is_err());
        let zero = StepperPlantConfig {
            nm_per_step: 0.0,
            ..CFG
        };
        assert!(zero.validate().is_err());
    }
}
