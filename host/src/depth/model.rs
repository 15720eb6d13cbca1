//! The depth-model file: one calibrated GP with everything needed to predict
//! and to audit it, and the pose-keyed set of them (paper 1, "Hybrid Model
//! with Few-Shot Calibration": the GPR is pose-dependent, so one model is
//! calibrated per out-of-plane pose and chosen by the pose a classifier
//! reports).
//!
//! Layout of a model file (JSON, keys in this order):
//!
//! ```text
//! { "format": "zfocus-gpr-model", "version": 1,
//!   "scene": "platform-a" | null, "pose": "tilt-0" | null,
//!   "frame_size_px": [256, 256] | null,
//!   "target": "z_um",
//!   "features": ["entropy", "tenengrad"],
//!   "cross_validation": { "folds", "seed", "rmse", "mae", "fold_rmse": [..],
//!                         "within_2_sigma", "residual_over_sigma" } | null,
//!   "gp": { "scaling": { "input_min": [..], "input_max": [..],
//!                        "target_mean", "target_std" },
//!           "kernel": { "constant", "length_scales": [..], "noise_level" },
//!           "log_marginal_likelihood",
//!           "fit": { "starts", "seed", "screen_points", "start_lml": [..],
//!                    "evaluations", "gradient_evaluations" },
//!           "measurement_noise": { "feature_sd": [..], "gradient_scale",
//!                                  "floor" },                        (optional)
//!           "training": { "inputs": [[..], ..], "targets": [..] } } }
//! ```
//!
//! A model set is `{ "format": "zfocus-gpr-model-set", "version": 1,
//! "models": { "<pose>": <model>, .. } }`.
//!
//! This module owns names, metadata and the file format; the numbers are
//! [`super::gp`]'s. It must not read or write files itself.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::cv::CvSummary;
use super::features::{select_columns, FeatureChoice};
use super::gp::{FitOptions, GpModel, GpModelFile, MeasurementNoise, Prediction};
use super::GprError;

/// The `format` of a single-model file.
pub const MODEL_FORMAT: &str = "zfocus-gpr-model";
/// The `format` of a model-set file.
pub const MODEL_SET_FORMAT: &str = "zfocus-gpr-model-set";
/// The file-format version this build reads and writes.
pub const FORMAT_VERSION: u32 = 1;

/// A calibrated depth model: a GP on named features, with the scene and pose
/// it was calibrated for and its cross-validated error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "DepthModelFile", into = "DepthModelFile")]
pub struct DepthModel {
    scene: Option<String>,
    pose: Option<String>,
    frame_size_px: Option<[u32; 2]>,
    frame_bit_depth: Option<u8>,
    target: String,
    features: Vec<String>,
    cross_validation: Option<CvSummary>,
    gp: GpModel,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct DepthModelFile {
    format: String,
    version: u32,
    scene: Option<String>,
    pose: Option<String>,
    #[serde(default)]
    frame_size_px: Option<[u32; 2]>,
    /// Significant bits of the calibration frames (absent in files from before it was
    /// recorded, and then not checked).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    frame_bit_depth: Option<u8>,
    target: String,
    features: Vec<String>,
    cross_validation: Option<CvSummary>,
    gp: GpModelFile,
}

impl From<DepthModel> for DepthModelFile {
    fn from(m: DepthModel) -> Self {
        Self {
            format: MODEL_FORMAT.into(),
            version: FORMAT_VERSION,
            scene: m.scene,
            pose: m.pose,
            frame_size_px: m.frame_size_px,
            frame_bit_depth: m.frame_bit_depth,
            target: m.target,
            features: m.features,
            cross_validation: m.cross_validation,
            gp: m.gp.into(),
        }
    }
}

impl TryFrom<DepthModelFile> for DepthModel {
    type Error = GprError;

