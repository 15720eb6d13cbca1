//! Paper 1's hybrid GPR-ResNet depth estimate for microrobots (Fig. 5, eqs. 10-11), and
//! its two halves on their own, as the controller's measurements.
//!
//! Per frame (Fig. 5): the focus measures of the frame are taken; the ResNet
//! ([`crate::cnn::Classifier`]) gives the out-of-plane pose (pitch, roll) and the depth
//! level `z_d`; the pose selects the pose-specific GPR of a [`ModelSet`] (few-shot
//! calibration, one model per pose), which regresses the depth `z_g` from the focus
//! measures; the depth level and the GPR's depth increment `z_g(t) - z_g(t-1)` are the two
//! rows of eq. 11, fused by the controller's Kalman filter (state `[x, v]`, eq. 10: the
//! firmware's `DepthFusion`, `MeasurementKind::Absolute` for the first row and
//! `MeasurementKind::Increment` for the second).
//!
//! [`Estimator`] chooses what a frame becomes:
//! - `gpr`: the GPR of one fixed pose alone, `Absolute` (mean, sigma x scale): the
//!   "GPR-based model" of Table 2. Absolute, not increments: increments alone cannot start
//!   the filter, nor hold its depth.
//! - `cnn`: the depth level alone, `Absolute` at the class centre (paper 1's `z_d`) or at
//!   the probability-weighted mean, variance `spread^2 + width^2 / 12` (the spread of the
//!   class probabilities plus the variance of a uniform position within a class): the
//!   "ResNet model" of Table 2.
//! - `hybrid`: both rows of eq. 11 each frame: the `cnn` measurement, and the increment of
//!   the GPR the CNN's pose selects. Both terms of the increment come from the same model
//!   (this frame's pose), so a change of the pose class between frames does not turn into a
//!   jump; its variance comes from the two frames' joint GPR posterior (eq. 9 with two test
//!   points: `var_t + var_{t-1} - 2 cov + 2 sigma_n^2`, times the sigma scale squared), so
//!   the strong correlation of consecutive frames' errors is not counted as noise.
//!
//! [`replay`] runs the firmware's own filter over a run's measurements (offline, as
//! `zfocus fuse` does), so the three estimators can be compared on the same frames.
//!
//! This module owns the per-frame estimate and the measurement rule; it must not touch the
//! link or a stage (the caller sends the measurements), nor train anything.

use std::error::Error as StdError;
use std::fmt;
use std::str::FromStr;

use serde::Serialize;
use zfocus_firmware::{DepthFusion, FrameMeasurement, Instant};
use zfocus_protocol::{FilterTuning, MeasurementKind};

use crate::calibrate::{measure_names, CalibrateError, FeatureExtractor, Region};
use crate::cnn::{Classifier, CnnError, Quantity};
use crate::depth::{
    CalibrationRange, DepthModel, GprError, LazyCheck, ModelSet, Prediction, RangeOptions,
};
use crate::fit::{FrameSpec, Misfit, ModelKind};
use crate::frames::Frame;
use crate::replay::RecordedStage;

/// What turns a frame into the controller's depth measurements.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Estimator {
    /// A fixed pose's GPR, absolute depth.
    Gpr,
    /// The CNN's depth level, absolute depth.
    Cnn,
    /// The CNN's depth level (absolute) and the pose-selected GPR's increment (paper 1, Fig. 5).
    Hybrid,
}

impl Estimator {
    /// All three, in Table 2's order.
    pub const ALL: [Estimator; 3] = [Estimator::Gpr, Estimator::Cnn, Estimator::Hybrid];

    /// `gpr`, `cnn` or `hybrid`.
    pub fn name(self) -> &'static str {
        match self {
            Estimator::Gpr => "gpr",
            Estimator::Cnn => "cnn",
            Estimator::Hybrid => "hybrid",
        }
    }

    /// Needs the CNN.
    pub fn needs_cnn(self) -> bool {
        self != Estimator::Gpr
    }
}

impl fmt::Display for Estimator {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Estimator {
    type Err = HybridError;

    fn from_str(s: &str) -> Result<Self, HybridError> {
        match s {
            "gpr" => Ok(Estimator::Gpr),
            "cnn" => Ok(Estimator::Cnn),
            "hybrid" => Ok(Estimator::Hybrid),
            _ => Err(HybridError::UnknownEstimator(s.to_owned())),
        }
    }
}

/// Which depth the CNN's measurement carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CnnDepth {
    /// The most probable depth level's centre (paper 1's `z_d`).
    Level,
    /// The probability-weighted mean of the level centres.
    Mean,
}

/// The sigma a GPR's depth is sent with: its own sigma times a factor, or the model's
/// calibrated measurement sigma.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SigmaScale {
    /// Each model's cross-validated RMS of residual / sigma (1 when it has none).
    Auto,
    /// This factor for every model.
    Fixed(f64),
    /// The model's measurement sigma ([`Prediction::sigma_measurement`]: a floor and the
    /// input-noise term, calibrated on the model's leave-one-out residuals), which follows
    /// the error frame by frame; [`SigmaScale::Auto`] for a model without that calibration.
    InputNoise,
}

