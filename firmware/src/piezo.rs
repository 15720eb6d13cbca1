//! The piezo axis: a slew-rate limited setpoint on the DAC, settled against the sensor.
//!
//! The setpoint moves toward the target at the axis speed, recomputed every
//! `update_period_us` from the time since the move started (exact integer
//! arithmetic, so no rounding accumulates), and each update writes the DAC; the first
//! update is written when the move starts, so a move's first step needs no wait. A
//! move is done when the setpoint equals the target and the sensor has read
//! within `settle_tolerance_nm` of it for `settle_time_us`. This module owns
//! the DAC and the sensor; it does not know about the link or the watchdog
//! (the controller tells it to stop).

use embedded_hal::spi::SpiDevice;
use heapless::Deque;
use zfocus_protocol::{Axis, AxisInfo, AxisKind, AxisStatus, ErrorCode, Event, Fault, FaultSet};

use crate::dac::{Dac20, DAC_MAX_CODE};
use crate::limits;
use crate::sensor::PositionSensor;
use crate::time::{Duration, Instant};

/// The piezo's hardware: the DAC's SPI device and the position sensor.
pub struct PiezoHw<SPI, SENS> {
    /// SPI device of the 20-bit DAC (chip select owned by the device).
    pub spi: SPI,
    /// Position readback.
    pub sensor: SENS,
}

/// Configuration of the piezo axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PiezoConfig {
    /// Travel at full DAC scale, nm (code `2^20-1` drives the piezo to this position).
    pub range_nm: i32,
    /// Lower soft limit, nm.
    pub min_nm: i32,
    /// Upper soft limit, nm.
    pub max_nm: i32,
    /// Slew rate at boot, nm/s.
    pub default_speed_nm_per_s: u32,
    /// Highest slew rate `SetSpeed` accepts, nm/s.
    pub max_speed_nm_per_s: u32,
    /// Time between setpoint updates (DAC writes and sensor reads), us.
    pub update_period_us: u32,
    /// How close the readback must be to the target to count as settled, nm.
    pub settle_tolerance_nm: i32,
    /// How long the readback must stay within tolerance, us.
    pub settle_time_us: u32,
}

impl PiezoConfig {
    /// The rig's piezo: 100 um, 1 mm/s default slew, 10 mm/s max, 100 us updates, 5 nm / 2 ms settling.
    pub const fn default_rig() -> Self {
        PiezoConfig {
            range_nm: 100_000,
            min_nm: 0,
            max_nm: 100_000,
            default_speed_nm_per_s: 1_000_000,
            max_speed_nm_per_s: 10_000_000,
            update_period_us: 100,
            settle_tolerance_nm: 5,
            settle_time_us: 2_000,
        }
    }

    /// The same configuration with unworkable values replaced by the nearest workable ones
    /// (range, period and max speed at least 1, default speed within `1..=max`, tolerance >= 0).
    pub(crate) fn sanitized(self) -> Self {
        let max_speed = self.max_speed_nm_per_s.max(1);
        PiezoConfig {
            range_nm: self.range_nm.max(1),
            max_speed_nm_per_s: max_speed,
            default_speed_nm_per_s: self.default_speed_nm_per_s.clamp(1, max_speed),
            update_period_us: self.update_period_us.max(1),
            settle_tolerance_nm: self.settle_tolerance_nm.max(0),
            ..self
        }
    }
}

/// DAC code for a setpoint: `round(setpoint_nm * (2^20-1) / range_nm)`, clamped to the DAC's range.
pub(crate) fn code_for_nm(setpoint_nm: i32, range_nm: i32) -> u32 {
    let range = i64::from(range_nm.max(1));
    let num = i64::from(setpoint_nm) * i64::from(DAC_MAX_CODE);
    // Round half up; the setpoint is clamped to >= 0 first so the division floors correctly.
    let code = (num.max(0) * 2 + range) / (2 * range);
    // The clamp makes the conversion lossless.
    code.clamp(0, i64::from(DAC_MAX_CODE)) as u32
}

