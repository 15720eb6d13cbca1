//! The controller: receives frames, dispatches commands to the axes, runs them, answers.
//!
//! It owns the receive decoder, the reply cache, the link watchdog and the
//! outbound queue, and the two axes. It sees hardware only through the axes
//! (embedded-hal traits) and time only through the `now` arguments.

use embedded_hal::digital::{InputPin, OutputPin};
use embedded_hal::spi::SpiDevice;
use heapless::Deque;
use zfocus_protocol::{
    encode, Answer, Axis, AxisSelect, Command, DecodeError, ErrorCode, Event, Fault, FilterTuning,
    FirmwareVersion, FocusState, FrameDecoder, LinkStats, LockTuning, LostReason, Rejection, Reply,
    Request, RigInfo, Status, ToHost, TuningField, WireFrame, MAX_FRAME_LEN, PROTOCOL_VERSION,
};

use crate::focus_lock::{
    default_lock_tuning, validate_lock_tuning, FocusLock, LockChange, LockInput,
};
use crate::fusion::{DepthFusion, FrameMeasurement};
use crate::kalman::{default_filter_tuning, validate_filter_tuning};
use crate::loop_trace::{LoopTrace, StageClock, Tracer};
use crate::outbound::Outbound;
use crate::piezo::{Piezo, PiezoConfig, PiezoHw};
use crate::reply_cache::{ReplyCache, RequestKey};
use crate::sensor::PositionSensor;
use crate::stage_history::{StageHistory, StagePath};
use crate::stepper::{Stepper, StepperConfig, StepperHw};
use crate::time::Instant;
use crate::watchdog::Watchdog;

/// The firmware's version, from the crate version.
pub const FIRMWARE_VERSION: FirmwareVersion = FirmwareVersion {
    major: parse_u8(env!("CARGO_PKG_VERSION_MAJOR")),
    minor: parse_u8(env!("CARGO_PKG_VERSION_MINOR")),
    patch: parse_u8(env!("CARGO_PKG_VERSION_PATCH")),
};

/// Decimal string to `u8`, saturating; stops at the first non-digit.
const fn parse_u8(s: &str) -> u8 {
    let bytes = s.as_bytes();
    let mut value: u32 = 0;
    let mut i = 0;
    while i < bytes.len() {
        let b = bytes[i];
        if !b.is_ascii_digit() {
            break;
        }
        value = value * 10 + (b - b'0') as u32;
        if value > u8::MAX as u32 {
            return u8::MAX;
        }
        i += 1;
    }
    value as u8
}

/// Knots of piezo path kept for latency correction. A focus-lock correction per frame makes
/// about two knots (slew, hold), so 48 knots cover about 24 frames: 240 ms at 100 frames/s,
/// far more than a camera's exposure-to-arrival latency.
pub const STAGE_HISTORY_KNOTS: usize = 48;

/// Configuration of the whole controller.
// Not `Eq`: the filter and lock tunings are `f32`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ControllerConfig {
    /// The piezo axis.
    pub piezo: PiezoConfig,
    /// The manipulator stepper (ignored when the rig has none).
    pub stepper: StepperConfig,
    /// Host silence after which moving axes are stopped (and an active focus lock with
    /// them), us.
    pub watchdog_timeout_us: u32,
    /// The depth filter at boot (invalid values: the defaults).
    pub filter: FilterTuning,
    /// The focus lock at boot (invalid values: the defaults).
    pub lock: LockTuning,
}

impl ControllerConfig {
    /// The reference rig: 100 um piezo, 25 mm / 40 nm-per-step manipulator, 1 s watchdog,
    /// the default filter and lock tunings.
    pub const fn default_rig() -> Self {
        ControllerConfig {
            piezo: PiezoConfig::default_rig(),
            stepper: StepperConfig::default_rig(),
            watchdog_timeout_us: 1_000_000,
            filter: default_filter_tuning(),
            lock: default_lock_tuning(),
        }
    }
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self::default_rig()
    }
}

/// The controller core, generic over its hardware.
///
/// `SPI`: the DAC's [`SpiDevice`]; `SENS`: the piezo [`PositionSensor`];
/// `STEP`, `DIR`, `EN`: stepper [`OutputPin`]s; `LO`, `HI`: limit switch [`InputPin`]s.
pub struct Controller<SPI, SENS, STEP, DIR, EN, LO, HI> {
    config: ControllerConfig,
    piezo: Piezo<SPI, SENS>,
    stepper: Option<Stepper<STEP, DIR, EN, LO, HI>>,
    decoder: FrameDecoder<MAX_FRAME_LEN>,
    frames_ok: u32,
    retransmissions: u32,
    cache: ReplyCache,
    watchdog: Watchdog,
    outbound: Outbound,
    fusion: DepthFusion,
    history: StageHistory<STAGE_HISTORY_KNOTS>,
    lock: FocusLock,
    /// Focus-lock events, sent after the reply of the command that caused them.
    lock_events: Deque<Event, 2>,
    /// The focus-drive target the lock last set while offloading (piezo plus manipulator,
    /// nm); the piezo walks back against the manipulator's steps to keep it.
    drive_target_nm: Option<i64>,
    /// Offload moves the lock started since boot.
    handovers: u32,
    /// The loop's stage times, when a clock is installed ([`Controller::set_stage_clock`]).
    tracer: Tracer,
}

