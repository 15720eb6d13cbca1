//! Autofocus: bring a static object into the focal plane with the z-stage, by one
//! of five strategies (issue 7), measured in frames, stage travel and time.
//!
//! - [`zstack`](mod@zstack): evenly spaced frames over a range, a Gaussian fitted to their
//!   scores, a move to its peak (after Micro-Manager's Z-stack optimiser).
//! - [`brent`](mod@brent): Brent's method on the score over `[z0 - range/2, z0 + range/2]`
//!   (after Micro-Manager's OughtaFocus: range 10 um, tolerance 1 um).
//! - [`coarse_fine`](mod@coarse_fine): a coarse hill climb, then a fine one, each stopping
//!   early when the score falls (after Micro-Manager's JAF: 2 um x 3, then 0.2 um x 11).
//! - [`single_shot`](mod@single_shot): one frame, the GPR depth model's defocus, one move,
//!   one verifying frame; more only when the verification asks for it.
//! - [`lock`](mod@lock): the controller's focus lock, fed one depth measurement a frame,
//!   until it reports `Locked`.
//!
//! Every strategy sees the rig only through the [`Stage`] trait and a [`Camera`], so
//! the same code runs on hardware and on the simulated rig ([`rig`], `sim` feature).
//! A [`Focuser`] is one run: it counts frames and travel, refuses any move outside
//! the axis's soft limits before it is sent, and writes the [`Outcome`].
//!
//! This module owns search logic and its bookkeeping. It must not talk bytes (that is
//! [`crate::link`]), render frames (hil-sim) or parse command lines.

use std::time::Instant;

use serde::Serialize;
use zfocus_protocol::{Axis, AxisSelect, FocusState, MeasurementKind, Rejection};

use crate::calibrate::{CalibrateError, FeatureExtractor, Region};
use crate::camera::{Camera, CaptureError};
use crate::depth::{CalibrationRange, CheckedPrediction, DepthModel, GprError, RangeOptions};
use crate::fit::FrameSpec;
use crate::frames::Frame;
use crate::stage::{SerialStage, Stage, StageError};
use crate::vision::FocusMeasure;

pub mod bench;
pub mod brent;
pub mod calibration;
pub mod coarse_fine;
pub mod lock;
pub mod single_shot;
pub mod zstack;

pub use brent::BrentOptions;
pub use coarse_fine::CoarseFineOptions;
pub use lock::LockOptions;
pub use single_shot::SingleShotOptions;
pub use zstack::ZStackOptions;

/// Checks the GPR `model` (called `name` in messages) against the frames `camera` will
/// deliver, frame size and scene ([`crate::fit::check`]): the command line calls it
/// before the first move. Passes a camera that cannot say what it delivers.
pub fn check_model<C: Camera + ?Sized>(
    camera: &C,
    model: &DepthModel,
    name: &str,
) -> Result<(), AutofocusError> {
    match camera.frame_spec() {
        Some(frames) => {
            Ok(crate::fit::check(&model.spec(name), &frames, None).map_err(GprError::from)?)
        }
        None => Ok(()),
    }
}

/// The controller's focus lock, beside the [`Stage`] (see [`SerialStage`]).
pub trait FocusLockStage {
    /// Engages the lock at `target_um` of defocus, or releases it (the piezo holds).
    fn focus_lock(&mut self, enable: bool, target_um: f64) -> Result<(), StageError>;
    /// Sends one absolute depth measurement taken at `frame_time_us` (controller clock).
    fn send_depth(
        &mut self,
        frame_time_us: u64,
        defocus_um: f64,
        sigma_um: f64,
    ) -> Result<Result<(), Rejection>, StageError>;
    /// The filter's estimate and the lock's phase.
    fn focus_state(&mut self) -> Result<FocusState, StageError>;
}

impl FocusLockStage for SerialStage {
    fn focus_lock(&mut self, enable: bool, target_um: f64) -> Result<(), StageError> {
        SerialStage::focus_lock(self, enable, target_um)
    }
    fn send_depth(
        &mut self,
        frame_time_us: u64,
        defocus_um: f64,
        sigma_um: f64,
    ) -> Result<Result<(), Rejection>, StageError> {
        self.send_measurement(
            frame_time_us,
            MeasurementKind::Absolute,
            defocus_um,
            sigma_um,
        )
    }
    fn focus_state(&mut self) -> Result<FocusState, StageError> {
        SerialStage::focus_state(self)
    }
}

