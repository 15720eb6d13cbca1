//! A rig made of vendor controllers (issue 22): the piezo from one device, the
//! manipulator's z from another, as one [`Stage`].
//!
//! [`CompositeStage`] routes each axis's commands to the device that drives it, merges
//! `info` and `status`, and remembers which axes this session moved, so that
//! [`CompositeStage::stop_started`] stops exactly those when the caller is interrupted,
//! gives up or fails, as [`crate::SerialStage::stop_started`] does on a zfocus controller.
//! Once a signal was received every command but a stop is refused with
//! [`StageError::Interrupted`].
//!
//! A vendor controller has no zfocus watchdog: if the host dies, a move already sent runs
//! to its end. The drivers stop what they started when they are dropped, and so does this
//! stage; a killed host process cannot.

use std::time::Duration;

use zfocus_firmware::Instant;
use zfocus_protocol::{
    ErrorCode, FilterTuning, FocusState, LockTuning, MeasurementKind, Rejection,
};

use crate::autofocus::FocusLockStage;
use crate::clock::{Clock, WallClock};
use crate::host_loop::HostLoop;
use crate::stage::{Stage, StageError, StageInfo, StageStatus, StopReport};
use crate::{interrupt, Axis, AxisSelect};

/// A vendor controller the host can drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VendorKind {
    /// A Physik Instrumente piezo controller speaking GCS 2 (E-709, E-727, E-753).
    PiGcs,
    /// A Sutter MP-285.
    Mp285,
    /// A Sutter MPC-200 or MPC-325.
    Mpc200,
}

impl VendorKind {
    /// Every kind, as the CLI spells it.
    pub const ALL: [VendorKind; 3] = [VendorKind::PiGcs, VendorKind::Mp285, VendorKind::Mpc200];

    /// The CLI name (`pi-gcs`, `mp285`, `mpc200`).
    pub fn name(self) -> &'static str {
        match self {
            VendorKind::PiGcs => "pi-gcs",
            VendorKind::Mp285 => "mp285",
            VendorKind::Mpc200 => "mpc200",
        }
    }

    /// The baud rate its driver opens the port at.
    pub fn baud(self) -> u32 {
        match self {
            VendorKind::PiGcs => crate::vendor::PiGcsConfig::default().baud,
            VendorKind::Mp285 => crate::vendor::Mp285Config::new(0.0, 1.0).baud,
            VendorKind::Mpc200 => crate::vendor::Mpc200Config::default().baud,
        }
    }

    /// The axis this kind of controller drives in a zfocus rig.
    pub fn axis(self) -> Axis {
        match self {
            VendorKind::PiGcs => Axis::Piezo,
            VendorKind::Mp285 | VendorKind::Mpc200 => Axis::Manipulator,
        }
    }
}

/// A device named on the command line as `KIND:PATH`, e.g. `pi-gcs:/dev/ttyUSB0`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceSpec {
    /// The controller.
    pub kind: VendorKind,
    /// Its serial port.
    pub path: String,
}

/// Why a `KIND:PATH` device spec was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SpecError {
    /// No `:` between kind and path, or an empty path.
    #[error("`{0}` is not KIND:PATH (e.g. pi-gcs:/dev/ttyUSB0 or mp285:/dev/ttyUSB1)")]
    Form(String),
    /// An unknown kind.
    #[error("unknown controller `{kind}` in `{spec}`: expected one of pi-gcs, mp285, mpc200")]
    Kind {
        /// The kind given.
        kind: String,
        /// The whole spec.
        spec: String,
    },
    /// A controller named for the axis it does not drive.
    #[error(
        "`{spec}` drives the {drives}, not the {wanted}: pass it as --{drives_flag}",
        drives_flag = drives.name()
    )]
    WrongAxis {
        /// The whole spec.
        spec: String,
        /// The axis the kind drives.
        drives: Axis,
        /// The axis it was given for.
        wanted: Axis,
    },
}

impl DeviceSpec {
    /// Parses `KIND:PATH` for `axis` (`--piezo` or `--manipulator`).
    pub fn parse(spec: &str, axis: Axis) -> Result<DeviceSpec, SpecError> {
        let Some((kind, path)) = spec.split_once(':') else {
            return Err(SpecError::Form(spec.to_owned()));
        };
        if path.is_empty() {
            return Err(SpecError::Form(spec.to_owned()));
        }
        let kind = VendorKind::ALL
            .into_iter()
            .find(|k| k.name() == kind)
            .ok_or_else(|| SpecError::Kind {
                kind: kind.to_owned(),
                spec: spec.to_owned(),
            })?;
        if kind.axis() != axis {
            return Err(SpecError::WrongAxis {
                spec: spec.to_owned(),
                drives: kind.axis(),
                wanted: axis,
            });
        }
        Ok(DeviceSpec {
            kind,
            path: path.to_owned(),
        })
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.kind.name(), self.path)
    }
}

