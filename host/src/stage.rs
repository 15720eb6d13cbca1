//! The z-stage seen from the host: the [`Stage`] trait in host units (`f64`
//! micrometres and seconds) and [`SerialStage`], its implementation over a [`Link`].
//!
//! Owns unit conversion at the API boundary and the meaning of answers. It must not
//! touch bytes or the port (that is [`crate::link`]) nor enforce soft limits: the
//! controller does, and refuses a move outside them without moving.

use std::time::Duration;

use zfocus_protocol::{
    Answer, Axis, AxisKind, AxisSelect, Command, ErrorCode, Event, Fault, FilterTuning,
    FirmwareVersion, FocusState, LinkStats, LockTuning, MeasurementKind, Rejection, RigInfo,
    Status,
};

use crate::clock::{Clock, ClockError, WallClock};
use crate::link::{answer_kind, Link, LinkError};
use crate::units::{self, UnitError};

/// How often [`Stage::wait_settled`] asks for status on the wall clock. Each `GetStatus`
/// also feeds the controller's watchdog, which stops moving axes when the host falls silent.
pub const SETTLE_POLL_PERIOD: Duration = crate::clock::DEFAULT_POLL_PERIOD;

/// How long [`SerialStage::stop_started`] waits for stopped axes to come to rest (the
/// manipulator decelerates at its quick-stop rate: 20 ms from its default 2 mm/s) before it
/// reports.
pub const STOP_REST_WAIT: Duration = Duration::from_secs(2);

/// Static description of one axis, host units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisDescription {
    /// Which axis.
    pub axis: Axis,
    /// How it is driven.
    pub kind: AxisKind,
    /// Lower soft limit, um.
    pub min_um: f64,
    /// Upper soft limit, um.
    pub max_um: f64,
    /// Smallest commandable increment, um.
    pub resolution_um: f64,
    /// Highest speed accepted, um/s.
    pub max_speed_um_per_s: f64,
    /// Whether the axis must be homed before it accepts moves.
    pub needs_homing: bool,
}

/// Static description of the rig, host units.
#[derive(Debug, Clone, PartialEq)]
pub struct StageInfo {
    /// Controller firmware version.
    pub firmware: FirmwareVersion,
    /// Protocol version the controller speaks.
    pub protocol_version: u16,
    /// The axes the controller drives, in wire order.
    pub axes: Vec<AxisDescription>,
    /// Host silence after which the controller stops moving axes, s.
    pub watchdog_timeout_s: f64,
}

impl StageInfo {
    /// The description of `axis`, if the controller drives it.
    pub fn axis(&self, axis: Axis) -> Option<&AxisDescription> {
        self.axes.iter().find(|a| a.axis == axis)
    }
}

/// Present state of one axis, host units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisState {
    /// Which axis.
    pub axis: Axis,
    /// Measured position, um (piezo: sensor readback; manipulator: step count).
    pub position_um: f64,
    /// Where the present or last move goes, um.
    pub target_um: f64,
    /// Speed of moves, um/s.
    pub speed_um_per_s: f64,
    /// A move or homing is in progress.
    pub moving: bool,
    /// The axis is referenced (always true for the piezo).
    pub homed: bool,
    /// Latched fault, if any.
    pub fault: Option<Fault>,
}

/// Present state of the rig, host units.
#[derive(Debug, Clone, PartialEq)]
pub struct StageStatus {
    /// Controller clock, s since boot.
    pub controller_time_s: f64,
    /// The axes the controller drives, in wire order.
    pub axes: Vec<AxisState>,
    /// Every latched fault, on any axis or the link.
    pub faults: Vec<Fault>,
    /// The controller's receive counters.
    pub link: LinkStats,
}

impl StageStatus {
    /// The state of `axis`, if the controller drives it.
    pub fn axis(&self, axis: Axis) -> Option<&AxisState> {
        self.axes.iter().find(|a| a.axis == axis)
    }
}

