//! The simulated rig as a session (`sim` feature): the one place that spawns a
//! [`SimRig`] and builds the stage and the camera the loops run on.
//!
//! A [`SimSession`] owns the rig (the real controller firmware on simulated peripherals,
//! behind a real pseudo-terminal). Its [`SimSession::stage`] is the same
//! [`SerialStage`] that drives hardware, over the rig's port, with its waits on the
//! rig's clock ([`SimClock`]): on the stepped clock nothing moves unless the host lets
//! simulated time pass, so a wait advances the simulation instead of sleeping, and lets
//! the plant settle after the controller's profile ends (the piezo lags its drive by a
//! 1 ms time constant). The camera is [`rig::RigCamera`] (a [`crate::camera::Camera`]
//! for the loops) or [`camera::SimCamera`] (a [`crate::frames::FrameSource`]).
//!
//! The command line reaches the simulator only through this module: the types it needs
//! from `zfocus-hil-sim` (scenes, trajectories, the rig's set-up and faults) are
//! re-exported here.

pub mod camera;
pub mod rig;
pub mod servo;

use std::time::Duration as WallDuration;

use zfocus_firmware::{Duration, Instant};

pub use zfocus_hil_sim::camera::{
    frame_seed, BitDepth, CameraConfig, CameraError, Microscope, PipetteParams, RandomWalk, Scene,
    SceneRenderer, Trajectory, MAX_DEFOCUS_UM,
};
pub use zfocus_hil_sim::emulate::{check_devices, DeviceKind};
pub use zfocus_hil_sim::{
    BootState, ClockMode, FaultRates, LinkFaults, RigClock, SimConfig, SimError, SimRig,
};

use crate::calibrate::{sweep, Label, SweepError, SweepPlan, Swept};
use crate::clock::{Clock, ClockError};
use crate::link::{Link, LinkConfig};
use crate::stage::{SerialStage, StageError};

/// Simulated time between status polls while a stepped-clock wait runs.
const POLL: WallDuration = WallDuration::from_millis(1);
/// Simulated time allowed after the controller's profile ends: ten of the piezo's 1 ms
/// time constants (a hardware stage's settle delay).
const PLANT_SETTLE: WallDuration = WallDuration::from_millis(10);

/// A rig's clock as the stage driver's [`Clock`]: waits run the simulation (stepped
/// clock) or sleep (real-time clock), in controller time.
#[derive(Debug, Clone)]
pub struct SimClock {
    clock: RigClock,
    origin: Instant,
}

impl SimClock {
    /// The clock of `rig`, reading zero now.
    pub fn of(rig: &SimRig) -> SimClock {
        let clock = rig.clock();
        SimClock {
            origin: clock.now(),
            clock,
        }
    }

    /// The clock of `rig`, reading the rig's own time (zero at its power-up): the time
    /// base of its camera's `controller_time_us`, for a host that keeps the loop's time
    /// itself (a rig of vendor controllers, [`crate::composite::CompositeStage`]).
    pub fn absolute(rig: &SimRig) -> SimClock {
        SimClock {
            clock: rig.clock(),
            origin: Instant::from_micros(0),
        }
    }

    fn stepped(&self) -> bool {
        self.clock.mode() == ClockMode::Stepped
    }
}

impl Clock for SimClock {
    fn elapsed(&self) -> WallDuration {
        WallDuration::from_micros(self.clock.now().as_micros() - self.origin.as_micros())
    }

    fn sleep(&mut self, d: WallDuration) -> Result<(), ClockError> {
        let us = u64::try_from(d.as_micros()).unwrap_or(u64::MAX);
        self.clock
            .try_advance(Duration::from_micros(us))
            .map_err(|e| ClockError {
                clock: "the simulated rig's clock",
                why: e.to_string(),
            })
    }

    fn settle_margin(&self) -> WallDuration {
        if self.stepped() {
            PLANT_SETTLE
        } else {
            WallDuration::ZERO
        }
    }

    fn poll_period(&self) -> WallDuration {
        if self.stepped() {
            POLL
        } else {
            crate::stage::SETTLE_POLL_PERIOD
        }
    }
}

/// A simulated rig and the means to reach it: the only place a rig is spawned.
#[derive(Debug)]
pub struct SimSession {
    rig: SimRig,
}

impl SimSession {
    /// Validates `config` and boots the rig (see [`SimRig::spawn`]).
    pub fn spawn(config: SimConfig) -> Result<SimSession, SimError> {
        Ok(SimSession {
            rig: SimRig::spawn(config)?,
        })
    }