/// One axis's device, with what the CLI calls it (`pi-gcs:/dev/ttyUSB0`).
pub struct AxisDevice {
    /// The driver.
    pub stage: Box<dyn Stage + Send>,
    /// The device spec as given, for reports.
    pub spec: String,
}

impl std::fmt::Debug for AxisDevice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AxisDevice")
            .field("spec", &self.spec)
            .finish_non_exhaustive()
    }
}

/// The manipulator's soft limits on an MP-285, whose controller reports none: the default
/// rig's 25 mm of travel, um.
pub const MP285_DEFAULT_LIMITS_UM: (f64, f64) = (0.0, 25_000.0);

impl DeviceSpec {
    /// Opens the device's driver on its port, with its default settings, waiting on `clock`.
    pub fn open(&self, clock: Box<dyn Clock>) -> Result<AxisDevice, StageError> {
        use crate::vendor::{
            Mp285, Mp285Config, Mpc200, Mpc200Config, PiGcs, PiGcsConfig, SerialTransport,
        };
        let stage: Box<dyn Stage + Send> = match self.kind {
            VendorKind::PiGcs => {
                let config = PiGcsConfig::default();
                let port = SerialTransport::open(&self.path, config.baud)?;
                Box::new(PiGcs::connect(port, clock, config)?)
            }
            VendorKind::Mp285 => {
                let (lo, hi) = MP285_DEFAULT_LIMITS_UM;
                let config = Mp285Config::new(lo, hi);
                let port = SerialTransport::open(&self.path, config.baud)?;
                Box::new(Mp285::connect(port, clock, config)?)
            }
            VendorKind::Mpc200 => {
                let config = Mpc200Config::default();
                let port = SerialTransport::open(&self.path, config.baud)?;
                Box::new(Mpc200::connect(port, clock, config)?)
            }
        };
        Ok(AxisDevice {
            stage,
            spec: self.to_string(),
        })
    }
}

/// The piezo and the manipulator from separate vendor controllers (either may be absent).
#[derive(Debug)]
pub struct CompositeStage {
    piezo: Option<AxisDevice>,
    manipulator: Option<AxisDevice>,
    clock: Box<dyn Clock>,
    started: [bool; 2],
    /// The filter and the lock, in the host (made with the piezo's limits on first use).
    host_loop: Option<HostLoop>,
    /// The host loop's tuning (the controller's defaults unless retuned).
    tuning: (FilterTuning, LockTuning),
}

fn slot(axis: Axis) -> usize {
    match axis {
        Axis::Piezo => 0,
        Axis::Manipulator => 1,
    }
}

impl CompositeStage {
    /// A rig of `piezo` and `manipulator`, waiting on the wall clock. At least one is needed.
    pub fn new(
        piezo: Option<AxisDevice>,
        manipulator: Option<AxisDevice>,
    ) -> Result<CompositeStage, StageError> {
        Self::with_clock(piezo, manipulator, Box::new(WallClock::default()))
    }

    /// Opens the devices named by `piezo` and `manipulator` (at least one), on the wall clock.
    pub fn open(
        piezo: Option<&DeviceSpec>,
        manipulator: Option<&DeviceSpec>,
    ) -> Result<CompositeStage, StageError> {
        let open = |spec: Option<&DeviceSpec>| {
            spec.map(|s| s.open(Box::new(WallClock::default())))
                .transpose()
        };
        let piezo = open(piezo)?;
        let manipulator = open(manipulator)?;
        CompositeStage::new(piezo, manipulator)
    }

    /// The same, waiting on `clock` (a simulated rig's, in tests).
    pub fn with_clock(
        piezo: Option<AxisDevice>,
        manipulator: Option<AxisDevice>,
        clock: Box<dyn Clock>,
    ) -> Result<CompositeStage, StageError> {
        if piezo.is_none() && manipulator.is_none() {
            return Err(StageError::NoSuchAxis { axis: Axis::Piezo });
        }
        Ok(CompositeStage {
            piezo,
            manipulator,
            clock,
            started: [false; 2],
            host_loop: None,
            tuning: (
                zfocus_firmware::default_filter_tuning(),
                zfocus_firmware::default_lock_tuning(),
            ),
        })
    }