/// What the setpoint is doing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Motion {
    /// Holding the setpoint; the move (if any) is done.
    Idle,
    /// Slewing from `from_nm` (the setpoint at `started`) toward the target.
    Slewing {
        from_nm: i32,
        started: Instant,
        next_update: Instant,
    },
    /// At the target; waiting for the readback to stay within tolerance.
    Settling {
        in_tolerance_since: Option<Instant>,
        next_check: Instant,
    },
}

/// The piezo axis state.
pub(crate) struct Piezo<SPI, SENS> {
    dac: Dac20<SPI>,
    sensor: SENS,
    cfg: PiezoConfig,
    /// Last setpoint written to the DAC, nm.
    setpoint_nm: i32,
    target_nm: i32,
    speed_nm_per_s: u32,
    /// Last sensor reading, nm.
    readback_nm: i32,
    last_read: Instant,
    faults: FaultSet,
    motion: Motion,
    /// Whether the present move ends with `MoveDone` (host moves do; focus-lock corrections,
    /// 100 a second, do not).
    report_done: bool,
    events: Deque<Event, 4>,
}

impl<SPI: SpiDevice, SENS: PositionSensor> Piezo<SPI, SENS> {
    /// Takes the hardware and drives the setpoint to 0 nm (clamped into the soft limits).
    pub(crate) fn new(cfg: PiezoConfig, hw: PiezoHw<SPI, SENS>, now: Instant) -> Self {
        let cfg = cfg.sanitized();
        let start = 0i32.clamp(cfg.min_nm.min(cfg.max_nm), cfg.max_nm.max(cfg.min_nm));
        let mut piezo = Piezo {
            dac: Dac20::new(hw.spi),
            sensor: hw.sensor,
            cfg,
            setpoint_nm: start,
            target_nm: start,
            speed_nm_per_s: cfg.default_speed_nm_per_s,
            readback_nm: start,
            last_read: now,
            faults: FaultSet::EMPTY,
            motion: Motion::Idle,
            report_done: true,
            events: Deque::new(),
        };
        if piezo.write_setpoint(start).is_ok() {
            piezo.read_sensor(now);
        }
        piezo
    }

    /// Static description.
    pub(crate) fn info(&self) -> AxisInfo {
        // One LSB in picometres: range * 1000 / (2^20 - 1), rounded.
        let lsb_pm = (i64::from(self.cfg.range_nm) * 1_000 * 2 + i64::from(DAC_MAX_CODE))
            / (2 * i64::from(DAC_MAX_CODE));
        AxisInfo {
            axis: Axis::Piezo,
            kind: AxisKind::Piezo,
            min_nm: self.cfg.min_nm,
            max_nm: self.cfg.max_nm,
            resolution_pm: u32::try_from(lsb_pm).unwrap_or(u32::MAX),
            max_speed_nm_per_s: self.cfg.max_speed_nm_per_s,
            needs_homing: false,
        }
    }

    /// Present state (position is the last sensor reading).
    pub(crate) fn status(&self) -> AxisStatus {
        AxisStatus {
            position_nm: self.readback_nm,
            target_nm: self.target_nm,
            speed_nm_per_s: self.speed_nm_per_s,
            moving: self.motion != Motion::Idle,
            homed: true,
            fault: self.faults.iter().next(),
        }
    }

    /// Latched faults.
    pub(crate) fn faults(&self) -> FaultSet {
        self.faults
    }

    /// Whether the setpoint is slewing (what the watchdog guards).
    pub(crate) fn is_slewing(&self) -> bool {
        matches!(self.motion, Motion::Slewing { .. })
    }

    /// Last setpoint written to the DAC, nm.
    pub(crate) fn setpoint_nm(&self) -> i32 {
        self.setpoint_nm
    }

    /// Where the present or last move goes, nm.
    pub(crate) fn target_nm(&self) -> i32 {
        self.target_nm
    }

    /// Soft limits `(min, max)`, nm.
    pub(crate) fn limits_nm(&self) -> (i32, i32) {
        (self.cfg.min_nm, self.cfg.max_nm)
    }

    /// Like [`Piezo::move_to`], but the move ends without `MoveDone` (focus-lock corrections).
    pub(crate) fn move_quietly(&mut self, target_nm: i32, now: Instant) -> Result<(), ErrorCode> {
        self.move_to(target_nm, now)?;
        self.report_done = false;
        Ok(())
    }

