//! The simulated camera as a [`FrameSource`]: `zfocus_hil_sim::camera` renders each
//! frame at the true stage position at its exposure time, and the frame carries that
//! truth (defocus, stage z, pose).
//!
//! Where the stage is comes from a [`StageTruth`]: a fixed or scripted position
//! ([`FixedStage`], [`StageFn`]) or the simulated rig's plant ([`RigStage`]). The
//! object's own motion is a [`Trajectory`] relative to the stage. This module owns the
//! mapping from positions to defocus; it does not move the stage (commands go through
//! [`crate::Stage`]) and does not do optics (that is hil-sim's).
//!
//! Geometry: `z_object(t) = object.z_um(t) + mount(t)`, where `mount` is the piezo's
//! true position for objects on the sample stage (platforms, robots) or the
//! manipulator's for the pipette; `defocus = z_object - focal_plane_z_um`. The truth is
//! the position at the start of the exposure (the renderer has no motion blur).

use crate::fit::FrameSpec;
use zfocus_hil_sim::camera::{
    frame_seed, CameraError, Microscope, Pose as CameraPose, Scene, SceneRenderer, Trajectory,
};

use crate::frames::{Frame, FrameError, FrameSource, GroundTruth, Pixels, Pose};

/// The true stage axes at one instant, micrometres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageSample {
    /// The time the sample is for, seconds since the camera started (may be later than
    /// asked for when the stage runs in real time).
    pub t_s: f64,
    /// The piezo (sample stage), um.
    pub piezo_um: f64,
    /// The micromanipulator's z-axis, um.
    pub manipulator_um: f64,
}

/// Why a [`StageTruth`] could not say where the stage is.
#[derive(Debug, thiserror::Error)]
pub enum StageTruthError {
    /// The simulated rig has stopped, or could not be advanced to the exposure time.
    #[error(transparent)]
    Rig(#[from] zfocus_hil_sim::SimError),
    /// The controller did not report its axes.
    #[error(transparent)]
    Stage(#[from] crate::StageError),
}

/// Where the stage truly is at a given time.
pub trait StageTruth {
    /// The stage at `t_s` seconds since the camera started (or as soon after as the
    /// source can tell).
    fn sample(&mut self, t_s: f64) -> Result<StageSample, StageTruthError>;

    /// The controller time of camera time 0, us, for a stage whose clock is the
    /// controller's (the simulated rig's); `None` otherwise.
    fn controller_origin_us(&self) -> Option<u64> {
        None
    }
}

/// A stage that never moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixedStage {
    /// The piezo, um.
    pub piezo_um: f64,
    /// The manipulator, um.
    pub manipulator_um: f64,
}

impl StageTruth for FixedStage {
    fn sample(&mut self, t_s: f64) -> Result<StageSample, StageTruthError> {
        Ok(StageSample {
            t_s,
            piezo_um: self.piezo_um,
            manipulator_um: self.manipulator_um,
        })
    }
}

/// A scripted stage: `f(t_s)` gives (piezo, manipulator) in um.
pub struct StageFn<F>(pub F);

impl<F: FnMut(f64) -> (f64, f64)> StageTruth for StageFn<F> {
    fn sample(&mut self, t_s: f64) -> Result<StageSample, StageTruthError> {
        let (piezo_um, manipulator_um) = (self.0)(t_s);
        Ok(StageSample {
            t_s,
            piezo_um,
            manipulator_um,
        })
    }
}

/// The simulated rig's plant, sampled at exposure time. On the stepped clock the rig
/// is advanced to the exposure time first (so frames and controller share one clock);
/// on the real-time clock the sample is taken now, and its `t_s` says when.
pub struct RigStage<'a> {
    rig: &'a zfocus_hil_sim::SimRig,
    /// Rig time of camera time 0, us.
    start_us: u64,
}

impl<'a> RigStage<'a> {
    /// Binds to `rig`; camera time 0 is the rig's time now.
    pub fn new(rig: &'a zfocus_hil_sim::SimRig) -> RigStage<'a> {
        RigStage {
            rig,
            start_us: rig.now().as_micros(),
        }
    }
}

impl StageTruth for RigStage<'_> {
    fn controller_origin_us(&self) -> Option<u64> {
        Some(self.start_us)
    }