/// What can stop an autofocus run. Messages name the input and the fix.
#[derive(Debug, thiserror::Error)]
pub enum AutofocusError {
    /// The stage failed or refused.
    #[error(transparent)]
    Stage(#[from] StageError),
    /// The camera failed or stopped.
    #[error(transparent)]
    Camera(#[from] CaptureError),
    /// The calibration sweep failed (boxed: it carries a step's stage or camera error).
    #[error(transparent)]
    Sweep(Box<crate::calibrate::SweepError>),
    /// A frame could not be measured.
    #[error(transparent)]
    Measure(#[from] CalibrateError),
    /// The depth model failed (wrong features or frame size).
    #[error(transparent)]
    Depth(#[from] GprError),
    /// A move the strategy needs lies outside the axis's soft limits.
    #[error(
        "{what} needs the {axis} at {lo_um:.3}..={hi_um:.3} um, outside its range \
         {min_um:.3}..={max_um:.3} um; refused before moving (start nearer the middle \
         of the range or search a shorter range)"
    )]
    OutOfRange {
        /// What needed the move, e.g. "zstack over 10 um".
        what: String,
        /// The axis.
        axis: Axis,
        /// Lowest position needed, um.
        lo_um: f64,
        /// Highest position needed, um.
        hi_um: f64,
        /// The axis's lower soft limit, um.
        min_um: f64,
        /// The axis's upper soft limit, um.
        max_um: f64,
    },
    /// The controller does not drive the axis.
    #[error("the controller has no {0} axis (see `zfocus stage info`)")]
    NoAxis(Axis),
    /// An option out of its range.
    #[error("{name} {value} must be {need}")]
    BadOption {
        /// The option, e.g. "zstack range_um".
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        need: &'static str,
    },
    /// The strategy needs a depth model and none was given.
    #[error("the {0} strategy needs a GPR depth model (calibrate one first)")]
    NoModel(&'static str),
    /// The simulated scene's object is not on the piezo.
    #[error("scene {scene} rides the manipulator; autofocus moves the piezo under a sample (use platform-a, platform-b, robot-a or robot-b)")]
    NotOnPiezo {
        /// The scene's name.
        scene: String,
    },
    /// The simulated scene's object is not held by the manipulator.
    #[error("scene {scene} lies on the piezo; the pipette camera needs the pipette scene")]
    NotOnManipulator {
        /// The scene's name.
        scene: String,
    },
    /// The lock strategy needs exposure times on the controller's clock.
    #[error("the camera's frames carry no controller time; the focus lock needs exposure times on the controller's clock")]
    NoFrameTime,
}

impl From<crate::calibrate::SweepError> for AutofocusError {
    fn from(e: crate::calibrate::SweepError) -> AutofocusError {
        AutofocusError::Sweep(Box::new(e))
    }
}

/// A GPR depth model with its features picked out of the nine measures, and the extent of
/// its calibration: every estimate says whether it may be trusted (issue 16).
#[derive(Debug, Clone)]
pub struct DepthEstimator {
    model: DepthModel,
    idx: Vec<usize>,
    range: CalibrationRange,
}

impl DepthEstimator {
    /// Wraps `model`; fails if it uses a feature that is not one of the nine measures.
    pub fn new(model: DepthModel) -> Result<DepthEstimator, AutofocusError> {
        let idx = model.feature_indices(&crate::calibrate::measure_names())?;
        let range = CalibrationRange::new(model.gp(), RangeOptions::default())?;
        Ok(DepthEstimator { model, idx, range })
    }

    /// The model.
    pub fn model(&self) -> &DepthModel {
        &self.model
    }

    /// The extent of the model's calibration.
    pub fn range(&self) -> &CalibrationRange {
        &self.range
    }

    /// Half the calibrated span of defocus, um: how far from focus the model can see.
    pub fn reach_um(&self) -> f64 {
        let (lo, hi) = self.range.target_span();
        0.5 * (hi - lo)
    }

    /// Whether the model uses the `spectral` measure (an FFT per frame).
    pub fn needs_spectral(&self) -> bool {
        self.idx
            .iter()
            .any(|&i| FocusMeasure::ALL[i] == FocusMeasure::Spectral)
    }

    /// Defocus and its sigma from the nine measures of a frame, um, with whether the frame
    /// lies within the model's calibration.
    pub fn estimate(&self, values: &[f64; 9]) -> Result<CheckedPrediction, AutofocusError> {
        let x: Vec<f64> = self.idx.iter().map(|&i| values[i]).collect();
        Ok(self.range.predict(self.model.gp(), &x)?)
    }
}

/// One frame of a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Step {
    /// Where the axis was commanded to be, um.
    pub z_um: f64,
    /// The focus score there.
    pub score: f64,
    /// The depth model's defocus, um (strategies that use it).
    pub estimate_um: Option<f64>,
    /// Its standard deviation, um.
    pub sigma_um: Option<f64>,
    /// Whether the frame lies within the model's calibration (strategies that use it);
    /// an estimate outside it is never acted on.
    pub in_range: Option<bool>,
    /// The true defocus at exposure, um, where the camera knows it.
    pub true_defocus_um: Option<f64>,
}

/// A frame, measured.
#[derive(Debug, Clone, Copy)]
pub struct Observation {
    /// The frame's row in the trace.
    pub step: Step,
    /// The nine focus measures.
    pub values: [f64; 9],
    /// Exposure time on the controller's clock, us, where the camera knows it.
    pub controller_time_us: Option<u64>,
}

/// What a run did and where it ended.
#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    /// The strategy's name.
    pub strategy: &'static str,
    /// The focus measure scored.
    pub measure: &'static str,
    /// Whether the run succeeded: the strategy met its own stopping rule and, with a
    /// depth model, the final frame verified it (see [`Focuser::finish`]).
    pub converged: bool,
    /// With a depth model: whether the final frame lay within the calibration with an
    /// estimate within the tolerance of the goal.
    pub verified: Option<bool>,
    /// Why the run could not see focus, if it could not.
    pub blind: Option<String>,
    /// The depth model's defocus at the final position, um.
    pub final_estimate_um: Option<f64>,
    /// Whether the final frame lay within the model's calibration.
    pub final_in_range: Option<bool>,
    /// Frames the strategy took (the closing frame excluded).
    pub frames: usize,
    /// Whether one more frame was taken after the last move, only to report the final
    /// score (a strategy that ends by moving has no frame at its final position).
    pub closing_frame: bool,
    /// Total commanded travel of the axis, um.
    pub travel_um: f64,
    /// Time the run took on the controller's clock, s (the rig's time, not this host's).
    pub elapsed_s: f64,
    /// Host wall time of the run, s (on the simulated rig: mostly rendering).
    pub wall_s: f64,
    /// Axis position at the start, um.
    pub start_um: f64,
    /// The defocus the run started from, um, where the caller knows it (the benchmark and
    /// the simulated rig's one-run command set it).
    pub start_defocus_um: Option<f64>,
    /// Axis position at the end, um.
    pub final_um: f64,
    /// True defocus at the end, um, where the camera knows it.
    pub final_defocus_um: Option<f64>,
    /// Focus score at the final position.
    pub final_score: f64,
    /// Strategy-specific figures (the Gaussian fit, Brent's evaluations, the lock's state).
    pub details: serde_json::Value,
    /// Every frame, in order.
    pub trace: Vec<Step>,
}

/// How a [`Focuser`] is set up.
#[derive(Debug, Clone, Copy)]
pub struct FocuserConfig {
    /// The axis that moves the object relative to the focal plane (the piezo for a
    /// sample on the stage).
    pub axis: Axis,
    /// The score of the search strategies.
    pub measure: FocusMeasure,
    /// A run reports success only if its last in-range depth estimate is within this of
    /// the goal, um (when there is a depth model).
    pub tolerance_um: f64,
    /// How far the widening search may look each way from where it starts, um: a
    /// strategy that cannot see focus steps outward this far (within the soft limits)
    /// before it gives up.
    pub search_um: f64,
}

impl Default for FocuserConfig {
    /// The piezo, the Laplacian variance, 0.05 um, a search of +-25 um.
    fn default() -> Self {
        FocuserConfig {
            axis: Axis::Piezo,
            measure: FocusMeasure::LaplacianVariance,
            tolerance_um: 0.05,
            search_um: 25.0,
        }
    }
}

/// Why a run could not see where focus is.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Blind {
    /// The widening search found no frame within the model's calibration.
    NotFound {
        /// How far it looked each way, um.
        searched_um: f64,
    },
    /// The object left the model's calibration during the run and did not come back.
    LostSight {
        /// Consecutive frames out of range when the run stopped.
        frames: usize,
    },
}

