//! The service's frame loop on a platform: one thread that owns the stage, the camera and
//! the estimator, tracks every frame into the controller, and runs the API's jobs between
//! frames with the library's own loops (paced by [`super::drive`]).

use std::time::{Duration, Instant};

use serde_json::json;
use zfocus_protocol::{AxisSelect, FocusState, LockPhase};

use super::drive::{
    common_job, lock_name, publish_frame, publish_live, publish_stage_events, unix_ms, Failures,
    FrameRate, Jobs, Work,
};
use super::{ApiError, Job, JobResult, Shared, Telemetry};
use crate::autofocus::{DepthEstimator, FocuserConfig};
use crate::camera::Camera;
use crate::depth::{DepthModel, ModelSet};
use crate::hybrid::{Estimator, EstimatorConfig, HybridEstimator};
use crate::stage::{SerialStage, Stage as _};
use crate::track::{TrackStep, Tracker};

/// How the frame loop runs.
#[derive(Debug, Clone, Copy)]
pub struct LoopConfig {
    /// Frames per second (host wall clock).
    pub fps: f64,
    /// The estimator whose measurements go to the controller.
    pub estimator: Estimator,
    /// The autofocus runs' set-up (axis, score, tolerance, search).
    pub focuser: FocuserConfig,
}

/// The frame loop (see the [module](super) doc).
pub struct FrameLoop<C> {
    stage: SerialStage,
    camera: C,
    est_config: EstimatorConfig,
    est: HybridEstimator,
    depth: DepthEstimator,
    tracker: Tracker,
    config: LoopConfig,
    lock_target_um: Option<f64>,
    failures: Failures,
    /// The model's focus measures: each name and its index in the frame's nine.
    curve_measures: Vec<(&'static str, usize)>,
    rate: FrameRate,
}

/// Consecutive failed frames after which the loop reports the camera lost and ends.
const MAX_FAILED_FRAMES: usize = 200;

impl<C: Camera> FrameLoop<C> {
    /// A loop over `stage` and `camera`, estimating depth with the GPR `model` (sent
    /// as `est_config` says; also the autofocus strategies' model). Fails if the model
    /// does not suit the camera's frames.
    pub fn new(
        stage: SerialStage,
        camera: C,
        est_config: EstimatorConfig,
        model: DepthModel,
        config: LoopConfig,
    ) -> Result<FrameLoop<C>, ApiError> {
        let curve_measures = curve_measures(&model);
        let (est, depth) = estimators(&est_config, model, camera.frame_spec())?;
        Ok(FrameLoop {
            stage,
            camera,
            est_config,
            est,
            depth,
            tracker: Tracker::new(config.estimator, Duration::ZERO),
            config,
            lock_target_um: None,
            failures: Failures::new(MAX_FAILED_FRAMES, 50),
            curve_measures,
            rate: FrameRate::default(),
        })
    }

    /// Puts `model` in use (the per-frame estimator and the searches'), checked against
    /// the camera's frames first: a model that does not suit them changes nothing.
    fn use_model(&mut self, model: DepthModel) -> Result<(), ApiError> {
        let measures = curve_measures(&model);
        let (est, depth) = estimators(&self.est_config, model, self.camera.frame_spec())?;
        self.est = est;
        self.depth = depth;
        self.curve_measures = measures;
        Ok(())
    }

    /// Runs until the service ends ([`super::drive::drive`]); the log's last line.
    pub fn run(mut self, shared: &Shared, jobs: Jobs) -> String {
        let fps = self.config.fps;
        super::drive::drive(&mut self, fps, shared, jobs)
    }

    /// One frame: track it into the controller and publish its telemetry.
    fn frame(&mut self, shared: &Shared) -> Result<(), String> {
        let started = Instant::now();
        self.rate.tick(started);
        let exposed_unix_ms = unix_ms();
        match self
            .tracker
            .step(&mut self.stage, &mut self.camera, &mut self.est)
        {
            Ok(step) => {
                self.failures.ok();
                let t = self.telemetry(&step, exposed_unix_ms, started);
                publish_frame(shared, &t);
                publish_live(shared, &step.frame);
                publish_stage_events(&mut self.stage, shared, Some(t.t_s));
                Ok(())
            }
            Err(e) => self
                .failures
                .failed(&e.to_string(), &mut self.stage, shared),
        }
    }

