//! The manipulator axis: a stepper on STEP/DIR/ENABLE pins with two limit switches.
//!
//! Moves follow a trapezoidal velocity profile ([`crate::profile`]); each
//! microstep is one STEP pulse (high then low within one `poll`), emitted when
//! its time from the profile is due, so a late poll catches up. DIR is set
//! before the first step of a move and never changed during it. Homing is a
//! state machine of its own ([`HomingPhase`]) at constant homing speed. The
//! limit switches are read after every step. This module owns the pins; it
//! does not know about the link or the watchdog (the controller halts it).
//!
//! Conventions: DIR high = positive direction (+nm), ENABLE high = driver
//! enabled (set at boot and kept, so the motor holds its position), a switch
//! reading high = closed = at the limit.

use embedded_hal::digital::{InputPin, OutputPin};
use heapless::Deque;
use zfocus_protocol::{Axis, AxisInfo, AxisKind, AxisStatus, ErrorCode, Event, Fault, FaultSet};

use crate::limits;
use crate::profile::Trapezoid;
use crate::time::{Duration, Instant};

/// The stepper's pins.
pub struct StepperHw<STEP, DIR, EN, LO, HI> {
    /// STEP output: one rising edge per microstep.
    pub step: STEP,
    /// DIR output: high = positive direction.
    pub dir: DIR,
    /// ENABLE output: high = driver enabled.
    pub enable: EN,
    /// Low limit switch input: high = closed (at the limit). Also the home reference.
    pub limit_low: LO,
    /// High limit switch input: high = closed (at the limit).
    pub limit_high: HI,
}

/// Configuration of the stepper axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepperConfig {
    /// Travel per microstep, nm.
    pub nm_per_step: i32,
    /// Lower soft limit, nm (after homing; the low switch edge is 0 nm).
    pub min_nm: i32,
    /// Upper soft limit, nm.
    pub max_nm: i32,
    /// Cruise speed at boot, nm/s.
    pub default_speed_nm_per_s: u32,
    /// Highest cruise speed `SetSpeed` accepts, nm/s.
    pub max_speed_nm_per_s: u32,
    /// Acceleration and deceleration of a move, nm/s^2.
    pub accel_nm_per_s2: u32,
    /// Deceleration after a `Stop` (the quick stop of CiA 402's drive profile: harder than the
    /// move ramp, so that an interrupted or refused move comes to rest within tens of ms),
    /// nm/s^2; at least `accel_nm_per_s2`.
    pub stop_decel_nm_per_s2: u32,
    /// Constant speed while homing, nm/s.
    pub homing_speed_nm_per_s: u32,
    /// Distance moved off the low switch after finding it, nm; the homed position.
    pub homing_backoff_nm: i32,
    /// Whether moves are refused until the axis is homed.
    pub needs_homing: bool,
}

impl StepperConfig {
    /// The rig's manipulator: 40 nm/step, 25 mm, 2 mm/s default, 2.9 mm/s max, 20 mm/s^2 (a stop
    /// at 100 mm/s^2: 20 ms from 2 mm/s), homing at 1 mm/s.
    pub const fn default_rig() -> Self {
        StepperConfig {
            nm_per_step: 40,
            min_nm: 0,
            max_nm: 25_000_000,
            default_speed_nm_per_s: 2_000_000,
            max_speed_nm_per_s: 2_900_000,
            accel_nm_per_s2: 20_000_000,
            stop_decel_nm_per_s2: 100_000_000,
            homing_speed_nm_per_s: 1_000_000,
            homing_backoff_nm: 100_000,
            needs_homing: true,
        }
    }

    /// The same configuration with unworkable values replaced by the nearest workable ones
    /// (step size, acceleration and max speed at least 1, the stop's deceleration at least the
    /// acceleration, speeds within `1..=max`, backoff >= 0).
    pub(crate) fn sanitized(self) -> Self {
        let max_speed = self.max_speed_nm_per_s.max(1);
        let accel = self.accel_nm_per_s2.max(1);
        StepperConfig {
            nm_per_step: self.nm_per_step.max(1),
            max_speed_nm_per_s: max_speed,
            default_speed_nm_per_s: self.default_speed_nm_per_s.clamp(1, max_speed),
            accel_nm_per_s2: accel,
            stop_decel_nm_per_s2: self.stop_decel_nm_per_s2.max(accel),
            homing_speed_nm_per_s: self.homing_speed_nm_per_s.clamp(1, max_speed),
            homing_backoff_nm: self.homing_backoff_nm.max(0),
            ..self
        }
    }
}

/// Direction of travel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Dir {
    /// Positive, DIR high.
    Up,
    /// Negative, DIR low.
    Down,
}

impl Dir {
    fn sign(self) -> i32 {
        match self {
            Dir::Up => 1,
            Dir::Down => -1,
        }
    }
}

/// A profiled move in progress.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Run {
    plan: Trapezoid,
    /// When the profile's time 0 is.
    origin: Instant,
    dir: Dir,
    /// Steps emitted so far.
    done: u32,
    /// Time of the last emitted step (the origin before the first).
    last_step: Instant,
    /// Shortest allowed interval between steps (the peak step period, floored to us).
    min_interval: Duration,
    /// Time of the next step.
    next_step: Instant,
    /// This run is the deceleration that a Stop asked for.
    stopping: bool,
}

impl Run {
    fn new(plan: Trapezoid, origin: Instant, dir: Dir, stopping: bool) -> Self {
        let period_us = libm::floor(1e6 / plan.peak_velocity() + 1e-6);
        let mut run = Run {
            plan,
            origin,
            dir,
            done: 0,
            last_step: origin,
            min_interval: Duration::from_micros(period_us as u64),
            next_step: origin,
            stopping,
        };
        run.next_step = run.due(1);
        run
    }