    /// Time on this stage's clock since it was made.
    pub fn elapsed(&self) -> Duration {
        self.clock.elapsed()
    }

    /// Lets `d` pass on this stage's clock (simulated time on an emulated rig).
    pub fn sleep(&mut self, d: Duration) -> Result<(), StageError> {
        Ok(self.clock.sleep(d)?)
    }

    /// The devices, e.g. `piezo pi-gcs:/dev/pts/3, manipulator mp285:/dev/pts/4`.
    pub fn describe(&self) -> String {
        [("piezo", &self.piezo), ("manipulator", &self.manipulator)]
            .into_iter()
            .filter_map(|(name, d)| d.as_ref().map(|d| format!("{name} {}", d.spec)))
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// Whether this session moved or homed an axis.
    pub fn motion_started(&self) -> bool {
        self.started.iter().any(|&s| s)
    }

    /// Stops every axis this session moved or homed, and says how that went.
    pub fn stop_started(&mut self) -> StopReport {
        let axes: Vec<Axis> = [Axis::Piezo, Axis::Manipulator]
            .into_iter()
            .filter(|&a| self.started[slot(a)])
            .collect();
        if axes.is_empty() {
            return StopReport::NothingStarted;
        }
        let lock_released = self.host_loop.as_ref().is_some_and(HostLoop::is_engaged);
        if let Some(l) = self.host_loop.as_mut() {
            l.release();
        }
        let mut failed = Vec::new();
        for &axis in &axes {
            if let Some(d) = self.device_mut(axis) {
                if let Err(e) = d.stage.stop(AxisSelect::One(axis)) {
                    failed.push(format!("{axis} ({}): {e}", d.spec));
                }
            }
        }
        if !failed.is_empty() {
            // The axes stay marked: a later stop_started tries again.
            return StopReport::NotAcknowledged {
                axes,
                why: failed.join("; "),
            };
        }
        self.started = [false; 2];
        StopReport::Stopped {
            axes,
            lock_released,
            status: self.status().ok(),
        }
    }

    fn device_mut(&mut self, axis: Axis) -> Option<&mut AxisDevice> {
        match axis {
            Axis::Piezo => self.piezo.as_mut(),
            Axis::Manipulator => self.manipulator.as_mut(),
        }
    }

    fn device(&mut self, axis: Axis) -> Result<&mut AxisDevice, StageError> {
        self.device_mut(axis).ok_or(StageError::NoSuchAxis { axis })
    }

    /// Runs `command` on the device of `axis`, a command that may start motion: refused
    /// once a signal was received. The axis counts as started unless the command was
    /// refused before anything moved (a refusal, host-side or the device's).
    fn motion(
        &mut self,
        axis: Axis,
        action: &str,
        command: impl FnOnce(&mut dyn Stage) -> Result<(), StageError>,
    ) -> Result<(), StageError> {
        if let Some(signal) = interrupt::requested() {
            return Err(StageError::Interrupted {
                action: format!("{action} {axis}"),
                signal: interrupt::signal_name(signal),
            });
        }
        let result = command(self.device(axis)?.stage.as_mut());
        let nothing_moved = matches!(
            result,
            Err(StageError::Refused { .. }
                | StageError::NoSuchAxis { .. }
                | StageError::Value(_)
                | StageError::Interrupted { .. })
        );
        if !nothing_moved {
            self.started[slot(axis)] = true;
        }
        result
    }

    /// The host time now, as the loop's [`Instant`].
    fn now(&self) -> Instant {
        Instant::from_micros(u64::try_from(self.clock.elapsed().as_micros()).unwrap_or(u64::MAX))
    }

    /// After a piezo move this stage sent: tells the host loop where the piezo goes
    /// (`target_um`, or the device's own account after a relative move).
    fn observe_piezo(&mut self, axis: Axis, target_um: Option<f64>) -> Result<(), StageError> {
        if axis != Axis::Piezo || self.host_loop.is_none() {
            return Ok(());
        }
        let target_um = match target_um {
            Some(t) => t,
            None => {
                let status = self.device(Axis::Piezo)?.stage.status()?;
                match status.axis(Axis::Piezo) {
                    Some(a) => a.target_um,
                    None => return Ok(()),
                }
            }
        };
        let now = self.now();
        if let Some(l) = self.host_loop.as_mut() {
            l.observe(now, target_um);
        }
        Ok(())
    }

    /// The host loop, made on first use from the piezo's limits and present target.
    fn host_loop(&mut self) -> Result<(&mut HostLoop, &mut dyn Stage, Instant), StageError> {
        let now = self.now();
        if self.host_loop.is_none() {
            let piezo = self.device(Axis::Piezo)?;
            let info = piezo.stage.info()?;
            let axis = info
                .axis(Axis::Piezo)
                .copied()
                .ok_or(StageError::NoSuchAxis { axis: Axis::Piezo })?;
            let status = piezo.stage.status()?;
            let mut l =
                HostLoop::with_tuning((axis.min_um, axis.max_um), self.tuning.0, self.tuning.1);
            if let Some(a) = status.axis(Axis::Piezo) {
                l.observe(now, a.target_um);
            }
            self.host_loop = Some(l);
        }
        let piezo = self
            .piezo
            .as_mut()
            .ok_or(StageError::NoSuchAxis { axis: Axis::Piezo })?;
        let l = self
            .host_loop
            .as_mut()
            .ok_or(StageError::NoSuchAxis { axis: Axis::Piezo })?;
        Ok((l, piezo.stage.as_mut(), now))
    }

    /// Retunes the host's depth filter, checked as the zfocus controller checks it (the
    /// filter restarts at the next measurement). Refused while the lock is engaged.
    pub fn set_filter_tuning(&mut self, t: FilterTuning) -> Result<(), StageError> {
        zfocus_firmware::validate_filter_tuning(&t).map_err(|field| StageError::Refused {
            action: "filter tuning".to_owned(),
            axis: None,
            code: ErrorCode::InvalidTuning { field },
        })?;
        self.retune("filter tuning")?;
        self.tuning.0 = t;
        Ok(())
    }

    /// Retunes the host's focus lock, checked as the zfocus controller checks it. Offload
    /// to the manipulator is a zfocus controller's (its stepper runs beside the lock):
    /// here it is refused. Refused while the lock is engaged.
    pub fn set_lock_tuning(&mut self, t: LockTuning) -> Result<(), StageError> {
        let refused = |field| StageError::Refused {
            action: "lock tuning".to_owned(),
            axis: None,
            code: ErrorCode::InvalidTuning { field },
        };
        zfocus_firmware::validate_lock_tuning(&t).map_err(refused)?;
        if t.offload_band_nm != 0 {
            return Err(refused(zfocus_protocol::TuningField::OffloadBand));
        }
        self.retune("lock tuning")?;
        self.tuning.1 = t;
        Ok(())
    }

    /// Drops the host loop so that it is made again with new tuning; refused while it
    /// holds the focus.
    fn retune(&mut self, action: &str) -> Result<(), StageError> {
        if self.host_loop.as_ref().is_some_and(HostLoop::is_engaged) {
            return Err(StageError::Refused {
                action: action.to_owned(),
                axis: None,
                code: ErrorCode::Busy,
            });
        }
        self.host_loop = None;
        Ok(())
    }

    /// Where the depth filter and the focus lock run on this rig: always the host.
    pub fn loop_location(&self) -> &'static str {
        "host"
    }