/// What went wrong with a stage operation. Messages name the input and the fix.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The link failed (port, timeout, version).
    #[error(transparent)]
    Link(#[from] LinkError),
    /// A host-unit value does not fit the wire.
    #[error(transparent)]
    Value(#[from] UnitError),
    /// The controller refused the command.
    #[error("{action} refused: {}", describe_refusal(*.code, *.axis))]
    Refused {
        /// What was asked, e.g. "move piezo to 150 um".
        action: String,
        /// The axis concerned, if one.
        axis: Option<Axis>,
        /// The controller's reason.
        code: ErrorCode,
    },
    /// The controller drives no such axis.
    #[error("the controller has no {axis} axis (see `zfocus stage info`)")]
    NoSuchAxis {
        /// The axis asked for.
        axis: Axis,
    },
    /// A command that changes state went unanswered: it may or may not have been
    /// executed (once at most). Never reported as a failure, never retried blindly.
    #[error("{action}: {link}; last known: {last_known}")]
    OutcomeUnknown {
        /// What was asked, e.g. "move piezo by 1 um".
        action: String,
        /// The link's account ([`LinkError::OutcomeUnknown`]).
        link: LinkError,
        /// The last status this session read, e.g. "piezo at 12.000 um (target 12.000 um)".
        last_known: String,
    },
    /// A signal asked the process to stop; the command was not sent.
    #[error("interrupted by {signal} before {action}")]
    Interrupted {
        /// The signal's name.
        signal: &'static str,
        /// What was about to be sent.
        action: String,
    },
    /// The clock a wait runs on could not let time pass (a simulated rig that stopped).
    #[error(transparent)]
    Clock(#[from] ClockError),
    /// Still moving when the wait ran out.
    #[error("still moving after {timeout_s} s: {where_}")]
    NotSettled {
        /// The timeout, s.
        timeout_s: f64,
        /// Where each moving axis is and where it goes.
        where_: String,
    },
}

/// Host-unit wording of a controller refusal.
pub fn describe_refusal(code: ErrorCode, axis: Option<Axis>) -> String {
    let axis_name = axis.map_or("the axis", Axis::name);
    match code {
        ErrorCode::OutOfRange { min_nm, max_nm } => format!(
            "outside the soft limits of {axis_name}, {:.3}..={:.3} um; nothing moved",
            units::nm_to_um(min_nm),
            units::nm_to_um(max_nm)
        ),
        ErrorCode::UnknownAxis => {
            format!("the controller drives no {axis_name} axis (see `zfocus stage info`)")
        }
        ErrorCode::Busy => {
            format!("{axis_name} is busy (moving or homing): wait until it settles, or stop it")
        }
        ErrorCode::NotHomed => format!("{axis_name} is not homed: home it first"),
        ErrorCode::FaultLatched(fault) => format!(
            "fault {fault} is latched on {axis_name}: remove its cause, then clear faults"
        ),
        ErrorCode::BadFrame => {
            "the controller could not decode the request: host and firmware disagree on the protocol"
                .to_owned()
        }
        ErrorCode::UnsupportedVersion { supported } => format!(
            "the controller speaks protocol version {supported}: use a matching zfocus or firmware"
        ),
        ErrorCode::InvalidSpeed { max_nm_per_s } => format!(
            "speed must be above 0 and at most {:.3} um/s",
            units::nm_per_s_to_um_per_s(max_nm_per_s)
        ),
        ErrorCode::Hardware => {
            "hardware error on the DAC or position-sensor bus: check the controller's wiring"
                .to_owned()
        }
        ErrorCode::FaultPersists(fault) => format!(
            "fault {fault} cannot be cleared while its cause persists (e.g. a limit switch still closed)"
        ),
        ErrorCode::MeasurementRejected(why) => {
            format!("the controller did not fuse the depth measurement: {why}")
        }
        ErrorCode::InvalidTuning { field } => format!(
            "tuning value {} is out of its range; nothing changed",
            field.name()
        ),
    }
}

/// A z-stage: the piezo and the manipulator, in host units.
pub trait Stage {
    /// Describes the rig: axes, limits, resolution, versions.
    fn info(&mut self) -> Result<StageInfo, StageError>;
    /// Positions, motion and faults now.
    fn status(&mut self) -> Result<StageStatus, StageError>;
    /// Starts a move of `axis` to `position_um`; returns once the controller accepted it.
    fn move_to(&mut self, axis: Axis, position_um: f64) -> Result<(), StageError>;
    /// Starts a move of `axis` by `delta_um` from its present target.
    fn move_by(&mut self, axis: Axis, delta_um: f64) -> Result<(), StageError>;
    /// Sets the speed of later moves of `axis`, um/s.
    fn set_speed(&mut self, axis: Axis, speed_um_per_s: f64) -> Result<(), StageError>;
    /// Stops `axes` now.
    fn stop(&mut self, axes: AxisSelect) -> Result<(), StageError>;
    /// Starts homing `axis` (manipulator: find the low limit switch; piezo: go to 0).
    fn home(&mut self, axis: Axis) -> Result<(), StageError>;
    /// Clears latched faults whose cause is gone.
    fn clear_faults(&mut self) -> Result<(), StageError>;
    /// Waits until no axis in `axes` moves; errs with where they are after `timeout_s`.
    fn wait_settled(&mut self, axes: AxisSelect, timeout_s: f64)
        -> Result<StageStatus, StageError>;
}

/// A [`Stage`] that remembers what motion this session started, so that a command that
/// is interrupted, gives up or fails stops exactly that: a zfocus controller
/// ([`SerialStage`]) or a rig of vendor controllers ([`crate::composite::CompositeStage`]).
pub trait StageSession: Stage {
    /// Time on the stage's clock (the rig's on a simulated rig) since it was opened.
    fn elapsed(&self) -> Duration;
    /// Whether this session started motion not yet stopped.
    fn motion_started(&self) -> bool;
    /// Stops the motion this session started, and says how that went.
    fn stop_started(&mut self) -> StopReport;
}

impl StageSession for SerialStage {
    fn elapsed(&self) -> Duration {
        SerialStage::elapsed(self)
    }
    fn motion_started(&self) -> bool {
        SerialStage::motion_started(self)
    }
    fn stop_started(&mut self) -> StopReport {
        SerialStage::stop_started(self)
    }
}

/// A [`Stage`] over a serial [`Link`].
///
/// It remembers what motion this session started (which axes it moved or homed, and
/// whether it engaged the focus lock), so that [`SerialStage::stop_started`] stops
/// exactly that when the caller is interrupted, gives up or fails. Once a signal was
/// received ([`crate::interrupt::requested`]), every command except a stop or a lock
/// release is refused with [`StageError::Interrupted`], so that any loop running on
/// the stage ends at its next step.
///
/// Its waits (for a move to settle, for stopped axes to come to rest) run on the
/// [`Clock`] it was given: the wall clock on hardware, the rig's clock on a stepped
/// simulated rig (`zfocus::sim`), so there is one driver whichever clock the controller
/// runs on.
#[derive(Debug)]
pub struct SerialStage {
    link: Link,
    clock: Box<dyn Clock>,
    started: Started,
    last_status: Option<StageStatus>,
    cancel: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

/// Motion a session started and has not stopped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Started {
    piezo: bool,
    manipulator: bool,
    lock: bool,
}

/// What [`SerialStage::stop_started`] did.
#[derive(Debug, Clone, PartialEq)]
pub enum StopReport {
    /// This session started no motion: nothing was sent.
    NothingStarted,
    /// The controller acknowledged the stop of every axis in `axes` (and the lock's
    /// release, if it was engaged); `status` is read after it, if the link allowed.
    Stopped {
        /// The axes stopped.
        axes: Vec<Axis>,
        /// Whether the focus lock was released first.
        lock_released: bool,
        /// Status after the stop.
        status: Option<StageStatus>,
    },
    /// The stop was retransmitted until the link was declared dead, unacknowledged.
    NotAcknowledged {
        /// The axes it was for.
        axes: Vec<Axis>,
        /// The link's account.
        why: String,
    },
}

impl std::fmt::Display for StopReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let names = |axes: &[Axis]| {
            axes.iter()
                .map(|a| a.name())
                .collect::<Vec<_>>()
                .join(" and ")
        };
        match self {
            StopReport::NothingStarted => write!(f, "nothing was moving on this command's behalf"),
            StopReport::Stopped {
                axes,
                lock_released,
                status,
            } => {
                if *lock_released {
                    write!(f, "focus lock released, ")?;
                }
                write!(f, "stop of {} acknowledged by the controller", names(axes))?;
                if let Some(status) = status {
                    let at = axes
                        .iter()
                        .filter_map(|a| status.axis(*a))
                        .map(|a| {
                            let state = if a.moving { "still moving" } else { "at rest" };
                            format!("{} {state} at {:.3} um", a.axis, a.position_um)
                        })
                        .collect::<Vec<_>>()
                        .join(", ");
                    write!(f, " ({at})")?;
                }
                Ok(())
            }
            StopReport::NotAcknowledged { axes, why } => write!(
                f,
                "STOP NOT ACKNOWLEDGED for {}: the link is dead ({why}); the controller's \
                 watchdog stops every axis 1 s after the last frame it received, unless \
                 another program keeps the link alive",
                names(axes)
            ),
        }
    }
}