    /// A rig on the stepped clock, otherwise as [`SimConfig::default`]: deterministic,
    /// and faster than real time.
    pub fn stepped() -> Result<SimSession, SimError> {
        SimSession::spawn(SimConfig::stepped())
    }

    /// The rig, for its truth, its clock and its camera.
    pub fn rig(&self) -> &SimRig {
        &self.rig
    }

    /// The rig's port, for another process (`--port`).
    pub fn port_path(&self) -> &str {
        self.rig.port_path()
    }

    /// The controller over the rig's port, as hardware is driven ([`SerialStage`]),
    /// with its waits on the rig's clock. On the stepped clock the link's timeouts are
    /// short: the simulated controller answers at once.
    pub fn stage(&self) -> Result<SerialStage, StageError> {
        match self.rig.clock_mode() {
            ClockMode::Stepped => {
                self.stage_with(LinkConfig::with(std::time::Duration::from_millis(100), 10))
            }
            ClockMode::RealTime => self.stage_with(LinkConfig::default()),
        }
    }

    /// [`SimSession::stage`] with the link's timeouts and retries of `config` (e.g. more
    /// tries on a rig that corrupts bytes).
    pub fn stage_with(&self, config: LinkConfig) -> Result<SerialStage, StageError> {
        let link = Link::open_with(self.rig.port_path(), config)?;
        Ok(SerialStage::with_clock(
            link,
            Box::new(SimClock::of(&self.rig)),
        ))
    }

    /// Stops the rig thread and closes the pty (also done on drop).
    pub fn shutdown(self) {
        self.rig.shutdown();
    }
}

/// A simulated rig of emulated vendor controllers (issue 22): a PI E-709 on the piezo
/// and a Sutter MP-285 or MPC-200 on the manipulator, each behind its own pty, all on
/// one plant (so one camera sees both axes), and the [`CompositeStage`] that drives them
/// with the host's drivers, waiting on the rig's clock.
///
/// [`CompositeStage`]: crate::composite::CompositeStage
#[derive(Debug)]
pub struct EmulatedSession {
    rig: SimRig,
    kinds: Vec<DeviceKind>,
}

impl EmulatedSession {
    /// Starts the devices `kinds` (one per axis; see [`SimRig::emulate_kinds`]).
    pub fn spawn(config: SimConfig, kinds: &[DeviceKind]) -> Result<EmulatedSession, SimError> {
        Ok(EmulatedSession {
            rig: SimRig::emulate_kinds(config, kinds)?,
            kinds: kinds.to_vec(),
        })
    }

    /// The rig, for its truth, its clock and its camera.
    pub fn rig(&self) -> &SimRig {
        &self.rig
    }

    /// Stops the rig thread and closes the ptys (also done on drop).
    pub fn shutdown(self) {
        self.rig.shutdown();
    }

    /// The emulated devices, in the order of their ports.
    pub fn kinds(&self) -> &[DeviceKind] {
        &self.kinds
    }

    /// The driver's spec of each device (`pi-gcs:/dev/pts/N`, ...), in port order.
    pub fn specs(&self) -> Vec<crate::composite::DeviceSpec> {
        self.kinds
            .iter()
            .zip(self.rig.port_paths())
            .map(|(&kind, path)| crate::composite::DeviceSpec {
                kind: vendor_kind(kind),
                path: path.clone(),
            })
            .collect()
    }

    /// The composite stage over every device, on the rig's own clock (the time base of
    /// its camera's frame stamps, as the host loop needs).
    pub fn stage(&self) -> Result<crate::composite::CompositeStage, StageError> {
        let (mut piezo, mut manipulator) = (None, None);
        for spec in self.specs() {
            let device = spec.open(Box::new(SimClock::absolute(&self.rig)))?;
            match spec.kind.axis() {
                zfocus_protocol::Axis::Piezo => piezo = Some(device),
                zfocus_protocol::Axis::Manipulator => manipulator = Some(device),
            }
        }
        crate::composite::CompositeStage::with_clock(
            piezo,
            manipulator,
            Box::new(SimClock::absolute(&self.rig)),
        )
    }
}

/// The host's driver for an emulated device.
pub fn vendor_kind(kind: DeviceKind) -> crate::composite::VendorKind {
    use crate::composite::VendorKind;
    match kind {
        DeviceKind::PiE709 => VendorKind::PiGcs,
        DeviceKind::Mp285 => VendorKind::Mp285,
        DeviceKind::Mpc200 => VendorKind::Mpc200,
    }
}