impl<SPI, SENS, STEP, DIR, EN, LO, HI> Controller<SPI, SENS, STEP, DIR, EN, LO, HI>
where
    SPI: SpiDevice,
    SENS: PositionSensor,
    STEP: OutputPin,
    DIR: OutputPin,
    EN: OutputPin,
    LO: InputPin,
    HI: InputPin,
{
    /// Takes the hardware at `now`: writes the piezo DAC (0 nm, clamped into the soft limits)
    /// and enables the stepper driver.
    ///
    /// `stepper: None` = a rig without a manipulator (its commands answer UnknownAxis).
    pub fn new(
        config: ControllerConfig,
        piezo: PiezoHw<SPI, SENS>,
        stepper: Option<StepperHw<STEP, DIR, EN, LO, HI>>,
        now: Instant,
    ) -> Self {
        let mut c = Controller {
            config,
            piezo: Piezo::new(config.piezo, piezo, now),
            stepper: stepper.map(|hw| Stepper::new(config.stepper, hw)),
            decoder: FrameDecoder::new(),
            frames_ok: 0,
            retransmissions: 0,
            cache: ReplyCache::default(),
            watchdog: Watchdog::new(config.watchdog_timeout_us, now),
            outbound: Outbound::default(),
            fusion: DepthFusion::new(config.filter),
            history: StageHistory::new(),
            lock: FocusLock::new(config.lock),
            lock_events: Deque::new(),
            drive_target_nm: None,
            handovers: 0,
            tracer: Tracer::default(),
        };
        // An offload this rig cannot do (a band over half the piezo's travel, a speed
        // beyond the manipulator's) is turned off rather than half obeyed.
        if c.check_offload(&config.lock).is_err() {
            c.lock.retune(LockTuning {
                offload_band_nm: 0,
                ..c.lock.tuning()
            });
        }
        c.observe_piezo(now);
        c.drain_axis_events();
        c
    }

    /// Feed received bytes (any chunking). Complete requests are executed at `now`; replies queued.
    pub fn handle_bytes(&mut self, bytes: &[u8], now: Instant) {
        for &byte in bytes {
            // A zero ends a frame (COBS): its decoding happens in this push.
            if byte == 0 {
                self.tracer.frame_start();
            }
            if let Some(outcome) = self.decoder.push::<Request>(byte) {
                self.on_frame(outcome, now);
            }
        }
    }

    /// Run motion profiles (piezo setpoint slew, stepper step timing), limits, watchdog.
    pub fn poll(&mut self, now: Instant) {
        if self.guarded() && self.watchdog.expired(now) {
            self.watchdog_stop(now);
        }
        if let Some(change) = self.lock.poll(now) {
            self.on_lock_change(change, now);
        }
        // Only a record waiting for its DAC write reads the stage clock here.
        let traced = self.tracer.awaits_dac().then(|| self.tracer.ticks());
        let before = self.piezo.setpoint_nm();
        self.piezo.poll(now);
        if let Some(from) = traced.filter(|_| self.piezo.setpoint_nm() != before) {
            self.tracer.dac_written(from, now);
        }
        if let Some(s) = self.stepper.as_mut() {
            s.poll(now);
        }
        self.walk_back(now);
        self.observe_piezo(now);
        self.drain_axis_events();
    }

    /// Earliest time poll() has work to do (next step edge / setpoint update / focus-lock
    /// timeout / watchdog deadline), None if idle.
    pub fn poll_at(&self) -> Option<Instant> {
        let piezo = self.piezo.poll_at();
        let stepper = self.stepper.as_ref().and_then(|s| s.poll_at());
        let watchdog = self.guarded().then(|| self.watchdog.deadline());
        [piezo, stepper, watchdog, self.lock.poll_at()]
            .into_iter()
            .flatten()
            .min()
    }

    /// What the watchdog guards: an axis in motion, or a focus lock that may move the piezo.
    fn guarded(&self) -> bool {
        self.piezo.is_slewing()
            || self.stepper.as_ref().is_some_and(|s| s.is_active())
            || self.lock.is_active()
    }

    /// The filter and focus-lock state; the same as the GetFocusState answer.
    pub fn focus_state(&self, now: Instant) -> FocusState {
        focus_state_of(&self.fusion, &self.lock, &self.history, now, self.handovers)
    }

    /// Installs (or, with `None`, removes) the clock the loop's stage times are read
    /// from; the record starts empty. Without one, no clock is read.
    pub fn set_stage_clock(&mut self, clock: Option<StageClock>) {
        self.tracer.set_clock(clock);
    }

    /// The controller's share of the last two measured frames' way to the piezo (the
    /// older first): decode, filter and lock ticks, and when the DAC took the lock's new
    /// target; `None`s without a stage clock or before the first measurements. The older
    /// one's DAC write has happened by the time the newer frame's measurement arrived
    /// (the piezo takes a new target at its next update, `update_period_us` later).
    pub fn loop_traces(&self) -> [Option<LoopTrace>; 2] {
        self.tracer.last_two()
    }

    /// The depth fusion (filter, counters), read-only.
    pub fn fusion(&self) -> &DepthFusion {
        &self.fusion
    }

    /// The focus lock, read-only.
    pub fn focus_lock(&self) -> &FocusLock {
        &self.lock
    }

    /// Next encoded frame (zfocus_protocol::WireFrame: a ToHost message, COBS + 0x00 included) to send to the host.
    pub fn pop_outbound(&mut self) -> Option<WireFrame> {
        self.outbound.pop()
    }

    /// Frames dropped from the outbound queue because it was full (oldest events first).
    pub fn outbound_dropped(&self) -> u32 {
        self.outbound.dropped()
    }

    /// The rig's present state; the same as the GetStatus answer.
    pub fn status(&self, now: Instant) -> Status {
        let mut faults = self.piezo.faults();
        if let Some(s) = &self.stepper {
            for f in s.faults().iter() {
                faults.insert(f);
            }
        }
        Status {
            now_us: now.as_micros(),
            axes: [
                Some(self.piezo.status()),
                self.stepper.as_ref().map(|s| s.status()),
            ],
            faults,
            link: self.link_stats(),
        }
    }

    /// The rig's description; the same as the GetInfo answer.
    pub fn info(&self) -> RigInfo {
        RigInfo {
            firmware: FIRMWARE_VERSION,
            protocol_version: PROTOCOL_VERSION,
            axes: [
                Some(self.piezo.info()),
                self.stepper.as_ref().map(|s| s.info()),
            ],
            watchdog_timeout_us: self.config.watchdog_timeout_us,
        }
    }

    /// The receive-path counters.
    fn link_stats(&self) -> LinkStats {
        let d = self.decoder.stats();
        LinkStats {
            frames_ok: self.frames_ok,
            crc_errors: d.crc_errors,
            bad_frames: d.oversize.saturating_add(d.malformed),
            undecodable: d.undecodable,
            retransmissions: self.retransmissions,
        }
    }

    fn on_frame(&mut self, outcome: Result<Request, DecodeError>, now: Instant) {
        match outcome {
            Ok(request) => {
                self.watchdog.feed(now);
                self.frames_ok = self.frames_ok.saturating_add(1);
                // The path was flat up to now; a command may start a slew from here.
                self.observe_piezo(now);
                self.on_request(request, now);
            }
            Err(DecodeError::Undecodable { leading_u16 }) => {
                // The CRC was good, so the host sent it: it feeds the watchdog.
                self.watchdog.feed(now);
                if let Some(seq) = leading_u16 {
                    if let Some(frame) = encode_reply(seq, Err(ErrorCode::BadFrame)) {
                        self.outbound.push_reply(frame);
                    }
                }
            }
            // Counted by the decoder; nobody to answer.
            Err(DecodeError::Crc | DecodeError::Oversize | DecodeError::Malformed) => {}
        }
    }

    fn on_request(&mut self, request: Request, now: Instant) {
        let key = RequestKey::of(&request);
        if let Command::Hello { .. } = request.body {
            // A new session: its sequence numbers owe nothing to the last one.
            self.cache.clear();
        } else if let Some(cached) = key.and_then(|k| self.cache.lookup(k)) {
            let frame = cached.clone();
            self.retransmissions = self.retransmissions.saturating_add(1);
            self.outbound.push_reply(frame);
            return;
        }
        let result = self.execute(request.body, now);
        let frame = encode_reply(request.seq, result);
        // Events caused by the command go after its reply.
        if let Some(frame) = frame {
            if let (Some(k), false) = (key, matches!(request.body, Command::Hello { .. })) {
                self.cache.store(k, frame.clone());
            }
            self.outbound.push_reply(frame);
        }
        self.drain_axis_events();
    }

    fn execute(&mut self, command: Command, now: Instant) -> Result<Answer, ErrorCode> {
        match command {
            Command::Hello { protocol_version } => {
                if protocol_version == PROTOCOL_VERSION {
                    Ok(Answer::Hello {
                        protocol_version: PROTOCOL_VERSION,
                        firmware: FIRMWARE_VERSION,
                    })
                } else {
                    Err(ErrorCode::UnsupportedVersion {
                        supported: PROTOCOL_VERSION,
                    })
                }
            }
            Command::GetInfo => Ok(Answer::Info(self.info())),
            Command::GetStatus => {
                self.piezo.refresh(now);
                Ok(Answer::Status(self.status(now)))
            }
            Command::MoveTo { axis, position_nm } => match axis {
                Axis::Piezo => self.piezo_free()?.move_to(position_nm, now),
                Axis::Manipulator => self.stepper_free()?.move_to(position_nm, now),
            }
            .map(|()| Answer::Ack),
            Command::MoveBy { axis, delta_nm } => match axis {
                Axis::Piezo => self.piezo_free()?.move_by(delta_nm, now),
                Axis::Manipulator => self.stepper_free()?.move_by(delta_nm, now),
            }
            .map(|()| Answer::Ack),
            Command::SetSpeed { axis, nm_per_s } => match axis {
                Axis::Piezo => self.piezo.set_speed(nm_per_s),
                Axis::Manipulator => self.stepper_mut()?.set_speed(nm_per_s),
            }
            .map(|()| Answer::Ack),
            Command::Stop { axis } => {
                match axis {
                    AxisSelect::One(Axis::Piezo) => {
                        // Stopping the piezo releases the focus lock too (and stops its
                        // offload).
                        self.release_lock();
                        self.piezo.stop(now);
                    }
                    AxisSelect::One(Axis::Manipulator) => {
                        // The lock's offload move included: the lock then saturates or
                        // offloads again.
                        self.stepper_mut()?.stop();
                        self.drive_target_nm = None;
                    }
                    AxisSelect::All => {
                        self.release_lock();
                        self.piezo.stop(now);
                        if let Some(s) = self.stepper.as_mut() {
                            s.stop();
                        }
                    }
                }
                Ok(Answer::Ack)
            }
            Command::Home { axis } => match axis {
                Axis::Piezo => self.piezo_free()?.move_to(0, now),
                Axis::Manipulator => self.stepper_free()?.home(now),
            }
            .map(|()| Answer::Ack),
            Command::ClearFaults => {
                let piezo = self.piezo.clear_faults(now);
                let stepper = match self.stepper.as_mut() {
                    Some(s) => s.clear_faults(),
                    None => Ok(()),
                };
                piezo.and(stepper).map(|()| Answer::Ack)
            }
            Command::Heartbeat => Ok(Answer::Ack),
            Command::Measurement {
                frame_time_us,
                kind,
                value_nm,
                variance_nm2,
            } => {
                let m = FrameMeasurement {
                    frame_time: Instant::from_micros(frame_time_us),
                    kind,
                    value_nm: value_nm as f32,
                    variance_nm2,
                };
                self.tracer.measurement(frame_time_us, now);
                let target_before = self.piezo.target_nm();
                let fused = self.on_measurement(&m, now);
                self.tracer.close(self.piezo.target_nm() != target_before);
                fused
                    .map(|()| Answer::Ack)
                    .map_err(ErrorCode::MeasurementRejected)
            }
            Command::FocusLock {
                enable,
                target_defocus_nm,
            } => {
                if enable {
                    if let Some(f) = self.piezo.faults().iter().next() {
                        return Err(ErrorCode::FaultLatched(f));
                    }
                    self.drive_target_nm = None;
                    self.lock.engage(target_defocus_nm, now);
                } else if self.lock.is_engaged() {
                    self.release_lock();
                    self.piezo.stop(now);
                }
                Ok(Answer::Ack)
            }
            Command::SetFilterTuning(t) => {
                validate_filter_tuning(&t).map_err(|field| ErrorCode::InvalidTuning { field })?;
                self.fusion.retune(t);
                Ok(Answer::Ack)
            }
            Command::SetLockTuning(t) => {
                validate_lock_tuning(&t).map_err(|field| ErrorCode::InvalidTuning { field })?;
                self.check_offload(&t)
                    .map_err(|field| ErrorCode::InvalidTuning { field })?;
                self.lock.retune(t);
                Ok(Answer::Ack)
            }
            Command::GetFocusState => Ok(Answer::FocusState(self.focus_state(now))),
        }
    }

    /// The piezo, if the focus lock does not own it.
    fn piezo_free(&mut self) -> Result<&mut Piezo<SPI, SENS>, ErrorCode> {
        if self.lock.is_engaged() {
            return Err(ErrorCode::Busy);
        }
        Ok(&mut self.piezo)
    }

    /// The manipulator, if the host may move it: not while an engaged lock offloads to it.
    fn stepper_free(&mut self) -> Result<&mut Stepper<STEP, DIR, EN, LO, HI>, ErrorCode> {
        if self.lock.is_engaged() && self.offloads() {
            return Err(ErrorCode::Busy);
        }
        self.stepper_mut()
    }

    /// The offload fields of `t` against this rig: the band below half the piezo's travel,
    /// the speed within the manipulator's.
    fn check_offload(&self, t: &LockTuning) -> Result<(), TuningField> {
        if t.offload_band_nm == 0 {
            return Ok(());
        }
        let (lo, hi) = self.piezo.limits_nm();
        let travel = (i64::from(hi) - i64::from(lo)).unsigned_abs();
        if 2 * u64::from(t.offload_band_nm) >= travel {
            return Err(TuningField::OffloadBand);
        }
        if let Some(s) = self.stepper.as_ref() {
            if t.offload_speed_nm_per_s > s.info().max_speed_nm_per_s {
                return Err(TuningField::OffloadSpeed);
            }
        }
        Ok(())
    }

    /// Whether the manipulator carries the piezo as the lock's coarse drive: offload on and
    /// a manipulator present. The filter then takes both axes' motion as its known input.
    fn offloads(&self) -> bool {
        self.stepper.is_some() && self.lock.tuning().offload_band_nm > 0
    }

    /// The manipulator's position as part of the focus drive, nm (0 when it is not part).
    fn manipulator_part_nm(&self) -> i64 {
        match self.stepper.as_ref() {
            Some(s) if self.offloads() => i64::from(s.position_nm()),
            _ => 0,
        }
    }

    /// Records the focus drive's setpoint in the history (after anything that may have
    /// moved it): the piezo's, plus the manipulator's position when it carries the piezo.
    fn observe_piezo(&mut self, now: Instant) {
        let drive = i64::from(self.piezo.setpoint_nm()) + self.manipulator_part_nm();
        let drive = i32::try_from(drive.clamp(i64::from(i32::MIN), i64::from(i32::MAX)))
            .unwrap_or(i32::MAX);
        self.history.observe(now, drive);
    }

    /// Releases the lock and stops an offload move it started.
    fn release_lock(&mut self) {
        self.lock.release();
        self.stop_offload();
    }

    /// Stops the manipulator if the lock's offload moves it, and forgets the drive target.
    fn stop_offload(&mut self) {
        if self.drive_target_nm.take().is_some() {
            if let Some(s) = self.stepper.as_mut() {
                s.stop();
            }
        }
    }

    /// While the lock offloads, keeps the focus drive on its target as the manipulator
    /// steps: the piezo moves back by each step in the same poll.
    fn walk_back(&mut self, now: Instant) {
        let Some(drive) = self.drive_target_nm else {
            return;
        };
        if !self.lock.is_active() || !self.piezo.faults().is_empty() {
            return;
        }
        let (lo, hi) = self.piezo_reach();
        let want = (drive - self.manipulator_part_nm()).clamp(lo, hi);
        let delta = want - i64::from(self.piezo.target_nm());
        if delta != 0 {
            let delta = i32::try_from(delta).unwrap_or(0);
            if self.piezo.shift_quietly(delta, now).is_err() {
                if let Some(change) = self.lock.lose(now, LostReason::PiezoFault) {
                    self.on_lock_change(change, now);
                }
            }
        }
    }

    /// The piezo's soft limits as `(low, high)` nm, in order.
    fn piezo_reach(&self) -> (i64, i64) {
        let (lo, hi) = self.piezo.limits_nm();
        (i64::from(lo.min(hi)), i64::from(hi.max(lo)))
    }

    /// The focus drive's reach, nm: the piezo's limits, plus the manipulator's when it can
    /// take over (offload on, homed, no fault), else plus where it stands.
    fn drive_reach(&self) -> (i64, i64) {
        let (lo, hi) = self.piezo_reach();
        match self.stepper.as_ref() {
            Some(s) if self.offloads() && s.usable() => {
                let (m_lo, m_hi) = s.limits_nm();
                (lo + i64::from(m_lo), hi + i64::from(m_hi))
            }
            _ => {
                let m = self.manipulator_part_nm();
                (lo + m, hi + m)
            }
        }
    }

    /// Applies a drive target from the lock: the piezo takes `drive - manipulator`; when that
    /// falls within the offload band of either end of the piezo's travel and the manipulator
    /// is free to move, the manipulator starts a move that brings the piezo back to the
    /// middle of its travel (the walk-back then follows it step by step).
    fn apply_drive_target(&mut self, drive: i64, now: Instant) -> Result<(), ErrorCode> {
        let (lo, hi) = self.piezo_reach();
        let m = self.manipulator_part_nm();
        let want = drive - m;
        if self.offloads() {
            self.drive_target_nm = Some(drive);
            let band = i64::from(self.lock.tuning().offload_band_nm);
            let speed = self.lock.tuning().offload_speed_nm_per_s;
            if let Some(s) = self.stepper.as_mut() {
                if (want < lo + band || want > hi - band) && s.can_move() {
                    let (m_lo, m_hi) = s.limits_nm();
                    let centre = (lo + hi) / 2;
                    let m_target = (m + want - centre).clamp(i64::from(m_lo), i64::from(m_hi));
                    if m_target != m {
                        let m_target = i32::try_from(m_target).unwrap_or(s.position_nm());
                        if s.move_quietly_at(m_target, speed, now).is_ok() {
                            self.handovers = self.handovers.saturating_add(1);
                        }
                    }
                }
            }
        }
        let target = i32::try_from(want.clamp(lo, hi)).unwrap_or(0);
        if target != self.piezo.target_nm() {
            self.piezo.move_quietly(target, now)?;
        }
        Ok(())
    }

    /// Fuses a measurement; an engaged lock then corrects the piezo (or counts the outlier).
    fn on_measurement(&mut self, m: &FrameMeasurement, now: Instant) -> Result<(), Rejection> {
        self.observe_piezo(now);
        let filter_start = self.tracer.ticks();
        let fused = self.fusion.fuse(m, &self.history, now);
        self.tracer.stage_done(filter_start, false);
        match fused {
            Ok(()) => {}
            Err(Rejection::Outlier) => {
                if let Some(change) = self.lock.on_outlier(now) {
                    self.on_lock_change(change, now);
                }
                return Err(Rejection::Outlier);
            }
            Err(why) => return Err(why),
        }
        if !self.lock.is_engaged() || !self.piezo.faults().is_empty() {
            // A faulted piezo cannot re-acquire; the lock stays lost until faults clear.
            return Ok(());
        }
        let lock_start = self.tracer.ticks();
        let Some(defocus_now_nm) = self.fusion.defocus_at(now, &self.history) else {
            return Ok(());
        };
        let (min_nm, max_nm) = self.drive_reach();
        let m = self.manipulator_part_nm();
        let input = LockInput {
            defocus_now_nm,
            rate_nm_per_s: self.fusion.filter().state()[1],
            defocus_sigma_nm: libm::sqrtf(self.fusion.filter().covariance()[0][0].max(0.0)),
            drive_setpoint_nm: i64::from(self.piezo.setpoint_nm()) + m,
            drive_target_nm: i64::from(self.piezo.target_nm()) + m,
            min_nm,
            max_nm,
        };
        let (target, change) = self.lock.on_fused(now, input);
        if let Some(change) = change {
            self.on_lock_change(change, now);
        }
        if let Some(target) = target {
            let (before, dac_start) = (self.piezo.setpoint_nm(), self.tracer.ticks());
            let applied = self.apply_drive_target(target, now);
            if self.piezo.setpoint_nm() != before {
                self.tracer.dac_written_with_measurement(dac_start, now);
            }
            if applied.is_err() {
                if let Some(change) = self.lock.lose(now, LostReason::PiezoFault) {
                    self.on_lock_change(change, now);
                }
            }
        }
        self.observe_piezo(now);
        self.tracer.stage_done(lock_start, true);
        Ok(())
    }

    /// Queues the lock's news; a lost lock holds the piezo where it is and forgets the
    /// estimate (it is stale by the time measurements return).
    fn on_lock_change(&mut self, change: LockChange, now: Instant) {
        let event = match change {
            LockChange::Locked => Event::FocusLocked {
                at_us: now.as_micros(),
                piezo_nm: self.piezo.target_nm(),
            },
            LockChange::Saturated => Event::FocusSaturated {
                at_us: now.as_micros(),
                piezo_nm: self.piezo.target_nm(),
            },
            LockChange::Lost(reason) => {
                self.piezo.stop(now);
                self.stop_offload();
                self.fusion.reset();
                Event::FocusLost {
                    at_us: now.as_micros(),
                    reason,
                    piezo_nm: self.piezo.setpoint_nm(),
                }
            }
        };
        if self.lock_events.is_full() {
            let _ = self.lock_events.pop_front();
        }
        let _ = self.lock_events.push_back(event);
    }

    fn stepper_mut(&mut self) -> Result<&mut Stepper<STEP, DIR, EN, LO, HI>, ErrorCode> {
        self.stepper.as_mut().ok_or(ErrorCode::UnknownAxis)
    }

    /// The host went silent while something moved: stop everything at once.
    fn watchdog_stop(&mut self, now: Instant) {
        if let Some(change) = self.lock.lose(now, LostReason::Watchdog) {
            self.on_lock_change(change, now);
        }
        self.piezo.halt_with(Fault::Watchdog);
        if let Some(s) = self.stepper.as_mut() {
            s.halt_with(Fault::Watchdog);
        }
        self.push_event(Event::WatchdogStop {
            at_us: now.as_micros(),
        });
    }

    fn drain_axis_events(&mut self) {
        while let Some(e) = self.lock_events.pop_front() {
            self.push_event(e);
        }
        while let Some(e) = self.piezo.take_event() {
            self.push_event(e);
        }
        while let Some(e) = self.stepper.as_mut().and_then(|s| s.take_event()) {
            self.push_event(e);
        }
    }

    fn push_event(&mut self, event: Event) {
        if let Ok(frame) = encode(&ToHost::Event(event)) {
            self.outbound.push_event(frame);
        }
    }
}