impl SerialStage {
    /// Opens the controller on `path` with the default link settings.
    pub fn open(path: &str) -> Result<SerialStage, StageError> {
        Ok(SerialStage::new(Link::open(path)?))
    }

    /// Wraps an open link; waits run on the wall clock.
    pub fn new(link: Link) -> SerialStage {
        SerialStage::with_clock(link, Box::new(WallClock::default()))
    }

    /// Wraps an open link whose waits run on `clock`.
    pub fn with_clock(link: Link, clock: Box<dyn Clock>) -> SerialStage {
        SerialStage {
            link,
            clock,
            started: Started::default(),
            last_status: None,
            cancel: None,
        }
    }

    /// Time on this stage's clock since it started (controller time on a simulated rig).
    pub fn elapsed(&self) -> Duration {
        self.clock.elapsed()
    }

    /// Lets `d` pass on this stage's clock (simulated time on a stepped rig).
    pub fn pause(&mut self, d: Duration) -> Result<(), StageError> {
        Ok(self.clock.sleep(d)?)
    }

    /// The last status this session read, if any.
    pub fn last_status(&self) -> Option<&StageStatus> {
        self.last_status.as_ref()
    }

    /// Whether this session started motion (a move, homing, the lock) not yet stopped.
    pub fn motion_started(&self) -> bool {
        self.started != Started::default()
    }

    /// Stops the motion this session started: releases the focus lock if it engaged it,
    /// then stops the axes it moved or homed. Each request is retransmitted (identically,
    /// so never executed twice) until acknowledged or until the link is declared dead
    /// ([`crate::LinkConfig::resolve_for`]). Works after a signal.
    pub fn stop_started(&mut self) -> StopReport {
        let started = self.started;
        let axes: Vec<Axis> = [
            (Axis::Piezo, started.piezo || started.lock),
            (Axis::Manipulator, started.manipulator),
        ]
        .into_iter()
        .filter_map(|(a, on)| on.then_some(a))
        .collect();
        if axes.is_empty() {
            return StopReport::NothingStarted;
        }
        let mut lock_released = false;
        if started.lock {
            let release = Command::FocusLock {
                enable: false,
                target_defocus_nm: 0,
            };
            match self.link.request(release) {
                // A refusal still means the controller is there; the stop below decides.
                Ok(_) | Err(LinkError::Controller(_)) => {
                    lock_released = true;
                    self.started.lock = false;
                }
                Err(e) => {
                    return StopReport::NotAcknowledged {
                        axes,
                        why: e.to_string(),
                    }
                }
            }
        }
        let select = if axes.len() == 2 {
            AxisSelect::All
        } else {
            AxisSelect::One(axes[0])
        };
        match self.link.request(Command::Stop { axis: select }) {
            Ok(_) | Err(LinkError::Controller(_)) => {
                self.started = Started::default();
                let status = self.await_rest(&axes);
                StopReport::Stopped {
                    axes,
                    lock_released,
                    status,
                }
            }
            Err(e) => StopReport::NotAcknowledged {
                axes,
                why: e.to_string(),
            },
        }
    }

    /// Polls (also after a signal) until none of `axes` moves, for at most
    /// [`STOP_REST_WAIT`]; the last status read, if any.
    fn await_rest(&mut self, axes: &[Axis]) -> Option<StageStatus> {
        self.link.set_patient(true);
        let last = self.poll_rest(axes);
        self.link.set_patient(false);
        last
    }