impl SigmaScale {
    /// `auto`, `input-noise` or a positive number, as `--sigma-scale` takes it.
    pub fn parse(s: &str) -> Result<Self, HybridError> {
        match s {
            "auto" => Ok(SigmaScale::Auto),
            "input-noise" => Ok(SigmaScale::InputNoise),
            v => match v.parse::<f64>() {
                Ok(x) if x.is_finite() && x > 0.0 => Ok(SigmaScale::Fixed(x)),
                _ => Err(HybridError::BadSigmaScale(v.to_owned())),
            },
        }
    }

    /// The factor on `model`'s sigma (for [`SigmaScale::InputNoise`], the one used where
    /// the model has no measurement sigma, and on its depth increments).
    pub fn for_model(self, model: &DepthModel) -> f64 {
        match self {
            SigmaScale::Fixed(x) => x,
            SigmaScale::Auto | SigmaScale::InputNoise => model
                .cross_validation()
                .and_then(|c| c.residual_over_sigma)
                .filter(|r| r.is_finite() && *r > 0.0)
                .unwrap_or(1.0),
        }
    }

    /// The sigma to send for the prediction `p` of `model` (unscaled).
    pub fn sigma_for(self, model: &DepthModel, p: &Prediction) -> f64 {
        match (self, p.sigma_measurement) {
            (SigmaScale::InputNoise, Some(s)) => s,
            _ => p.sigma * self.for_model(model),
        }
    }
}

/// An out-of-plane pose class, whole degrees, and its model-set label `pitch{P}_roll{R}`
/// (e.g. `pitch10_roll-20`): the label `zfocus calibrate --pose` must use for the CNN to
/// find the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub struct PoseKey {
    /// Pitch, degrees.
    pub pitch_deg: i32,
    /// Roll, degrees.
    pub roll_deg: i32,
}

impl PoseKey {
    /// The pose class nearest to `(pitch, roll)` on a grid of `step_deg` (paper 1: 10 degrees).
    pub fn nearest(pitch_deg: f64, roll_deg: f64, step_deg: f64) -> PoseKey {
        let snap = |v: f64| ((v / step_deg).round() * step_deg).round() as i32;
        PoseKey {
            pitch_deg: snap(pitch_deg),
            roll_deg: snap(roll_deg),
        }
    }

    /// The model-set label.
    pub fn label(self) -> String {
        format!("pitch{}_roll{}", self.pitch_deg, self.roll_deg)
    }

    /// Parses a label made by [`PoseKey::label`].
    pub fn parse(label: &str) -> Option<PoseKey> {
        let rest = label.strip_prefix("pitch")?;
        let (p, r) = rest.split_once("_roll")?;
        Some(PoseKey {
            pitch_deg: p.parse().ok()?,
            roll_deg: r.parse().ok()?,
        })
    }
}

impl fmt::Display for PoseKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.label())
    }
}

/// A boxed error from a model source the caller supplies (e.g. a calibration sweep).
pub type SourceError = Box<dyn StdError + Send + Sync>;

/// Calibrates the GPR of a pose the set lacks (e.g. a sweep of the simulated rig).
pub type Calibrator = Box<dyn FnMut(PoseKey) -> Result<DepthModel, SourceError>>;