    /// Moves the setpoint and the target by `delta_nm` at once (clamped into the soft
    /// limits), writing the DAC now; a slew in progress goes on from the new setpoint. The
    /// focus lock's walk-back while the manipulator takes over: each manipulator step is
    /// matched in the same poll, so the focus drive (piezo plus manipulator) stays put.
    pub(crate) fn shift_quietly(&mut self, delta_nm: i32, now: Instant) -> Result<(), ErrorCode> {
        if let Some(f) = self.faults.iter().next() {
            return Err(ErrorCode::FaultLatched(f));
        }
        let (lo, hi) = (
            self.cfg.min_nm.min(self.cfg.max_nm),
            self.cfg.max_nm.max(self.cfg.min_nm),
        );
        let setpoint = self.setpoint_nm.saturating_add(delta_nm).clamp(lo, hi);
        let target = self.target_nm.saturating_add(delta_nm).clamp(lo, hi);
        if self.write_setpoint(setpoint).is_err() {
            return Err(ErrorCode::Hardware);
        }
        self.move_quietly(target, now)
    }

    /// Next event, if any.
    pub(crate) fn take_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    /// Starts a move to `target_nm`; retargets a move in progress.
    pub(crate) fn move_to(&mut self, target_nm: i32, now: Instant) -> Result<(), ErrorCode> {
        if let Some(f) = self.faults.iter().next() {
            return Err(ErrorCode::FaultLatched(f));
        }
        let target_nm = limits::within(target_nm, self.cfg.min_nm, self.cfg.max_nm)?;
        self.target_nm = target_nm;
        self.report_done = true;
        let next = now + self.period();
        let settling = Motion::Settling {
            in_tolerance_since: None,
            next_check: next,
        };
        if target_nm == self.setpoint_nm {
            self.motion = settling;
            return Ok(());
        }
        // The slew's first update is written now rather than one update period later
        // (issue 23: a lock correction reaches the piezo with the measurement, not
        // `update_period_us` after it). The slew then leads its start by one period, so
        // each write still moves the setpoint at most `speed x update_period` on.
        let from_nm = self.setpoint_nm;
        let first = self.slew_setpoint(from_nm, Duration::from_micros(0));
        if self.write_setpoint(first).is_err() {
            return Err(ErrorCode::Hardware);
        }
        self.motion = if first == target_nm {
            settling
        } else {
            Motion::Slewing {
                from_nm,
                started: now,
                next_update: next,
            }
        };
        Ok(())
    }

    /// Starts a move by `delta_nm` from the present target.
    pub(crate) fn move_by(&mut self, delta_nm: i32, now: Instant) -> Result<(), ErrorCode> {
        if let Some(f) = self.faults.iter().next() {
            return Err(ErrorCode::FaultLatched(f));
        }
        let target_nm =
            limits::offset_within(self.target_nm, delta_nm, self.cfg.min_nm, self.cfg.max_nm)?;
        self.move_to(target_nm, now)
    }

    /// Sets the slew rate of subsequent moves.
    pub(crate) fn set_speed(&mut self, nm_per_s: u32) -> Result<(), ErrorCode> {
        self.speed_nm_per_s = limits::speed(nm_per_s, self.cfg.max_speed_nm_per_s)?;
        Ok(())
    }

    /// Holds the present setpoint; the axis then settles there.
    pub(crate) fn stop(&mut self, now: Instant) {
        if self.motion == Motion::Idle {
            return;
        }
        self.target_nm = self.setpoint_nm;
        self.motion = Motion::Settling {
            in_tolerance_since: None,
            next_check: now + self.period(),
        };
    }

    /// Stops at the present setpoint and latches `fault` (no settling, no MoveDone).
    pub(crate) fn halt_with(&mut self, fault: Fault) {
        self.target_nm = self.setpoint_nm;
        self.motion = Motion::Idle;
        self.faults.insert(fault);
    }