    fn poll_rest(&mut self, axes: &[Axis]) -> Option<StageStatus> {
        let start = self.clock.elapsed();
        let mut last = None;
        loop {
            let Ok(raw) = self.read_status() else {
                return last;
            };
            let status = stage_status(&raw);
            let moving = status
                .axes
                .iter()
                .any(|a| a.moving && axes.contains(&a.axis));
            self.last_status = Some(status.clone());
            last = Some(status);
            if !moving || self.clock.elapsed() - start >= STOP_REST_WAIT {
                return last;
            }
            let poll = self.clock.poll_period();
            if self.clock.sleep(poll).is_err() {
                return last;
            }
        }
    }

    /// Makes `flag` a stop request of this session's own: while it is set, every
    /// command except a stop or a lock release is refused with
    /// [`StageError::Interrupted`], as after a signal, so that a loop running on the
    /// stage ends at its next step (the service's `POST /api/stop` during a run).
    pub fn set_cancel(&mut self, flag: std::sync::Arc<std::sync::atomic::AtomicBool>) {
        self.cancel = Some(flag);
    }

    /// Refuses to go on once a signal (or the session's stop request) asked to stop.
    fn check_interrupt(&self, action: impl FnOnce() -> String) -> Result<(), StageError> {
        if self
            .cancel
            .as_ref()
            .is_some_and(|c| c.load(std::sync::atomic::Ordering::SeqCst))
        {
            return Err(StageError::Interrupted {
                signal: "a stop request",
                action: action(),
            });
        }
        match crate::interrupt::requested() {
            None => Ok(()),
            Some(signal) => Err(StageError::Interrupted {
                signal: crate::interrupt::signal_name(signal),
                action: action(),
            }),
        }
    }

    /// Notes the motion `body` starts, once the controller accepted it (or may have).
    fn note_started(&mut self, body: &Command) {
        match *body {
            Command::MoveTo { axis, .. }
            | Command::MoveBy { axis, .. }
            | Command::Home { axis } => match axis {
                Axis::Piezo => self.started.piezo = true,
                Axis::Manipulator => self.started.manipulator = true,
            },
            Command::FocusLock { enable: true, .. } => self.started.lock = true,
            Command::FocusLock { enable: false, .. } => self.started.lock = false,
            Command::Stop { axis } => {
                if selected(axis, Axis::Piezo) {
                    self.started.piezo = false;
                }
                if selected(axis, Axis::Manipulator) {
                    self.started.manipulator = false;
                }
            }
            _ => {}
        }
    }

    /// What the last status said about `axis` (or every axis), for unknown outcomes.
    fn last_known(&self, axis: Option<Axis>) -> String {
        let Some(status) = &self.last_status else {
            return "no status read in this session".to_owned();
        };
        let text = status
            .axes
            .iter()
            .filter(|a| axis.is_none_or(|x| x == a.axis))
            .map(|a| {
                format!(
                    "{} at {:.3} um (target {:.3} um{}) at controller time {:.3} s",
                    a.axis,
                    a.position_um,
                    a.target_um,
                    if a.moving { ", moving" } else { "" },
                    status.controller_time_s
                )
            })
            .collect::<Vec<_>>()
            .join("; ");
        if text.is_empty() {
            "no status of that axis".to_owned()
        } else {
            text
        }
    }

    /// The link, e.g. to reconnect or read its counters.
    pub fn link(&mut self) -> &mut Link {
        &mut self.link
    }

    /// Every event received so far and not yet taken, oldest first.
    pub fn take_events(&mut self) -> Vec<Event> {
        self.link.take_events()
    }

    /// Sends a command that answers `Ack`.
    fn command(
        &mut self,
        body: Command,
        action: String,
        axis: Option<Axis>,
    ) -> Result<(), StageError> {
        let winds_down = matches!(
            body,
            Command::Stop { .. } | Command::FocusLock { enable: false, .. }
        );
        if !winds_down {
            self.check_interrupt(|| action.clone())?;
        }
        match self.link.request(body) {
            Ok(Answer::Ack) => {
                self.note_started(&body);
                Ok(())
            }
            Ok(other) => Err(self.unexpected(command_name(&body), &other)),
            Err(LinkError::Controller(code)) => Err(StageError::Refused { action, axis, code }),
            Err(link @ LinkError::OutcomeUnknown { .. }) => {
                // It may have been executed: a later stop must cover it.
                if !winds_down {
                    self.note_started(&body);
                }
                Err(StageError::OutcomeUnknown {
                    action,
                    link,
                    last_known: self.last_known(axis),
                })
            }
            Err(e) => Err(e.into()),
        }
    }

    /// Sends one depth measurement for the controller's filter: `frame_time_us` on the
    /// controller's clock, `value_um` the defocus (or its increment), `sigma_um` its standard
    /// deviation. `Ok(Err(why))` when the filter rejected it (an outlier, out of order, ...).
    pub fn send_measurement(
        &mut self,
        frame_time_us: u64,
        kind: MeasurementKind,
        value_um: f64,
        sigma_um: f64,
    ) -> Result<Result<(), Rejection>, StageError> {
        self.check_interrupt(|| "a depth measurement".to_owned())?;
        let value_nm = units::um_to_nm("measured defocus", value_um)?;
        let sigma_nm = sigma_um * 1000.0;
        let body = Command::Measurement {
            frame_time_us,
            kind,
            value_nm,
            variance_nm2: (sigma_nm * sigma_nm) as f32,
        };
        match self.link.request(body) {
            Ok(Answer::Ack) => Ok(Ok(())),
            Ok(other) => Err(self.unexpected("Measurement", &other)),
            Err(LinkError::Controller(ErrorCode::MeasurementRejected(why))) => Ok(Err(why)),
            Err(LinkError::Controller(code)) => Err(StageError::Refused {
                action: "measurement".to_owned(),
                axis: None,
                code,
            }),
            Err(e) => Err(e.into()),
        }
    }