impl std::fmt::Display for Blind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Blind::NotFound { searched_um } => write!(
                f,
                "no frame within the depth model's calibration in a search of +-{searched_um:.1} um"
            ),
            Blind::LostSight { frames } => write!(
                f,
                "the object left the depth model's calibration for {frames} frames"
            ),
        }
    }
}

/// One autofocus run: the stage, the camera, and the run's bookkeeping.
pub struct Focuser<'a, S: ?Sized, C: ?Sized> {
    stage: &'a mut S,
    camera: &'a mut C,
    estimator: Option<&'a DepthEstimator>,
    config: FocuserConfig,
    extractor: FeatureExtractor,
    min_um: f64,
    max_um: f64,
    speed_um_per_s: f64,
    start_um: f64,
    target_um: f64,
    travel_um: f64,
    frames: usize,
    trace: Vec<Step>,
    /// Whether the last frame was taken at the present target (no move since).
    frame_at_target: bool,
    /// The defocus the run aims for, um (the lock's target; 0 for the others).
    goal_um: f64,
    /// Set when the run could not see focus (the outcome reports it).
    blind: Option<Blind>,
    started: Instant,
    start_time_s: f64,
}

impl<'a, S: Stage + ?Sized, C: Camera + ?Sized> Focuser<'a, S, C> {
    /// Starts a run: reads the axis's limits and present target from the stage.
    pub fn new(
        stage: &'a mut S,
        camera: &'a mut C,
        estimator: Option<&'a DepthEstimator>,
        config: FocuserConfig,
    ) -> Result<Self, AutofocusError> {
        let started = Instant::now();
        let info = stage.info()?;
        let desc = *info
            .axis(config.axis)
            .ok_or(AutofocusError::NoAxis(config.axis))?;
        let status = stage.status()?;
        let state = *status
            .axis(config.axis)
            .ok_or(AutofocusError::NoAxis(config.axis))?;
        let spectral = config.measure == FocusMeasure::Spectral
            || estimator.is_some_and(DepthEstimator::needs_spectral);
        Ok(Focuser {
            stage,
            camera,
            estimator,
            config,
            extractor: FeatureExtractor::new(Region::Whole, spectral),
            min_um: desc.min_um,
            max_um: desc.max_um,
            speed_um_per_s: state.speed_um_per_s.max(1e-3),
            start_um: state.target_um,
            target_um: state.target_um,
            travel_um: 0.0,
            frames: 0,
            trace: Vec::new(),
            frame_at_target: false,
            goal_um: 0.0,
            blind: None,
            started,
            start_time_s: status.controller_time_s,
        })
    }