    /// Clears faults whose cause is gone; a hardware fault is cleared only if the DAC and sensor work again.
    pub(crate) fn clear_faults(&mut self, now: Instant) -> Result<(), ErrorCode> {
        for f in self.faults.iter() {
            if f == Fault::Hardware {
                let dac_ok = self
                    .dac
                    .write_code(code_for_nm(self.setpoint_nm, self.cfg.range_nm))
                    .is_ok();
                let sensor_ok = match self.sensor.read_position_nm() {
                    Ok(p) => {
                        self.readback_nm = p;
                        self.last_read = now;
                        true
                    }
                    Err(_) => false,
                };
                if !(dac_ok && sensor_ok) {
                    // Other faults are cleared anyway; this one stays.
                    self.faults = FaultSet::EMPTY;
                    self.faults.insert(Fault::Hardware);
                    return Err(ErrorCode::FaultPersists(Fault::Hardware));
                }
            }
        }
        self.faults = FaultSet::EMPTY;
        Ok(())
    }

    /// Reads the sensor now if the last reading is older than one update period.
    pub(crate) fn refresh(&mut self, now: Instant) {
        if now - self.last_read >= self.period() || now < self.last_read {
            self.read_sensor(now);
        }
    }

    /// Earliest instant at which [`Piezo::poll`] has work.
    pub(crate) fn poll_at(&self) -> Option<Instant> {
        match self.motion {
            Motion::Idle => None,
            Motion::Slewing { next_update, .. } => Some(next_update),
            Motion::Settling { next_check, .. } => Some(next_check),
        }
    }

    /// Runs the setpoint update and the settle check due by `now`.
    pub(crate) fn poll(&mut self, now: Instant) {
        match self.motion {
            Motion::Idle => self.refresh(now),
            Motion::Slewing {
                from_nm,
                started,
                next_update,
            } => {
                if now < next_update {
                    return;
                }
                let setpoint = self.slew_setpoint(from_nm, now - started);
                if self.write_setpoint(setpoint).is_err() || !self.read_sensor(now) {
                    return;
                }
                let next = self.next_tick(next_update, now);
                if setpoint == self.target_nm {
                    self.motion = Motion::Settling {
                        in_tolerance_since: None,
                        next_check: next,
                    };
                    self.settle_check(now, next);
                } else {
                    self.motion = Motion::Slewing {
                        from_nm,
                        started,
                        next_update: next,
                    };
                }
            }
            Motion::Settling { next_check, .. } => {
                if now < next_check {
                    return;
                }
                if !self.read_sensor(now) {
                    return;
                }
                let next = self.next_tick(next_check, now);
                self.settle_check(now, next);
            }
        }
    }

    /// With a fresh reading at `now`, advances the settle timer; emits MoveDone when settled.
    fn settle_check(&mut self, now: Instant, next_check: Instant) {
        let Motion::Settling {
            in_tolerance_since, ..
        } = self.motion
        else {
            return;
        };
        let error = i64::from(self.readback_nm) - i64::from(self.target_nm);
        if error.abs() > i64::from(self.cfg.settle_tolerance_nm) {
            self.motion = Motion::Settling {
                in_tolerance_since: None,
                next_check,
            };
            return;
        }
        let since = in_tolerance_since.unwrap_or(now);
        if now - since >= Duration::from_micros(u64::from(self.cfg.settle_time_us)) {
            self.motion = Motion::Idle;
            if self.report_done {
                self.push_event(Event::MoveDone {
                    axis: Axis::Piezo,
                    position_nm: self.readback_nm,
                });
            }
        } else {
            self.motion = Motion::Settling {
                in_tolerance_since: Some(since),
                next_check,
            };
        }
    }

    /// The slew-limited setpoint `elapsed` after a slew from `from_nm` started: the travel
    /// of `elapsed` plus one update period (the first update is written at the start).
    fn slew_setpoint(&self, from_nm: i32, elapsed: Duration) -> i32 {
        let lead_us = elapsed
            .as_micros()
            .saturating_add(u64::from(self.cfg.update_period_us.max(1)));
        let travel = u64::from(self.speed_nm_per_s).saturating_mul(lead_us) / 1_000_000;
        let distance = i64::from(self.target_nm) - i64::from(from_nm);
        let step = i64::try_from(travel)
            .unwrap_or(i64::MAX)
            .min(distance.abs());
        let setpoint = i64::from(from_nm) + step * distance.signum();
        // Between from and target, both i32.
        i32::try_from(setpoint).unwrap_or(self.target_nm)
    }