    /// When step `k` (1-based) is due: the profile time rounded to us, never closer
    /// to the previous step than the peak step period.
    fn due(&self, k: u32) -> Instant {
        let t_us = libm::round(self.plan.time_of_step_s(k) * 1e6);
        // `as` saturates (and maps NaN to 0), which is what we want here.
        let t = self.origin + Duration::from_micros(t_us as u64);
        t.max(self.last_step + self.min_interval)
    }
}

/// The stages of homing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum HomingPhase {
    /// Moving down until the low switch closes.
    Seek,
    /// Moving up until the low switch opens again; that step is 0 nm.
    Release,
    /// Moving up `homing_backoff_nm` off the switch.
    Backoff,
}

/// Homing in progress: constant speed, one phase at a time.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Homing {
    phase: HomingPhase,
    /// When the phase started (its step `j` is due at `origin + j * period`).
    origin: Instant,
    period_us: f64,
    /// Steps emitted in this phase.
    done: u32,
    /// Steps this phase may take before homing fails.
    limit: u32,
    next_step: Instant,
}

impl Homing {
    fn new(phase: HomingPhase, origin: Instant, period_us: f64, limit: u32) -> Self {
        let mut h = Homing {
            phase,
            origin,
            period_us,
            done: 0,
            limit,
            next_step: origin,
        };
        h.next_step = h.due(1);
        h
    }

    fn due(&self, j: u32) -> Instant {
        let t_us = libm::round(f64::from(j) * self.period_us);
        self.origin + Duration::from_micros(t_us as u64)
    }

    fn dir(&self) -> Dir {
        match self.phase {
            HomingPhase::Seek => Dir::Down,
            HomingPhase::Release | HomingPhase::Backoff => Dir::Up,
        }
    }
}

/// What the stepper is doing.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Motion {
    Idle,
    Moving(Run),
    Homing(Homing),
}

/// The switches as read after a step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Switches {
    low: bool,
}

/// The stepper axis state.
pub(crate) struct Stepper<STEP, DIR, EN, LO, HI> {
    hw: StepperHw<STEP, DIR, EN, LO, HI>,
    cfg: StepperConfig,
    position_steps: i32,
    target_steps: i32,
    speed_nm_per_s: u32,
    homed: bool,
    faults: FaultSet,
    motion: Motion,
    /// Switch readings after the last step, to see a switch *close* behind the motion.
    low_was_closed: bool,
    high_was_closed: bool,
    events: Deque<Event, 4>,
    /// The present move ends without `MoveDone` (a focus-lock offload, not a host move).
    quiet: bool,
}