    /// The axis's commanded position, um.
    pub fn position_um(&self) -> f64 {
        self.target_um
    }

    /// Frames taken so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// The frames so far.
    pub fn trace(&self) -> &[Step] {
        &self.trace
    }

    /// The stage, for what the [`Stage`] trait does not cover (the focus lock).
    pub fn stage_mut(&mut self) -> &mut S {
        self.stage
    }

    /// The depth model, or an error naming `strategy`.
    pub fn estimator(&self, strategy: &'static str) -> Result<&'a DepthEstimator, AutofocusError> {
        self.estimator.ok_or(AutofocusError::NoModel(strategy))
    }

    /// Refuses, before anything moves, a plan that needs the axis over `lo_um..=hi_um`
    /// outside its soft limits.
    pub fn check_span(&self, what: &str, lo_um: f64, hi_um: f64) -> Result<(), AutofocusError> {
        let (lo_um, hi_um) = (lo_um.min(hi_um), lo_um.max(hi_um));
        if lo_um.is_finite() && hi_um.is_finite() && lo_um >= self.min_um && hi_um <= self.max_um {
            return Ok(());
        }
        Err(AutofocusError::OutOfRange {
            what: what.to_owned(),
            axis: self.config.axis,
            lo_um,
            hi_um,
            min_um: self.min_um,
            max_um: self.max_um,
        })
    }

    /// Moves the axis to `z_um` and waits until it settles; refused before moving if
    /// `z_um` is outside the soft limits.
    pub fn move_to(&mut self, z_um: f64) -> Result<(), AutofocusError> {
        self.check_span(&format!("a move to {z_um:.3} um"), z_um, z_um)?;
        let distance = (z_um - self.target_um).abs();
        if distance < 1e-4 {
            return Ok(());
        }
        self.stage.move_to(self.config.axis, z_um)?;
        // As `zfocus stage move`: 2 s plus 1.5 times the move's duration.
        let timeout_s = 2.0 + 1.5 * distance / self.speed_um_per_s;
        self.stage
            .wait_settled(AxisSelect::One(self.config.axis), timeout_s)?;
        self.travel_um += distance;
        self.target_um = z_um;
        self.frame_at_target = false;
        Ok(())
    }

    /// Reads where the controller has put the axis (the lock moves it on its own) and
    /// counts the travel since the last look.
    pub fn sync_target(&mut self) -> Result<(), AutofocusError> {
        let status = self.stage.status()?;
        let state = status
            .axis(self.config.axis)
            .ok_or(AutofocusError::NoAxis(self.config.axis))?;
        self.travel_um += (state.target_um - self.target_um).abs();
        if (state.target_um - self.target_um).abs() > 1e-4 {
            self.frame_at_target = false;
        }
        self.target_um = state.target_um;
        Ok(())
    }

    /// Takes a frame here, measures it (score, and the model's defocus where there is
    /// a model) and adds it to the trace.
    pub fn observe(&mut self) -> Result<Observation, AutofocusError> {
        let frame = self.camera.capture()?;
        self.frames += 1;
        let obs = self.measure(&frame)?;
        self.trace.push(obs.step);
        self.frame_at_target = true;
        Ok(obs)
    }

    fn measure(&mut self, frame: &Frame) -> Result<Observation, AutofocusError> {
        if let Some(e) = self.estimator {
            // A model calibrated on frames of another size sees other features: refuse it
            // at the first frame (the command line checks the camera's spec before the
            // first move; this catches a camera that cannot say), as `analyze` does.
            let frames = FrameSpec {
                size_px: [frame.width_px, frame.height_px],
                scene: None,
            };
            crate::fit::check(&e.model().spec("the depth model"), &frames, None)
                .map_err(GprError::from)?;
        }
        let values = self.extractor.measure(frame)?.values;
        let score = values[measure_index(self.config.measure)];
        let prediction = match self.estimator {
            Some(e) => Some(e.estimate(&values)?),
            None => None,
        };
        Ok(Observation {
            step: Step {
                z_um: self.target_um,
                score,
                estimate_um: prediction.as_ref().map(|p| p.prediction.mean),
                sigma_um: prediction.as_ref().map(|p| p.prediction.sigma),
                in_range: prediction.as_ref().map(CheckedPrediction::in_range),
                true_defocus_um: frame.truth.map(|t| t.defocus_um),
            },
            values,
            controller_time_us: self.camera.controller_time_us(frame),
        })
    }

    /// Sets the defocus the run aims for, um (default 0: in focus).
    pub fn set_goal_um(&mut self, goal_um: f64) {
        self.goal_um = goal_um;
    }

    /// Records that the run could not see focus; [`Focuser::finish`] then reports no
    /// success and says why.
    pub fn set_blind(&mut self, why: Blind) {
        self.blind = Some(why);
    }

    /// The widening search (issue 16): from `centre_um`, frames at `centre +- k step`
    /// alternately above and below (`k = 1, 2, ..`), `step` 0.8 times the model's reach so
    /// that no stretch the model can see is stepped over, as far as
    /// [`FocuserConfig::search_um`] each way and within the soft limits, until a frame
    /// lies within the model's calibration. That frame, or `None` (and the run is
    /// marked [`Blind::NotFound`]).
    pub fn search_for_range(
        &mut self,
        centre_um: f64,
    ) -> Result<Option<Observation>, AutofocusError> {
        let estimator = self.estimator("the widening search")?;
        let step = 0.8 * estimator.reach_um();
        let reach = self.config.search_um;
        if !(step.is_finite() && step > 0.0) {
            self.set_blind(Blind::NotFound { searched_um: 0.0 });
            return Ok(None);
        }
        let mut k = 1.0;
        while k * step <= reach + 1e-9 {
            let mut any = false;
            for dir in [1.0, -1.0] {
                let z = centre_um + dir * k * step;
                if z < self.min_um || z > self.max_um {
                    continue;
                }
                any = true;
                self.move_to(z)?;
                let obs = self.observe()?;
                if obs.step.in_range == Some(true) {
                    return Ok(Some(obs));
                }
            }
            if !any {
                break;
            }
            k += 1.0;
        }
        self.set_blind(Blind::NotFound { searched_um: reach });
        Ok(None)
    }

    /// For the score searches (zstack, brent, coarse-fine), after a pass: with a depth
    /// model, looks at where the pass ended (one frame, the run's verifying frame) and, if
    /// that frame is outside the model's calibration, runs the widening search. `true`
    /// when the search brought the object back into range, so the pass should run again
    /// from here; `false` when the model could see (or there is no model, or the search
    /// found nothing: then the run is marked blind).
    pub fn recentre_if_blind(&mut self) -> Result<bool, AutofocusError> {
        if self.estimator.is_none() {
            return Ok(false);
        }
        let in_range = match (self.frame_at_target, self.trace.last()) {
            (true, Some(last)) => last.in_range,
            _ => self.observe()?.step.in_range,
        };
        if in_range == Some(true) {
            return Ok(false);
        }
        Ok(self.search_for_range(self.target_um)?.is_some())
    }

    /// Runs a score search's `pass` and, where the model could not see where it ended, the
    /// widening search and the pass once more ([`Focuser::recentre_if_blind`]); ends the
    /// run with the last pass's rule and figures (and how many passes ran).
    pub fn run_passes(
        mut self,
        strategy: &'static str,
        mut pass: impl FnMut(&mut Self) -> Result<(bool, serde_json::Value), AutofocusError>,
    ) -> Result<Outcome, AutofocusError> {
        let (mut ok, mut details) = pass(&mut self)?;
        let mut passes = 1;
        if self.recentre_if_blind()? {
            (ok, details) = pass(&mut self)?;
            passes += 1;
        }
        details["passes"] = passes.into();
        self.finish(strategy, ok, details)
    }

    /// Moves to `z_um`, takes a frame and returns its score.
    pub fn score_at(&mut self, z_um: f64) -> Result<f64, AutofocusError> {
        self.move_to(z_um)?;
        Ok(self.observe()?.step.score)
    }

    /// Ends the run: the final score (from the last frame if it was taken here, else from
    /// one closing frame), the true defocus, the counters. With a depth model the run is
    /// verified: it reports `converged` only if the strategy met its own rule *and* the
    /// final frame lies within the model's calibration with an estimate within
    /// [`FocuserConfig::tolerance_um`] of the goal (a search that cannot see is never a
    /// success).
    pub fn finish(
        mut self,
        strategy: &'static str,
        converged: bool,
        details: serde_json::Value,
    ) -> Result<Outcome, AutofocusError> {
        let closing = !self.frame_at_target || self.trace.is_empty();
        let last = if closing {
            let frame = self.camera.capture()?;
            self.measure(&frame)?.step
        } else {
            *self.trace.last().expect("a frame at the target")
        };
        let verified = last.estimate_um.map(|d| {
            last.in_range == Some(true) && (d - self.goal_um).abs() <= self.config.tolerance_um
        });
        let final_defocus_um = self.camera.true_defocus_um()?;
        let end_time_s = self.stage.status()?.controller_time_s;
        Ok(Outcome {
            strategy,
            measure: self.config.measure.name(),
            converged: converged && self.blind.is_none() && verified != Some(false),
            verified,
            blind: self.blind.map(|b| b.to_string()),
            final_estimate_um: last.estimate_um,
            final_in_range: last.in_range,
            frames: self.frames,
            closing_frame: closing,
            travel_um: self.travel_um,
            elapsed_s: end_time_s - self.start_time_s,
            wall_s: self.started.elapsed().as_secs_f64(),
            start_um: self.start_um,
            start_defocus_um: None,
            final_um: self.target_um,
            final_defocus_um,
            final_score: last.score,
            details,
            trace: self.trace,
        })
    }
}

/// The position of `m` in [`FocusMeasure::ALL`].
fn measure_index(m: FocusMeasure) -> usize {
    FocusMeasure::ALL.iter().position(|&x| x == m).unwrap_or(0)
}

/// Checks that `value` is finite and above 0.
pub(crate) fn positive(name: &'static str, value: f64) -> Result<f64, AutofocusError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(AutofocusError::BadOption {
            name,
            value,
            need: "a finite number above 0",
        })
    }
}