    fn devices(&mut self, axes: AxisSelect) -> Vec<(Axis, &mut AxisDevice)> {
        let want = |a: Axis| match axes {
            AxisSelect::All => true,
            AxisSelect::One(b) => a == b,
        };
        let mut out = Vec::new();
        if let Some(d) = self.piezo.as_mut().filter(|_| want(Axis::Piezo)) {
            out.push((Axis::Piezo, d));
        }
        if let Some(d) = self
            .manipulator
            .as_mut()
            .filter(|_| want(Axis::Manipulator))
        {
            out.push((Axis::Manipulator, d));
        }
        out
    }
}

impl Stage for CompositeStage {
    fn info(&mut self) -> Result<StageInfo, StageError> {
        let mut merged: Option<StageInfo> = None;
        for (axis, d) in self.devices(AxisSelect::All) {
            let info = d.stage.info()?;
            let mine = info.axes.into_iter().filter(|a| a.axis == axis);
            match merged.as_mut() {
                None => {
                    merged = Some(StageInfo {
                        axes: mine.collect(),
                        ..info
                    })
                }
                Some(m) => {
                    m.axes.extend(mine);
                    m.watchdog_timeout_s = m.watchdog_timeout_s.min(info.watchdog_timeout_s);
                }
            }
        }
        merged.ok_or(StageError::NoSuchAxis { axis: Axis::Piezo })
    }