/// Encodes a reply frame; `None` only if it would not fit a frame (never for our messages).
fn encode_reply(seq: u16, result: Result<Answer, ErrorCode>) -> Option<WireFrame> {
    encode(&ToHost::Reply(Reply { seq, result })).ok()
}

/// The focus state a controller reports, from the filter, the lock and the stage's path at
/// `now` (with `handovers` offload moves so far): also what a host that runs the same
/// filter and lock itself (a rig of vendor controllers) reports.
pub fn focus_state_of(
    fusion: &DepthFusion,
    lock: &FocusLock,
    history: &impl StagePath,
    now: Instant,
    handovers: u32,
) -> FocusState {
    let f = fusion.filter();
    let [defocus_nm, rate_nm_per_s] = f.state();
    let p = f.covariance();
    let stats = f.stats();
    let (phase, lost_reason) = lock.phase();
    FocusState {
        now_us: now.as_micros(),
        filter_time_us: fusion.time().map(Instant::as_micros),
        defocus_nm,
        rate_nm_per_s,
        covariance: [p[0][0], p[0][1], p[1][1]],
        defocus_now_nm: fusion.defocus_at(now, history).unwrap_or(defocus_nm),
        accepted: stats.accepted,
        outliers: stats.outliers,
        invalid: stats.invalid,
        reacquisitions: stats.reacquisitions,
        lock: phase,
        lost_reason,
        target_defocus_nm: lock.target_defocus_nm(),
        handovers,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::no_pin::NoPin;
    use crate::piezo::code_for_nm;
    use crate::test_support::{bench, cobs_encode, decode_all, piezo_hw, TestSensor, TestSpi};
    use proptest::prelude::*;
    use zfocus_protocol::{Answer, MeasurementKind};

    use crate::test_support::{move_to, Rig};

    #[test]
    fn hello_checks_the_version() {
        let mut r = Rig::homed();
        assert_eq!(
            r.send(
                1,
                Command::Hello {
                    protocol_version: PROTOCOL_VERSION
                }
            ),
            Ok(Answer::Hello {
                protocol_version: PROTOCOL_VERSION,
                firmware: FIRMWARE_VERSION
            })
        );
        assert_eq!(
            r.send(
                2,
                Command::Hello {
                    protocol_version: 99
                }
            ),
            Err(ErrorCode::UnsupportedVersion {
                supported: PROTOCOL_VERSION
            })
        );
        assert_eq!(
            FIRMWARE_VERSION,
            FirmwareVersion {
                major: 0,
                minor: 1,
                patch: 0
            }
        );
    }

    #[test]
    fn info_describes_the_rig() {
        let mut r = Rig::new(ControllerConfig::default_rig());
        let info = r.c.info();
        assert_eq!(r.send(1, Command::GetInfo), Ok(Answer::Info(info)));
        assert_eq!(info.watchdog_timeout_us, 1_000_000);
        let p = info.axes[0].unwrap();
        assert_eq!(
            (p.min_nm, p.max_nm, p.max_speed_nm_per_s),
            (0, 100_000, 10_000_000)
        );
        let m = info.axes[1].unwrap();
        assert_eq!((m.min_nm, m.max_nm), (0, 25_000_000));
        assert_eq!((m.resolution_pm, m.max_speed_nm_per_s), (40_000, 2_900_000));
        assert!(m.needs_homing);
    }

    #[test]
    fn status_reply_equals_status() {
        let mut r = Rig::homed();
        r.now_us = 1234;
        let status = r.c.status(r.now());
        let Ok(Answer::Status(answered)) = r.send(3, Command::GetStatus) else {
            panic!("status answer");
        };
        // The answer counts its own frame.
        assert_eq!(answered.link.frames_ok, status.link.frames_ok + 1);
        assert_eq!(answered.axes, status.axes);
        assert_eq!(answered.now_us, 1234);
    }

    #[test]
    fn piezo_move_reaches_target_and_reports_done() {
        let mut r = Rig::homed();
        assert_eq!(r.send(1, move_to(Axis::Piezo, 50_000)), Ok(Answer::Ack));
        r.run_to(100_000);
        assert_eq!(
            r.events(),
            vec![Event::MoveDone {
                axis: Axis::Piezo,
                position_nm: 50_000
            }]
        );
        // The slew's first 100 nm are written with the command: at the target after
        // 49.9 ms, settled 2 ms later.
        assert_eq!(r.log.last().unwrap().0, 51_900);
        assert_eq!(
            *r.b.borrow().codes.last().unwrap(),
            code_for_nm(50_000, 100_000)
        );
        let s = r.axis(Axis::Piezo);
        assert_eq!(
            (s.position_nm, s.target_nm, s.moving),
            (50_000, 50_000, false)
        );
    }

    #[test]
    fn out_of_range_is_refused_with_no_motion() {
        let mut r = Rig::homed();
        let writes = r.dac_writes();
        let piezo_err = Err(ErrorCode::OutOfRange {
            min_nm: 0,
            max_nm: 100_000,
        });
        let stepper_err = Err(ErrorCode::OutOfRange {
            min_nm: 0,
            max_nm: 25_000_000,
        });
        assert_eq!(r.send(1, move_to(Axis::Piezo, 100_001)), piezo_err);
        assert_eq!(r.send(2, move_to(Axis::Piezo, -1)), piezo_err);
        let by = |axis, delta_nm| Command::MoveBy { axis, delta_nm };
        assert_eq!(r.send(3, by(Axis::Piezo, i32::MIN)), piezo_err);
        assert_eq!(
            r.send(4, move_to(Axis::Manipulator, 25_000_001)),
            stepper_err
        );
        assert_eq!(r.send(5, by(Axis::Manipulator, -40)), stepper_err);
        assert_eq!(r.send(6, by(Axis::Manipulator, i32::MAX)), stepper_err);
        r.run_to(2_000_000);
        assert_eq!(r.steps(), 0);
        assert_eq!(r.dac_writes(), writes);
        assert!(r.events().is_empty());
        assert_eq!(r.axis(Axis::Piezo).target_nm, 0);
        assert_eq!(r.axis(Axis::Manipulator).target_nm, 0);
    }

    #[test]
    fn retransmission_is_answered_identically_without_executing() {
        let mut r = Rig::homed();
        let request = Request {
            seq: 5,
            body: Command::MoveBy {
                axis: Axis::Manipulator,
                delta_nm: 1_000_000,
            },
        };
        let frame = encode(&request).unwrap();
        r.c.handle_bytes(&frame, r.now());
        let first = r.c.pop_outbound().unwrap();
        assert_eq!(r.c.pop_outbound(), None);
        r.run_to(10_000);
        r.c.handle_bytes(&frame, r.now());
        let second = r.c.pop_outbound().unwrap();
        assert_eq!(first, second);
        r.run_to(2_000_000);
        // Executed once: 1 mm, not 2.
        assert_eq!(r.steps(), 25_000);
        assert_eq!(r.axis(Axis::Manipulator).position_nm, 1_000_000);
        // Even after the move finished, the same seq + payload is still a retransmission.
        r.c.handle_bytes(&frame, r.now());
        assert_eq!(r.c.pop_outbound(), Some(first));
        r.run_to(4_000_000);
        assert_eq!(r.steps(), 25_000);
        assert_eq!(r.c.status(r.now()).link.retransmissions, 2);
        // A new seq with the same body is a new command.
        assert_eq!(
            r.send(
                6,
                Command::MoveBy {
                    axis: Axis::Manipulator,
                    delta_nm: 1_000_000
                }
            ),
            Ok(Answer::Ack)
        );
        r.run_to(6_000_000);
        assert_eq!(r.steps(), 50_000);
    }

    #[test]
    fn hello_starts_a_fresh_cache() {
        let mut r = Rig::homed();
        let body = Command::MoveBy {
            axis: Axis::Piezo,
            delta_nm: 1_000,
        };
        assert_eq!(r.send(0, body), Ok(Answer::Ack));
        assert_eq!(
            r.send(
                0,
                Command::Hello {
                    protocol_version: PROTOCOL_VERSION
                }
            ),
            Ok(Answer::Hello {
                protocol_version: PROTOCOL_VERSION,
                firmware: FIRMWARE_VERSION
            })
        );
        // The host restarted at seq 0 with the same command: executed again.
        assert_eq!(r.send(0, body), Ok(Answer::Ack));
        assert_eq!(r.axis(Axis::Piezo).target_nm, 2_000);
        assert_eq!(r.c.status(r.now()).link.retransmissions, 0);
    }

    #[test]
    fn undecodable_payload_with_good_crc_gets_bad_frame() {
        let mut r = Rig::homed();
        // seq 300 (varint 0xAC 0x02), then command tag 0x7F: not a Command.
        let payload = [0xAC, 0x02, 0x7F, 0x01];
        let crc = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC).checksum(&payload);
        let mut raw = payload.to_vec();
        raw.extend_from_slice(&crc.to_le_bytes());
        let out = r.feed(&cobs_encode(&raw));
        assert_eq!(
            out,
            vec![ToHost::Reply(Reply {
                seq: 300,
                result: Err(ErrorCode::BadFrame)
            })]
        );
        assert_eq!(r.c.status(r.now()).link.undecodable, 1);
        // A frame with a bad CRC: counted, never answered.
        let mut bad = raw.clone();
        bad[2] ^= 0x01;
        assert!(r.feed(&cobs_encode(&bad)).is_empty());
        let link = r.c.status(r.now()).link;
        assert_eq!((link.crc_errors, link.frames_ok), (1, 0));
        // Garbage, then a good frame: the good one is answered.
        let mut bytes = vec![0x13, 0x37, 0x00];
        bytes.extend_from_slice(
            &encode(&Request {
                seq: 9,
                body: Command::Heartbeat,
            })
            .unwrap(),
        );
        let out = r.feed(&bytes);
        assert_eq!(
            out,
            vec![ToHost::Reply(Reply {
                seq: 9,
                result: Ok(Answer::Ack)
            })]
        );
        assert_eq!(r.c.status(r.now()).link.bad_frames, 1);
    }

    #[test]
    fn bytes_in_any_chunking() {
        let mut r = Rig::homed();
        let mut stream = Vec::new();
        for seq in 0..5u16 {
            stream.extend_from_slice(
                &encode(&Request {
                    seq,
                    body: Command::Heartbeat,
                })
                .unwrap(),
            );
        }
        for chunk in stream.chunks(3) {
            r.c.handle_bytes(chunk, r.now());
        }
        let seqs: Vec<u16> = r
            .drain()
            .iter()
            .filter_map(|m| match m {
                ToHost::Reply(rep) => Some(rep.seq),
                ToHost::Event(_) => None,
            })
            .collect();
        assert_eq!(seqs, vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn stepper_refusals_busy_not_homed_invalid_speed() {
        let mut r = Rig::new(ControllerConfig::default_rig());
        r.b.borrow_mut().pos_steps = 2_000;
        assert_eq!(
            r.send(1, move_to(Axis::Manipulator, 1_000)),
            Err(ErrorCode::NotHomed)
        );
        assert_eq!(
            r.send(
                2,
                Command::MoveBy {
                    axis: Axis::Manipulator,
                    delta_nm: 1
                }
            ),
            Err(ErrorCode::NotHomed)
        );
        assert_eq!(
            r.send(
                3,
                Command::Home {
                    axis: Axis::Manipulator
                }
            ),
            Ok(Answer::Ack)
        );
        assert_eq!(
            r.send(4, move_to(Axis::Manipulator, 1_000)),
            Err(ErrorCode::Busy)
        );
        assert_eq!(
            r.send(
                5,
                Command::Home {
                    axis: Axis::Manipulator
                }
            ),
            Err(ErrorCode::Busy)
        );
        let speed = |axis, nm_per_s| Command::SetSpeed { axis, nm_per_s };
        assert_eq!(
            r.send(6, speed(Axis::Manipulator, 0)),
            Err(ErrorCode::InvalidSpeed {
                max_nm_per_s: 2_900_000
            })
        );
        assert_eq!(
            r.send(7, speed(Axis::Manipulator, 2_900_001)),
            Err(ErrorCode::InvalidSpeed {
                max_nm_per_s: 2_900_000
            })
        );
        assert_eq!(
            r.send(8, speed(Axis::Piezo, 10_000_001)),
            Err(ErrorCode::InvalidSpeed {
                max_nm_per_s: 10_000_000
            })
        );
        assert_eq!(
            r.send(9, speed(Axis::Manipulator, 1_000_000)),
            Ok(Answer::Ack)
        );
        // The piezo retargets at any time.
        assert_eq!(r.send(10, move_to(Axis::Piezo, 10_000)), Ok(Answer::Ack));
        assert_eq!(r.send(11, move_to(Axis::Piezo, 20_000)), Ok(Answer::Ack));
        r.run_to(1_000_000);
        assert!(r.events().contains(&Event::Homed {
            axis: Axis::Manipulator
        }));
        let m = r.axis(Axis::Manipulator);
        assert!(m.homed);
        assert_eq!((m.position_nm, m.speed_nm_per_s), (100_000, 1_000_000));
        assert_eq!(
            r.send(12, move_to(Axis::Manipulator, 1_000)),
            Ok(Answer::Ack)
        );
    }

    #[test]
    fn rig_without_stepper_answers_unknown_axis() {
        let b = bench();
        let mut c: Controller<TestSpi, TestSensor, NoPin, NoPin, NoPin, NoPin, NoPin> =
            Controller::new(
                ControllerConfig::default_rig(),
                piezo_hw(&b),
                None,
                Instant::from_micros(0),
            );
        let mut ask = |seq: u16, body: Command| {
            c.handle_bytes(
                &encode(&Request { seq, body }).unwrap(),
                Instant::from_micros(0),
            );
            let msgs = decode_all(&c.pop_outbound().unwrap());
            assert_eq!(c.pop_outbound(), None);
            match msgs.as_slice() {
                [ToHost::Reply(r)] if r.seq == seq => r.result,
                other => panic!("{other:?}"),
            }
        };
        let m = Axis::Manipulator;
        for (seq, body) in [
            move_to(m, 0),
            Command::MoveBy {
                axis: m,
                delta_nm: 0,
            },
            Command::SetSpeed {
                axis: m,
                nm_per_s: 1,
            },
            Command::Home { axis: m },
            Command::Stop {
                axis: AxisSelect::One(m),
            },
        ]
        .into_iter()
        .enumerate()
        {
            assert_eq!(ask(seq as u16, body), Err(ErrorCode::UnknownAxis));
        }
        assert_eq!(
            ask(
                10,
                Command::Stop {
                    axis: AxisSelect::All
                }
            ),
            Ok(Answer::Ack)
        );
        assert_eq!(ask(11, Command::ClearFaults), Ok(Answer::Ack));
        assert_eq!(ask(12, move_to(Axis::Piezo, 1_000)), Ok(Answer::Ack));
        assert_eq!(c.info().axes[1], None);
        assert_eq!(c.status(Instant::from_micros(0)).axes[1], None);
    }

    #[test]
    fn watchdog_stops_moving_axes_after_timeout_not_before() {
        let mut r = Rig::homed();
        assert_eq!(
            r.send(1, move_to(Axis::Manipulator, 10_000_000)),
            Ok(Answer::Ack)
        );
        assert_eq!(r.send(2, move_to(Axis::Piezo, 100_000)), Ok(Answer::Ack));
        r.run_to(1_000_000);
        assert!(r
            .events()
            .iter()
            .all(|e| !matches!(e, Event::WatchdogStop { .. })));
        assert!(r.axis(Axis::Manipulator).moving);
        let steps_at_timeout = r.steps();
        r.run_to(1_000_001);
        assert!(r
            .events()
            .contains(&Event::WatchdogStop { at_us: 1_000_001 }));
        // Stopped at once: no step after the deadline, no ramp.
        assert_eq!(r.steps(), steps_at_timeout);
        r.run_to(5_000_000);
        assert_eq!(r.steps(), steps_at_timeout);
        let status = r.c.status(r.now());
        assert!(status.faults.contains(Fault::Watchdog));
        let m = r.axis(Axis::Manipulator);
        assert!(!m.moving);
        assert_eq!(m.fault, Some(Fault::Watchdog));
        assert_eq!(m.target_nm, m.position_nm);
        assert_eq!(r.axis(Axis::Piezo).fault, Some(Fault::Watchdog));
        assert_eq!(
            r.send(3, move_to(Axis::Piezo, 0)),
            Err(ErrorCode::FaultLatched(Fault::Watchdog))
        );
        assert_eq!(r.send(4, Command::ClearFaults), Ok(Answer::Ack));
        assert!(r.c.status(r.now()).faults.is_empty());
        assert_eq!(r.send(5, move_to(Axis::Piezo, 0)), Ok(Answer::Ack));
    }

    #[test]
    fn heartbeats_keep_a_long_move_going() {
        let mut r = Rig::homed();
        assert_eq!(
            r.send(1, move_to(Axis::Manipulator, 10_000_000)),
            Ok(Answer::Ack)
        );
        for i in 1..=12u16 {
            r.run_to(u64::from(i) * 500_000);
            assert_eq!(r.send(1 + i, Command::Heartbeat), Ok(Answer::Ack));
        }
        assert_eq!(r.steps(), 250_000);
        assert_eq!(
            r.events(),
            vec![Event::MoveDone {
                axis: Axis::Manipulator,
                position_nm: 10_000_000
            }]
        );
    }

    #[test]
    fn silence_while_idle_is_fine() {
        let mut r = Rig::homed();
        assert_eq!(r.c.poll_at(), None);
        r.run_to(10_000_000);
        assert!(r.events().is_empty());
        // A piezo move that finishes well within the timeout, then silence.
        assert_eq!(r.send(1, move_to(Axis::Piezo, 1_000)), Ok(Answer::Ack));
        r.run_to(30_000_000);
        assert_eq!(
            r.events(),
            vec![Event::MoveDone {
                axis: Axis::Piezo,
                position_nm: 1_000
            }]
        );
        assert_eq!(r.c.poll_at(), None);
    }

    #[test]
    fn stop_all_decelerates_the_stepper_and_holds_the_piezo() {
        let mut r = Rig::homed();
        let slow = Command::SetSpeed {
            axis: Axis::Piezo,
            nm_per_s: 100_000,
        };
        assert_eq!(r.send(1, slow), Ok(Answer::Ack));
        assert_eq!(
            r.send(2, move_to(Axis::Manipulator, 10_000_000)),
            Ok(Answer::Ack)
        );
        assert_eq!(r.send(3, move_to(Axis::Piezo, 100_000)), Ok(Answer::Ack));
        r.run_to(500_000);
        assert_eq!(
            r.send(
                4,
                Command::Stop {
                    axis: AxisSelect::All
                }
            ),
            Ok(Answer::Ack)
        );
        let at_stop = r.steps();
        r.run_to(1_000_000);
        // 2 mm/s decelerating at the stop's 100 mm/s^2: 20 um = 500 more steps.
        assert_eq!(r.steps() - at_stop, 500);
        let m = r.axis(Axis::Manipulator);
        assert!(!m.moving);
        assert_eq!(m.target_nm, m.position_nm);
        // 0.1 mm/s for 500 ms, and the first 10 nm written with the command: the piezo
        // holds 50.01 um.
        let p = r.axis(Axis::Piezo);
        assert_eq!(
            (p.target_nm, p.position_nm, p.moving),
            (50_010, 50_010, false)
        );
        assert_eq!(
            r.events(),
            vec![
                Event::MoveDone {
                    axis: Axis::Piezo,
                    position_nm: 50_010
                },
                Event::MoveDone {
                    axis: Axis::Manipulator,
                    position_nm: m.position_nm
                }
            ]
        );
    }

    #[test]
    fn limit_switch_fault_reaches_the_host() {
        let mut r = Rig::homed();
        r.b.borrow_mut().high_switch = 1_000;
        assert_eq!(
            r.send(1, move_to(Axis::Manipulator, 1_000_000)),
            Ok(Answer::Ack)
        );
        r.run_to(1_000_000);
        assert_eq!(r.steps(), 1_000);
        assert_eq!(
            r.events(),
            vec![Event::Fault {
                axis: Axis::Manipulator,
                fault: Fault::LimitHigh
            }]
        );
        assert!(r.c.status(r.now()).faults.contains(Fault::LimitHigh));
        assert_eq!(
            r.send(2, move_to(Axis::Manipulator, 0)),
            Err(ErrorCode::FaultLatched(Fault::LimitHigh))
        );
        assert_eq!(r.send(3, Command::ClearFaults), Ok(Answer::Ack));
        assert_eq!(r.send(4, move_to(Axis::Manipulator, 0)), Ok(Answer::Ack));
        r.run_to(2_000_000);
        assert_eq!(r.b.borrow().pos_steps, 0);
    }

    #[test]
    fn hardware_fault_persists_until_the_bus_works() {
        let mut r = Rig::homed();
        r.b.borrow_mut().sensor_fail = true;
        assert_eq!(r.send(1, move_to(Axis::Piezo, 1_000)), Ok(Answer::Ack));
        r.run_to(10_000);
        assert_eq!(
            r.events(),
            vec![Event::Fault {
                axis: Axis::Piezo,
                fault: Fault::Hardware
            }]
        );
        assert_eq!(
            r.send(2, Command::ClearFaults),
            Err(ErrorCode::FaultPersists(Fault::Hardware))
        );
        r.b.borrow_mut().sensor_fail = false;
        assert_eq!(r.send(3, Command::ClearFaults), Ok(Answer::Ack));
    }

    #[test]
    fn home_piezo_moves_to_zero() {
        let mut r = Rig::homed();
        assert_eq!(r.send(1, move_to(Axis::Piezo, 2_000)), Ok(Answer::Ack));
        r.run_to(10_000);
        assert_eq!(
            r.send(2, Command::Home { axis: Axis::Piezo }),
            Ok(Answer::Ack)
        );
        r.run_to(20_000);
        assert_eq!(*r.b.borrow().codes.last().unwrap(), 0);
        assert_eq!(r.axis(Axis::Piezo).position_nm, 0);
    }

    /// One thing the host (or the line) can do.
    #[derive(Debug, Clone)]
    enum Action {
        Garbage(Vec<u8>),
        Send(u16, Command),
        Corrupt(u16, Command, usize, u8),
        Wait(u32),
    }

    fn axis_strategy() -> impl Strategy<Value = Axis> {
        prop_oneof![Just(Axis::Piezo), Just(Axis::Manipulator)]
    }

    fn position_strategy() -> impl Strategy<Value = i32> {
        prop_oneof![
            1 => any::<i32>(),
            4 => -100_000..5_200_000i32,
            3 => 0..100_000i32,
            1 => -200_000..200_000i32,
        ]
    }

    fn command_strategy() -> impl Strategy<Value = Command> {
        prop_oneof![
            1 => any::<u16>().prop_map(|v| Command::Hello {
                protocol_version: v % 3
            }),
            1 => Just(Command::GetInfo),
            1 => Just(Command::GetStatus),
            4 => (axis_strategy(), position_strategy())
                .prop_map(|(axis, position_nm)| Command::MoveTo { axis, position_nm }),
            3 => (axis_strategy(), position_strategy())
                .prop_map(|(axis, delta_nm)| Command::MoveBy { axis, delta_nm }),
            1 => (axis_strategy(), prop_oneof![1 => any::<u32>(), 3 => 0..3_000_000u32])
                .prop_map(|(axis, nm_per_s)| Command::SetSpeed { axis, nm_per_s }),
            1 => prop_oneof![
                axis_strategy().prop_map(AxisSelect::One),
                Just(AxisSelect::All)
            ]
            .prop_map(|axis| Command::Stop { axis }),
            1 => axis_strategy().prop_map(|axis| Command::Home { axis }),
            1 => Just(Command::ClearFaults),
            1 => Just(Command::Heartbeat),
            5 => focus_command_strategy(),
        ]
    }

    /// Measurements (often far outside the piezo's reach, so the lock saturates), lock
    /// engagement, and tunings with any bits (NaN and negative included).
    fn focus_command_strategy() -> impl Strategy<Value = Command> {
        let kind = prop_oneof![
            3 => Just(MeasurementKind::Absolute),
            1 => (0..3_000_000u64).prop_map(|from_frame_time_us| MeasurementKind::Increment {
                from_frame_time_us
            }),
        ];
        let variance = prop_oneof![4 => 1.0..1e6f32, 1 => any::<f32>()];
        prop_oneof![
            6 => (0..3_000_000u64, kind, position_strategy(), variance).prop_map(
                |(frame_time_us, kind, value_nm, variance_nm2)| Command::Measurement {
                    frame_time_us,
                    kind,
                    value_nm,
                    variance_nm2,
                }
            ),
            2 => (any::<bool>(), -5_000..5_000i32).prop_map(|(enable, target_defocus_nm)| {
                Command::FocusLock {
                    enable,
                    target_defocus_nm,
                }
            }),
            1 => (any::<f32>(), any::<f32>(), any::<f32>()).prop_map(|(q, g, v)| {
                Command::SetFilterTuning(FilterTuning {
                    process_noise_nm2_per_s3: q,
                    gate_sigma: g,
                    initial_rate_variance_nm2_per_s2: v,
                    ..default_filter_tuning()
                })
            }),
            1 => (0.0..2.0f32, any::<u8>(), any::<u32>()).prop_map(|(kp, n, us)| {
                Command::SetLockTuning(LockTuning {
                    kp,
                    lock_frames: n,
                    lost_timeout_us: us % 2_000_000,
                    max_step_nm: us % 200_000,
                    ..default_lock_tuning()
                })
            }),
            1 => Just(Command::GetFocusState),
        ]
    }

    fn action_strategy() -> impl Strategy<Value = Action> {
        prop_oneof![
            1 => proptest::collection::vec(any::<u8>(), 0..200).prop_map(Action::Garbage),
            // Few distinct seqs, so retransmissions (same seq and body) happen too.
            6 => (0..16u16, command_strategy()).prop_map(|(s, c)| Action::Send(s, c)),
            1 => (0..16u16, command_strategy(), any::<usize>(), 1..=255u8)
                .prop_map(|(s, c, i, x)| Action::Corrupt(s, c, i, x)),
            4 => prop_oneof![1..2_000u32, 1..300_000u32, 900_000..1_500_000u32]
                .prop_map(Action::Wait),
        ]
    }

    /// Runs `actions` against a rig with narrowed soft limits (piezo 10..=90 um,
    /// manipulator 0..=5 mm), checking after each that nothing left them.
    /// `homed`: the manipulator needs no homing and starts at 0 nm (physical 0), and
    /// `Home` on it is left out, so the stepper may never leave `0..=5 mm` at all.
    fn check_actions(actions: Vec<Action>, homed: bool) -> Result<(), TestCaseError> {
        let mut cfg = ControllerConfig::default_rig();
        cfg.piezo.min_nm = 10_000;
        cfg.piezo.max_nm = 90_000;
        cfg.stepper.max_nm = 5_000_000; // 125_000 steps
        cfg.stepper.needs_homing = !homed;
        let mut r = Rig::new(cfg);
        let start = if homed { 0 } else { 1_000 };
        {
            let mut b = r.b.borrow_mut();
            b.pos_steps = start;
            b.pos_min = start;
            b.pos_max = start;
        }
        let lowest = if homed { 0 } else { -1 };
        for action in actions {
            match action {
                Action::Garbage(bytes) => {
                    r.feed(&bytes);
                }
                Action::Send(
                    _,
                    Command::Home {
                        axis: Axis::Manipulator,
                    },
                ) if homed => {}
                Action::Send(seq, body) => {
                    // Flush whatever partial frame the garbage left, then exactly one reply.
                    r.feed(&[0]);
                    // Any answer will do; `send` checks there is exactly one, with this seq.
                    let _ = r.send(seq, body);
                }
                Action::Corrupt(seq, body, i, x) => {
                    let mut frame = encode(&Request { seq, body }).unwrap().to_vec();
                    let n = frame.len();
                    frame[i % n] ^= x;
                    r.feed(&frame);
                }
                Action::Wait(us) => {
                    let end = r.now_us + u64::from(us);
                    r.run_to(end);
                }
            }
            let b = r.b.borrow();
            let lo = code_for_nm(10_000, 100_000);
            let hi = code_for_nm(90_000, 100_000);
            prop_assert!(
                b.codes.iter().all(|&c| (lo..=hi).contains(&c)),
                "DAC outside soft limits"
            );
            // Never below the soft limit (or the low switch at -1 while homing), never above.
            prop_assert!(
                b.pos_min >= lowest,
                "stepper below {}: {}",
                lowest,
                b.pos_min
            );
            prop_assert!(
                b.pos_max <= 125_000,
                "stepper above the soft limit: {}",
                b.pos_max
            );
            prop_assert_eq!(b.dir_glitches, 0);
            drop(b);
            let status = r.c.status(r.now());
            if let Some(m) = status.axes[1] {
                if m.homed && !m.moving {
                    prop_assert!((0..=5_000_000).contains(&m.position_nm));
                }
            }
        }
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            cases: 128,
            rng_seed: proptest::test_runner::RngSeed::Fixed(0x5eed_c0de),
            ..ProptestConfig::default()
        })]

        #[test]
        fn random_input_never_panics_or_leaves_the_limits(
            actions in proptest::collection::vec(action_strategy(), 1..40)
        ) {
            check_actions(actions, false)?;
        }

        #[test]
        fn random_input_on_a_homed_rig_stays_within_soft_limits(
            actions in proptest::collection::vec(action_strategy(), 1..40)
        ) {
            check_actions(actions, true)?;
        }
    }
}