/// A strategy and its options.
#[derive(Debug, Clone, PartialEq)]
pub enum Strategy {
    /// Evenly spaced frames, a Gaussian fit.
    ZStack(ZStackOptions),
    /// Brent's method on the score.
    Brent(BrentOptions),
    /// A coarse then a fine hill climb.
    CoarseFine(CoarseFineOptions),
    /// GPR defocus, one move, one verifying frame.
    SingleShot(SingleShotOptions),
    /// The controller's focus lock.
    Lock(LockOptions),
}

impl Strategy {
    /// The command-line name.
    pub fn name(&self) -> &'static str {
        match self {
            Strategy::ZStack(_) => zstack::NAME,
            Strategy::Brent(_) => brent::NAME,
            Strategy::CoarseFine(_) => coarse_fine::NAME,
            Strategy::SingleShot(_) => single_shot::NAME,
            Strategy::Lock(_) => lock::NAME,
        }
    }

    /// The strategy called `name` (its command-line name) with its default options.
    pub fn by_name(name: &str) -> Option<Strategy> {
        Some(match name {
            zstack::NAME => Strategy::ZStack(ZStackOptions::default()),
            brent::NAME => Strategy::Brent(BrentOptions::default()),
            coarse_fine::NAME => Strategy::CoarseFine(CoarseFineOptions::default()),
            single_shot::NAME => Strategy::SingleShot(SingleShotOptions::default()),
            lock::NAME => Strategy::Lock(LockOptions::default()),
            _ => return None,
        })
    }

    /// Every strategy's command-line name.
    pub const NAMES: [&'static str; 5] = [
        zstack::NAME,
        brent::NAME,
        coarse_fine::NAME,
        single_shot::NAME,
        lock::NAME,
    ];

    /// Whether it needs a depth model.
    pub fn needs_model(&self) -> bool {
        matches!(self, Strategy::SingleShot(_) | Strategy::Lock(_))
    }
}

/// Runs `strategy` from where the stage is now.
pub fn run<S, C>(
    stage: &mut S,
    camera: &mut C,
    estimator: Option<&DepthEstimator>,
    config: FocuserConfig,
    strategy: &Strategy,
) -> Result<Outcome, AutofocusError>
where
    S: Stage + FocusLockStage + ?Sized,
    C: Camera + ?Sized,
{
    let f = Focuser::new(stage, camera, estimator, config)?;
    match strategy {
        Strategy::ZStack(o) => zstack::run(f, o),
        Strategy::Brent(o) => brent::run(f, o),
        Strategy::CoarseFine(o) => coarse_fine::run(f, o),
        Strategy::SingleShot(o) => single_shot::run(f, o),
        Strategy::Lock(o) => lock::run(f, o),
    }
}