    fn status(&mut self) -> Result<StageStatus, StageError> {
        let asked = self.clock.elapsed();
        let mut merged: Option<StageStatus> = None;
        for (axis, d) in self.devices(AxisSelect::All) {
            let status = d.stage.status()?;
            let mine: Vec<_> = status
                .axes
                .iter()
                .filter(|a| a.axis == axis)
                .copied()
                .collect();
            match merged.as_mut() {
                None => {
                    merged = Some(StageStatus {
                        axes: mine,
                        ..status
                    })
                }
                Some(m) => {
                    m.axes.extend(mine);
                    m.faults.extend(status.faults);
                }
            }
        }
        let mut status = merged.ok_or(StageError::NoSuchAxis { axis: Axis::Piezo })?;
        // One time base for the whole rig: this stage's clock (the host loop's), at the
        // middle of the queries. A caller that maps its clock onto the rig's from the
        // round trip (a camera's `sync_controller`) assumes the time was read half-way; read
        // at the end, a 9600-baud MP-285 (15.8 ms a query) put every frame 8 ms in the
        // future of the host loop, which refused them all.
        let answered = self.clock.elapsed();
        status.controller_time_s = (asked.as_secs_f64() + answered.as_secs_f64()) / 2.0;
        Ok(status)
    }

    fn move_to(&mut self, axis: Axis, position_um: f64) -> Result<(), StageError> {
        self.motion(axis, "move", |s| s.move_to(axis, position_um))?;
        self.observe_piezo(axis, Some(position_um))
    }

    fn move_by(&mut self, axis: Axis, delta_um: f64) -> Result<(), StageError> {
        self.motion(axis, "move", |s| s.move_by(axis, delta_um))?;
        self.observe_piezo(axis, None)
    }

    fn set_speed(&mut self, axis: Axis, speed_um_per_s: f64) -> Result<(), StageError> {
        self.device(axis)?.stage.set_speed(axis, speed_um_per_s)
    }

    fn stop(&mut self, axes: AxisSelect) -> Result<(), StageError> {
        if let AxisSelect::One(axis) = axes {
            self.device(axis)?;
        }
        let mut first_error = None;
        for (axis, d) in self.devices(axes) {
            if let Err(e) = d.stage.stop(AxisSelect::One(axis)) {
                first_error.get_or_insert(e);
            }
        }
        first_error.map_or(Ok(()), Err)
    }

    fn home(&mut self, axis: Axis) -> Result<(), StageError> {
        self.motion(axis, "home", |s| s.home(axis))
    }

    fn clear_faults(&mut self) -> Result<(), StageError> {
        for (_, d) in self.devices(AxisSelect::All) {
            d.stage.clear_faults()?;
        }
        Ok(())
    }

    fn wait_settled(
        &mut self,
        axes: AxisSelect,
        timeout_s: f64,
    ) -> Result<StageStatus, StageError> {
        if let AxisSelect::One(axis) = axes {
            self.device(axis)?;
        }
        let start = self.clock.elapsed();
        let axes: Vec<Axis> = self.devices(axes).into_iter().map(|(a, _)| a).collect();
        for axis in axes {
            // Each device waits in turn, from what is left of the common budget.
            let spent_s = (self.clock.elapsed() - start).as_secs_f64();
            let left_s = (timeout_s - spent_s).max(0.0);
            self.device(axis)?
                .stage
                .wait_settled(AxisSelect::One(axis), left_s)?;
        }
        self.status()
    }
}

/// The focus lock of a rig without a zfocus controller: the firmware's filter and lock in
/// the host ([`HostLoop`]), correcting the vendor piezo with absolute moves.
impl FocusLockStage for CompositeStage {
    fn focus_lock(&mut self, enable: bool, target_um: f64) -> Result<(), StageError> {
        if enable {
            if let Some(signal) = interrupt::requested() {
                return Err(StageError::Interrupted {
                    action: "engage the focus lock".to_owned(),
                    signal: interrupt::signal_name(signal),
                });
            }
            let (l, _, now) = self.host_loop()?;
            l.engage(target_um, now);
            self.started[slot(Axis::Piezo)] = true;
        } else if let Some(l) = self.host_loop.as_mut() {
            l.release();
        }
        Ok(())
    }