impl<STEP, DIR, EN, LO, HI> Stepper<STEP, DIR, EN, LO, HI>
where
    STEP: OutputPin,
    DIR: OutputPin,
    EN: OutputPin,
    LO: InputPin,
    HI: InputPin,
{
    /// Takes the pins and enables the driver. Position 0, unhomed if the axis needs homing.
    pub(crate) fn new(cfg: StepperConfig, hw: StepperHw<STEP, DIR, EN, LO, HI>) -> Self {
        let cfg = cfg.sanitized();
        let mut s = Stepper {
            hw,
            cfg,
            position_steps: 0,
            target_steps: 0,
            speed_nm_per_s: cfg.default_speed_nm_per_s,
            homed: !cfg.needs_homing,
            faults: FaultSet::EMPTY,
            motion: Motion::Idle,
            low_was_closed: false,
            high_was_closed: false,
            events: Deque::new(),
            quiet: false,
        };
        let ok = s.hw.step.set_low().is_ok() && s.hw.enable.set_high().is_ok();
        if !ok || s.read_switches_raw().is_none() {
            s.latch(Fault::Hardware);
        }
        s
    }

    /// Static description.
    pub(crate) fn info(&self) -> AxisInfo {
        AxisInfo {
            axis: Axis::Manipulator,
            kind: AxisKind::Stepper,
            min_nm: self.cfg.min_nm,
            max_nm: self.cfg.max_nm,
            resolution_pm: u32::try_from(self.cfg.nm_per_step)
                .unwrap_or(0)
                .saturating_mul(1_000),
            max_speed_nm_per_s: self.cfg.max_speed_nm_per_s,
            needs_homing: self.cfg.needs_homing,
        }
    }

    /// Present state (position is the step count times the step size).
    pub(crate) fn status(&self) -> AxisStatus {
        AxisStatus {
            position_nm: self.steps_to_nm(self.position_steps),
            target_nm: self.steps_to_nm(self.target_steps),
            speed_nm_per_s: self.speed_nm_per_s,
            moving: self.motion != Motion::Idle,
            homed: self.homed,
            fault: self.faults.iter().next(),
        }
    }

    /// Latched faults.
    pub(crate) fn faults(&self) -> FaultSet {
        self.faults
    }

    /// Whether a move or homing is in progress (what the watchdog guards).
    pub(crate) fn is_active(&self) -> bool {
        self.motion != Motion::Idle
    }

    /// Position, microsteps from zero.
    #[cfg(test)]
    pub(crate) fn position_steps(&self) -> i32 {
        self.position_steps
    }

    /// Next event, if any.
    pub(crate) fn take_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    /// Earliest instant at which [`Stepper::poll`] has a step to emit.
    pub(crate) fn poll_at(&self) -> Option<Instant> {
        match self.motion {
            Motion::Idle => None,
            Motion::Moving(run) => Some(run.next_step),
            Motion::Homing(h) => Some(h.next_step),
        }
    }

    /// Starts a profiled move to `target_nm`.
    pub(crate) fn move_to(&mut self, target_nm: i32, now: Instant) -> Result<(), ErrorCode> {
        self.ready_to_move()?;
        let out_of_range = ErrorCode::OutOfRange {
            min_nm: self.cfg.min_nm,
            max_nm: self.cfg.max_nm,
        };
        limits::within(target_nm, self.cfg.min_nm, self.cfg.max_nm)?;
        let s = i64::from(self.cfg.nm_per_step);
        let min_steps = ceil_div(i64::from(self.cfg.min_nm), s);
        let max_steps = i64::from(self.cfg.max_nm).div_euclid(s);
        if min_steps > max_steps {
            return Err(out_of_range);
        }
        // Round to the nearest step, staying inside the soft limits (a sub-step nudge, not a clip).
        let target = round_div(i64::from(target_nm), s).clamp(min_steps, max_steps);
        let target = i32::try_from(target).map_err(|_| out_of_range)?;
        let distance = i64::from(target) - i64::from(self.position_steps);
        if distance == 0 {
            self.target_steps = target;
            self.push_event(Event::MoveDone {
                axis: Axis::Manipulator,
                position_nm: self.steps_to_nm(self.position_steps),
            });
            return Ok(());
        }
        let dir = if distance > 0 { Dir::Up } else { Dir::Down };
        self.refuse_into_closed_switch(dir)?;
        if self.set_dir(dir).is_err() {
            self.halt_with(Fault::Hardware);
            return Err(ErrorCode::Hardware);
        }
        let steps = u32::try_from(distance.unsigned_abs()).unwrap_or(u32::MAX);
        let plan = Trapezoid::new(
            steps,
            0.0,
            self.per_step(self.speed_nm_per_s),
            self.per_step(self.cfg.accel_nm_per_s2),
        );
        self.target_steps = target;
        self.motion = Motion::Moving(Run::new(plan, now, dir, false));
        self.quiet = false;
        Ok(())
    }

    /// Starts a move to `target_nm` at `speed_nm_per_s` (this move only; clamped to the
    /// axis's maximum) that ends without `MoveDone`: the focus lock's offload. Refused as
    /// [`Stepper::move_to`] refuses (faults, busy, not homed, out of range).
    pub(crate) fn move_quietly_at(
        &mut self,
        target_nm: i32,
        speed_nm_per_s: u32,
        now: Instant,
    ) -> Result<(), ErrorCode> {
        let speed = self.speed_nm_per_s;
        self.speed_nm_per_s = speed_nm_per_s.clamp(1, self.cfg.max_speed_nm_per_s);
        let started = self.move_to(target_nm, now);
        self.speed_nm_per_s = speed;
        started?;
        // A move of no steps reported MoveDone already; drop it, it was not the host's.
        if self.motion == Motion::Idle {
            if let Some(Event::MoveDone { .. }) = self.events.back() {
                let _ = self.events.pop_back();
            }
        } else {
            self.quiet = true;
        }
        Ok(())
    }

    /// Position, nm.
    pub(crate) fn position_nm(&self) -> i32 {
        self.steps_to_nm(self.position_steps)
    }

    /// Whether the axis can take a move now: homed (or needing none), no latched fault,
    /// not moving.
    pub(crate) fn can_move(&self) -> bool {
        self.ready_to_move().is_ok()
    }

    /// Whether the axis is homed (or needs no homing) with no latched fault.
    pub(crate) fn usable(&self) -> bool {
        self.faults.is_empty() && (self.homed || !self.cfg.needs_homing)
    }

    /// Soft limits `(low, high)`, nm, in order whatever the configuration says.
    pub(crate) fn limits_nm(&self) -> (i32, i32) {
        let (a, b) = (self.cfg.min_nm, self.cfg.max_nm);
        (a.min(b), a.max(b))
    }

    /// Starts a profiled move by `delta_nm` from the present target.
    pub(crate) fn move_by(&mut self, delta_nm: i32, now: Instant) -> Result<(), ErrorCode> {
        self.ready_to_move()?;
        let base_nm = self.steps_to_nm(self.target_steps);
        let target_nm = limits::offset_within(base_nm, delta_nm, self.cfg.min_nm, self.cfg.max_nm)?;
        self.move_to(target_nm, now)
    }

    /// Sets the cruise speed of subsequent moves.
    pub(crate) fn set_speed(&mut self, nm_per_s: u32) -> Result<(), ErrorCode> {
        self.speed_nm_per_s = limits::speed(nm_per_s, self.cfg.max_speed_nm_per_s)?;
        Ok(())
    }

    /// Decelerates to rest at the stop's deceleration (at once if already slow, or homing).
    pub(crate) fn stop(&mut self) {
        match self.motion {
            Motion::Idle => {}
            Motion::Homing(_) => {
                // Homing runs at a speed the motor starts and stops at without a ramp.
                self.motion = Motion::Idle;
                self.target_steps = self.position_steps;
            }
            Motion::Moving(run) => {
                if run.stopping {
                    return;
                }
                let a = self.per_step(self.cfg.stop_decel_nm_per_s2);
                let v = run.plan.velocity_at_step(run.done);
                let remaining = run.plan.steps().saturating_sub(run.done);
                // Steps needed to stop from v: v^2 / (2a), rounded up.
                let stop_steps = libm::ceil(v * v / (2.0 * a));
                if stop_steps <= 1.0 {
                    self.finish_move();
                } else if f64::from(remaining) <= stop_steps {
                    // Already on the final ramp: let it finish.
                    self.motion = Motion::Moving(Run {
                        stopping: true,
                        ..run
                    });
                } else {
                    // stop_steps < remaining <= u32::MAX, so the conversion is exact.
                    let n = stop_steps as u32;
                    let plan = Trapezoid::new(n, v, v, a);
                    let mut decel = Run::new(plan, run.last_step, run.dir, true);
                    decel.min_interval = run.min_interval;
                    decel.next_step = decel.due(1);
                    let n_signed = i32::try_from(n).unwrap_or(i32::MAX);
                    self.target_steps = self
                        .position_steps
                        .saturating_add(run.dir.sign().saturating_mul(n_signed));
                    self.motion = Motion::Moving(decel);
                }
            }
        }
    }

    /// Stops at once (no deceleration) and latches `fault`, with no event
    /// (the caller reports why: watchdog).
    pub(crate) fn halt_with(&mut self, fault: Fault) {
        self.motion = Motion::Idle;
        self.quiet = false;
        self.target_steps = self.position_steps;
        self.faults.insert(fault);
    }

    /// Starts homing: down to the low switch, up until it opens (0 nm), up by the backoff.
    pub(crate) fn home(&mut self, now: Instant) -> Result<(), ErrorCode> {
        if let Some(f) = self.faults.iter().next() {
            return Err(ErrorCode::FaultLatched(f));
        }
        if self.motion != Motion::Idle {
            return Err(ErrorCode::Busy);
        }
        let Some((low, high)) = self.read_switches_raw() else {
            self.latch(Fault::Hardware);
            return Err(ErrorCode::Hardware);
        };
        self.low_was_closed = low;
        self.high_was_closed = high;
        let phase = if low {
            HomingPhase::Release
        } else {
            HomingPhase::Seek
        };
        let homing = Homing::new(phase, now, self.homing_period_us(), self.homing_limit());
        if phase == HomingPhase::Release && high {
            // Both switches closed: the wiring or the switches are broken.
            self.latch(Fault::LimitHigh);
            return Err(ErrorCode::FaultLatched(Fault::LimitHigh));
        }
        if self.set_dir(homing.dir()).is_err() {
            self.latch(Fault::Hardware);
            return Err(ErrorCode::Hardware);
        }
        self.homed = false;
        self.target_steps = self.position_steps;
        self.motion = Motion::Homing(homing);
        Ok(())
    }

    /// Clears faults whose cause is gone. Limit faults always clear (the axis
    /// stopped; moving away must be possible); a move back into a switch that is
    /// still closed is refused and latches again. A hardware fault clears only if
    /// the driver can be enabled again.
    pub(crate) fn clear_faults(&mut self) -> Result<(), ErrorCode> {
        if self.faults.contains(Fault::Hardware)
            && (self.hw.enable.set_high().is_err() || self.read_switches_raw().is_none())
        {
            self.faults = FaultSet::EMPTY;
            self.faults.insert(Fault::Hardware);
            return Err(ErrorCode::FaultPersists(Fault::Hardware));
        }
        self.faults = FaultSet::EMPTY;
        if let Some((low, high)) = self.read_switches_raw() {
            self.low_was_closed = low;
            self.high_was_closed = high;
        }
        Ok(())
    }

    /// Emits every step due by `now`, checking the switches after each.
    pub(crate) fn poll(&mut self, now: Instant) {
        loop {
            match self.motion {
                Motion::Idle => return,
                Motion::Moving(run) => {
                    if run.next_step > now {
                        return;
                    }
                    self.step_run(run);
                }
                Motion::Homing(h) => {
                    if h.next_step > now {
                        return;
                    }
                    self.step_homing(h);
                }
            }
        }
    }

    /// Emits the next step of `run` and advances it (or ends the move).
    fn step_run(&mut self, mut run: Run) {
        if self.pulse(run.dir).is_err() {
            return;
        }
        run.done = run.done.saturating_add(1);
        run.last_step = run.next_step;
        if self.check_switches(run.dir, false).is_none() {
            return;
        }
        if run.done >= run.plan.steps() {
            self.finish_move();
            return;
        }
        run.next_step = run.due(run.done.saturating_add(1));
        self.motion = Motion::Moving(run);
    }

    /// Emits the next homing step and advances the homing state machine.
    fn step_homing(&mut self, mut h: Homing) {
        let dir = h.dir();
        if self.pulse(dir).is_err() {
            return;
        }
        h.done = h.done.saturating_add(1);
        let last_step = h.next_step;
        let Some(sw) = self.check_switches(dir, h.phase == HomingPhase::Seek) else {
            return;
        };
        let next = match h.phase {
            HomingPhase::Seek if sw.low => Some(Homing::new(
                HomingPhase::Release,
                last_step,
                h.period_us,
                h.limit,
            )),
            HomingPhase::Release if !sw.low => {
                self.position_steps = 0;
                if self.backoff_steps() == 0 {
                    None
                } else {
                    Some(Homing::new(
                        HomingPhase::Backoff,
                        last_step,
                        h.period_us,
                        self.backoff_steps(),
                    ))
                }
            }
            HomingPhase::Backoff if h.done >= h.limit => None,
            HomingPhase::Seek | HomingPhase::Release if h.done >= h.limit => {
                self.latch(Fault::HomingFailed);
                return;
            }
            _ => {
                h.next_step = h.due(h.done.saturating_add(1));
                Some(h)
            }
        };
        match next {
            Some(n) => {
                if n.phase != h.phase && self.set_dir(n.dir()).is_err() {
                    self.latch(Fault::Hardware);
                    return;
                }
                self.motion = Motion::Homing(n);
            }
            None => {
                self.motion = Motion::Idle;
                self.homed = true;
                self.target_steps = self.position_steps;
                self.push_event(Event::Homed {
                    axis: Axis::Manipulator,
                });
            }
        }
    }

    /// Ends a move where it is and reports it.
    fn finish_move(&mut self) {
        self.motion = Motion::Idle;
        self.target_steps = self.position_steps;
        if core::mem::take(&mut self.quiet) {
            return;
        }
        self.push_event(Event::MoveDone {
            axis: Axis::Manipulator,
            position_nm: self.steps_to_nm(self.position_steps),
        });
    }

    /// One STEP pulse and the position update; a pin error latches a hardware fault.
    fn pulse(&mut self, dir: Dir) -> Result<(), ()> {
        let ok = self.hw.step.set_high().is_ok() && self.hw.step.set_low().is_ok();
        if !ok {
            self.latch(Fault::Hardware);
            return Err(());
        }
        self.position_steps = self.position_steps.saturating_add(dir.sign());
        Ok(())
    }

    /// Reads both switches after a step. The switch ahead stops the axis when it
    /// reads closed; the one behind when it *becomes* closed. During the homing
    /// seek the low switch is the goal, not a fault. `None` if a fault was latched.
    fn check_switches(&mut self, dir: Dir, low_is_goal: bool) -> Option<Switches> {
        let Some((low, high)) = self.read_switches_raw() else {
            self.latch(Fault::Hardware);
            return None;
        };
        let low_fault = match dir {
            Dir::Down => low && !low_is_goal,
            Dir::Up => low && !self.low_was_closed,
        };
        let high_fault = match dir {
            Dir::Up => high,
            Dir::Down => high && !self.high_was_closed,
        };
        self.low_was_closed = low;
        self.high_was_closed = high;
        if high_fault {
            self.latch(Fault::LimitHigh);
            return None;
        }
        if low_fault {
            self.latch(Fault::LimitLow);
            return None;
        }
        Some(Switches { low })
    }

    /// Refuses (and latches) a move toward a switch that reads closed.
    fn refuse_into_closed_switch(&mut self, dir: Dir) -> Result<(), ErrorCode> {
        let Some((low, high)) = self.read_switches_raw() else {
            self.latch(Fault::Hardware);
            return Err(ErrorCode::Hardware);
        };
        self.low_was_closed = low;
        self.high_was_closed = high;
        let blocked = match dir {
            Dir::Up if high => Some(Fault::LimitHigh),
            Dir::Down if low => Some(Fault::LimitLow),
            _ => None,
        };
        match blocked {
            Some(f) => {
                self.latch(f);
                Err(ErrorCode::FaultLatched(f))
            }
            None => Ok(()),
        }
    }

    /// Faults, busy and homing checks shared by the move commands.
    fn ready_to_move(&self) -> Result<(), ErrorCode> {
        if let Some(f) = self.faults.iter().next() {
            return Err(ErrorCode::FaultLatched(f));
        }
        if self.motion != Motion::Idle {
            return Err(ErrorCode::Busy);
        }
        if self.cfg.needs_homing && !self.homed {
            return Err(ErrorCode::NotHomed);
        }
        Ok(())
    }

    /// Stops at once, latches `fault` and reports it.
    fn latch(&mut self, fault: Fault) {
        self.halt_with(fault);
        self.push_event(Event::Fault {
            axis: Axis::Manipulator,
            fault,
        });
    }

    fn read_switches_raw(&mut self) -> Option<(bool, bool)> {
        let low = self.hw.limit_low.is_high().ok()?;
        let high = self.hw.limit_high.is_high().ok()?;
        Some((low, high))
    }

    fn set_dir(&mut self, dir: Dir) -> Result<(), ()> {
        let r = match dir {
            Dir::Up => self.hw.dir.set_high(),
            Dir::Down => self.hw.dir.set_low(),
        };
        r.map_err(|_| ())
    }

    /// A rate in nm/s (or nm/s^2) in steps/s (or steps/s^2).
    fn per_step(&self, nm_rate: u32) -> f64 {
        f64::from(nm_rate) / f64::from(self.cfg.nm_per_step)
    }

    fn homing_period_us(&self) -> f64 {
        1e6 / self.per_step(self.cfg.homing_speed_nm_per_s)
    }

    /// Steps the seek (or release) may take: 1.2 times the soft travel.
    fn homing_limit(&self) -> u32 {
        let travel = (i64::from(self.cfg.max_nm) - i64::from(self.cfg.min_nm)).max(0);
        let steps = ceil_div(
            travel.saturating_mul(6),
            5 * i64::from(self.cfg.nm_per_step),
        );
        u32::try_from(steps.max(1)).unwrap_or(u32::MAX)
    }

    fn backoff_steps(&self) -> u32 {
        let steps = round_div(
            i64::from(self.cfg.homing_backoff_nm),
            i64::from(self.cfg.nm_per_step),
        );
        u32::try_from(steps.max(0)).unwrap_or(u32::MAX)
    }

    fn steps_to_nm(&self, steps: i32) -> i32 {
        let nm = i64::from(steps) * i64::from(self.cfg.nm_per_step);
        // Clamped into i32, so the conversion cannot fail.
        i32::try_from(nm.clamp(i64::from(i32::MIN), i64::from(i32::MAX))).unwrap_or(0)
    }

    fn push_event(&mut self, event: Event) {
        // Drained after every call, so the slots never fill; if they did, the oldest news goes.
        if self.events.is_full() {
            let _ = self.events.pop_front();
        }
        let _ = self.events.push_back(event);
    }
}