    fn try_from(f: DepthModelFile) -> Result<Self, GprError> {
        check_format(&f.format, f.version, MODEL_FORMAT)?;
        let mut m = DepthModel::new(f.features, GpModel::try_from(f.gp)?)?;
        m.scene = f.scene;
        m.pose = f.pose;
        m.frame_size_px = f.frame_size_px;
        m.frame_bit_depth = f.frame_bit_depth;
        m.target = f.target;
        m.cross_validation = f.cross_validation;
        Ok(m)
    }
}

fn check_format(format: &str, version: u32, want: &str) -> Result<(), GprError> {
    if format != want {
        return Err(GprError::InvalidModel(format!(
            "format is {format:?}, expected {want:?}"
        )));
    }
    if version != FORMAT_VERSION {
        return Err(GprError::InvalidModel(format!(
            "format version {version}, this build reads version {FORMAT_VERSION}"
        )));
    }
    Ok(())
}

impl DepthModel {
    /// Names a fitted GP's inputs (one distinct name per feature). The target
    /// is `z_um` until [`with_target`](Self::with_target) says otherwise.
    pub fn new(features: Vec<String>, gp: GpModel) -> Result<Self, GprError> {
        if features.len() != gp.dim() {
            return Err(GprError::LengthMismatch {
                what: "feature names for the model's inputs",
                expected: gp.dim(),
                found: features.len(),
            });
        }
        for (i, f) in features.iter().enumerate() {
            if features[..i].contains(f) {
                return Err(GprError::InvalidModel(format!(
                    "feature {f:?} appears twice"
                )));
            }
        }
        Ok(Self {
            scene: None,
            pose: None,
            frame_size_px: None,
            frame_bit_depth: None,
            target: "z_um".into(),
            features,
            cross_validation: None,
            gp,
        })
    }

    /// Chooses features from `rows` (columns named `names`) by `choice` and
    /// fits a GP to `z` on them.
    pub fn fit<R: AsRef<[f64]>>(
        names: &[String],
        rows: &[R],
        z: &[f64],
        choice: &FeatureChoice,
        opts: &FitOptions,
    ) -> Result<Self, GprError> {
        let idx = choice.choose(names, rows)?;
        let chosen: Vec<String> = idx.iter().map(|&i| names[i].clone()).collect();
        let x = select_columns(rows, &idx);
        let gp = GpModel::fit_named(&x, z, Some(&chosen), opts)?;
        Self::new(chosen, gp)
    }

    /// Records the scene the model was calibrated on.
    pub fn with_scene(mut self, scene: impl Into<String>) -> Self {
        self.scene = Some(scene.into());
        self
    }

    /// Records the pose the model was calibrated for.
    pub fn with_pose(mut self, pose: impl Into<String>) -> Self {
        self.pose = Some(pose.into());
        self
    }

    /// Records the size (width, height, pixels) of the frames or ROI crops
    /// whose focus measures the model was calibrated on.
    pub fn with_frame_size(mut self, width_px: u32, height_px: u32) -> Self {
        self.frame_size_px = Some([width_px, height_px]);
        self
    }

    /// Records the significant bits of the frames the model was calibrated on: focus
    /// measures scale with the pixel values, so 16-bit frames are far outside what an
    /// 8-bit calibration saw.
    pub fn with_frame_bit_depth(mut self, bits: u8) -> Self {
        self.frame_bit_depth = Some(bits);
        self
    }

    /// Significant bits of the calibration frames, if recorded.
    pub fn frame_bit_depth(&self) -> Option<u8> {
        self.frame_bit_depth
    }

    /// Names the target and its unit (default `z_um`).
    pub fn with_target(mut self, target: impl Into<String>) -> Self {
        self.target = target.into();
        self
    }

    /// Records a cross-validation of this model's fit.
    pub fn with_cross_validation(mut self, cv: CvSummary) -> Self {
        self.cross_validation = Some(cv);
        self
    }

    /// The scene calibrated on, if recorded.
    pub fn scene(&self) -> Option<&str> {
        self.scene.as_deref()
    }

    /// The pose calibrated for, if recorded.
    pub fn pose(&self) -> Option<&str> {
        self.pose.as_deref()
    }

    /// Frame (or crop) size calibrated on, if recorded: `[width, height]`.
    pub fn frame_size_px(&self) -> Option<[u32; 2]> {
        self.frame_size_px
    }