    fn sample(&mut self, t_s: f64) -> Result<StageSample, StageTruthError> {
        use zfocus_hil_sim::ClockMode;
        if self.rig.clock_mode() == ClockMode::Stepped && t_s.is_finite() && t_s > 0.0 {
            let target_us = self.start_us.saturating_add((t_s * 1e6).round() as u64);
            let now_us = self.rig.now().as_micros();
            if target_us > now_us {
                self.rig
                    .try_advance(zfocus_firmware::Duration::from_micros(target_us - now_us))?;
            }
        }
        let truth = self.rig.try_truth()?;
        Ok(StageSample {
            t_s: truth.now.as_micros().saturating_sub(self.start_us) as f64 / 1e6,
            piezo_um: truth.piezo_nm / 1000.0,
            manipulator_um: truth.manipulator_nm / 1000.0,
        })
    }
}

/// Which axis carries the object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mount {
    /// The object lies on the sample stage (the piezo): platforms and robots.
    Piezo,
    /// The object is held by the micromanipulator (the pipette).
    Manipulator,
    /// The object lies on the piezo, which rides on the manipulator's z (a coarse/fine
    /// focus drive, issue 20): both axes move it; the manipulator counts from
    /// `manipulator_ref_um` (where it stood when the camera started).
    Stacked {
        /// The manipulator position at which the object is where [`Mount::Piezo`] puts it, um.
        manipulator_ref_um: f64,
    },
}

impl Mount {
    /// The axis a scene's object rides on.
    pub fn for_scene(scene: &Scene) -> Mount {
        match scene {
            Scene::Pipette(_) => Mount::Manipulator,
            _ => Mount::Piezo,
        }
    }
}

/// How the simulated camera is set up, besides the scene and the stage.
#[derive(Debug, Clone, PartialEq)]
pub struct SimCameraConfig {
    /// The object's own z relative to its mount, um, over time.
    pub object: Trajectory,
    /// Focal plane z in the mount's coordinates, um: defocus is 0 when
    /// `object z + mount position` equals it.
    pub focal_plane_z_um: f64,
    /// Which axis carries the object.
    pub mount: Mount,
    /// The object's pose (scenes with a pose only).
    pub pose: Option<Pose>,
    /// Frame rate, frames per second: frame `i` is exposed at `i / fps`, and never sooner
    /// than `1 / fps` after the previous frame's actual exposure (a camera cannot deliver
    /// frames faster than its rate, even when the rig's clock ran ahead of the schedule
    /// while the host waited for a move).
    pub fps: f64,
    /// Frames to deliver (`None`: never ends).
    pub frames: Option<usize>,
    /// Seed of the sensor noise; frame `i` uses `frame_seed(seed, i)`.
    pub seed: u64,
}

/// A camera frame source over a scene and a stage.
pub struct SimCamera<T: StageTruth> {
    renderer: SceneRenderer,
    stage: T,
    config: SimCameraConfig,
    next: usize,
    /// The previous frame's actual exposure time, s.
    last_t_s: Option<f64>,
}

/// Builds the renderer for `scene` with its own camera preset (100x for paper 1's
/// objects, 4x for the pipette).
pub fn renderer_for(scene: Scene) -> Result<SceneRenderer, CameraError> {
    let camera = Microscope::new(scene.camera_config())?;
    SceneRenderer::new(scene, &camera)
}

/// The frames the simulated camera delivers for `scene` (its preset's size, and the
/// scene), for checking a model before a rig is started ([`crate::fit`]).
pub fn frame_spec_of(scene: &Scene) -> FrameSpec<'static> {
    let c = scene.camera_config();
    FrameSpec {
        size_px: [
            u32::try_from(c.width_px).unwrap_or(u32::MAX),
            u32::try_from(c.height_px).unwrap_or(u32::MAX),
        ],
        scene: Some(scene.name()),
    }
}

/// The host's pose as the camera's.
pub fn camera_pose(p: Pose) -> CameraPose {
    CameraPose {
        pitch_deg: p.pitch_deg,
        roll_deg: p.roll_deg,
        yaw_deg: p.yaw_deg,
    }
}