    /// The update after `scheduled`, never in the past of `now`.
    fn next_tick(&self, scheduled: Instant, now: Instant) -> Instant {
        let next = scheduled + self.period();
        if next > now {
            next
        } else {
            now + self.period()
        }
    }

    fn period(&self) -> Duration {
        Duration::from_micros(u64::from(self.cfg.update_period_us))
    }

    /// Writes the DAC; on failure latches a hardware fault and stops.
    fn write_setpoint(&mut self, setpoint_nm: i32) -> Result<(), ()> {
        match self
            .dac
            .write_code(code_for_nm(setpoint_nm, self.cfg.range_nm))
        {
            Ok(()) => {
                self.setpoint_nm = setpoint_nm;
                Ok(())
            }
            Err(_) => {
                self.hardware_fault();
                Err(())
            }
        }
    }

    /// Reads the sensor; on failure latches a hardware fault and stops. Returns success.
    fn read_sensor(&mut self, now: Instant) -> bool {
        match self.sensor.read_position_nm() {
            Ok(p) => {
                self.readback_nm = p;
                self.last_read = now;
                true
            }
            Err(_) => {
                self.last_read = now;
                self.hardware_fault();
                false
            }
        }
    }

    fn hardware_fault(&mut self) {
        let newly = !self.faults.contains(Fault::Hardware);
        self.halt_with(Fault::Hardware);
        if newly {
            self.push_event(Event::Fault {
                axis: Axis::Piezo,
                fault: Fault::Hardware,
            });
        }
    }