    /// Checks that frames of `width_px x height_px` suit the model: focus
    /// measures depend on the crop size, so a model calibrated on one size
    /// does not apply to another. Passes when no size was recorded.
    pub fn check_frame_size(&self, width_px: u32, height_px: u32) -> Result<(), GprError> {
        Ok(crate::fit::check_frame_size(
            self.frame_size_px,
            [width_px, height_px],
        )?)
    }

    /// What the model was made for, named `name` in messages ([`crate::fit`]).
    pub fn spec(&self, name: impl Into<String>) -> crate::fit::ModelSpec {
        crate::fit::ModelSpec {
            name: name.into(),
            kind: crate::fit::ModelKind::GprDepth,
            scene: self.scene.clone(),
            frame_px: self.frame_size_px,
        }
    }

    /// Name and unit of the target.
    pub fn target(&self) -> &str {
        &self.target
    }

    /// The input features, in the model's order.
    pub fn features(&self) -> &[String] {
        &self.features
    }

    /// The cross-validation, if recorded.
    pub fn cross_validation(&self) -> Option<&CvSummary> {
        self.cross_validation.as_ref()
    }

    /// The GP.
    pub fn gp(&self) -> &GpModel {
        &self.gp
    }

    /// Prepares fast predictive variances ([`GpModel::prepare_fast_variance`]): worth it
    /// before a few thousand predictions.
    pub fn prepare_fast_variance(&mut self) -> Result<(), GprError> {
        self.gp.prepare_fast_variance()
    }

    /// Checks that `names` are exactly the model's features, in order.
    pub fn check_features<S: AsRef<str>>(&self, names: &[S]) -> Result<(), GprError> {
        let same = names.len() == self.features.len()
            && names
                .iter()
                .zip(&self.features)
                .all(|(a, b)| a.as_ref() == b);
        if same {
            Ok(())
        } else {
            Err(self.mismatch(names))
        }
    }

    /// Where each of the model's features sits among `available`; a missing
    /// one is a [`GprError::FeatureMismatch`].
    pub fn feature_indices<S: AsRef<str>>(&self, available: &[S]) -> Result<Vec<usize>, GprError> {
        self.features
            .iter()
            .map(|f| {
                available
                    .iter()
                    .position(|a| a.as_ref() == f)
                    .ok_or_else(|| self.mismatch(available))
            })
            .collect()
    }

    fn mismatch<S: AsRef<str>>(&self, names: &[S]) -> GprError {
        GprError::FeatureMismatch {
            expected: self.features.clone(),
            found: names.iter().map(|s| s.as_ref().to_string()).collect(),
        }
    }

    /// The calibration of [`Prediction::sigma_measurement`] (`None` for a file written
    /// before it existed: its predictions then carry none).
    pub fn measurement_noise(&self) -> Option<&MeasurementNoise> {
        self.gp.measurement_noise()
    }

    /// Prediction for features in the model's order, with
    /// [`Prediction::sigma_measurement`] where the model has its calibration.
    pub fn predict(&self, x: &[f64]) -> Result<Prediction, GprError> {
        self.gp.predict(x)
    }

    /// Predictive mean for features in the model's order.
    pub fn predict_mean(&self, x: &[f64]) -> Result<f64, GprError> {
        self.gp.predict_mean(x)
    }

    /// Prediction from a full measurement vector, taking the model's features
    /// at `idx` (from [`feature_indices`](Self::feature_indices)); as
    /// [`predict`](Self::predict), with the measurement sigma.
    pub fn predict_indexed(&self, idx: &[usize], all: &[f64]) -> Result<Prediction, GprError> {
        self.gp.predict(&self.pick(idx, all)?)
    }

    /// The model's inputs, in its order, from a full measurement vector: the features at
    /// `idx` (from [`feature_indices`](Self::feature_indices)).
    pub fn pick(&self, idx: &[usize], all: &[f64]) -> Result<Vec<f64>, GprError> {
        if idx.len() != self.features.len() {
            return Err(GprError::LengthMismatch {
                what: "feature indices for the model's inputs",
                expected: self.features.len(),
                found: idx.len(),
            });
        }
        idx.iter()
            .map(|&i| {
                all.get(i).copied().ok_or(GprError::LengthMismatch {
                    what: "measurements for the feature indices",
                    expected: i + 1,
                    found: all.len(),
                })
            })
            .collect()
    }

