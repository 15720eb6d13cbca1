//! The service's frame loop on a pipette held by the manipulator (`serve --sim --scene
//! pipette`): each frame is classified by paper 2's depth classifier and its tip located,
//! for the view; between frames it runs the pipette servo ([`crate::servo::servo`]) and
//! the common jobs. The pipette has no GPR depth model, so the lock, autofocus and
//! calibration are refused here (they run on the platforms).

use std::time::Instant;

use super::drive::{
    common_job, publish_frame, publish_live, publish_stage_events, unix_ms, Failures, FrameRate,
    Jobs, Work,
};
use super::{ApiError, Job, JobResult, Shared, Telemetry};
use crate::calibrate::frame_view;
use crate::camera::Camera;
use crate::servo::{check_classifier, DepthClass, DepthClassifier, ServoOptions};
use crate::stage::SerialStage;
use crate::vision::locate_tip;

/// Consecutive failed frames after which the loop reports the camera lost and ends.
const MAX_FAILED_FRAMES: usize = 50;

/// The pipette's frame loop (see the [module](self) doc).
pub struct PipetteLoop<C, K> {
    stage: SerialStage,
    camera: C,
    classifier: K,
    options: ServoOptions,
    fps: f64,
    frames: usize,
    failures: Failures,
    rate: FrameRate,
}

/// What the telemetry says of a pipette frame besides the common fields: the classifier's
/// confidence and the tip, as fractions of the frame's width and height.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PipetteTelemetry {
    /// The classifier's top probability.
    pub confidence: f64,
    /// Whether the top class is the central one (the tip within a class of focus).
    pub central: bool,
    /// The tip, `[x, y]` as fractions of the frame (none when it is not found).
    pub tip: Option<[f64; 2]>,
}

impl<C: Camera, K: DepthClassifier> PipetteLoop<C, K> {
    /// A loop over `stage` and `camera` classifying with `classifier`, the servo run with
    /// `options` (each request may override the floor, the region offset and the minimum
    /// confidence). Fails if the options are bad or the classifier does not suit the
    /// camera's frames.
    pub fn new(
        stage: SerialStage,
        camera: C,
        classifier: K,
        options: ServoOptions,
        fps: f64,
    ) -> Result<PipetteLoop<C, K>, ApiError> {
        options
            .validate()
            .map_err(|e| ApiError::bad_request(e.to_string()))?;
        check_classifier(&camera, &classifier).map_err(|e| ApiError::refused(e.to_string()))?;
        Ok(PipetteLoop {
            stage,
            camera,
            classifier,
            options,
            fps,
            frames: 0,
            failures: Failures::new(MAX_FAILED_FRAMES, 10),
            rate: FrameRate::default(),
        })
    }

    /// Runs until the service ends ([`super::drive::drive`]); the log's last line.
    pub fn run(mut self, shared: &Shared, jobs: Jobs) -> String {
        let fps = self.fps;
        super::drive::drive(&mut self, fps, shared, jobs)
    }

    fn observe(&mut self, shared: &Shared) -> Result<(), String> {
        let started = Instant::now();
        self.rate.tick(started);
        let exposed_unix_ms = unix_ms();
        let frame = self.camera.capture().map_err(|e| e.to_string())?;
        let class = self.classifier.depth(&frame).map_err(|e| e.to_string())?;
        let tip = frame_view(&frame)
            .ok()
            .and_then(|v| locate_tip(&v, &self.options.tip).ok())
            .map(|t| {
                [
                    t.x_px / f64::from(frame.width_px),
                    t.y_px / f64::from(frame.height_px),
                ]
            });
        let t = self.telemetry(&frame, &class, tip, exposed_unix_ms, started);
        publish_frame(shared, &t);
        publish_live(shared, &frame);
        self.frames += 1;
        publish_stage_events(&mut self.stage, shared, Some(t.t_s));
        Ok(())
    }

    fn telemetry(
        &self,
        frame: &crate::frames::Frame,
        class: &DepthClass,
        tip: Option<[f64; 2]>,
        exposed_unix_ms: f64,
        started: Instant,
    ) -> Telemetry {
        let truth = frame.truth.as_ref();
        let position = |axis| {
            self.stage
                .last_status()
                .and_then(|s| s.axis(axis))
                .map(|a| a.position_um)
        };
        Telemetry {
            kind: "frame",
            frame: self.frames,
            t_s: self
                .camera
                .controller_time_us(frame)
                .map_or(frame.timestamp_s, |us| us as f64 / 1e6),
            exposed_unix_ms,
            raw_um: Some(class.mean_um).filter(|v| v.is_finite()),
            raw_sigma_um: None,
            in_range: None,
            fused_um: None,
            fused_sigma_um: None,
            truth_um: truth.map(|t| t.defocus_um),
            status: "none",
            lock: "Idle",
            target_um: None,
            residual_um: None,
            lost_reason: None,
            piezo_um: position(zfocus_protocol::Axis::Piezo),
            manipulator_um: truth
                .and_then(|t| t.manipulator_um)
                .or_else(|| position(zfocus_protocol::Axis::Manipulator)),
            score: f64::NAN,
            measures: Default::default(),
            loop_ms: started.elapsed().as_secs_f64() * 1e3,
            fps: self.rate.fps(),
            pipette: Some(PipetteTelemetry {
                confidence: class.confidence,
                central: class.central,
                tip,
            }),
        }
    }

    /// The pipette servo from where the tip is, with the service's options and the
    /// request's overrides (checked by the servo's own validation).
    fn servo(
        &mut self,
        floor_um: Option<f64>,
        roi_offset_um: Option<f64>,
        min_confidence: Option<f64>,
    ) -> JobResult {
        let mut options = self.options;
        if let Some(v) = floor_um {
            options.floor_um = v;
        }
        if let Some(v) = roi_offset_um {
            options.roi_peak_offset_um = v;
        }
        if let Some(v) = min_confidence {
            options.min_confidence = v;
        }
        options
            .validate()
            .map_err(|e| ApiError::bad_request(e.to_string()))?;
        let outcome = crate::servo::servo(
            &mut self.stage,
            &mut self.camera,
            &mut self.classifier,
            &options,
        );
        // A run that ends on an error leaves nothing moving on its behalf.
        if outcome.is_err() {
            let _ = self.stage.stop_started();
        }
        let outcome = outcome.map_err(|e| ApiError::refused(e.to_string()))?;
        serde_json::to_value(&outcome).map_err(|e| ApiError::unavailable(e.to_string()))
    }
}

impl<C: Camera, K: DepthClassifier> Work for PipetteLoop<C, K> {
    fn stage(&mut self) -> &mut SerialStage {
        &mut self.stage
    }

    fn frame(&mut self, shared: &Shared) -> Result<(), String> {
        match self.observe(shared) {
            Ok(()) => {
                self.failures.ok();
                Ok(())
            }
            Err(e) => self.failures.failed(&e, &mut self.stage, shared),
        }
    }

    fn job(&mut self, job: Job, shared: &Shared) -> JobResult {
        if let Some(answer) = common_job(&mut self.stage, &job, shared, None, self.frames) {
            return answer;
        }
        match job {
            Job::Servo {
                floor_um,
                roi_offset_um,
                min_confidence,
            } => self.servo(floor_um, roi_offset_um, min_confidence),
            other => Err(ApiError::conflict(format!(
                "{} needs a depth model of a platform (serve --sim --scene platform-a); \
                 the pipette has the servo",
                other.name()
            ))),
        }
    }
}