    /// Engages the focus lock at `target_um` of defocus, or releases it (the piezo holds).
    pub fn focus_lock(&mut self, enable: bool, target_um: f64) -> Result<(), StageError> {
        let target_defocus_nm = units::um_to_nm("lock target", target_um)?;
        let action = if enable {
            format!("focus lock at {target_um} um")
        } else {
            "focus lock release".to_owned()
        };
        self.command(
            Command::FocusLock {
                enable,
                target_defocus_nm,
            },
            action,
            Some(Axis::Piezo),
        )
    }

    /// Retunes the controller's depth filter (it restarts at the next measurement).
    pub fn set_filter_tuning(&mut self, t: FilterTuning) -> Result<(), StageError> {
        self.command(
            Command::SetFilterTuning(t),
            "filter tuning".to_owned(),
            None,
        )
    }

    /// Retunes the focus lock.
    pub fn set_lock_tuning(&mut self, t: LockTuning) -> Result<(), StageError> {
        self.command(Command::SetLockTuning(t), "lock tuning".to_owned(), None)
    }

    /// The filter's estimate and the lock's phase.
    pub fn focus_state(&mut self) -> Result<FocusState, StageError> {
        self.check_interrupt(|| "a focus-state query".to_owned())?;
        match self.link.request(Command::GetFocusState) {
            Ok(Answer::FocusState(f)) => Ok(f),
            Ok(other) => Err(self.unexpected("GetFocusState", &other)),
            Err(LinkError::Controller(code)) => Err(StageError::Refused {
                action: "focus state".to_owned(),
                axis: None,
                code,
            }),
            Err(e) => Err(e.into()),
        }
    }

    fn unexpected(&self, command: &'static str, answer: &Answer) -> StageError {
        StageError::Link(LinkError::UnexpectedAnswer {
            path: self.link.path().to_owned(),
            command,
            answer: answer_kind(answer),
        })
    }

    fn raw_status(&mut self) -> Result<Status, StageError> {
        self.check_interrupt(|| "a status query".to_owned())?;
        let status = match self.read_status() {
            Ok(s) => s,
            // A query the link abandoned because a signal came while it retried
            // ([`Link::set_patient`]): the signal is the reason, not the link.
            Err(e) => {
                self.check_interrupt(|| "a status query".to_owned())?;
                return Err(e);
            }
        };
        self.last_status = Some(stage_status(&status));
        Ok(status)
    }

    /// `GetStatus`, also after a signal (for the report of a stop).
    fn read_status(&mut self) -> Result<Status, StageError> {
        match self.link.request(Command::GetStatus) {
            Ok(Answer::Status(s)) => Ok(s),
            Ok(other) => Err(self.unexpected("GetStatus", &other)),
            Err(LinkError::Controller(code)) => Err(StageError::Refused {
                action: "status".to_owned(),
                axis: None,
                code,
            }),
            Err(e) => Err(e.into()),
        }
    }
}

impl Stage for SerialStage {
    fn info(&mut self) -> Result<StageInfo, StageError> {
        self.check_interrupt(|| "an info query".to_owned())?;
        match self.link.request(Command::GetInfo) {
            Ok(Answer::Info(info)) => Ok(stage_info(&info)),
            Ok(other) => Err(self.unexpected("GetInfo", &other)),
            Err(LinkError::Controller(code)) => Err(StageError::Refused {
                action: "info".to_owned(),
                axis: None,
                code,
            }),
            Err(e) => Err(e.into()),
        }
    }

    fn status(&mut self) -> Result<StageStatus, StageError> {
        Ok(stage_status(&self.raw_status()?))
    }

    fn move_to(&mut self, axis: Axis, position_um: f64) -> Result<(), StageError> {
        let position_nm = units::um_to_nm(target_what(axis), position_um)?;
        self.command(
            Command::MoveTo { axis, position_nm },
            format!("move {axis} to {position_um} um"),
            Some(axis),
        )
    }

    fn move_by(&mut self, axis: Axis, delta_um: f64) -> Result<(), StageError> {
        let delta_nm = units::um_to_nm(delta_what(axis), delta_um)?;
        self.command(
            Command::MoveBy { axis, delta_nm },
            format!("move {axis} by {delta_um} um"),
            Some(axis),
        )
    }

    fn set_speed(&mut self, axis: Axis, speed_um_per_s: f64) -> Result<(), StageError> {
        let nm_per_s = units::um_per_s_to_nm_per_s(speed_what(axis), speed_um_per_s)?;
        self.command(
            Command::SetSpeed { axis, nm_per_s },
            format!("set {axis} speed to {speed_um_per_s} um/s"),
            Some(axis),
        )
    }

    fn stop(&mut self, axes: AxisSelect) -> Result<(), StageError> {
        let (action, axis) = match axes {
            AxisSelect::One(a) => (format!("stop {a}"), Some(a)),
            AxisSelect::All => ("stop all axes".to_owned(), None),
        };
        self.command(Command::Stop { axis: axes }, action, axis)
    }

    fn home(&mut self, axis: Axis) -> Result<(), StageError> {
        self.command(Command::Home { axis }, format!("home {axis}"), Some(axis))
    }

    fn clear_faults(&mut self) -> Result<(), StageError> {
        self.command(Command::ClearFaults, "clear faults".to_owned(), None)
    }