/// `a / b` rounded toward +infinity, for `b > 0`.
fn ceil_div(a: i64, b: i64) -> i64 {
    let b = b.max(1);
    let q = a.div_euclid(b);
    if a.rem_euclid(b) == 0 {
        q
    } else {
        q.saturating_add(1)
    }
}

/// `a / b` rounded to nearest, halves away from zero, for `b > 0`.
fn round_div(a: i64, b: i64) -> i64 {
    let b = b.max(1);
    let half = b / 2;
    if a >= 0 {
        a.saturating_add(half) / b
    } else {
        a.saturating_sub(half) / b
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{bench, stepper_hw, DirPin, EnPin, HighPin, LowPin, Shared, StepPin};

    type TestStepper = Stepper<StepPin, DirPin, EnPin, LowPin, HighPin>;

    fn homed_cfg() -> StepperConfig {
        StepperConfig {
            needs_homing: false,
            ..StepperConfig::default_rig()
        }
    }

    fn stepper(cfg: StepperConfig) -> (TestStepper, Shared) {
        let b = bench();
        let s = Stepper::new(cfg, stepper_hw(&b));
        (s, b)
    }

    /// Polls at every deadline up to `end_us`, stamping the bench clock; returns the events.
    fn run(s: &mut TestStepper, b: &Shared, end_us: u64) -> Vec<(u64, Event)> {
        let mut events = Vec::new();
        for _ in 0..10_000_000 {
            match s.poll_at() {
                Some(t) if t.as_micros() <= end_us => {
                    b.borrow_mut().now_us = t.as_micros();
                    s.poll(t);
                    while let Some(e) = s.take_event() {
                        events.push((t.as_micros(), e));
                    }
                }
                _ => return events,
            }
        }
        panic!("poll_at did not advance");
    }

    fn intervals(b: &Shared) -> Vec<u64> {
        let log = &b.borrow().step_log;
        log.windows(2).map(|w| w[1].0 - w[0].0).collect()
    }

    #[test]
    fn one_mm_move_takes_the_predicted_time() {
        let (mut s, b) = stepper(homed_cfg());
        assert!(b.borrow().enable_high);
        s.move_to(1_000_000, Instant::from_micros(1_000)).unwrap();
        let events = run(&mut s, &b, 2_000_000);
        let bench = b.borrow();
        assert_eq!(bench.steps, 25_000);
        assert!(bench.step_log.iter().all(|&(_, dir_high)| dir_high));
        assert_eq!(bench.dir_glitches, 0);
        // d/v + v/a = 1 mm / 2 mm/s + 2 mm/s / 20 mm/s^2 = 0.6 s, within one 20 us step period.
        let last = bench.step_log.last().unwrap().0 - 1_000;
        assert!(last.abs_diff(600_000) <= 20, "last step at {last} us");
        // First step at sqrt(2 * 40 nm / a) = 2 ms.
        assert_eq!(bench.step_log[0].0 - 1_000, 2_000);
        assert_eq!(
            events,
            vec![(
                bench.step_log.last().unwrap().0,
                Event::MoveDone {
                    axis: Axis::Manipulator,
                    position_nm: 1_000_000
                }
            )]
        );
        drop(bench);
        assert_eq!(s.status().position_nm, 1_000_000);
        assert!(!s.status().moving);
    }

    #[test]
    fn peak_step_rate_never_exceeds_cruise_speed() {
        let (mut s, b) = stepper(homed_cfg());
        s.move_to(3_000_000, Instant::from_micros(0)).unwrap();
        run(&mut s, &b, 5_000_000);
        let iv = intervals(&b);
        assert_eq!(iv.len(), 74_999);
        // 2 mm/s = 50_000 steps/s = one step per 20 us, exactly.
        assert_eq!(*iv.iter().min().unwrap(), 20);
        // The ramps are there: the first intervals are much longer than the cruise period.
        assert!(iv[0] > 400);
    }

    #[test]
    fn peak_step_rate_at_max_speed() {
        let (mut s, b) = stepper(homed_cfg());
        s.set_speed(2_900_000).unwrap();
        s.move_to(5_000_000, Instant::from_micros(0)).unwrap();
        run(&mut s, &b, 5_000_000);
        let log = b.borrow().step_log.clone();
        assert_eq!(log.len(), 125_000);
        // 2.9 mm/s = 72_500 steps/s, a 13.79 us period: microsecond timing gives 13 or 14.
        assert!(intervals(&b).iter().all(|&i| i >= 13));
        // Over any 1000 steps the rate stays at or below cruise (1000 steps >= 13_793 us).
        for w in log.windows(1001).step_by(97) {
            assert!(w[1000].0 - w[0].0 >= 13_793, "{} us", w[1000].0 - w[0].0);
        }
        // d/v + v/a = 5/2.9 + 2.9/20 s.
        let predicted = 5.0 / 2.9 + 2.9 / 20.0;
        let last = log.last().unwrap().0 as f64 / 1e6;
        assert!((last - predicted).abs() <= 14e-6, "{last} vs {predicted}");
    }

    #[test]
    fn short_move_is_a_triangle() {
        let (mut s, b) = stepper(homed_cfg());
        // 40 um = 1000 steps < v^2/a = 5000 steps: T = 2 sqrt(d / a) = 2 sqrt(1000 / 500_000) s.
        s.move_to(40_000, Instant::from_micros(0)).unwrap();
        run(&mut s, &b, 1_000_000);
        assert_eq!(b.borrow().steps, 1_000);
        let last = b.borrow().step_log.last().unwrap().0;
        assert!(last.abs_diff(89_443) <= 1, "{last}");
    }

    #[test]
    fn late_poll_catches_up() {
        let (mut s, b) = stepper(homed_cfg());
        s.move_to(1_000_000, Instant::from_micros(0)).unwrap();
        b.borrow_mut().now_us = 300_000;
        s.poll(Instant::from_micros(300_000));
        // Half the time: exactly half the distance (the profile is symmetric).
        assert_eq!(b.borrow().steps, 12_500);
        s.poll(Instant::from_micros(700_000));
        assert_eq!(b.borrow().steps, 25_000);
        assert_eq!(
            s.take_event(),
            Some(Event::MoveDone {
                axis: Axis::Manipulator,
                position_nm: 1_000_000
            })
        );
    }

    #[test]
    fn negative_move_sets_dir_low() {
        let (mut s, b) = stepper(homed_cfg());
        s.move_to(400_000, Instant::from_micros(0)).unwrap();
        run(&mut s, &b, 1_000_000);
        s.move_by(-200_000, Instant::from_micros(1_000_000))
            .unwrap();
        run(&mut s, &b, 2_000_000);
        let bench = b.borrow();
        assert_eq!(bench.steps, 10_000 + 5_000);
        assert_eq!(bench.pos_steps, 5_000);
        assert!(bench.step_log[10_000..].iter().all(|&(_, d)| !d));
        assert_eq!(bench.dir_glitches, 0);
    }

    #[test]
    fn out_of_range_moves_nothing() {
        let (mut s, b) = stepper(homed_cfg());
        let err = Err(ErrorCode::OutOfRange {
            min_nm: 0,
            max_nm: 25_000_000,
        });
        assert_eq!(s.move_to(25_000_001, Instant::from_micros(0)), err);
        assert_eq!(s.move_to(-40, Instant::from_micros(0)), err);
        assert_eq!(s.move_by(i32::MIN, Instant::from_micros(0)), err);
        assert_eq!(s.move_by(i32::MAX, Instant::from_micros(0)), err);
        assert_eq!(s.poll_at(), None);
        run(&mut s, &b, 1_000_000);
        assert_eq!(b.borrow().steps, 0);
        // Sub-step targets round to the nearest step inside the limits.
        s.move_to(25_000_000 - 10, Instant::from_micros(0)).unwrap();
        assert_eq!(s.status().target_nm, 25_000_000);
    }

    #[test]
    fn needs_homing_and_busy() {
        let (mut s, b) = stepper(StepperConfig::default_rig());
        assert!(!s.status().homed);
        assert_eq!(
            s.move_to(1_000, Instant::from_micros(0)),
            Err(ErrorCode::NotHomed)
        );
        assert_eq!(
            s.move_by(1_000, Instant::from_micros(0)),
            Err(ErrorCode::NotHomed)
        );
        // The rig boots somewhere above the switch.
        b.borrow_mut().pos_steps = 1_000;
        s.home(Instant::from_micros(0)).unwrap();
        assert_eq!(s.home(Instant::from_micros(10)), Err(ErrorCode::Busy));
        assert_eq!(
            s.move_to(1_000, Instant::from_micros(10)),
            Err(ErrorCode::Busy)
        );
    }

    #[test]
    fn homing_finds_the_switch_and_sets_position() {
        let (mut s, b) = stepper(StepperConfig::default_rig());
        {
            let mut bench = b.borrow_mut();
            bench.pos_steps = 5_000; // 200 um above the switch
            bench.low_switch = 0; // closed at physical step <= 0
        }
        s.home(Instant::from_micros(0)).unwrap();
        assert!(s.status().moving);
        let events = run(&mut s, &b, 10_000_000);
        // Seek 5000 steps down, release 1 up (the switch opens at physical 1 = 0 nm),
        // back off 100 um = 2500 steps.
        let bench = b.borrow();
        assert_eq!(bench.steps, 5_000 + 1 + 2_500);
        assert_eq!(bench.pos_steps, 2_501);
        // 1 mm/s = one step per 40 us, no ramps.
        assert_eq!(bench.step_log[0].0, 40);
        assert!(intervals(&b).iter().all(|&i| i == 40));
        assert_eq!(
            events,
            vec![(
                7_501 * 40,
                Event::Homed {
                    axis: Axis::Manipulator
                }
            )]
        );
        let st = s.status();
        assert_eq!((st.position_nm, st.target_nm), (100_000, 100_000));
        assert!(st.homed && !st.moving && st.fault.is_none());
        drop(bench);
        // Referenced: 0 nm is the last open step above the switch; going there keeps it open.
        s.move_to(0, Instant::from_micros(1_000_000)).unwrap();
        let events = run(&mut s, &b, 2_000_000);
        assert_eq!(b.borrow().pos_steps, 1);
        assert_eq!(
            events,
            vec![(
                b.borrow().step_log.last().unwrap().0,
                Event::MoveDone {
                    axis: Axis::Manipulator,
                    position_nm: 0
                }
            )]
        );
    }

    #[test]
    fn homing_from_a_closed_switch_releases_first() {
        let (mut s, b) = stepper(StepperConfig::default_rig());
        b.borrow_mut().pos_steps = -3; // already on the switch
        s.home(Instant::from_micros(0)).unwrap();
        let events = run(&mut s, &b, 1_000_000);
        // The switch opens at physical 0 (= 0 nm); backoff 2500 steps.
        assert_eq!(b.borrow().pos_steps, 2_500);
        assert_eq!(s.status().position_nm, 100_000);
        assert_eq!(events.len(), 1);
        assert!(b.borrow().step_log.iter().all(|&(_, d)| d));
    }

    #[test]
    fn homing_without_a_switch_fails() {
        let cfg = StepperConfig {
            max_nm: 400_000, // 10_000 steps of travel: give up after 12_000
            ..StepperConfig::default_rig()
        };
        let (mut s, b) = stepper(cfg);
        b.borrow_mut().low_switch = i64::MIN;
        s.home(Instant::from_micros(0)).unwrap();
        let events = run(&mut s, &b, 10_000_000);
        assert_eq!(b.borrow().steps, 12_000);
        assert_eq!(
            events,
            vec![(
                12_000 * 40,
                Event::Fault {
                    axis: Axis::Manipulator,
                    fault: Fault::HomingFailed
                }
            )]
        );
        assert!(!s.status().homed);
        assert_eq!(s.status().fault, Some(Fault::HomingFailed));
        assert_eq!(s.clear_faults(), Ok(()));
        assert_eq!(s.status().fault, None);
    }

    #[test]
    fn limit_switch_stops_at_once_and_latches() {
        let (mut s, b) = stepper(homed_cfg());
        b.borrow_mut().high_switch = 10_000; // 400 um: inside the soft range
        s.move_to(1_000_000, Instant::from_micros(0)).unwrap();
        let events = run(&mut s, &b, 2_000_000);
        assert_eq!(b.borrow().steps, 10_000);
        let at = b.borrow().step_log.last().unwrap().0;
        assert_eq!(
            events,
            vec![(
                at,
                Event::Fault {
                    axis: Axis::Manipulator,
                    fault: Fault::LimitHigh
                }
            )]
        );
        let st = s.status();
        assert_eq!(
            (st.position_nm, st.target_nm, st.moving),
            (400_000, 400_000, false)
        );
        assert_eq!(st.fault, Some(Fault::LimitHigh));
        assert_eq!(s.poll_at(), None);
        assert_eq!(
            s.move_to(0, Instant::from_micros(2_000_000)),
            Err(ErrorCode::FaultLatched(Fault::LimitHigh))
        );
        // Clearing works; moving further into the closed switch latches again, no step.
        assert_eq!(s.clear_faults(), Ok(()));
        assert_eq!(
            s.move_by(40, Instant::from_micros(2_000_000)),
            Err(ErrorCode::FaultLatched(Fault::LimitHigh))
        );
        assert_eq!(b.borrow().steps, 10_000);
        // Moving away is allowed.
        assert_eq!(s.clear_faults(), Ok(()));
        s.move_by(-200_000, Instant::from_micros(2_000_000))
            .unwrap();
        run(&mut s, &b, 4_000_000);
        assert_eq!(s.status().position_nm, 200_000);
        assert_eq!(s.status().fault, None);
        assert_eq!(b.borrow().pos_steps, 5_000);
    }

    #[test]
    fn low_switch_outside_homing_is_a_fault() {
        let (mut s, b) = stepper(homed_cfg());
        s.move_to(400_000, Instant::from_micros(0)).unwrap();
        run(&mut s, &b, 1_000_000);
        b.borrow_mut().low_switch = 7_000;
        s.move_to(0, Instant::from_micros(1_000_000)).unwrap();
        run(&mut s, &b, 2_000_000);
        assert_eq!(b.borrow().pos_steps, 7_000);
        assert_eq!(s.status().fault, Some(Fault::LimitLow));
    }

    #[test]
    fn stop_decelerates_at_the_stop_deceleration() {
        let (mut s, b) = stepper(homed_cfg());
        s.move_to(10_000_000, Instant::from_micros(0)).unwrap();
        run(&mut s, &b, 1_000_000); // cruising at 2 mm/s by now
        let before = b.borrow().steps;
        s.stop();
        let events = run(&mut s, &b, 3_000_000);
        // v^2 / 2a = (2 mm/s)^2 / (200 mm/s^2) = 20 um = 500 steps, in v / a = 20 ms.
        let after = b.borrow().steps;
        assert_eq!(after - before, 500);
        let last = b.borrow().step_log.last().unwrap().0;
        assert!(last.abs_diff(1_000_000 + 20_000) <= 40, "{last}");
        let pos = s.status().position_nm;
        assert_eq!(pos, i32::try_from(after).unwrap() * 40);
        assert_eq!(s.status().target_nm, pos);
        assert_eq!(
            events,
            vec![(
                last,
                Event::MoveDone {
                    axis: Axis::Manipulator,
                    position_nm: pos
                }
            )]
        );
        assert!(intervals(&b).iter().all(|&i| i >= 20));
    }

    #[test]
    fn stop_before_the_first_step_is_immediate() {
        let (mut s, b) = stepper(homed_cfg());
        s.move_to(1_000_000, Instant::from_micros(0)).unwrap();
        s.stop();
        assert!(!s.status().moving);
        assert_eq!(s.status().target_nm, 0);
        run(&mut s, &b, 1_000_000);
        assert_eq!(b.borrow().steps, 0);
    }

    #[test]
    fn halt_is_immediate() {
        let (mut s, b) = stepper(homed_cfg());
        s.move_to(10_000_000, Instant::from_micros(0)).unwrap();
        run(&mut s, &b, 500_000);
        let n = b.borrow().steps;
        s.halt_with(Fault::Watchdog);
        assert!(run(&mut s, &b, 3_000_000).is_empty());
        assert_eq!(b.borrow().steps, n);
        assert_eq!(s.position_steps(), i32::try_from(n).unwrap());
        assert_eq!(s.status().fault, Some(Fault::Watchdog));
    }

    #[test]
    fn degenerate_config_does_not_panic() {
        let cfg = StepperConfig {
            nm_per_step: 0,
            min_nm: 10,
            max_nm: -10,
            default_speed_nm_per_s: 0,
            max_speed_nm_per_s: 0,
            accel_nm_per_s2: 0,
            stop_decel_nm_per_s2: 0,
            homing_speed_nm_per_s: 0,
            homing_backoff_nm: -5,
            needs_homing: false,
        };
        let (mut s, _b) = stepper(cfg);
        assert!(s.move_to(0, Instant::from_micros(0)).is_err());
        assert_eq!(s.info().resolution_pm, 1_000);
    }
}