/// Why the estimate cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum HybridError {
    /// Not `auto`, `input-noise` or a positive number.
    #[error("--sigma-scale {0}: give `auto`, `input-noise` or a positive number")]
    BadSigmaScale(String),
    /// Not `gpr`, `cnn` or `hybrid`.
    #[error("unknown estimator {0:?}: use gpr, cnn or hybrid")]
    UnknownEstimator(String),
    /// The estimator needs the CNN and none was given.
    #[error("--estimator {0} needs a CNN model (the robots' are models/robot-a.onnx and models/robot-b.onnx)")]
    NoClassifier(Estimator),
    /// The CNN lacks a head the estimate needs.
    #[error("the CNN {model} has no {head} head; the hybrid needs depth_um, pitch_deg and roll_deg (a robot model)")]
    MissingHead {
        /// The model's name.
        model: String,
        /// The quantity.
        head: &'static str,
    },
    /// The estimator needs a GPR and the set is empty with no way to calibrate.
    #[error("--estimator {0} needs a GPR model set (from `zfocus calibrate --pose pitchP_rollR --add-to SET`)")]
    NoGpr(Estimator),
    /// No fixed pose was chosen for the `gpr` estimator and the set has several.
    #[error("the GPR model set has {} poses ({}); say which one the gpr estimator uses (track --gpr-pose, analyze --pose)", .0.len(), .0.join(", "))]
    GprPoseNeeded(Vec<String>),
    /// A model does not suit the frames (size, scene, kind).
    #[error(transparent)]
    Misfit(#[from] Misfit),
    /// The classifier failed.
    #[error(transparent)]
    Cnn(#[from] CnnError),
    /// A GPR failed or a pose has no model.
    #[error(transparent)]
    Gpr(#[from] GprError),
    /// A frame could not be measured.
    #[error(transparent)]
    Features(#[from] CalibrateError),
    /// Calibrating a missing pose failed.
    #[error("calibrating the GPR for pose {pose}: {source}")]
    Calibration {
        /// The pose.
        pose: PoseKey,
        /// Why.
        source: SourceError,
    },
}

/// What the CNN said about a frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CnnEstimate {
    /// The depth the measurement carries (level or mean, [`CnnDepth`]), um.
    pub depth_um: f64,
    /// Its standard deviation: `sqrt(spread^2 + width^2 / 12)`, um.
    pub sigma_um: f64,
    /// The most probable depth level, um.
    pub level_um: f64,
    /// The most probable pose class.
    pub pose: PoseKey,
    /// The depth level's probability.
    pub confidence: f64,
}

/// The pose-selected GPR's depth increment from the previous frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IncrementEstimate {
    /// `z_g(t) - z_g(t-1)`, both with this frame's pose model, um.
    pub value_um: f64,
    /// Its standard deviation (scaled), um.
    pub sigma_um: f64,
    /// The pose whose model gave it.
    pub pose: String,
}

/// Everything estimated from one frame (only what the configuration asked for).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameEstimate {
    /// The CNN's depth level and pose.
    pub cnn: Option<CnnEstimate>,
    /// The fixed pose's GPR depth, um.
    pub gpr: Option<GprDepth>,
    /// Whether that depth lies within its model's calibration (issue 16): one that does
    /// not goes to the controller with its sigma times [`OUT_OF_RANGE_SIGMA_FACTOR`].
    pub gpr_in_range: Option<bool>,
    /// The pose-selected GPR's increment (none on the first frame, or when the set has no
    /// model for the CNN's pose and none can be calibrated).
    pub increment: Option<IncrementEstimate>,
    /// The frame's nine focus measures on the configured region, in the order of
    /// [`measure_names`] (NaN where one is not taken; all NaN when only the CNN's
    /// estimate was asked for, which needs none of them). Not in the JSON outputs.
    #[serde(skip)]
    pub measures: [f64; 9],
}

/// A GPR's depth as the controller gets it, um.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GprDepth {
    /// Predictive mean (eq. 9).
    pub mean: f64,
    /// Its sigma, um: as [`SigmaScale`] says inside the calibration; beyond it the GP's
    /// own sigma times the scale, which goes out times [`OUT_OF_RANGE_SIGMA_FACTOR`].
    pub sigma: f64,
    /// The latent sigma (eq. 9's `sigma_f`) times the sigma scale; `None` where it was not
    /// computed: a depth inside its calibration sent with the measurement sigma, which
    /// needs only a bound on it (`CalibrationRange::predict_lazily`).
    pub sigma_f: Option<f64>,
}

/// What one measurement measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// The defocus (eq. 11, row 1).
    Absolute,
    /// The defocus change since the previous frame (eq. 11, row 2).
    Increment,
}

/// One measurement for the controller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Measurement {
    /// Absolute or increment from the previous frame.
    pub kind: Kind,
    /// Defocus or its change, um.
    pub value_um: f64,
    /// Standard deviation, um.
    pub sigma_um: f64,
}

/// The factor on the sigma of a GPR depth outside its model's calibration. Withholding such
/// depths altogether leaves the filter coasting on its rate for as long as the object stays
/// out (a GPR calibrated a few degrees from the robot's pose flags most frames and coasted
/// to 1.6 um of error on robot-a); ten times the sigma lets it follow without trusting it.
pub const OUT_OF_RANGE_SIGMA_FACTOR: f64 = 10.0;

impl FrameEstimate {
    /// The measurements estimator `e` sends for this frame, in the order to send them
    /// (absolute first, so that the first frame starts the filter).
    pub fn measurements(&self, e: Estimator) -> Vec<Measurement> {
        let abs = |value_um, sigma_um| Measurement {
            kind: Kind::Absolute,
            value_um,
            sigma_um,
        };
        let mut out = Vec::with_capacity(2);
        match e {
            Estimator::Gpr => out.extend(self.gpr.map(|p| {
                // Outside its calibration the GPR's own sigma is no measure of its error:
                // send it, but never as a confident measurement (issue 16).
                let k = if self.gpr_in_range == Some(false) {
                    OUT_OF_RANGE_SIGMA_FACTOR
                } else {
                    1.0
                };
                abs(p.mean, p.sigma * k)
            })),
            Estimator::Cnn => out.extend(self.cnn.map(|c| abs(c.depth_um, c.sigma_um))),
            Estimator::Hybrid => {
                out.extend(self.cnn.map(|c| abs(c.depth_um, c.sigma_um)));
                out.extend(self.increment.as_ref().map(|i| Measurement {
                    kind: Kind::Increment,
                    value_um: i.value_um,
                    sigma_um: i.sigma_um,
                }));
            }
        }
        out
    }

    /// The single-frame depth estimator `e` reports (the hybrid's is the CNN's anchor), um.
    pub fn raw_um(&self, e: Estimator) -> Option<f64> {
        match e {
            Estimator::Gpr => self.gpr.map(|p| p.mean),
            Estimator::Cnn | Estimator::Hybrid => self.cnn.map(|c| c.depth_um),
        }
    }
}