    fn send_depth(
        &mut self,
        frame_time_us: u64,
        defocus_um: f64,
        sigma_um: f64,
    ) -> Result<Result<(), Rejection>, StageError> {
        self.measurement(
            frame_time_us,
            MeasurementKind::Absolute,
            defocus_um,
            sigma_um,
        )
    }

    fn focus_state(&mut self) -> Result<FocusState, StageError> {
        let (l, piezo, now) = self.host_loop()?;
        l.poll(piezo, now)?;
        Ok(l.focus_state(now))
    }
}

impl CompositeStage {
    /// One depth measurement of `kind` for the host loop (see [`HostLoop::measure`]).
    pub fn measurement(
        &mut self,
        frame_time_us: u64,
        kind: MeasurementKind,
        value_um: f64,
        sigma_um: f64,
    ) -> Result<Result<(), Rejection>, StageError> {
        if self.host_loop.as_ref().is_some_and(HostLoop::is_engaged) {
            if let Some(signal) = interrupt::requested() {
                return Err(StageError::Interrupted {
                    action: "correct the piezo".to_owned(),
                    signal: interrupt::signal_name(signal),
                });
            }
        }
        self.host_loop()?;
        let clock = &self.clock;
        let now =
            || Instant::from_micros(u64::try_from(clock.elapsed().as_micros()).unwrap_or(u64::MAX));
        let (Some(l), Some(piezo)) = (self.host_loop.as_mut(), self.piezo.as_mut()) else {
            return Err(StageError::NoSuchAxis { axis: Axis::Piezo });
        };
        l.measure(
            piezo.stage.as_mut(),
            &now,
            Instant::from_micros(frame_time_us),
            kind,
            value_um,
            sigma_um,
        )
    }
}

impl crate::stage::StageSession for CompositeStage {
    fn elapsed(&self) -> Duration {
        CompositeStage::elapsed(self)
    }
    fn motion_started(&self) -> bool {
        CompositeStage::motion_started(self)
    }
    fn stop_started(&mut self) -> StopReport {
        CompositeStage::stop_started(self)
    }
}

