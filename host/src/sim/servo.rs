//! The pipette servo on the simulated rig ([`run_on_rig`]): a stepped-clock rig of its
//! own (the zfocus controller, or an emulated Sutter manipulator controller driven from
//! the host), the pipette camera on the manipulator, the tip region's focus offset
//! measured by a sweep unless given, then [`crate::servo::bench`] from each start. The
//! same recipe serves `zfocus servo --sim` (and `--sim --emulate mp285|mpc200`) and the
//! demo.

use crate::autofocus::AutofocusError;
use crate::cnn::Classifier;
use crate::servo::{
    bench, calibrate_roi_offset, check_classifier, ServoBench, ServoError, ServoOptions,
    ServoOutcome,
};
use crate::stage::StageError;

use super::rig::{RigCamera, RigCameraConfig};
use super::{DeviceKind, EmulatedSession, Scene, SimConfig, SimError, SimRig, SimSession};

/// What to run.
#[derive(Debug, Clone, PartialEq)]
pub struct RigServoPlan {
    /// The tip's starting defoci, um (one run each).
    pub starts_um: Vec<f64>,
    /// The manipulator position at which the tip is in focus, um.
    pub focus_at_um: f64,
    /// The tip region's focus offset, um; `None`: measure it first with a sweep.
    pub roi_offset_um: Option<f64>,
    /// The servo's options.
    pub options: ServoOptions,
    /// Seed of the rig and the camera's noise.
    pub seed: u64,
    /// The manipulator's controller: `None` for the zfocus one, or a Sutter controller
    /// emulated at its baud rate ([`DeviceKind::Mp285`], [`DeviceKind::Mpc200`]) and
    /// driven by the host's driver.
    pub manipulator: Option<DeviceKind>,
}

/// What [`run_on_rig`] did.
#[derive(Debug, Clone)]
pub struct RigServo {
    /// The region offset used, um.
    pub roi_offset_um: f64,
    /// Whether it was measured by a sweep.
    pub roi_offset_measured: bool,
    /// Every run.
    pub bench: ServoBench,
}

/// Why the servo could not run.
#[derive(Debug, thiserror::Error)]
pub enum RigServoError {
    /// The rig did not start.
    #[error("cannot start the simulated rig: {0}")]
    Rig(#[from] SimError),
    /// The rig's port did not open.
    #[error("cannot open the rig's port: {0}")]
    Stage(#[from] StageError),
    /// The pipette camera could not be set up.
    #[error(transparent)]
    Camera(#[from] AutofocusError),
    /// The classifier does not suit the camera, or the servo failed.
    #[error(transparent)]
    Servo(#[from] ServoError),
    /// Measuring the region offset failed.
    #[error("measuring the tip region's focus offset: {0}")]
    RoiOffset(ServoError),
}

/// Runs `plan` with `classifier` on a rig of its own; `on_run` is told each finished
/// run. The classifier is checked against the pipette camera before anything moves.
/// On an emulated manipulator controller the manipulator is first moved to the focus
/// (where the zfocus rig parks it at power-up).
pub fn run_on_rig(
    plan: &RigServoPlan,
    classifier: &mut Classifier,
    on_run: impl FnMut(usize, &ServoOutcome),
) -> Result<RigServo, RigServoError> {
    let config = SimConfig {
        seed: plan.seed,
        ..SimConfig::stepped()
    };
    match plan.manipulator {
        None => {
            let sim = SimSession::spawn(config)?;
            let mut stage = sim.stage()?;
            run_on(plan, classifier, on_run, sim.rig(), &mut stage)
        }
        Some(DeviceKind::PiE709) => Err(RigServoError::Servo(ServoError::Setup(
            "the PI E-709 drives the piezo; the servo moves the manipulator (mp285 or mpc200)"
                .into(),
        ))),
        Some(kind) => {
            let sim = EmulatedSession::spawn(config, &[kind])?;
            let mut stage = sim.stage()?;
            // At the controller's top speed: a 12.5 mm move at a few mm/s.
            let info = crate::stage::Stage::info(&mut stage)?;
            let top = info
                .axis(crate::Axis::Manipulator)
                .map(|a| a.max_speed_um_per_s)
                .filter(|v| v.is_finite() && *v > 0.0)
                .unwrap_or(PLACING_SPEED_UM_PER_S);
            crate::stage::Stage::set_speed(&mut stage, crate::Axis::Manipulator, top)?;
            crate::stage::Stage::move_to(&mut stage, crate::Axis::Manipulator, plan.focus_at_um)?;
            crate::stage::Stage::wait_settled(
                &mut stage,
                crate::AxisSelect::One(crate::Axis::Manipulator),
                60.0,
            )?;
            run_on(plan, classifier, on_run, sim.rig(), &mut stage)
        }
    }
}

/// Speed of the move to the focus before an emulated rig's runs where the controller
/// does not say its top speed, um/s.
const PLACING_SPEED_UM_PER_S: f64 = 2_000.0;

fn run_on(
    plan: &RigServoPlan,
    classifier: &mut Classifier,
    on_run: impl FnMut(usize, &ServoOutcome),
    rig: &SimRig,
    stage: &mut dyn crate::stage::Stage,
) -> Result<RigServo, RigServoError> {
    let pipette = Scene::by_name("pipette").map_err(|e| {
        AutofocusError::Camera(crate::camera::CaptureError::Frame(
            crate::frames::FrameError::Render {
                frame: 0,
                detail: e.to_string(),
            },
        ))
    })?;
    let mut camera = RigCamera::pipette(
        rig,
        pipette,
        RigCameraConfig {
            focus_um: plan.focus_at_um,
            fps: 10.0,
            seed: plan.seed,
        },
    )?;
    // Before the first move (the region-offset sweep moves): the classifier must be a
    // depth classifier of this camera's scene and frame size.
    check_classifier(&camera, classifier)?;
    let mut options = plan.options;
    let measured = plan.roi_offset_um.is_none();
    match plan.roi_offset_um {
        Some(x) => options.roi_peak_offset_um = x,
        None => {
            options.roi_peak_offset_um =
                calibrate_roi_offset(stage, &mut camera, plan.focus_at_um, &options)
                    .map_err(RigServoError::RoiOffset)?;
        }
    }
    let report = bench(
        stage,
        &mut camera,
        classifier,
        plan.focus_at_um,
        &plan.starts_um,
        &options,
        on_run,
    )?;
    Ok(RigServo {
        roi_offset_um: options.roi_peak_offset_um,
        roi_offset_measured: measured,
        bench: report,
    })
}