/// How [`HybridEstimator`] is set up.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorConfig {
    /// The estimators whose inputs to compute each frame (the one sent, plus any compared).
    pub estimators: Vec<Estimator>,
    /// Level or mean for the CNN's measurement.
    pub cnn_depth: CnnDepth,
    /// Factor on the GPRs' sigma.
    pub sigma_scale: SigmaScale,
    /// A further factor on the increments' sigma only: the joint posterior knows nothing of
    /// the pose mismatch between the robot and the nearest calibrated pose (1: none).
    pub increment_sigma_scale: f64,
    /// Hybrid: drop an increment when its pose model's absolute depth, at this frame or the
    /// previous one, is more than this many standard deviations from the CNN's (`None`: keep
    /// every increment). Near the focal plane a model calibrated a few degrees from the
    /// robot's pose can fold (its depth mirrored about focus); the CNN's depth, which does
    /// not fold, shows it.
    pub increment_gate: Option<f64>,
    /// The pose label of the `gpr` estimator's model (`None`: the set's only model).
    pub gpr_pose: Option<String>,
    /// Where the focus measures are taken.
    pub region: Region,
}

/// The per-frame estimator: focus measures, the CNN and the pose-keyed GPRs.
pub struct HybridEstimator {
    config: EstimatorConfig,
    classifier: Option<Classifier>,
    set: ModelSet,
    calibrator: Option<Calibrator>,
    extractor: FeatureExtractor,
    names: Vec<String>,
    gpr_pose: Option<String>,
    prev: Option<[f64; 9]>,
    /// Whether the previous frame's pose model agreed with the CNN (see `increment_gate`).
    prev_agrees: bool,
    calibrated: Vec<PoseKey>,
    missing: usize,
    gated: usize,
    /// Each pose model's calibration extent, measured when the model is first used.
    ranges: std::collections::BTreeMap<String, CalibrationRange>,
    /// Frames whose GPR depth was outside its model's calibration.
    out_of_range: usize,
    /// The last frame's wall-clock split.
    timings: EstimateTimings,
}

/// Where one frame's estimate spent its time, on the host's wall clock
/// ([`HybridEstimator::last_timings`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EstimateTimings {
    /// Locating the object (the ROI tracker; zero without one).
    pub locate: std::time::Duration,
    /// The focus measures on the located crop.
    pub measure: std::time::Duration,
    /// The CNN (preprocessing and inference; zero when it is not run).
    pub cnn: std::time::Duration,
    /// The GPR's depth and sigma, the hybrid's gate and increment.
    pub estimate: std::time::Duration,
}

impl fmt::Debug for HybridEstimator {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("HybridEstimator")
            .field("config", &self.config)
            .field("classifier", &self.classifier)
            .field("poses", &self.set.poses().collect::<Vec<_>>())
            .finish()
    }
}

impl HybridEstimator {
    /// An estimator over `classifier` and the GPRs of `set`; `calibrator`, when given,
    /// supplies the model of a pose the set lacks (it is then added to the set). Checks up
    /// front that each estimator asked for has what it needs.
    pub fn new(
        config: EstimatorConfig,
        classifier: Option<Classifier>,
        set: ModelSet,
        calibrator: Option<Calibrator>,
    ) -> Result<HybridEstimator, HybridError> {
        for &e in &config.estimators {
            if e.needs_cnn() && classifier.is_none() {
                return Err(HybridError::NoClassifier(e));
            }
            if e != Estimator::Cnn && set.is_empty() && calibrator.is_none() {
                return Err(HybridError::NoGpr(e));
            }
        }
        if let Some(c) = &classifier {
            for q in [Quantity::DepthUm, Quantity::PitchDeg, Quantity::RollDeg] {
                if !c.card().heads.iter().any(|h| h.quantity == q) {
                    return Err(HybridError::MissingHead {
                        model: c.card().name.clone(),
                        head: q.name(),
                    });
                }
            }
        }
        let gpr_pose = if config.estimators.contains(&Estimator::Gpr) {
            match &config.gpr_pose {
                Some(p) => {
                    if calibrator.is_none() || PoseKey::parse(p).is_none() {
                        set.get(p)?;
                    }
                    Some(p.clone())
                }
                None if set.len() == 1 => set.poses().next().map(str::to_owned),
                None => {
                    return Err(HybridError::GprPoseNeeded(
                        set.poses().map(String::from).collect(),
                    ))
                }
            }
        } else {
            None
        };
        // A calibrator may add models that use the spectral measure; measure it then too.
        let spectral = calibrator.is_some()
            || set
                .poses()
                .filter_map(|p| set.get(p).ok())
                .any(|m| m.features().iter().any(|f| f == "spectral"));
        Ok(HybridEstimator {
            extractor: FeatureExtractor::new(config.region, spectral),
            config,
            classifier,
            set,
            calibrator,
            names: measure_names(),
            gpr_pose,
            prev: None,
            prev_agrees: true,
            calibrated: Vec::new(),
            missing: 0,
            gated: 0,
            ranges: std::collections::BTreeMap::new(),
            out_of_range: 0,
            timings: EstimateTimings::default(),
        })
    }