    fn telemetry(&self, step: &TrackStep, exposed_unix_ms: f64, started: Instant) -> Telemetry {
        let r = &step.row;
        let fs: &FocusState = &step.focus;
        let engaged = !matches!(fs.lock, LockPhase::Idle);
        let target = self.lock_target_um.filter(|_| engaged);
        let finite = |v: f64| v.is_finite().then_some(v);
        let m = &step.estimate.measures;
        Telemetry {
            kind: "frame",
            frame: self.tracker.frames,
            t_s: self
                .camera
                .controller_time_us(&step.frame)
                .map_or(r.time_s, |us| us as f64 / 1e6),
            exposed_unix_ms,
            raw_um: finite(r.raw_um),
            raw_sigma_um: finite(r.raw_sigma_um),
            in_range: step.estimate.gpr_in_range,
            fused_um: r.fused_um,
            fused_sigma_um: r.fused_sigma_um,
            truth_um: finite(r.truth_um),
            status: r.status,
            lock: lock_name(fs.lock),
            target_um: target,
            residual_um: target.and_then(|t| Some(r.fused_um? - t)),
            lost_reason: (fs.lock == LockPhase::Lost)
                .then(|| fs.lost_reason.map_or("unknown", |x| x.name())),
            piezo_um: finite(r.piezo_um).or_else(|| self.position(zfocus_protocol::Axis::Piezo)),
            manipulator_um: finite(r.manipulator_um)
                .or_else(|| self.position(zfocus_protocol::Axis::Manipulator)),
            score: m[LAPLACIAN_VARIANCE],
            measures: self
                .curve_measures
                .iter()
                .map(|&(name, i)| (name, m[i]))
                .collect(),
            loop_ms: started.elapsed().as_secs_f64() * 1e3,
            fps: self.rate.fps(),
            pipette: None,
        }
    }

    fn position(&self, axis: zfocus_protocol::Axis) -> Option<f64> {
        self.stage
            .last_status()
            .and_then(|s| s.axis(axis))
            .map(|a| a.position_um)
    }

    /// Runs one job with the library's code; its answer.
    fn execute(&mut self, job: Job) -> JobResult {
        match job {
            Job::Lock { on, target_um } => {
                self.stage.focus_lock(on, target_um)?;
                if on {
                    self.lock_target_um = Some(target_um);
                    self.tracker.lock_engaged();
                } else {
                    self.lock_target_um = None;
                }
                self.status()
            }
            Job::Autofocus { strategy } => {
                let outcome = crate::autofocus::run(
                    &mut self.stage,
                    &mut self.camera,
                    Some(&self.depth),
                    self.config.focuser,
                    &strategy,
                );
                // A run that ends on an error leaves nothing moving on its behalf.
                if outcome.is_err() {
                    let _ = self.stage.stop_started();
                }
                let outcome = outcome.map_err(|e| ApiError::refused(e.to_string()))?;
                serde_json::to_value(&outcome).map_err(|e| ApiError::unavailable(e.to_string()))
            }
            Job::SaveModel { path } => {
                let text = self
                    .depth
                    .model()
                    .to_json()
                    .map_err(|e| ApiError::unavailable(e.to_string()))?;
                save_new(&path, &text)?;
                Ok(json!({"saved": path.display().to_string()}))
            }
            Job::LoadModel { path } => self.load_model(&path),
            Job::Curve => Ok(curve_json(self.depth.model())),
            Job::Calibrate {
                half_range_um,
                step_um,
            } => self.calibrate(half_range_um, step_um),
            Job::Servo { .. } => Err(ApiError::conflict(
                "the servo brings a pipette's tip into focus with the manipulator: \
                 serve --sim --scene pipette",
            )),
            Job::Status | Job::Info | Job::Move { .. } | Job::Stop => {
                unreachable!("the common jobs are answered by common_job")
            }
        }
    }

