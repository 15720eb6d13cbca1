//! The simulated rig as an autofocus target (`sim` feature): [`SteppedStage`], the
//! controller over its pty with waits that run the rig's virtual clock, and
//! [`RigCamera`], the simulated camera rendering at the plant's true position.
//!
//! On the stepped clock nothing moves unless the host lets simulated time pass, so a
//! [`Stage::wait_settled`] that only polled (as [`SerialStage`]'s does in wall time)
//! would never see a move end; [`SteppedStage`] advances the clock between polls
//! instead, and adds the plant's settling time (the piezo lags its drive by 1 ms).

use zfocus_firmware::Duration;
use zfocus_hil_sim::camera::{Scene, Trajectory};
use zfocus_hil_sim::{SimError, SimRig};
use zfocus_protocol::{Axis, AxisSelect, FocusState, Rejection};

use super::{AutofocusError, FocusLockStage};
use crate::camera::{Camera, CaptureError};
use crate::fit::FrameSpec;
use crate::frames::sim_camera::{renderer_for, Mount, RigStage, SimCamera, SimCameraConfig};
use crate::frames::{Frame, FrameError, FrameSource as _};
use crate::link::{Link, LinkConfig};
use crate::stage::{SerialStage, Stage, StageError, StageInfo, StageStatus};

/// Simulated time between status polls while waiting for a move, us.
const POLL_US: u64 = 1_000;
/// Simulated time allowed after the controller's profile ends: ten of the piezo's 1 ms
/// time constants (a hardware stage's settle delay).
const PLANT_SETTLE_US: u64 = 10_000;

/// A [`SerialStage`] on a stepped-clock [`SimRig`] whose waits run the rig's clock.
pub struct SteppedStage<'r> {
    stage: SerialStage,
    rig: &'r SimRig,
}

fn sim_error(e: SimError) -> StageError {
    StageError::Link(crate::link::LinkError::Io {
        path: "the simulated rig".to_owned(),
        reason: std::io::Error::other(format!("advancing its virtual clock: {e}")),
    })
}

impl<'r> SteppedStage<'r> {
    /// Opens the rig's port (short timeouts: the simulated controller answers at once).
    pub fn open(rig: &'r SimRig) -> Result<SteppedStage<'r>, StageError> {
        let link = Link::open_with(
            rig.port_path(),
            LinkConfig::with(std::time::Duration::from_millis(100), 10),
        )?;
        Ok(SteppedStage {
            stage: SerialStage::new(link),
            rig,
        })
    }

    /// The stage underneath.
    pub fn inner(&mut self) -> &mut SerialStage {
        &mut self.stage
    }

    fn advance_us(&self, us: u64) -> Result<(), StageError> {
        self.rig
            .try_advance(Duration::from_micros(us))
            .map_err(sim_error)
    }
}

impl Stage for SteppedStage<'_> {
    fn info(&mut self) -> Result<StageInfo, StageError> {
        self.stage.info()
    }
    fn status(&mut self) -> Result<StageStatus, StageError> {
        self.stage.status()
    }
    fn move_to(&mut self, axis: Axis, position_um: f64) -> Result<(), StageError> {
        self.stage.move_to(axis, position_um)
    }
    fn move_by(&mut self, axis: Axis, delta_um: f64) -> Result<(), StageError> {
        self.stage.move_by(axis, delta_um)
    }
    fn set_speed(&mut self, axis: Axis, speed_um_per_s: f64) -> Result<(), StageError> {
        self.stage.set_speed(axis, speed_um_per_s)
    }
    fn stop(&mut self, axes: AxisSelect) -> Result<(), StageError> {
        self.stage.stop(axes)
    }
    fn home(&mut self, axis: Axis) -> Result<(), StageError> {
        self.stage.home(axis)
    }
    fn clear_faults(&mut self) -> Result<(), StageError> {
        self.stage.clear_faults()
    }

    /// Polls every millisecond of simulated time, then lets the plant settle; the
    /// timeout is simulated time too.
    fn wait_settled(
        &mut self,
        axes: AxisSelect,
        timeout_s: f64,
    ) -> Result<StageStatus, StageError> {
        crate::units::seconds("settle timeout", timeout_s)?;
        let polls = (timeout_s * 1e6 / POLL_US as f64).ceil() as u64;
        for _ in 0..polls {
            let status = self.stage.status()?;
            if !status
                .axes
                .iter()
                .any(|a| a.moving && crate::stage::selected(axes, a.axis))
            {
                self.advance_us(PLANT_SETTLE_US)?;
                return self.stage.status();
            }
            self.advance_us(POLL_US)?;
        }
        let status = self.stage.status()?;
        Err(StageError::not_settled(&status, axes, timeout_s))
    }
}

impl FocusLockStage for SteppedStage<'_> {
    fn focus_lock(&mut self, enable: bool, target_um: f64) -> Result<(), StageError> {
        self.stage.focus_lock(enable, target_um)
    }
    fn send_depth(
        &mut self,
        frame_time_us: u64,
        defocus_um: f64,
        sigma_um: f64,
    ) -> Result<Result<(), Rejection>, StageError> {
        FocusLockStage::send_depth(&mut self.stage, frame_time_us, defocus_um, sigma_um)
    }
    fn focus_state(&mut self) -> Result<FocusState, StageError> {
        self.stage.focus_state()
    }
}