    fn wait_settled(
        &mut self,
        axes: AxisSelect,
        timeout_s: f64,
    ) -> Result<StageStatus, StageError> {
        let timeout = units::seconds("settle timeout", timeout_s)?;
        let start = self.clock.elapsed();
        loop {
            let status = self.status()?;
            if let AxisSelect::One(axis) = axes {
                if status.axis(axis).is_none() {
                    return Err(StageError::NoSuchAxis { axis });
                }
            }
            let moving = status
                .axes
                .iter()
                .any(|a| a.moving && selected(axes, a.axis));
            if !moving {
                let margin = self.clock.settle_margin();
                if margin.is_zero() {
                    return Ok(status);
                }
                self.clock.sleep(margin)?;
                return self.status();
            }
            let waited = self.clock.elapsed() - start;
            if waited >= timeout {
                return Err(StageError::not_settled(&status, axes, timeout_s));
            }
            let poll = self.clock.poll_period();
            self.clock.sleep(poll.min(timeout - waited))?;
        }
    }
}

impl StageError {
    /// [`StageError::NotSettled`] for the axes of `axes` that `status` shows moving,
    /// after a wait of `timeout_s`.
    pub fn not_settled(status: &StageStatus, axes: AxisSelect, timeout_s: f64) -> StageError {
        let where_ = status
            .axes
            .iter()
            .filter(|a| a.moving && selected(axes, a.axis))
            .map(|a| {
                format!(
                    "{} at {:.3} um moving to {:.3} um",
                    a.axis, a.position_um, a.target_um
                )
            })
            .collect::<Vec<_>>()
            .join(", ");
        StageError::NotSettled { timeout_s, where_ }
    }
}

/// Whether `axis` is one of `axes`.
pub fn selected(axes: AxisSelect, axis: Axis) -> bool {
    match axes {
        AxisSelect::One(a) => a == axis,
        AxisSelect::All => true,
    }
}

fn target_what(axis: Axis) -> &'static str {
    match axis {
        Axis::Piezo => "piezo target",
        Axis::Manipulator => "manipulator target",
    }
}

fn delta_what(axis: Axis) -> &'static str {
    match axis {
        Axis::Piezo => "piezo displacement",
        Axis::Manipulator => "manipulator displacement",
    }
}

fn speed_what(axis: Axis) -> &'static str {
    match axis {
        Axis::Piezo => "piezo speed",
        Axis::Manipulator => "manipulator speed",
    }
}

fn command_name(body: &Command) -> &'static str {
    crate::link::command_kind(body)
}

/// Converts the wire's rig description to host units.
pub fn stage_info(info: &RigInfo) -> StageInfo {
    StageInfo {
        firmware: info.firmware,
        protocol_version: info.protocol_version,
        axes: info
            .axes
            .iter()
            .flatten()
            .map(|a| AxisDescription {
                axis: a.axis,
                kind: a.kind,
                min_um: units::nm_to_um(a.min_nm),
                max_um: units::nm_to_um(a.max_nm),
                resolution_um: units::pm_to_um(a.resolution_pm),
                max_speed_um_per_s: units::nm_per_s_to_um_per_s(a.max_speed_nm_per_s),
                needs_homing: a.needs_homing,
            })
            .collect(),
        watchdog_timeout_s: units::us_to_s(u64::from(info.watchdog_timeout_us)),
    }
}