    fn load_model(&mut self, path: &std::path::Path) -> JobResult {
        let text = crate::infile::read_text(path)
            .map_err(|e| ApiError::refused(format!("cannot read {}: {e}", path.display())))?;
        let model = DepthModel::from_json(&text).map_err(|e| {
            ApiError::refused(format!(
                "{} is not a zfocus depth model: {e}",
                path.display()
            ))
        })?;
        self.use_model(model)?;
        Ok(json!({"loaded": path.display().to_string()}))
    }

    /// A sweep of the piezo over +-`half_range_um` about where it is, labelled with the
    /// settled positions, fitted with the tracking features and 5-fold cross-validation
    /// (the library's [`crate::calibrate::sweep`] and [`crate::calibrate::fit_swept`]),
    /// then used. Refused while the lock is engaged.
    fn calibrate(&mut self, half_range_um: f64, step_um: f64) -> JobResult {
        use crate::calibrate::{fit_swept, sweep, CalibrateOptions, Label, Region, SweepPlan};
        let fs = self.stage.focus_state()?;
        if fs.lock != LockPhase::Idle {
            return Err(ApiError::conflict(
                "release the lock before a calibration sweep (it moves the piezo)",
            ));
        }
        let axis = self.config.focuser.axis;
        // About where the axis stands, not where a move in progress passes.
        let status = self
            .stage
            .wait_settled(AxisSelect::All, 30.0)
            .map_err(ApiError::from)?;
        let centre_um = status
            .axis(axis)
            .map(|a| a.position_um)
            .ok_or_else(|| ApiError::refused(format!("the rig has no {axis}")))?;
        let n = (half_range_um / step_um).round() as i64;
        let plan = SweepPlan {
            axis,
            centre_um,
            offsets_um: (-n..=n).map(|i| i as f64 * step_um).collect(),
            settle_timeout_s: 30.0,
            label: Label::Settled,
            return_to_centre: true,
        };
        let swept = sweep(&mut self.stage, &mut self.camera, &plan, |_| {});
        if swept.is_err() {
            let _ = self.stage.stop_started();
        }
        let swept = swept.map_err(|e| ApiError::refused(e.to_string()))?;
        let scene = self
            .camera
            .frame_spec()
            .and_then(|s| s.scene.map(str::to_owned));
        let cal = fit_swept(
            &swept,
            Region::Whole,
            false,
            &CalibrateOptions {
                features: crate::depth::FeatureChoice::Named(
                    crate::calibrate::TRACK_FEATURES.map(String::from).to_vec(),
                ),
                folds: 5,
                scene,
                ..CalibrateOptions::default()
            },
            |_| (),
        )
        .map_err(|e| ApiError::refused(e.to_string()))?;
        self.use_model(cal.model)?;
        Ok(json!({
            "calibrated": true,
            "frames": swept.frames.len(),
            "centre_um": centre_um,
            "features": crate::calibrate::TRACK_FEATURES,
            "cv_rmse_um": cal.cv.as_ref().map(|c| c.rmse),
            "fit_time_s": cal.fit_time_s,
        }))
    }

    fn status(&mut self) -> JobResult {
        super::drive::status(&mut self.stage, self.lock_target_um, self.tracker.frames)
    }
}

impl<C: Camera> Work for FrameLoop<C> {
    fn stage(&mut self) -> &mut SerialStage {
        &mut self.stage
    }

    fn frame(&mut self, shared: &Shared) -> Result<(), String> {
        FrameLoop::frame(self, shared)
    }