    /// The change of depth between two full measurement vectors (this frame's and an
    /// earlier one's), from the joint posterior ([`GpModel::predict_difference`]).
    pub fn predict_difference_indexed(
        &self,
        idx: &[usize],
        now: &[f64],
        before: &[f64],
    ) -> Result<Prediction, GprError> {
        self.gp
            .predict_difference(&self.pick(idx, now)?, &self.pick(idx, before)?)
    }

    /// The model file as JSON.
    pub fn to_json(&self) -> Result<String, GprError> {
        Ok(serde_json::to_string_pretty(self)?)
    }

    /// A model from its JSON file; checks format, version and consistency.
    pub fn from_json(s: &str) -> Result<Self, GprError> {
        // Through the file form, so consistency errors keep their type.
        let file: DepthModelFile = serde_json::from_str(s)?;
        DepthModel::try_from(file)
    }
}

/// Depth models keyed by pose: the GP is pose-dependent, so each out-of-plane
/// pose gets its own few-shot calibration, and the pose a classifier reports
/// chooses the model.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "ModelSetFile", into = "ModelSetFile")]
pub struct ModelSet {
    models: BTreeMap<String, DepthModel>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct ModelSetFile {
    format: String,
    version: u32,
    models: BTreeMap<String, DepthModelFile>,
}

impl From<ModelSet> for ModelSetFile {
    fn from(s: ModelSet) -> Self {
        Self {
            format: MODEL_SET_FORMAT.into(),
            version: FORMAT_VERSION,
            models: s.models.into_iter().map(|(k, m)| (k, m.into())).collect(),
        }
    }
}

impl TryFrom<ModelSetFile> for ModelSet {
    type Error = GprError;

    fn try_from(f: ModelSetFile) -> Result<Self, GprError> {
        check_format(&f.format, f.version, MODEL_SET_FORMAT)?;
        let mut set = ModelSet::new();
        for (pose, model) in f.models {
            set.insert(pose, DepthModel::try_from(model)?)?;
        }
        Ok(set)
    }
}

impl ModelSet {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds (or replaces) the model for `pose`. A model that records another
    /// pose is an error; one that records none is labelled with `pose`.
    pub fn insert(&mut self, pose: impl Into<String>, model: DepthModel) -> Result<(), GprError> {
        let pose = pose.into();
        if let Some(p) = model.pose() {
            if p != pose {
                return Err(GprError::InvalidModel(format!(
                    "model calibrated for pose {p:?} filed under pose {pose:?}"
                )));
            }
        }
        let model = model.with_pose(pose.clone());
        self.models.insert(pose, model);
        Ok(())
    }

    /// The model for `pose`.
    pub fn get(&self, pose: &str) -> Result<&DepthModel, GprError> {
        self.models.get(pose).ok_or_else(|| GprError::UnknownPose {
            pose: pose.to_string(),
            available: self.models.keys().cloned().collect(),
        })
    }

    /// Poses with a model, in sorted order.
    pub fn poses(&self) -> impl Iterator<Item = &str> {
        self.models.keys().map(String::as_str)
    }

    /// Number of models.
    pub fn len(&self) -> usize {
        self.models.len()
    }

    /// True when the set holds no model.
    pub fn is_empty(&self) -> bool {
        self.models.is_empty()
    }

    /// Prediction with the model of `pose`.
    pub fn predict(&self, pose: &str, x: &[f64]) -> Result<Prediction, GprError> {
        self.get(pose)?.predict(x)
    }

    /// The set as JSON.
    pub fn to_json(&self) -> Result<String, GprError> {
        Ok(serde_json::to_string_pretty(self)?)
    }