impl Drop for CompositeStage {
    fn drop(&mut self) {
        if self.motion_started() {
            let _ = self.stop_started();
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use super::*;
    use crate::stage::{AxisDescription, AxisState};
    use zfocus_protocol::{AxisKind, FirmwareVersion, LinkStats};

    /// One axis that records the commands it gets and moves at once.
    #[derive(Debug)]
    struct FakeAxis {
        axis: Axis,
        log: Arc<Mutex<Vec<String>>>,
        position_um: f64,
        /// Its waits take 1 s of this clock, its status queries `query`.
        time: Arc<Mutex<Duration>>,
        query: Duration,
    }

    /// A clock that moves only when a fake axis waits.
    #[derive(Debug)]
    struct TestClock(Arc<Mutex<Duration>>);

    impl Clock for TestClock {
        fn elapsed(&self) -> Duration {
            *self.0.lock().unwrap()
        }
        fn sleep(&mut self, d: Duration) -> Result<(), crate::clock::ClockError> {
            *self.0.lock().unwrap() += d;
            Ok(())
        }
        fn poll_period(&self) -> Duration {
            Duration::from_millis(10)
        }
    }

    impl FakeAxis {
        fn boxed(axis: Axis, log: &Arc<Mutex<Vec<String>>>) -> AxisDevice {
            AxisDevice {
                stage: Box::new(FakeAxis {
                    axis,
                    log: log.clone(),
                    position_um: 10.0,
                    time: Arc::default(),
                    query: Duration::ZERO,
                }),
                spec: format!("fake:{axis}"),
            }
        }
        fn note(&self, what: &str) {
            self.log
                .lock()
                .unwrap()
                .push(format!("{} {what}", self.axis));
        }
    }

    impl Stage for FakeAxis {
        fn info(&mut self) -> Result<StageInfo, StageError> {
            Ok(StageInfo {
                firmware: FirmwareVersion {
                    major: 1,
                    minor: 0,
                    patch: 0,
                },
                protocol_version: 0,
                axes: vec![AxisDescription {
                    axis: self.axis,
                    kind: AxisKind::Piezo,
                    min_um: 0.0,
                    max_um: 100.0,
                    resolution_um: 0.001,
                    max_speed_um_per_s: 1000.0,
                    needs_homing: false,
                }],
                watchdog_timeout_s: if self.axis == Axis::Piezo { 5.0 } else { 2.0 },
            })
        }
        fn status(&mut self) -> Result<StageStatus, StageError> {
            *self.time.lock().unwrap() += self.query;
            Ok(StageStatus {
                controller_time_s: 0.0,
                axes: vec![AxisState {
                    axis: self.axis,
                    position_um: self.position_um,
                    target_um: self.position_um,
                    speed_um_per_s: 100.0,
                    moving: false,
                    homed: true,
                    fault: None,
                }],
                faults: Vec::new(),
                link: LinkStats::default(),
            })
        }
        fn move_to(&mut self, axis: Axis, position_um: f64) -> Result<(), StageError> {
            assert_eq!(axis, self.axis, "routed to the wrong device");
            if position_um > 100.0 {
                return Err(StageError::Refused {
                    action: format!("move {axis} to {position_um} um"),
                    axis: Some(axis),
                    code: zfocus_protocol::ErrorCode::OutOfRange {
                        min_nm: 0,
                        max_nm: 100_000,
                    },
                });
            }
            self.note(&format!("move_to {position_um}"));
            self.position_um = position_um;
            Ok(())
        }
        fn move_by(&mut self, axis: Axis, delta_um: f64) -> Result<(), StageError> {
            self.move_to(axis, self.position_um + delta_um)
        }
        fn set_speed(&mut self, _: Axis, s: f64) -> Result<(), StageError> {
            self.note(&format!("speed {s}"));
            Ok(())
        }
        fn stop(&mut self, axes: AxisSelect) -> Result<(), StageError> {
            assert_eq!(axes, AxisSelect::One(self.axis));
            self.note("stop");
            Ok(())
        }
        fn home(&mut self, _: Axis) -> Result<(), StageError> {
            self.note("home");
            Ok(())
        }
        fn clear_faults(&mut self) -> Result<(), StageError> {
            Ok(())
        }
        fn wait_settled(&mut self, _: AxisSelect, t: f64) -> Result<StageStatus, StageError> {
            self.note(&format!("wait {t}"));
            *self.time.lock().unwrap() += Duration::from_secs(1);
            self.status()
        }
    }

    fn rig(log: &Arc<Mutex<Vec<String>>>) -> CompositeStage {
        CompositeStage::new(
            Some(FakeAxis::boxed(Axis::Piezo, log)),
            Some(FakeAxis::boxed(Axis::Manipulator, log)),
        )
        .unwrap()
    }

    #[test]
    fn each_axis_goes_to_its_own_device_and_info_merges_both() {
        let log = Arc::default();
        let mut s = rig(&log);
        s.move_to(Axis::Manipulator, 42.0).unwrap();
        s.move_by(Axis::Piezo, 2.5).unwrap();
        let info = s.info().unwrap();
        let axes: Vec<Axis> = info.axes.iter().map(|a| a.axis).collect();
        assert_eq!(axes, [Axis::Piezo, Axis::Manipulator]);
        assert_eq!(info.watchdog_timeout_s, 2.0, "the shorter of the two");
        let status = s.status().unwrap();
        assert_eq!(status.axis(Axis::Manipulator).unwrap().position_um, 42.0);
        assert_eq!(status.axis(Axis::Piezo).unwrap().position_um, 12.5);
        assert_eq!(
            s.describe(),
            "piezo fake:piezo, manipulator fake:manipulator"
        );
        assert_eq!(
            *log.lock().unwrap(),
            ["manipulator move_to 42", "piezo move_to 12.5"]
        );
    }

    #[test]
    fn stop_started_stops_only_the_axes_this_session_moved_and_drop_does_too() {
        let log: Arc<Mutex<Vec<String>>> = Arc::default();
        let mut s = rig(&log);
        assert!(matches!(s.stop_started(), StopReport::NothingStarted));
        s.move_to(Axis::Piezo, 50.0).unwrap();
        assert!(s.motion_started());
        match s.stop_started() {
            StopReport::Stopped { axes, .. } => assert_eq!(axes, [Axis::Piezo]),
            other => panic!("{other:?}"),
        }
        assert!(!s.motion_started());
        s.home(Axis::Manipulator).unwrap();
        drop(s);
        assert_eq!(
            *log.lock().unwrap(),
            [
                "piezo move_to 50",
                "piezo stop",
                "manipulator home",
                "manipulator stop"
            ]
        );
    }

    #[test]
    fn an_absent_axis_is_refused_and_nothing_is_sent() {
        let log: Arc<Mutex<Vec<String>>> = Arc::default();
        let mut s = CompositeStage::new(Some(FakeAxis::boxed(Axis::Piezo, &log)), None).unwrap();
        assert!(matches!(
            s.move_to(Axis::Manipulator, 1.0),
            Err(StageError::NoSuchAxis {
                axis: Axis::Manipulator
            })
        ));
        assert!(matches!(
            s.stop(AxisSelect::One(Axis::Manipulator)),
            Err(StageError::NoSuchAxis { .. })
        ));
        assert!(!s.motion_started(), "a refused move starts nothing");
        assert!(matches!(
            s.move_to(Axis::Piezo, 150.0),
            Err(StageError::Refused { .. })
        ));
        assert!(!s.motion_started(), "nor does one the device refused");
        assert!(matches!(s.stop_started(), StopReport::NothingStarted));
        assert!(log.lock().unwrap().is_empty());
        assert!(CompositeStage::new(None, None).is_err());
    }

    #[test]
    fn device_specs_name_kind_and_path_and_the_axis_must_match() {
        let pi = DeviceSpec::parse("pi-gcs:/dev/pts/3", Axis::Piezo).unwrap();
        assert_eq!(pi.kind, VendorKind::PiGcs);
        assert_eq!(pi.path, "/dev/pts/3");
        assert_eq!(pi.to_string(), "pi-gcs:/dev/pts/3");
        assert_eq!(
            DeviceSpec::parse("mpc200:/dev/ttyUSB1", Axis::Manipulator)
                .unwrap()
                .kind,
            VendorKind::Mpc200
        );
        let wrong = DeviceSpec::parse("mp285:/dev/ttyUSB0", Axis::Piezo).unwrap_err();
        assert_eq!(
            wrong.to_string(),
            "`mp285:/dev/ttyUSB0` drives the manipulator, not the piezo: pass it as --manipulator"
        );
        assert!(matches!(
            DeviceSpec::parse("/dev/ttyUSB0", Axis::Piezo),
            Err(SpecError::Form(_))
        ));
        assert!(matches!(
            DeviceSpec::parse("pi-gcs:", Axis::Piezo),
            Err(SpecError::Form(_))
        ));
        assert!(DeviceSpec::parse("e709:/dev/x", Axis::Piezo)
            .unwrap_err()
            .to_string()
            .contains("expected one of pi-gcs, mp285, mpc200"));
    }

    #[test]
    fn wait_settled_shares_one_budget() {
        let log: Arc<Mutex<Vec<String>>> = Arc::default();
        let time: Arc<Mutex<Duration>> = Arc::default();
        let axis = |a| {
            let mut d = FakeAxis::boxed(a, &log);
            d.stage = Box::new(FakeAxis {
                axis: a,
                log: log.clone(),
                position_um: 0.0,
                time: time.clone(),
                query: Duration::ZERO,
            });
            Some(d)
        };
        let mut s = CompositeStage::with_clock(
            axis(Axis::Piezo),
            axis(Axis::Manipulator),
            Box::new(TestClock(time.clone())),
        )
        .unwrap();
        s.wait_settled(AxisSelect::All, 3.0).unwrap();
        assert_eq!(
            *log.lock().unwrap(),
            ["piezo wait 3", "manipulator wait 2"],
            "the second device waits for what the first left"
        );
    }

    #[test]
    fn the_rigs_time_in_a_status_is_read_half_way_through_its_queries() {
        // A PI answers in 2 ms, an MP-285 in 16 ms: a clock mapped from the round trip
        // (a camera's sync) takes the time as read at the middle, 9 ms here.
        let log: Arc<Mutex<Vec<String>>> = Arc::default();
        let time: Arc<Mutex<Duration>> = Arc::default();
        let axis = |a, ms| AxisDevice {
            stage: Box::new(FakeAxis {
                axis: a,
                log: log.clone(),
                position_um: 0.0,
                time: time.clone(),
                query: Duration::from_millis(ms),
            }),
            spec: format!("fake:{a}"),
        };
        let mut s = CompositeStage::with_clock(
            Some(axis(Axis::Piezo, 2)),
            Some(axis(Axis::Manipulator, 16)),
            Box::new(TestClock(time.clone())),
        )
        .unwrap();
        let status = s.status().unwrap();
        assert!(
            (status.controller_time_s - 0.009).abs() < 1e-9,
            "{}",
            status.controller_time_s
        );
        assert_eq!(*time.lock().unwrap(), Duration::from_millis(18));
    }
}