    /// Where the last frame's estimate spent its time, on the host's wall clock.
    pub fn last_timings(&self) -> EstimateTimings {
        self.timings
    }

    /// Checks the classifier (a pose model) and every GPR of the set against `frames`
    /// (frame size, as measured on the configured region, and scene; [`crate::fit`]):
    /// before the first frame, and before anything moves. The frame size `frames` gives
    /// is the whole frame's.
    pub fn check_fits(&self, frames: &FrameSpec<'_>) -> Result<(), HybridError> {
        if let Some(c) = &self.classifier {
            crate::fit::check(
                &c.card().spec(c.path().display().to_string()),
                frames,
                Some(ModelKind::PoseModel),
            )?;
        }
        let [w, h] = frames.size_px;
        let measured = FrameSpec {
            size_px: self.extractor.measured_size(w, h),
            scene: frames.scene,
        };
        for pose in self.set.poses() {
            let model = self.set.get(pose)?;
            crate::fit::check(
                &model.spec(format!("the GPR of pose {pose}")),
                &measured,
                None,
            )?;
        }
        Ok(())
    }

    /// The GPR models (including any calibrated on the way).
    pub fn models(&self) -> &ModelSet {
        &self.set
    }

    /// Poses calibrated by the calibrator during the run, in order.
    pub fn calibrated(&self) -> &[PoseKey] {
        &self.calibrated
    }

    /// Frames whose CNN pose had no GPR (no increment for them).
    pub fn frames_without_gpr(&self) -> usize {
        self.missing
    }

    /// Frames whose `gpr` depth lay outside its model's calibration (sent, if at all, as
    /// untrusted: the GP's own sigma times [`OUT_OF_RANGE_SIGMA_FACTOR`]).
    pub fn frames_out_of_range(&self) -> usize {
        self.out_of_range
    }

    /// Increments dropped by the gate (`EstimatorConfig::increment_gate`).
    pub fn increments_gated(&self) -> usize {
        self.gated
    }

    /// The classifier.
    pub fn classifier(&self) -> Option<&Classifier> {
        self.classifier.as_ref()
    }

    /// The `gpr` estimator's pose label.
    pub fn gpr_pose(&self) -> Option<&str> {
        self.gpr_pose.as_deref()
    }

    /// Forgets the previous frame (the next frame gives no increment).
    pub fn restart(&mut self) {
        self.prev = None;
        self.prev_agrees = true;
    }

    /// The model for `label`, calibrating it when missing and possible.
    fn model(&mut self, label: &str) -> Result<Option<&DepthModel>, HybridError> {
        if self.set.get(label).is_err() {
            let (Some(cal), Some(key)) = (self.calibrator.as_mut(), PoseKey::parse(label)) else {
                return Ok(None);
            };
            let model =
                cal(key).map_err(|source| HybridError::Calibration { pose: key, source })?;
            let model = if model.pose().is_some_and(|p| p != label) {
                // The calibrator labelled it otherwise: the set's key is the CNN's label.
                model.with_pose(label)
            } else {
                model
            };
            self.set.insert(label, model)?;
            self.calibrated.push(key);
        }
        Ok(self.set.get(label).ok())
    }

    fn predict(&mut self, label: &str, x: &[f64]) -> Result<Option<GprDepth>, HybridError> {
        Ok(self.predict_checked(label, x)?.map(|(p, _)| p))
    }

    /// The pose model's depth, sigma scaled, and whether it lies within the model's
    /// calibration ([`CalibrationRange`], checked on the unscaled prediction). With the
    /// measurement sigma, a depth inside the calibration needs no latent variance, and
    /// none is computed ([`CalibrationRange::predict_lazily`]).
    fn predict_checked(
        &mut self,
        label: &str,
        x: &[f64],
    ) -> Result<Option<(GprDepth, bool)>, HybridError> {
        let scale = self.config.sigma_scale;
        if self.model(label)?.is_none() {
            return Ok(None);
        }
        let m = self.set.get(label)?;
        if !self.ranges.contains_key(label) {
            let r = CalibrationRange::new(m.gp(), RangeOptions::default())?;
            self.ranges.insert(label.to_owned(), r);
        }
        let range = &self.ranges[label];
        let picked = m.pick(&m.feature_indices(&self.names)?, x)?;
        let k = scale.for_model(m);
        let checked = if scale == SigmaScale::InputNoise {
            range.predict_lazily(m.gp(), &picked)?
        } else {
            LazyCheck::Checked(range.predict(m.gp(), &picked)?)
        };
        let c = match checked {
            LazyCheck::InRange {
                mean,
                sigma_measurement: Some(sigma),
            } => {
                let depth = GprDepth {
                    mean,
                    sigma,
                    sigma_f: None,
                };
                return Ok(Some((depth, true)));
            }
            LazyCheck::InRange { .. } => range.predict(m.gp(), &picked)?,
            LazyCheck::Checked(c) => c,
        };
        let (p, in_range) = (c.prediction, c.in_range());
        // The measurement sigma is calibrated on the model's own residuals, inside its
        // calibration; beyond it the GP mean flattens to its prior, the gradient with it,
        // and that sigma falls to its floor (a few nm) however wrong the depth. There the
        // GP's own sigma, which grows toward the prior's, is the one that knows.
        let sigma = if in_range {
            scale.sigma_for(m, &p)
        } else {
            p.sigma * k
        };
        Ok(Some((
            GprDepth {
                mean: p.mean,
                sigma,
                sigma_f: Some(p.sigma_f * k),
            },
            in_range,
        )))
    }