    /// A set from its JSON file.
    pub fn from_json(s: &str) -> Result<Self, GprError> {
        let file: ModelSetFile = serde_json::from_str(s)?;
        ModelSet::try_from(file)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth::cv::cross_validate;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    /// Three synthetic focus measures over z in [-3, 3] um; the middle one is
    /// nearly flat, so the paper's rule leaves it out.
    fn sweep(offset_um: f64) -> (Vec<String>, Vec<Vec<f64>>, Vec<f64>) {
        let z: Vec<f64> = (0..40).map(|i| -3.0 + 6.0 * i as f64 / 39.0).collect();
        let rows = z
            .iter()
            .map(|&z| {
                let u = z - offset_um;
                vec![
                    (-u * u / 4.0).exp(),
                    1.0 + 0.01 * (u / 3.0).tanh() + if u > 2.9 { 0.5 } else { 0.0 },
                    0.5 + 0.4 * (u / 2.0).tanh(),
                ]
            })
            .collect();
        (
            names(&["laplacian_variance", "entropy", "tenengrad"]),
            rows,
            z,
        )
    }

    fn opts() -> FitOptions {
        FitOptions {
            threads: Some(1),
            ..FitOptions::default()
        }
    }

    #[test]
    fn fit_names_and_round_trips() {
        let (n, rows, z) = sweep(0.0);
        let m = DepthModel::fit(&n, &rows, &z, &FeatureChoice::All, &opts()).unwrap();
        let cv = cross_validate(&select_columns(&rows, &[0, 1, 2]), &z, 4, 1, &opts()).unwrap();
        let m = m
            .with_scene("platform-a")
            .with_frame_size(256, 256)
            .with_cross_validation(CvSummary::from(&cv));
        // A file from before the bit depth was recorded reads back without one.
        let old = DepthModel::from_json(&m.to_json().unwrap()).unwrap();
        assert_eq!(old.frame_bit_depth(), None);
        assert!(!m.to_json().unwrap().contains("frame_bit_depth"));
        let m = m.with_frame_bit_depth(12);
        let json = m.to_json().unwrap();
        let back = DepthModel::from_json(&json).unwrap();
        assert_eq!(back, m);
        assert_eq!(back.frame_bit_depth(), Some(12));
        assert_eq!(back.scene(), Some("platform-a"));
        assert_eq!(back.frame_size_px(), Some([256, 256]));
        assert!(back.check_frame_size(256, 256).is_ok());
        assert!(matches!(
            back.check_frame_size(128, 256),
            Err(GprError::Misfit(crate::fit::Misfit::FrameSize { .. }))
        ));
        assert_eq!(back.features(), &n[..]);
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            [
                "format",
                "version",
                "scene",
                "pose",
                "frame_size_px",
                "frame_bit_depth",
                "target",
                "features",
                "cross_validation",
                "gp"
            ]
        );
        assert_eq!(v["format"], MODEL_FORMAT);
        for x in &rows[..5] {
            assert_eq!(back.predict(x).unwrap(), m.predict(x).unwrap());
        }
    }

    #[test]
    fn paper_rule_and_feature_checks() {
        let (n, rows, z) = sweep(0.0);
        let m = DepthModel::fit(&n, &rows, &z, &FeatureChoice::default(), &opts()).unwrap();
        assert_eq!(
            m.features(),
            &names(&["laplacian_variance", "tenengrad"])[..]
        );
        assert!(m
            .check_features(&["laplacian_variance", "tenengrad"])
            .is_ok());
        assert!(matches!(
            m.check_features(&["tenengrad", "laplacian_variance"]),
            Err(GprError::FeatureMismatch { .. })
        ));
        let idx = m.feature_indices(&n).unwrap();
        assert_eq!(idx, vec![0, 2]);
        let p = m.predict_indexed(&idx, &rows[7]).unwrap();
        assert_eq!(p, m.predict(&[rows[7][0], rows[7][2]]).unwrap());
        assert!((p.mean - z[7]).abs() < 0.05, "{p:?} vs {}", z[7]);
        assert!(matches!(
            m.feature_indices(&["entropy", "tenengrad"]),
            Err(GprError::FeatureMismatch { .. })
        ));
        assert!(m.predict_indexed(&[0, 9], &rows[7]).is_err());
        assert!(m.predict(&rows[7]).is_err());
    }