/// Converts the wire's status to host units.
pub fn stage_status(status: &Status) -> StageStatus {
    StageStatus {
        controller_time_s: units::us_to_s(status.now_us),
        axes: Axis::ALL
            .iter()
            .zip(status.axes.iter())
            .filter_map(|(&axis, s)| {
                s.map(|s| AxisState {
                    axis,
                    position_um: units::nm_to_um(s.position_nm),
                    target_um: units::nm_to_um(s.target_nm),
                    speed_um_per_s: units::nm_per_s_to_um_per_s(s.speed_nm_per_s),
                    moving: s.moving,
                    homed: s.homed,
                    fault: s.fault,
                })
            })
            .collect(),
        faults: status.faults.iter().collect(),
        link: status.link,
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;

    use zfocus_protocol::{AxisStatus, Request};

    use super::*;
    use crate::fake_controller::{
        healthy_answer, reply, sample_info, sample_status, FakeController, Outgoing,
    };
    use crate::link::LinkConfig;

    fn stage_on(fake: &FakeController) -> SerialStage {
        let config = LinkConfig {
            // Generous: a retry would make the fakes count an extra poll.
            timeout: Duration::from_millis(200),
            tries: 3,
            resolve_for: Duration::from_millis(600),
            busy_poll: Duration::ZERO,
        };
        SerialStage::new(Link::open_with(fake.path(), config).expect("open"))
    }

    fn sent_after_hello(fake: &FakeController) -> Vec<Command> {
        fake.received()
            .into_iter()
            .skip(1)
            .map(|r| r.body)
            .collect()
    }

    #[test]
    fn stop_started_stops_only_what_this_session_started() {
        let fake = FakeController::healthy();
        let mut stage = stage_on(&fake);
        assert_eq!(stage.stop_started(), StopReport::NothingStarted);
        assert!(sent_after_hello(&fake).is_empty(), "nothing sent");
        stage.move_by(Axis::Manipulator, 100.0).expect("move");
        assert!(stage.motion_started());
        let report = stage.stop_started();
        let StopReport::Stopped {
            axes,
            lock_released: false,
            status: Some(_),
        } = &report
        else {
            panic!("{report:?}");
        };
        assert_eq!(axes, &vec![Axis::Manipulator]);
        let sent = sent_after_hello(&fake);
        assert_eq!(
            sent[1],
            Command::Stop {
                axis: AxisSelect::One(Axis::Manipulator)
            }
        );
        assert_eq!(
            report.to_string(),
            "stop of manipulator acknowledged by the controller (manipulator at rest at 12500.000 um)"
        );
        assert!(!stage.motion_started());
        // The lock and a piezo move: release first, then stop both axes it started.
        stage.focus_lock(true, 0.0).expect("lock");
        stage.move_to(Axis::Manipulator, 10.0).expect("move");
        let before = fake.received().len();
        let report = stage.stop_started();
        assert!(
            matches!(
                report,
                StopReport::Stopped {
                    lock_released: true,
                    ..
                }
            ),
            "{report:?}"
        );
        let sent: Vec<Command> = fake
            .received()
            .into_iter()
            .skip(before)
            .map(|r| r.body)
            .collect();
        assert_eq!(
            sent[..2],
            [
                Command::FocusLock {
                    enable: false,
                    target_defocus_nm: 0
                },
                Command::Stop {
                    axis: AxisSelect::All
                }
            ]
        );
    }

    #[test]
    fn an_unanswered_move_is_an_unknown_outcome_with_the_last_known_position() {
        let fake = FakeController::spawn(|req| match req.body {
            Command::MoveBy { .. } => vec![],
            Command::GetStatus => vec![Outgoing::Msg(reply(
                req,
                Ok(Answer::Status(sample_status(false))),
            ))],
            _ => vec![Outgoing::Msg(healthy_answer(req))],
        });
        let mut stage = stage_on(&fake);
        stage.status().expect("status");
        let e = stage.move_by(Axis::Piezo, 1.0).expect_err("silent");
        let StageError::OutcomeUnknown { last_known, .. } = &e else {
            panic!("{e:?}");
        };
        assert_eq!(
            last_known,
            "piezo at 50.001 um (target 50.000 um) at controller time 2.500 s"
        );
        let text = e.to_string();
        assert!(
            text.starts_with("move piezo by 1 um: outcome unknown: MoveBy was sent"),
            "{text}"
        );
        // It may have run: a stop covers it.
        assert!(stage.motion_started());
        assert!(matches!(stage.stop_started(), StopReport::Stopped { .. }));
    }

    #[test]
    fn a_stop_that_is_never_answered_is_reported_as_not_acknowledged() {
        let fake = FakeController::spawn(|req| match req.body {
            Command::Stop { .. } => vec![],
            _ => vec![Outgoing::Msg(healthy_answer(req))],
        });
        let mut stage = stage_on(&fake);
        stage.move_by(Axis::Piezo, 1.0).expect("move");
        let report = stage.stop_started();
        assert!(
            matches!(report, StopReport::NotAcknowledged { .. }),
            "{report:?}"
        );
        let text = report.to_string();
        assert!(
            text.starts_with("STOP NOT ACKNOWLEDGED for piezo: the link is dead"),
            "{text}"
        );
        // Retransmitted (identically) through the tries and the resolve window.
        let stops = fake
            .received()
            .into_iter()
            .filter(|r| matches!(r.body, Command::Stop { .. }))
            .count();
        assert!(stops >= 5, "{stops}");
        assert!(stage.motion_started(), "still owed a stop");
    }

    #[test]
    fn moves_are_sent_in_rounded_nanometres() {
        let fake = FakeController::healthy();
        let mut stage = stage_on(&fake);
        stage.move_to(Axis::Piezo, 50.0).expect("move to");
        stage.move_by(Axis::Manipulator, -250.0).expect("move by");
        stage.move_to(Axis::Piezo, 12.3456).expect("rounded");
        stage.set_speed(Axis::Manipulator, 2900.0).expect("speed");
        assert_eq!(
            sent_after_hello(&fake),
            vec![
                Command::MoveTo {
                    axis: Axis::Piezo,
                    position_nm: 50_000
                },
                Command::MoveBy {
                    axis: Axis::Manipulator,
                    delta_nm: -250_000
                },
                Command::MoveTo {
                    axis: Axis::Piezo,
                    position_nm: 12_346
                },
                Command::SetSpeed {
                    axis: Axis::Manipulator,
                    nm_per_s: 2_900_000
                },
            ]
        );
    }

    #[test]
    fn values_that_do_not_fit_are_refused_before_sending() {
        let fake = FakeController::healthy();
        let mut stage = stage_on(&fake);
        let e = stage.move_to(Axis::Piezo, f64::NAN).expect_err("nan");
        assert!(matches!(e, StageError::Value(UnitError::NotFinite { .. })));
        let e = stage
            .move_by(Axis::Manipulator, 3.0e6)
            .expect_err("too far");
        assert!(matches!(
            e,
            StageError::Value(UnitError::Unrepresentable { .. })
        ));
        assert_eq!(
            e.to_string(),
            "manipulator displacement of 3000000 um is outside the representable range \
             -2147483.648..=2147483.647 um"
        );
        let e = stage.set_speed(Axis::Piezo, 0.0).expect_err("zero");
        assert!(matches!(
            e,
            StageError::Value(UnitError::NotPositive { .. })
        ));
        assert!(sent_after_hello(&fake).is_empty());
    }

    #[test]
    fn refusals_are_worded_in_micrometres() {
        let fake = FakeController::spawn(|req: &Request| match req.body {
            Command::MoveTo { .. } => vec![Outgoing::Msg(reply(
                req,
                Err(ErrorCode::OutOfRange {
                    min_nm: 0,
                    max_nm: 100_000,
                }),
            ))],
            Command::MoveBy { .. } => vec![Outgoing::Msg(reply(req, Err(ErrorCode::NotHomed)))],
            Command::SetSpeed { .. } => vec![Outgoing::Msg(reply(
                req,
                Err(ErrorCode::InvalidSpeed {
                    max_nm_per_s: 2_900_000,
                }),
            ))],
            _ => vec![Outgoing::Msg(healthy_answer(req))],
        });
        let mut stage = stage_on(&fake);
        let e = stage.move_to(Axis::Piezo, 150.0).expect_err("out of range");
        assert!(matches!(
            e,
            StageError::Refused {
                code: ErrorCode::OutOfRange { .. },
                axis: Some(Axis::Piezo),
                ..
            }
        ));
        assert_eq!(
            e.to_string(),
            "move piezo to 150 um refused: outside the soft limits of piezo, \
             0.000..=100.000 um; nothing moved"
        );
        let e = stage
            .move_by(Axis::Manipulator, -250.0)
            .expect_err("unhomed");
        assert_eq!(
            e.to_string(),
            "move manipulator by -250 um refused: manipulator is not homed: home it first"
        );
        let e = stage
            .set_speed(Axis::Manipulator, 5000.0)
            .expect_err("fast");
        assert_eq!(
            e.to_string(),
            "set manipulator speed to 5000 um/s refused: speed must be above 0 and at most 2900.000 um/s"
        );
    }

    #[test]
    fn info_and_status_are_in_host_units() {
        let fake = FakeController::healthy();
        let mut stage = stage_on(&fake);
        let info = stage.info().expect("info");
        assert_eq!(info, stage_info(&sample_info()));
        let m = info.axis(Axis::Manipulator).expect("manipulator");
        assert_eq!(m.max_um, 25_000.0);
        assert_eq!(m.resolution_um, 0.04);
        assert_eq!(m.max_speed_um_per_s, 2900.0);
        assert!(m.needs_homing);
        assert_eq!(info.watchdog_timeout_s, 1.0);
        let status = stage.status().expect("status");
        let p = status.axis(Axis::Piezo).expect("piezo");
        assert_eq!(p.position_um, 50.001);
        assert_eq!(p.target_um, 50.0);
        assert_eq!(p.speed_um_per_s, 500.0);
        assert_eq!(status.controller_time_s, 2.5);
        assert_eq!(status.link.frames_ok, 7);
    }

    #[test]
    fn wait_settled_polls_until_nothing_moves() {
        let polls = Arc::new(AtomicUsize::new(0));
        let fake = {
            let polls = Arc::clone(&polls);
            FakeController::spawn(move |req: &Request| {
                if req.body == Command::GetStatus {
                    let n = polls.fetch_add(1, Ordering::Relaxed);
                    let status = sample_status(n < 3);
                    return vec![Outgoing::Msg(reply(req, Ok(Answer::Status(status))))];
                }
                vec![Outgoing::Msg(healthy_answer(req))]
            })
        };
        let mut stage = stage_on(&fake);
        let started = std::time::Instant::now();
        let status = stage
            .wait_settled(AxisSelect::One(Axis::Piezo), 2.0)
            .expect("settles");
        assert_eq!(polls.load(Ordering::Relaxed), 4);
        assert_eq!(
            status.axis(Axis::Piezo).map(|a| a.position_um),
            Some(50.001)
        );
        // Three sleeps between four polls.
        assert!(started.elapsed() >= 3 * SETTLE_POLL_PERIOD);
    }

    #[test]
    fn wait_settled_times_out_saying_where_the_axis_is() {
        let fake = FakeController::spawn(|req: &Request| {
            if req.body == Command::GetStatus {
                return vec![Outgoing::Msg(reply(
                    req,
                    Ok(Answer::Status(sample_status(true))),
                ))];
            }
            vec![Outgoing::Msg(healthy_answer(req))]
        });
        let mut stage = stage_on(&fake);
        let e = stage
            .wait_settled(AxisSelect::All, 0.05)
            .expect_err("never settles");
        assert_eq!(
            e.to_string(),
            "still moving after 0.05 s: piezo at 12.345 um moving to 50.000 um"
        );
        // The manipulator alone is at rest.
        stage
            .wait_settled(AxisSelect::One(Axis::Manipulator), 0.05)
            .expect("manipulator at rest");
    }

    #[test]
    fn wait_settled_on_an_absent_axis_is_an_error() {
        let fake = FakeController::spawn(|req: &Request| {
            if req.body == Command::GetStatus {
                let mut status = sample_status(false);
                status.axes[Axis::Manipulator.index()] = None::<AxisStatus>;
                return vec![Outgoing::Msg(reply(req, Ok(Answer::Status(status))))];
            }
            vec![Outgoing::Msg(healthy_answer(req))]
        });
        let mut stage = stage_on(&fake);
        let e = stage
            .wait_settled(AxisSelect::One(Axis::Manipulator), 1.0)
            .expect_err("absent");
        assert!(matches!(
            e,
            StageError::NoSuchAxis {
                axis: Axis::Manipulator
            }
        ));
        let e = stage
            .wait_settled(AxisSelect::All, f64::NAN)
            .expect_err("nan timeout");
        assert!(matches!(e, StageError::Value(UnitError::NotFinite { .. })));
    }

    #[test]
    fn an_unexpected_answer_is_a_protocol_error() {
        let fake = FakeController::spawn(|req: &Request| match req.body {
            Command::GetInfo => vec![Outgoing::Msg(reply(req, Ok(Answer::Ack)))],
            _ => vec![Outgoing::Msg(healthy_answer(req))],
        });
        let mut stage = stage_on(&fake);
        let e = stage.info().expect_err("ack to info");
        assert!(matches!(
            e,
            StageError::Link(LinkError::UnexpectedAnswer {
                command: "GetInfo",
                answer: "Ack",
                ..
            })
        ));
    }
}