    /// The pose model's depth change from `before` to `now` (joint posterior, eq. 9), sigma
    /// scaled as the absolute depths are.
    fn predict_difference(
        &mut self,
        label: &str,
        now: &[f64],
        before: &[f64],
    ) -> Result<Option<Prediction>, HybridError> {
        let scale = self.config.sigma_scale;
        let extra = self.config.increment_sigma_scale;
        let names = self.names.clone();
        let Some(m) = self.model(label)? else {
            return Ok(None);
        };
        let idx = m.feature_indices(&names)?;
        let d = m.predict_difference_indexed(&idx, now, before)?;
        let k = scale.for_model(m) * extra;
        Ok(Some(Prediction {
            mean: d.mean,
            sigma: d.sigma * k,
            sigma_f: d.sigma_f * k,
            sigma_measurement: None,
        }))
    }

    /// Estimates `frame`: focus measures, then what the configured estimators need.
    pub fn estimate(&mut self, frame: &Frame) -> Result<FrameEstimate, HybridError> {
        let want = |e| self.config.estimators.contains(&e);
        let (want_gpr, want_cnn, want_hybrid) = (
            want(Estimator::Gpr),
            want(Estimator::Cnn),
            want(Estimator::Hybrid),
        );
        // The CNN alone needs no focus measures (the robots' nine include an FFT): the
        // GPR and the hybrid's gate and increments do.
        let (features, [locate, measure]) = if want_gpr || want_hybrid {
            let values = self.extractor.measure(frame)?.values;
            (values, self.extractor.last_split())
        } else {
            ([f64::NAN; 9], [std::time::Duration::ZERO; 2])
        };
        let cnn_start = std::time::Instant::now();
        let cnn = match self.classifier.as_mut() {
            Some(c) if want_cnn || want_hybrid => {
                let r = c.classify(frame)?;
                let name = c.card().name.clone();
                let head = |q: Quantity| {
                    r.get(q).ok_or(HybridError::MissingHead {
                        model: name.clone(),
                        head: q.name(),
                    })
                };
                let (d, p, ro) = (
                    head(Quantity::DepthUm)?,
                    head(Quantity::PitchDeg)?,
                    head(Quantity::RollDeg)?,
                );
                let width = c
                    .card()
                    .heads
                    .iter()
                    .find(|h| h.quantity == Quantity::DepthUm)
                    .map_or(0.0, |h| h.width);
                Some(CnnEstimate {
                    depth_um: match self.config.cnn_depth {
                        CnnDepth::Level => d.centre,
                        CnnDepth::Mean => d.mean,
                    },
                    sigma_um: (d.spread * d.spread + width * width / 12.0).sqrt(),
                    level_um: d.centre,
                    pose: PoseKey {
                        pitch_deg: p.centre.round() as i32,
                        roll_deg: ro.centre.round() as i32,
                    },
                    confidence: d.confidence,
                })
            }
            _ => None,
        };
        let estimate_start = std::time::Instant::now();
        let gpr = match self.gpr_pose.clone() {
            Some(label) if want_gpr => self.predict_checked(&label, &features)?,
            _ => None,
        };
        if gpr.is_some_and(|(_, ok)| !ok) {
            self.out_of_range += 1;
        }
        // The gate: does this frame's pose model agree with the CNN on the absolute depth?
        let agrees = match (cnn, self.config.increment_gate) {
            (Some(c), Some(k)) if want_hybrid => match self.predict(&c.pose.label(), &features)? {
                Some(p) => {
                    let s = (p.sigma * p.sigma + c.sigma_um * c.sigma_um).sqrt();
                    (p.mean - c.depth_um).abs() <= k * s
                }
                None => true,
            },
            _ => true,
        };
        let increment = match (cnn, self.prev) {
            (Some(c), Some(prev)) if want_hybrid => {
                let label = c.pose.label();
                if self.model(&label)?.is_none() {
                    self.missing += 1;
                    None
                } else if !(agrees && self.prev_agrees) {
                    // Gated: the joint posterior is not worth computing.
                    self.gated += 1;
                    None
                } else {
                    self.predict_difference(&label, &features, &prev)?
                        .map(|d| IncrementEstimate {
                            value_um: d.mean,
                            sigma_um: d.sigma,
                            pose: label,
                        })
                }
            }
            _ => None,
        };
        self.prev = Some(features);
        self.prev_agrees = agrees;
        self.timings = EstimateTimings {
            locate,
            measure,
            cnn: if cnn.is_some() {
                estimate_start - cnn_start
            } else {
                std::time::Duration::ZERO
            },
            estimate: estimate_start.elapsed(),
        };
        Ok(FrameEstimate {
            cnn,
            gpr: gpr.map(|(p, _)| p),
            gpr_in_range: gpr.map(|(_, ok)| ok),
            increment,
            measures: features,
        })
    }
}