    fn job(&mut self, job: Job, shared: &Shared) -> JobResult {
        if job == Job::Stop {
            self.lock_target_um = None;
        }
        let frames = self.tracker.frames;
        match common_job(&mut self.stage, &job, shared, self.lock_target_um, frames) {
            Some(answer) => answer,
            None => self.execute(job),
        }
    }
}

/// Where the Laplacian variance (the telemetry's `score`) sits among the nine measures.
const LAPLACIAN_VARIANCE: usize = measure_index(crate::vision::FocusMeasure::LaplacianVariance);

const fn measure_index(m: crate::vision::FocusMeasure) -> usize {
    let mut i = 0;
    while i < crate::vision::FocusMeasure::ALL.len() {
        if crate::vision::FocusMeasure::ALL[i] as u8 == m as u8 {
            return i;
        }
        i += 1;
    }
    panic!("every measure is in FocusMeasure::ALL")
}

/// The model's focus measures that the frame's nine include: each name and its index.
fn curve_measures(model: &DepthModel) -> Vec<(&'static str, usize)> {
    crate::vision::FocusMeasure::ALL
        .iter()
        .enumerate()
        .filter(|(_, m)| model.features().iter().any(|f| f == m.name()))
        .map(|(i, m)| (m.name(), i))
        .collect()
}

/// The calibration curve of `model`: its training depths in increasing order and, for
/// each of its focus measures, the training frames' values (the live view draws one
/// against depth, with the current frame on it).
pub fn curve_json(model: &DepthModel) -> serde_json::Value {
    let (x, y) = model.gp().training_set();
    let mut order: Vec<usize> = (0..y.len()).collect();
    order.sort_by(|&a, &b| y[a].total_cmp(&y[b]));
    let finite = |v: f64| v.is_finite().then_some(v);
    let values: serde_json::Map<String, serde_json::Value> = model
        .features()
        .iter()
        .enumerate()
        .map(|(k, name)| {
            let column: Vec<Option<f64>> = order.iter().map(|&i| finite(x[i][k])).collect();
            (name.clone(), json!(column))
        })
        .collect();
    json!({
        "scene": model.scene(),
        "target": model.target(),
        "features": model.features(),
        "depth_um": order.iter().map(|&i| finite(y[i])).collect::<Vec<_>>(),
        "values": values,
    })
}

/// The per-frame estimator and the autofocus strategies' estimator over `model`,
/// checked against the camera's frames.
fn estimators(
    config: &EstimatorConfig,
    model: DepthModel,
    spec: Option<crate::fit::FrameSpec<'_>>,
) -> Result<(HybridEstimator, DepthEstimator), ApiError> {
    let refused = |e: &dyn std::fmt::Display| ApiError::refused(e.to_string());
    let depth = DepthEstimator::new(model.clone()).map_err(|e| refused(&e))?;
    // A long-running loop: the fast variance, as `track` uses for long runs.
    let mut model = model;
    model.prepare_fast_variance().map_err(|e| refused(&e))?;
    let mut set = ModelSet::new();
    let pose = config.gpr_pose.clone().unwrap_or_else(|| "platform".into());
    set.insert(&pose, model).map_err(|e| refused(&e))?;
    let est = HybridEstimator::new(config.clone(), None, set, None).map_err(|e| refused(&e))?;
    if let Some(spec) = spec {
        est.check_fits(&spec)
            .map_err(|e| ApiError::refused(format!("the model does not suit the camera: {e}")))?;
    }
    Ok((est, depth))
}

/// Writes `text` to `path`, which must not exist (the service never replaces a file).
fn save_new(path: &std::path::Path, text: &str) -> Result<(), ApiError> {
    use std::io::Write as _;
    let refused = |e: &dyn std::fmt::Display| ApiError::refused(format!("{}: {e}", path.display()));
    let mut outputs = crate::outfile::Outputs::new(false);
    outputs.check_file(path).map_err(|e| refused(&e))?;
    let mut file = crate::outfile::AtomicFile::create(path).map_err(|e| refused(&e))?;
    file.write_all(text.as_bytes()).map_err(|e| refused(&e))?;
    file.commit().map_err(|e| refused(&e))
}