/// A rendered camera frame as a host [`Frame`].
pub fn to_frame(
    f: zfocus_hil_sim::camera::RawImage,
    index: usize,
    timestamp_s: f64,
    truth: Option<GroundTruth>,
) -> Frame {
    let pixels = if f.bit_depth <= 8 {
        // Values are within 0..=255 at 8 bits; saturate rather than wrap regardless.
        Pixels::Gray8(f.pixels.iter().map(|&p| p.min(255) as u8).collect())
    } else {
        Pixels::Gray16(f.pixels)
    };
    Frame {
        index,
        timestamp_s,
        width_px: f.width,
        height_px: f.height,
        bit_depth: f.bit_depth,
        pixels,
        truth,
        notes: Vec::new(),
    }
}

impl<T: StageTruth> SimCamera<T> {
    /// A camera rendering `renderer`'s scene as `stage` moves.
    pub fn new(renderer: SceneRenderer, stage: T, config: SimCameraConfig) -> SimCamera<T> {
        SimCamera {
            renderer,
            stage,
            config,
            next: 0,
            last_t_s: None,
        }
    }

    /// The renderer (its scene and camera).
    pub fn renderer(&self) -> &SceneRenderer {
        &self.renderer
    }

    /// The stage truth, e.g. to command the rig between frames.
    pub fn stage_mut(&mut self) -> &mut T {
        &mut self.stage
    }
}

impl<T: StageTruth> FrameSource for SimCamera<T> {
    fn next_frame(&mut self) -> Result<Option<Frame>, FrameError> {
        let index = self.next;
        if self.config.frames.is_some_and(|n| index >= n) {
            return Ok(None);
        }
        let period_s = 1.0 / self.config.fps;
        let scheduled_s = index as f64 * period_s;
        // The next slot of the camera's frame clock after the previous exposure: a frame
        // is never exposed sooner than one period after the last one, and never off the
        // clock's grid (a late read delays one frame, not every frame after it).
        let t_s = match self.last_t_s {
            Some(last) => {
                let slot = (last * self.config.fps + 1e-6).floor() + 1.0;
                if slot > index as f64 {
                    slot * period_s
                } else {
                    scheduled_s
                }
            }
            None => scheduled_s,
        };
        let s = self.stage.sample(t_s).map_err(|e| FrameError::StageTruth {
            frame: index,
            detail: e.to_string(),
        })?;
        self.last_t_s = Some(s.t_s);
        let mount_um = match self.config.mount {
            Mount::Piezo => s.piezo_um,
            Mount::Manipulator => s.manipulator_um,
            Mount::Stacked { manipulator_ref_um } => {
                s.piezo_um + (s.manipulator_um - manipulator_ref_um)
            }
        };
        let defocus_um = self.config.object.z_um(s.t_s) + mount_um - self.config.focal_plane_z_um;
        let pose = if self.renderer.scene().takes_pose() {
            Some(self.config.pose.unwrap_or_default())
        } else {
            None
        };
        let rendered = self
            .renderer
            .render(
                defocus_um,
                pose.map(camera_pose),
                frame_seed(self.config.seed, index as u64),
            )
            .map_err(|e| FrameError::Render {
                frame: index,
                detail: e.to_string(),
            })?;
        self.next += 1;
        let truth = GroundTruth {
            defocus_um,
            stage_z_um: Some(mount_um),
            manipulator_um: Some(s.manipulator_um),
            pose,
        };
        Ok(Some(to_frame(rendered, index, s.t_s, Some(truth))))
    }

    fn remaining(&self) -> Option<usize> {
        self.config.frames.map(|n| n.saturating_sub(self.next))
    }

    fn describe(&self) -> String {
        format!("simulated camera ({})", self.renderer.scene().name())
    }
}

/// The simulated camera as a camera a loop triggers: each capture is the next frame,
/// exposed at the camera's next frame slot where its [`StageTruth`] says the stage is.
impl<T: StageTruth> crate::camera::Camera for SimCamera<T> {
    fn capture(&mut self) -> Result<Frame, crate::camera::CaptureError> {
        self.next_frame()?
            .ok_or(crate::camera::CaptureError::Stopped)
    }

    fn controller_time_us(&self, frame: &Frame) -> Option<u64> {
        let origin = self.stage.controller_origin_us()?;
        Some(origin + (frame.timestamp_s * 1e6).round() as u64)
    }

    fn frame_spec(&self) -> Option<FrameSpec<'_>> {
        let c = self.renderer.camera().config();
        Some(FrameSpec {
            size_px: [
                u32::try_from(c.width_px).ok()?,
                u32::try_from(c.height_px).ok()?,
            ],
            scene: Some(self.renderer.scene().name()),
        })
    }
}