/// The simulated camera on a rig: a static object on the piezo, in focus when the
/// piezo is at `focus_um`; frames at the camera's frame slots, rendered where the
/// plant truly is then.
pub struct RigCamera<'r> {
    camera: SimCamera<RigStage<'r>>,
    rig: &'r SimRig,
    start_us: u64,
    focus_um: f64,
    mount: Mount,
    object: Trajectory,
}

/// How the rig's camera is set up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigCameraConfig {
    /// Piezo position at which the object is in focus, um.
    pub focus_um: f64,
    /// Frame rate: frame `i` is exposed no earlier than `i / fps` after the start, s^-1.
    pub fps: f64,
    /// Seed of the sensor noise.
    pub seed: u64,
}

impl<'r> RigCamera<'r> {
    /// A camera on `rig` looking at `scene` (a static object on the piezo).
    pub fn new(
        rig: &'r SimRig,
        scene: Scene,
        c: RigCameraConfig,
    ) -> Result<RigCamera<'r>, AutofocusError> {
        RigCamera::moving(rig, scene, c, Trajectory::Static { z_um: 0.0 })
    }

    /// A camera on `rig` looking at an object on the piezo that moves by itself along
    /// `object` (relative to the piezo; time 0 is now), e.g. a drifting sample.
    pub fn moving(
        rig: &'r SimRig,
        scene: Scene,
        c: RigCameraConfig,
        object: Trajectory,
    ) -> Result<RigCamera<'r>, AutofocusError> {
        if Mount::for_scene(&scene) != Mount::Piezo {
            return Err(AutofocusError::NotOnPiezo {
                scene: scene.name().to_owned(),
            });
        }
        RigCamera::build(rig, scene, c, Mount::Piezo, object)
    }

    /// A camera on `rig` looking at the pipette held by the manipulator, whose tip is in
    /// focus when the manipulator is at `c.focus_um`.
    pub fn pipette(
        rig: &'r SimRig,
        scene: Scene,
        c: RigCameraConfig,
    ) -> Result<RigCamera<'r>, AutofocusError> {
        if Mount::for_scene(&scene) != Mount::Manipulator {
            return Err(AutofocusError::NotOnManipulator {
                scene: scene.name().to_owned(),
            });
        }
        RigCamera::build(
            rig,
            scene,
            c,
            Mount::Manipulator,
            Trajectory::Static { z_um: 0.0 },
        )
    }

    fn build(
        rig: &'r SimRig,
        scene: Scene,
        c: RigCameraConfig,
        mount: Mount,
        object: Trajectory,
    ) -> Result<RigCamera<'r>, AutofocusError> {
        let unrenderable = |e: zfocus_hil_sim::camera::CameraError| {
            CaptureError::Frame(FrameError::Render {
                frame: 0,
                detail: e.to_string(),
            })
        };
        object.validate().map_err(unrenderable)?;
        let renderer = renderer_for(scene).map_err(unrenderable)?;
        let stage = RigStage::new(rig);
        let start_us = rig.now().as_micros();
        let camera = SimCamera::new(
            renderer,
            stage,
            SimCameraConfig {
                object: object.clone(),
                focal_plane_z_um: c.focus_um,
                mount,
                pose: None,
                fps: c.fps,
                frames: None,
                seed: c.seed,
            },
        );
        Ok(RigCamera {
            camera,
            rig,
            start_us,
            focus_um: c.focus_um,
            mount,
            object,
        })
    }
}

impl Camera for RigCamera<'_> {
    fn capture(&mut self) -> Result<Frame, CaptureError> {
        self.camera.next_frame()?.ok_or(CaptureError::Stopped)
    }

    fn controller_time_us(&self, frame: &Frame) -> Option<u64> {
        Some(self.start_us + (frame.timestamp_s * 1e6).round() as u64)
    }

    fn frame_spec(&self) -> Option<FrameSpec<'_>> {
        let r = self.camera.renderer();
        let c = r.camera().config();
        Some(FrameSpec {
            size_px: [
                u32::try_from(c.width_px).ok()?,
                u32::try_from(c.height_px).ok()?,
            ],
            scene: Some(r.scene().name()),
        })
    }

    fn true_defocus_um(&mut self) -> Result<Option<f64>, CaptureError> {
        let t = self.rig.try_truth().map_err(|e| FrameError::StageTruth {
            frame: 0,
            detail: e.to_string(),
        })?;
        let mount_um = match self.mount {
            Mount::Piezo => t.piezo_nm,
            Mount::Manipulator => t.manipulator_nm,
        } / 1000.0;
        let t_s = t.now.as_micros().saturating_sub(self.start_us) as f64 / 1e6;
        Ok(Some(self.object.z_um(t_s) + mount_um - self.focus_um))
    }
}

/// `n` starting defoci uniform in `-max_um..=max_um`, from `seed` (the camera's seeded
/// hash, so the same seed gives the same starts in every build).
pub fn seeded_starts(seed: u64, n: usize, max_um: f64) -> Vec<f64> {
    (0..n as u64)
        .map(|i| {
            let u = (zfocus_hil_sim::camera::frame_seed(seed ^ 0xa5f0_c3e1, i) >> 11) as f64
                / (1u64 << 53) as f64;
            max_um * (2.0 * u - 1.0)
        })
        .collect()
}