    #[test]
    fn predictions_carry_the_measurement_sigma_and_old_files_do_without() {
        let (n, rows, z) = sweep(0.0);
        let m = DepthModel::fit(&n, &rows, &z, &FeatureChoice::default(), &opts()).unwrap();
        let noise = m.measurement_noise().expect("a fit calibrates").clone();
        assert_eq!(noise.feature_sd.len(), 2);
        let idx = m.feature_indices(&n).unwrap();
        let p = m.predict_indexed(&idx, &rows[7]).unwrap();
        let gp = m.gp().predict(&[rows[7][0], rows[7][2]]).unwrap();
        assert_eq!(p, gp);
        let g = m.gp().mean_gradient(&[rows[7][0], rows[7][2]]).unwrap();
        assert_eq!(p.sigma_measurement, Some(noise.sigma(&g)));
        // The section survives the model file, inside "gp" after "fit".
        let json = m.to_json().unwrap();
        let back = DepthModel::from_json(&json).unwrap();
        assert_eq!(back.measurement_noise(), Some(&noise));
        let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
        let keys: Vec<&str> = v["gp"]
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        assert_eq!(keys[3..5], ["fit", "measurement_noise"]);
        // A file from before it: loads, and predicts as before, without the new sigma.
        v["gp"]
            .as_object_mut()
            .unwrap()
            .remove("measurement_noise")
            .unwrap();
        let old = DepthModel::from_json(&v.to_string()).unwrap();
        assert_eq!(old.measurement_noise(), None);
        let q = old.predict_indexed(&idx, &rows[7]).unwrap();
        assert_eq!(
            q,
            Prediction {
                sigma_measurement: None,
                ..p
            }
        );
        assert_eq!(q.filter_sigma(), q.sigma);
    }

    #[test]
    fn bad_files_are_typed_errors() {
        let (n, rows, z) = sweep(0.0);
        let m = DepthModel::fit(&n, &rows, &z, &FeatureChoice::All, &opts()).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&m.to_json().unwrap()).unwrap();
        v["version"] = serde_json::json!(99);
        assert!(matches!(
            DepthModel::from_json(&v.to_string()),
            Err(GprError::InvalidModel(_))
        ));
        // Through serde directly the same error arrives as a message.
        assert!(serde_json::from_value::<DepthModel>(v).is_err());
        let mut v: serde_json::Value = serde_json::from_str(&m.to_json().unwrap()).unwrap();
        v["features"] = serde_json::json!(["a", "b"]);
        assert!(matches!(
            DepthModel::from_json(&v.to_string()),
            Err(GprError::LengthMismatch { .. })
        ));
        assert!(matches!(
            DepthModel::from_json("[]"),
            Err(GprError::Json(_))
        ));
        assert!(DepthModel::new(names(&["a", "a", "b"]), m.gp().clone()).is_err());
    }

    #[test]
    fn model_set_chooses_by_pose() {
        let mut set = ModelSet::new();
        for (pose, off) in [("flat", 0.0), ("tilt-30", 0.7)] {
            let (n, rows, z) = sweep(off);
            let m = DepthModel::fit(&n, &rows, &z, &FeatureChoice::All, &opts()).unwrap();
            set.insert(pose, m).unwrap();
        }
        assert_eq!(set.poses().collect::<Vec<_>>(), ["flat", "tilt-30"]);
        assert_eq!(set.get("tilt-30").unwrap().pose(), Some("tilt-30"));
        // The same measurements mean different depths in different poses.
        let (_, rows, _) = sweep(0.0);
        let a = set.predict("flat", &rows[20]).unwrap().mean;
        let b = set.predict("tilt-30", &rows[20]).unwrap().mean;
        assert!((b - a - 0.7).abs() < 0.1, "{a} {b}");
        assert!(matches!(
            set.get("upside-down"),
            Err(GprError::UnknownPose { .. })
        ));
        let back = ModelSet::from_json(&set.to_json().unwrap()).unwrap();
        assert_eq!(back, set);
        let flat = set.get("flat").unwrap().clone();
        assert!(set.insert("other", flat).is_err());
    }
}
