//! [`RigCamera`]: the simulated camera on a [`SimRig`], rendering each frame where the
//! plant truly is at the frame's exposure, as a [`Camera`] for the library's loops.

use zfocus_hil_sim::camera::{Scene, SceneRenderer, Trajectory};
use zfocus_hil_sim::SimRig;

use super::camera::{renderer_for, Mount, RigStage, SimCamera, SimCameraConfig};
use crate::autofocus::AutofocusError;
use crate::camera::{Camera, CaptureError};
use crate::fit::FrameSpec;
use crate::frames::{Frame, FrameError, FrameSource as _};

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

    /// [`RigCamera::pipette`] with a renderer built before (a clone of one shared by many
    /// runs: building the pipette's 800 x 800 renderer takes seconds, a clone
    /// milliseconds). The frames are the same as with a renderer built here.
    pub fn pipette_rendered_by(
        rig: &'r SimRig,
        renderer: SceneRenderer,
        c: RigCameraConfig,
    ) -> Result<RigCamera<'r>, AutofocusError> {
        let scene = renderer.scene().clone();
        if Mount::for_scene(&scene) != Mount::Manipulator {
            return Err(AutofocusError::NotOnManipulator {
                scene: scene.name().to_owned(),
            });
        }
        let object = Trajectory::Static { z_um: 0.0 };
        object.validate().map_err(unrenderable)?;
        Ok(RigCamera::with_renderer(
            rig,
            renderer,
            c,
            Mount::Manipulator,
            object,
        ))
    }

    fn build(
        rig: &'r SimRig,
        scene: Scene,
        c: RigCameraConfig,
        mount: Mount,
        object: Trajectory,
    ) -> Result<RigCamera<'r>, AutofocusError> {
        object.validate().map_err(unrenderable)?;
        let renderer = renderer_for(scene).map_err(unrenderable)?;
        Ok(RigCamera::with_renderer(rig, renderer, c, mount, object))
    }

    fn with_renderer(
        rig: &'r SimRig,
        renderer: SceneRenderer,
        c: RigCameraConfig,
        mount: Mount,
        object: Trajectory,
    ) -> RigCamera<'r> {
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
        RigCamera {
            camera,
            rig,
            start_us,
            focus_um: c.focus_um,
            mount,
            object,
        }
    }
}

/// A scene the renderer cannot draw, as the capture error a camera reports.
fn unrenderable(e: zfocus_hil_sim::camera::CameraError) -> CaptureError {
    CaptureError::Frame(FrameError::Render {
        frame: 0,
        detail: e.to_string(),
    })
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
            Mount::Piezo => t.piezo_nm / 1000.0,
            Mount::Manipulator => t.manipulator_nm / 1000.0,
            Mount::Stacked { manipulator_ref_um } => {
                t.piezo_nm / 1000.0 + (t.manipulator_nm / 1000.0 - manipulator_ref_um)
            }
        };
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