/// One frame of a run, for [`replay`].
#[derive(Debug, Clone, PartialEq)]
pub struct RunFrame {
    /// Exposure time, s.
    pub time_s: f64,
    /// Stage (mount) position at exposure, um (a known input to the filter).
    pub stage_um: f64,
    /// The estimate.
    pub estimate: FrameEstimate,
}

/// The firmware filter's output over a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Replayed {
    /// Fused defocus per frame, um (`None` before the filter starts).
    pub fused_um: Vec<Option<f64>>,
    /// Its standard deviation, um.
    pub fused_sigma_um: Vec<Option<f64>>,
    /// Measurements fused.
    pub accepted: u32,
    /// Beyond the gate.
    pub outliers: u32,
    /// Rejected otherwise.
    pub invalid: u32,
}

/// Microseconds on a replay clock that starts at 1 s (nothing at the clock's origin).
fn replay_us(t_s: f64, t0_s: f64) -> u64 {
    1_000_000 + ((t_s - t0_s) * 1e6).round() as u64
}

/// Runs the controller's filter (`zfocus_firmware::DepthFusion`, eqs. 10-11) over the
/// measurements estimator `e` makes of `frames`, each fused right after its exposure.
pub fn replay(e: Estimator, frames: &[RunFrame], tuning: FilterTuning) -> Replayed {
    let t0 = frames.first().map_or(0.0, |f| f.time_s);
    let knots: Vec<(u64, f32)> = frames
        .iter()
        .map(|f| (replay_us(f.time_s, t0), (f.stage_um * 1000.0) as f32))
        .collect();
    let stage = RecordedStage::new(&knots);
    let mut fusion = DepthFusion::new(tuning);
    let mut out = Replayed {
        fused_um: Vec::with_capacity(frames.len()),
        fused_sigma_um: Vec::with_capacity(frames.len()),
        accepted: 0,
        outliers: 0,
        invalid: 0,
    };
    let mut prev_us = None;
    for f in frames {
        let t_us = replay_us(f.time_s, t0);
        let t = Instant::from_micros(t_us);
        for m in f.estimate.measurements(e) {
            let kind = match (m.kind, prev_us) {
                (Kind::Absolute, _) => MeasurementKind::Absolute,
                (Kind::Increment, Some(from)) => MeasurementKind::Increment {
                    from_frame_time_us: from,
                },
                (Kind::Increment, None) => continue,
            };
            let sigma_nm = m.sigma_um * 1000.0;
            // Rejections are counted by the filter itself.
            let _ = fusion.fuse(
                &FrameMeasurement {
                    frame_time: t,
                    kind,
                    value_nm: (m.value_um * 1000.0) as f32,
                    variance_nm2: (sigma_nm * sigma_nm) as f32,
                },
                &stage,
                t,
            );
        }
        prev_us = Some(t_us);
        let started = fusion.time().is_some();
        let [d, _] = fusion.filter().state();
        let p = fusion.filter().covariance();
        out.fused_um.push(started.then(|| f64::from(d) / 1000.0));
        out.fused_sigma_um
            .push(started.then(|| f64::from(p[0][0].max(0.0)).sqrt() / 1000.0));
    }
    let s = fusion.filter().stats();
    out.accepted = s.accepted;
    out.outliers = s.outliers;
    out.invalid = s.invalid;
    out
}

/// Root-mean-square of `estimate - truth` over the frames with an estimate; `None` if none.
pub fn rmse(estimate: &[Option<f64>], truth: &[f64]) -> Option<f64> {
    let e: Vec<f64> = estimate
        .iter()
        .zip(truth)
        .filter_map(|(e, t)| Some(e.as_ref()? - t))
        .collect();
    (!e.is_empty()).then(|| (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt())
}

/// One estimator's figures on a run with known truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EstimatorFigures {
    /// The estimator.
    pub estimator: Estimator,
    /// RMSE of its single-frame depth (the hybrid's: the CNN anchor), um.
    pub raw_rmse_um: Option<f64>,
    /// RMSE of the filter's fused depth, um.
    pub fused_rmse_um: Option<f64>,
    /// Measurements fused.
    pub accepted: u32,
    /// Outliers.
    pub outliers: u32,
    /// Other rejections.
    pub invalid: u32,
}

/// RMS over the frames with an increment of `(increment - true change) / sigma`: 1 when the
/// increments' sigma is right, above 1 when it is too small.
pub fn increment_z_rms(frames: &[RunFrame], truth_um: &[f64]) -> Option<f64> {
    let z: Vec<f64> = frames
        .iter()
        .zip(truth_um)
        .enumerate()
        .skip(1)
        .filter_map(|(i, (f, t))| {
            let inc = f.estimate.increment.as_ref()?;
            Some((inc.value_um - (t - truth_um[i - 1])) / inc.sigma_um)
        })
        .collect();
    (!z.is_empty()).then(|| (z.iter().map(|v| v * v).sum::<f64>() / z.len() as f64).sqrt())
}