/// Why [`calibration_sweep`] stopped.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationSweepError {
    /// No such scene, or its camera cannot be set up.
    #[error("the simulated camera: {0}")]
    Camera(#[from] CameraError),
    /// The rig did not start.
    #[error("cannot start the simulated rig: {0}")]
    Rig(#[from] SimError),
    /// The rig's port did not open.
    #[error("cannot open the simulated rig's port: {0}")]
    Stage(#[from] StageError),
    /// A step of the sweep failed.
    #[error(transparent)]
    Sweep(#[from] SweepError),
}

/// The simulated rig's calibration sweep of `scene`: a stepped-clock rig of its own, the
/// axis that carries the object (the piezo, centred at 50 um; the manipulator for the
/// pipette, at 12500 um) moved to each offset of `offsets_um` with the library's
/// [`sweep()`], and a frame rendered at each (noise from `seed`, the robots at
/// `pose_deg` = (pitch, roll)), labelled with its true defocus. `on_step` is told each
/// step done.
pub fn calibration_sweep(
    scene: &str,
    offsets_um: &[f64],
    seed: u64,
    pose_deg: (f64, f64),
    on_step: impl FnMut(usize),
) -> Result<Swept, CalibrationSweepError> {
    use camera::{renderer_for, Mount, RigStage, SimCamera, SimCameraConfig};
    use zfocus_protocol::Axis;

    let scene = Scene::by_name(scene)?;
    let mount = Mount::for_scene(&scene);
    let renderer = renderer_for(scene)?;
    let sim = SimSession::stepped()?;
    let mut stage = sim.stage()?;
    let (axis, centre_um) = match mount {
        Mount::Piezo | Mount::Stacked { .. } => (Axis::Piezo, 50.0),
        Mount::Manipulator => (Axis::Manipulator, 12_500.0),
    };
    let mut camera = SimCamera::new(
        renderer,
        RigStage::new(sim.rig()),
        SimCameraConfig {
            object: Trajectory::Static { z_um: 0.0 },
            focal_plane_z_um: centre_um,
            mount,
            pose: Some(crate::frames::Pose {
                pitch_deg: pose_deg.0,
                roll_deg: pose_deg.1,
                yaw_deg: 0.0,
            }),
            fps: 1000.0,
            frames: None,
            seed,
        },
    );
    let plan = SweepPlan {
        axis,
        centre_um,
        offsets_um: offsets_um.to_vec(),
        settle_timeout_s: 30.0,
        label: Label::Truth,
        return_to_centre: false,
    };
    Ok(sweep(&mut stage, &mut camera, &plan, on_step)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::Stage as _;
    use zfocus_protocol::{Axis, AxisSelect};

    #[test]
    fn a_stepped_wait_runs_the_rig_clock_until_the_move_has_settled() {
        let sim = SimSession::stepped().unwrap();
        let mut stage = sim.stage().unwrap();
        let t0 = sim.rig().now().as_micros();
        stage.move_to(Axis::Piezo, 60.0).unwrap();
        let status = stage
            .wait_settled(AxisSelect::One(Axis::Piezo), 5.0)
            .unwrap();
        let waited_us = sim.rig().now().as_micros() - t0;
        let piezo = status.axis(Axis::Piezo).unwrap();
        assert!(!piezo.moving);
        assert!(
            (piezo.position_um - 60.0).abs() < 0.01,
            "{}",
            piezo.position_um
        );
        // The profile of a 10 um move plus the plant's 10 ms settle, in simulated time;
        // the wall clock did not have to wait for it.
        assert!((10_000..2_000_000).contains(&waited_us), "{waited_us} us");
        assert!((sim.rig().truth().piezo_nm / 1000.0 - 60.0).abs() < 0.01);
    }

    #[test]
    fn a_stepped_wait_times_out_in_simulated_time() {
        let sim = SimSession::stepped().unwrap();
        let mut stage = sim.stage().unwrap();
        stage.set_speed(Axis::Manipulator, 10.0).unwrap();
        stage.move_by(Axis::Manipulator, 1000.0).unwrap();
        let t0 = sim.rig().now().as_micros();
        let err = stage
            .wait_settled(AxisSelect::One(Axis::Manipulator), 0.25)
            .unwrap_err();
        assert!(matches!(err, StageError::NotSettled { .. }), "{err}");
        assert_eq!(sim.rig().now().as_micros() - t0, 250_000);
        let report = stage.stop_started();
        assert!(report.to_string().contains("acknowledged"), "{report}");
    }

    #[test]
    fn a_wait_on_a_stopped_rig_is_an_error_not_a_hang() {
        let sim = SimSession::stepped().unwrap();
        let mut clock = SimClock::of(sim.rig());
        sim.shutdown();
        let err = clock.sleep(WallDuration::from_millis(1)).unwrap_err();
        assert!(err.to_string().contains("simulated rig"), "{err}");
    }
}
