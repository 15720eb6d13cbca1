//! Depth from focus measures by Gaussian process regression (paper 1, "Gaussian
//! Process Regression", eqs. 6-9).
//!
//! A calibration z-stack gives pairs (focus measures `M(p_t)`, depth `z_t`); the
//! regression model is `z_t = f(M(p_t)) + eps` with `eps ~ N(0, sigma_n^2)` and
//! `f ~ GP(0, K)` (eq. 6) after the inputs are min-max scaled and the targets
//! standardised. The covariance (eq. 7) is a constant times an RBF with one
//! length scale per feature (ARD), plus white noise for the `sigma_n^2 I` of
//! eq. (8). The hyperparameters maximise the log marginal likelihood; a
//! prediction is the conditional Gaussian of eq. (9): a mean and a standard
//! deviation.
//!
//! What lives where:
//! - [`scaling`]: min-max inputs to `[0, 1]`, standardised targets.
//! - [`kernel`]: the covariance function and its gradient with respect to the
//!   log-hyperparameters.
//! - [`gp`]: [`GpModel`]: fit (Cholesky, `alpha`, log marginal likelihood and
//!   its gradient) and prediction (mean and sigma), and the measurement sigma's
//!   calibration ([`MeasurementNoise`]: the feature noise propagated through the mean).
//! - [`optimise`]: bounded L-BFGS on the log-hyperparameters, multi-start.
//! - [`features`]: which focus measures become inputs (all, a named list, or
//!   paper 1's two-highest-variance rule).
//! - [`cv`]: k-fold cross-validated RMSE with deterministic folds.
//! - [`range`]: whether a query lies within the calibration ([`CalibrationRange`]).
//! - [`model`]: the JSON model file ([`DepthModel`]) and the pose-keyed
//!   [`ModelSet`].
//!
//! This module owns numbers only: it must not read frames, compute focus
//! measures or touch files or the controller; callers pass feature vectors in
//! and get depths out, and read or write model files through the JSON strings.

use thiserror::Error;

pub mod cv;
pub mod features;
pub mod gp;
pub mod kernel;
pub mod model;
pub mod optimise;
pub mod range;
pub mod scaling;
#[cfg(test)]
mod sklearn_check;
mod vector;

pub use cv::{cross_validate, kfold_indices, CvReport, CvSummary};
pub use features::{select_columns, FeatureChoice};
pub use gp::{Bounded, FitOptions, FitReport, GpModel, MeasurementNoise, Prediction};
pub use kernel::{HyperBounds, Hyperparameters};
pub use model::{DepthModel, ModelSet};
pub use range::{CalibrationRange, CheckedPrediction, LazyCheck, OutOfRange, RangeOptions};
pub use scaling::{MinMaxScaler, Standardiser};

/// Everything that can go wrong fitting, loading or applying a depth model.
///
/// Each variant names the offending input so a caller can tell the user what
/// to fix; none of them is raised by a panic.
#[derive(Debug, Error)]
pub enum GprError {
    /// No samples, or samples with no features.
    #[error("no training data: {what}")]
    Empty {
        /// What was empty (e.g. "no samples", "no features").
        what: &'static str,
    },
    /// Two things that must have the same length do not.
    #[error("{what}: expected {expected}, found {found}")]
    LengthMismatch {
        /// Which lengths disagree (e.g. "targets for the samples").
        what: &'static str,
        /// The length implied by the rest of the data.
        expected: usize,
        /// The length found.
        found: usize,
    },
    /// A NaN or an infinity in the data.
    #[error("{what} holds a non-finite value (NaN or infinity) at row {row}, column {col}")]
    NonFinite {
        /// Which data ("training inputs", "training targets", "query").
        what: &'static str,
        /// Row (sample) index.
        row: usize,
        /// Column (feature) index; 0 for targets.
        col: usize,
    },
    /// A feature with the same value in every training sample: min-max scaling
    /// has zero range, so the feature carries no information about depth.
    #[error("feature {feature} is constant over the training set (zero range after scaling); drop it or calibrate over a wider depth range")]
    ConstantFeature {
        /// The feature's name, or its column index when unnamed.
        feature: String,
    },
    /// Every training target is the same: nothing to regress.
    #[error(
        "the training targets are all equal; the calibration sweep must cover more than one depth"
    )]
    ConstantTarget,
    /// Too few samples for what was asked (a fit, or k folds).
    #[error("{what}: needs at least {needed} samples, has {found}")]
    TooFewSamples {
        /// What needs them.
        what: &'static str,
        /// Minimum number of samples.
        needed: usize,
        /// Samples given.
        found: usize,
    },
    /// A model applied to inputs with other features than it was fitted on.
    #[error("the model was fitted on features [{}] but the input has [{}]", expected.join(", "), found.join(", "))]
    FeatureMismatch {
        /// The model's features, in order.
        expected: Vec<String>,
        /// The features offered.
        found: Vec<String>,
    },
    /// A model applied to frames (or crops) of another size or scene than it was
    /// calibrated on ([`crate::fit`]).
    #[error(transparent)]
    Misfit(#[from] crate::fit::Misfit),
    /// A named feature that the data does not have.
    #[error("unknown feature {name:?}; available: [{}]", available.join(", "))]
    UnknownFeature {
        /// The name asked for.
        name: String,
        /// The names available.
        available: Vec<String>,
    },
    /// An option out of its range (bounds, counts, tolerances).
    #[error("invalid option: {0}")]
    InvalidOption(String),
    /// The covariance matrix was not positive definite at any start.
    #[error("the kernel matrix is not positive definite at any start; raise the lower bound of the noise level")]
    NotPositiveDefinite,
    /// A model file that is not valid JSON of the expected shape.
    #[error("model file: {0}")]
    Json(#[from] serde_json::Error),
    /// A model file that parses but is inconsistent.
    #[error("model file is inconsistent: {0}")]
    InvalidModel(String),
    /// A pose for which the model set has no model.
    #[error("no depth model for pose {pose:?}; the set has [{}]", available.join(", "))]
    UnknownPose {
        /// The pose asked for.
        pose: String,
        /// The poses the set has.
        available: Vec<String>,
    },
}

/// Checks that every row has `d` finite features and returns `(n, d)`.
pub(crate) fn check_rows<R: AsRef<[f64]>>(
    rows: &[R],
    what: &'static str,
) -> Result<(usize, usize), GprError> {
    let n = rows.len();
    if n == 0 {
        return Err(GprError::Empty { what: "no samples" });
    }
    let d = rows[0].as_ref().len();
    if d == 0 {
        return Err(GprError::Empty {
            what: "no features",
        });
    }
    for (row, r) in rows.iter().enumerate() {
        let r = r.as_ref();
        if r.len() != d {
            return Err(GprError::LengthMismatch {
                what: "features in a sample (row lengths differ)",
                expected: d,
                found: r.len(),
            });
        }
        if let Some(col) = r.iter().position(|v| !v.is_finite()) {
            return Err(GprError::NonFinite { what, row, col });
        }
    }
    Ok((n, d))
}

/// Checks that the targets are finite and as many as the samples.
pub(crate) fn check_targets(y: &[f64], n: usize) -> Result<(), GprError> {
    if y.len() != n {
        return Err(GprError::LengthMismatch {
            what: "targets for the samples",
            expected: n,
            found: y.len(),
        });
    }
    if let Some(row) = y.iter().position(|v| !v.is_finite()) {
        return Err(GprError::NonFinite {
            what: "training targets",
            row,
            col: 0,
        });
    }
    Ok(())
}