    fn push_event(&mut self, event: Event) {
        // Drained after every call, so the slots never fill; if they did, the oldest news goes.
        if self.events.is_full() {
            let _ = self.events.pop_front();
        }
        let _ = self.events.push_back(event);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{bench, piezo_hw, Shared, TestSensor, TestSpi};

    type TestPiezo = Piezo<TestSpi, TestSensor>;

    fn piezo() -> (TestPiezo, Shared) {
        let b = bench();
        let p = Piezo::new(
            PiezoConfig::default_rig(),
            piezo_hw(&b),
            Instant::from_micros(0),
        );
        (p, b)
    }

    /// Polls at every deadline up to `end_us`; returns the events with their times.
    fn run(p: &mut TestPiezo, end_us: u64) -> Vec<(u64, Event)> {
        let mut events = Vec::new();
        for _ in 0..1_000_000 {
            match p.poll_at() {
                Some(t) if t.as_micros() <= end_us => {
                    p.poll(t);
                    while let Some(e) = p.take_event() {
                        events.push((t.as_micros(), e));
                    }
                }
                _ => return events,
            }
        }
        panic!("poll_at did not advance");
    }

    #[test]
    fn code_mapping_zero_mid_full() {
        assert_eq!(code_for_nm(0, 100_000), 0);
        // 50_000 * 1_048_575 / 100_000 = 524_287.5, rounded half up.
        assert_eq!(code_for_nm(50_000, 100_000), 524_288);
        assert_eq!(code_for_nm(100_000, 100_000), 1_048_575);
        assert_eq!(code_for_nm(-5, 100_000), 0);
        assert_eq!(code_for_nm(i32::MAX, 100_000), DAC_MAX_CODE);
        assert_eq!(code_for_nm(1, 100_000), 10); // 10.48575 -> 10
    }

    #[test]
    fn boot_writes_zero() {
        let (p, b) = piezo();
        assert_eq!(b.borrow().codes, vec![0]);
        assert_eq!(p.status().position_nm, 0);
        assert!(!p.status().moving);
    }

    #[test]
    fn slews_at_speed_settles_and_reports_move_done() {
        let (mut p, b) = piezo();
        p.move_to(50_000, Instant::from_micros(0)).unwrap();
        assert!(p.status().moving);
        let events = run(&mut p, 100_000);
        // 1 mm/s for 50 um: 50 ms of slew, one update per 100 us, 100 nm each.
        let codes = b.borrow().codes.clone();
        assert_eq!(codes.len(), 1 + 500);
        assert_eq!(codes[1], code_for_nm(100, 100_000));
        assert_eq!(codes[250], code_for_nm(25_000, 100_000));
        assert_eq!(*codes.last().unwrap(), 524_288);
        // The first 100 nm written with the move: at the target at 49.9 ms; within
        // tolerance from then; settled 2 ms later.
        assert_eq!(
            events,
            vec![(
                51_900,
                Event::MoveDone {
                    axis: Axis::Piezo,
                    position_nm: 50_000
                }
            )]
        );
        let s = p.status();
        assert_eq!(
            (s.position_nm, s.target_nm, s.moving),
            (50_000, 50_000, false)
        );
        assert_eq!(p.poll_at(), None);
    }

    #[test]
    fn full_scale_and_back_to_zero() {
        let (mut p, b) = piezo();
        p.set_speed(10_000_000).unwrap();
        p.move_to(100_000, Instant::from_micros(0)).unwrap();
        run(&mut p, 20_000);
        assert_eq!(*b.borrow().codes.last().unwrap(), 1_048_575);
        p.move_to(0, Instant::from_micros(20_000)).unwrap();
        let events = run(&mut p, 60_000);
        assert_eq!(*b.borrow().codes.last().unwrap(), 0);
        assert!(matches!(
            events.last(),
            Some((_, Event::MoveDone { position_nm: 0, .. }))
        ));
    }

    #[test]
    fn retarget_mid_slew_starts_from_present_setpoint() {
        let (mut p, _b) = piezo();
        p.move_to(50_000, Instant::from_micros(0)).unwrap();
        // 10 ms at 1 mm/s, plus the first update written at the start: 10_100 nm.
        run(&mut p, 10_000);
        assert_eq!(p.setpoint_nm(), 10_100);
        // The retarget writes its first step back at once: 10_000 nm.
        p.move_to(5_000, Instant::from_micros(10_000)).unwrap();
        assert_eq!(p.setpoint_nm(), 10_000);
        run(&mut p, 12_000); // 2 ms back plus the first step: 8_000 nm
        assert_eq!(p.setpoint_nm(), 8_000);
        let events = run(&mut p, 40_000);
        assert_eq!(p.setpoint_nm(), 5_000);
        assert_eq!(events.len(), 1);
    }

    #[test]
    fn settling_waits_for_the_sensor() {
        let (mut p, b) = piezo();
        // The readback sits 6 nm off: outside the 5 nm tolerance, never settles.
        b.borrow_mut().sensor_offset_nm = 6;
        p.move_to(1_000, Instant::from_micros(0)).unwrap();
        assert!(run(&mut p, 20_000).is_empty());
        assert!(p.status().moving);
        // Back within tolerance at 20 ms: settles 2 ms after the first good reading.
        b.borrow_mut().sensor_offset_nm = -5;
        let events = run(&mut p, 30_000);
        assert_eq!(events.len(), 1);
        assert_eq!(events[0].0, 22_100);
        assert_eq!(
            events[0].1,
            Event::MoveDone {
                axis: Axis::Piezo,
                position_nm: 995
            }
        );
    }

    #[test]
    fn out_of_range_is_refused_without_a_dac_write() {
        let (mut p, b) = piezo();
        let err = ErrorCode::OutOfRange {
            min_nm: 0,
            max_nm: 100_000,
        };
        assert_eq!(p.move_to(100_001, Instant::from_micros(0)), Err(err));
        assert_eq!(p.move_to(-1, Instant::from_micros(0)), Err(err));
        assert_eq!(p.move_by(i32::MAX, Instant::from_micros(0)), Err(err));
        assert_eq!(p.move_by(i32::MIN, Instant::from_micros(0)), Err(err));
        run(&mut p, 100_000);
        assert_eq!(b.borrow().codes.len(), 1);
        assert_eq!(p.status().target_nm, 0);
    }

    #[test]
    fn stop_holds_the_present_setpoint() {
        let (mut p, _b) = piezo();
        p.move_to(50_000, Instant::from_micros(0)).unwrap();
        // 3 ms at 1 mm/s, the first update written at the start: 3_100 nm.
        run(&mut p, 3_000);
        p.stop(Instant::from_micros(3_050));
        let events = run(&mut p, 20_000);
        assert_eq!(p.setpoint_nm(), 3_100);
        assert_eq!(p.status().target_nm, 3_100);
        assert_eq!(
            events.last().map(|e| e.1),
            Some(Event::MoveDone {
                axis: Axis::Piezo,
                position_nm: 3_100
            })
        );
    }

    #[test]
    fn speed_limits() {
        let (mut p, _b) = piezo();
        let err = Err(ErrorCode::InvalidSpeed {
            max_nm_per_s: 10_000_000,
        });
        assert_eq!(p.set_speed(0), err);
        assert_eq!(p.set_speed(10_000_001), err);
        assert_eq!(p.set_speed(10_000_000), Ok(()));
        assert_eq!(p.status().speed_nm_per_s, 10_000_000);
    }

    #[test]
    fn bus_errors_latch_a_hardware_fault() {
        let (mut p, b) = piezo();
        p.move_to(10_000, Instant::from_micros(0)).unwrap();
        run(&mut p, 1_000);
        b.borrow_mut().spi_fail = true;
        let events = run(&mut p, 5_000);
        assert_eq!(
            events,
            vec![(
                1_100,
                Event::Fault {
                    axis: Axis::Piezo,
                    fault: Fault::Hardware
                }
            )]
        );
        assert_eq!(p.status().fault, Some(Fault::Hardware));
        // 1 ms at 1 mm/s plus the first update, written at the start.
        assert_eq!(p.status().target_nm, 1_100);
        assert!(!p.status().moving);
        assert_eq!(
            p.move_to(0, Instant::from_micros(5_000)),
            Err(ErrorCode::FaultLatched(Fault::Hardware))
        );
        assert_eq!(
            p.clear_faults(Instant::from_micros(5_000)),
            Err(ErrorCode::FaultPersists(Fault::Hardware))
        );
        b.borrow_mut().spi_fail = false;
        assert_eq!(p.clear_faults(Instant::from_micros(6_000)), Ok(()));
        assert_eq!(p.move_to(0, Instant::from_micros(6_000)), Ok(()));

        b.borrow_mut().sensor_fail = true;
        let events = run(&mut p, 10_000);
        assert_eq!(events.len(), 1);
        assert_eq!(p.faults().iter().collect::<Vec<_>>(), vec![Fault::Hardware]);
    }

    #[test]
    fn a_first_step_that_cannot_be_written_is_the_move_s_answer() {
        let (mut p, b) = piezo();
        b.borrow_mut().spi_fail = true;
        assert_eq!(
            p.move_to(10_000, Instant::from_micros(0)),
            Err(ErrorCode::Hardware)
        );
        let s = p.status();
        assert_eq!((s.position_nm, s.target_nm, s.moving), (0, 0, false));
        assert_eq!(s.fault, Some(Fault::Hardware));
        assert_eq!(
            p.take_event(),
            Some(Event::Fault {
                axis: Axis::Piezo,
                fault: Fault::Hardware
            })
        );
        assert_eq!(p.poll_at(), None, "nothing left to run");
        assert_eq!(
            b.borrow().codes,
            vec![0],
            "only the boot write reached the DAC"
        );
    }

    #[test]
    fn halt_latches_without_settling() {
        let (mut p, _b) = piezo();
        p.move_to(10_000, Instant::from_micros(0)).unwrap();
        run(&mut p, 1_000);
        p.halt_with(Fault::Watchdog);
        assert!(run(&mut p, 10_000).is_empty());
        // 1 ms at 1 mm/s plus the first update, written at the start.
        assert_eq!(p.status().target_nm, 1_100);
        assert_eq!(p.status().fault, Some(Fault::Watchdog));
    }

    #[test]
    fn resolution_is_one_lsb() {
        let (p, _b) = piezo();
        // 100 um / (2^20 - 1) = 95.37 pm.
        assert_eq!(p.info().resolution_pm, 95);
        assert!(!p.info().needs_homing);
    }
}