/// Replays every estimator in `which` over `frames` and scores it against `truth_um`.
pub fn compare(
    which: &[Estimator],
    frames: &[RunFrame],
    truth_um: &[f64],
    tuning: FilterTuning,
) -> Vec<EstimatorFigures> {
    which
        .iter()
        .map(|&e| {
            let r = replay(e, frames, tuning);
            let raw: Vec<Option<f64>> = frames.iter().map(|f| f.estimate.raw_um(e)).collect();
            EstimatorFigures {
                estimator: e,
                raw_rmse_um: rmse(&raw, truth_um),
                fused_rmse_um: rmse(&r.fused_um, truth_um),
                accepted: r.accepted,
                outliers: r.outliers,
                invalid: r.invalid,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_labels_round_trip_and_snap() {
        let k = PoseKey::nearest(7.2, -14.9, 10.0);
        assert_eq!(
            k,
            PoseKey {
                pitch_deg: 10,
                roll_deg: -10
            }
        );
        assert_eq!(k.label(), "pitch10_roll-10");
        assert_eq!(PoseKey::parse(&k.label()), Some(k));
        assert_eq!(PoseKey::parse("p10_r0"), None);
        assert_eq!(PoseKey::parse("pitch1_rollx"), None);
    }

    #[test]
    fn estimator_names() {
        for e in Estimator::ALL {
            assert_eq!(e.name().parse::<Estimator>().unwrap(), e);
        }
        assert!("kalman".parse::<Estimator>().is_err());
    }

    fn frame_est(cnn: f64, gpr: f64, inc: Option<f64>) -> FrameEstimate {
        FrameEstimate {
            cnn: Some(CnnEstimate {
                depth_um: cnn,
                sigma_um: 0.3,
                level_um: cnn,
                pose: PoseKey {
                    pitch_deg: 0,
                    roll_deg: 0,
                },
                confidence: 1.0,
            }),
            gpr: Some(GprDepth {
                mean: gpr,
                sigma: 0.05,
                sigma_f: Some(0.05),
            }),
            gpr_in_range: Some(true),
            increment: inc.map(|v| IncrementEstimate {
                value_um: v,
                sigma_um: 0.01,
                pose: "pitch0_roll0".into(),
            }),
            measures: [f64::NAN; 9],
        }
    }

    #[test]
    fn measurement_rules() {
        let f = frame_est(1.0, 1.2, Some(0.02));
        let m = f.measurements(Estimator::Hybrid);
        assert_eq!(m.len(), 2);
        assert_eq!((m[0].kind, m[0].value_um), (Kind::Absolute, 1.0));
        assert_eq!((m[1].kind, m[1].value_um), (Kind::Increment, 0.02));
        let m = f.measurements(Estimator::Gpr);
        assert_eq!(
            (m.len(), m[0].kind, m[0].value_um),
            (1, Kind::Absolute, 1.2)
        );
        assert_eq!(f.measurements(Estimator::Cnn)[0].sigma_um, 0.3);
        assert_eq!(f.raw_um(Estimator::Hybrid), Some(1.0));
        // Issue 16: a GPR depth outside its model's calibration is never confident.
        let blind = FrameEstimate {
            gpr_in_range: Some(false),
            ..frame_est(1.0, 0.01, None)
        };
        let m = blind.measurements(Estimator::Gpr);
        assert_eq!((m.len(), m[0].value_um), (1, 0.01));
        assert!((m[0].sigma_um - 0.05 * OUT_OF_RANGE_SIGMA_FACTOR).abs() < 1e-12);
        assert_eq!(blind.raw_um(Estimator::Gpr), Some(0.01));
    }

    /// A ramp seen by a quantised "CNN" (levels 1 um apart) and exact increments: the
    /// increments let the filter average the staircase, so the hybrid beats the CNN alone
    /// (eq. 11 with both rows against the first row only).
    #[test]
    fn increments_beat_the_staircase() {
        let truth: Vec<f64> = (0..500).map(|i| -2.0 + 0.008 * i as f64).collect();
        let frames: Vec<RunFrame> = truth
            .iter()
            .enumerate()
            .map(|(i, &z)| RunFrame {
                time_s: i as f64 * 0.02,
                stage_um: 0.0,
                estimate: frame_est(z.round(), z, (i > 0).then_some(0.008)),
            })
            .collect();
        let mut tuning = zfocus_firmware::default_filter_tuning();
        tuning.process_noise_nm2_per_s3 = 1e8;
        let figs = compare(
            &[Estimator::Cnn, Estimator::Hybrid],
            &frames,
            &truth,
            tuning,
        );
        let (cnn, hyb) = (
            figs[0].fused_rmse_um.unwrap(),
            figs[1].fused_rmse_um.unwrap(),
        );
        assert!(figs[0].raw_rmse_um.unwrap() > 0.25, "{figs:?}");
        // Measured: 0.16 against 0.30.
        assert!(hyb < 0.7 * cnn, "hybrid {hyb} vs cnn {cnn}");
        assert_eq!(figs[1].accepted, 999, "{figs:?}");
    }
}
