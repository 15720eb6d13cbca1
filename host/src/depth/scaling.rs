//! Input and target scaling (paper 1, "Depth Estimation for Microplatform":
//! the focus measures are normalised to `[0, 1]` before calibration; eq. (9)
//! assumes a zero prior mean, so the depths are standardised).
//!
//! This module owns the affine maps and their inverses, fitted on a training
//! set and stored in the model file. It must not choose features or fit
//! anything else.

use serde::{Deserialize, Serialize};

use super::GprError;

/// Min-max scaling of each input feature to `[0, 1]` over the training set.
///
/// Queries outside the training range map outside `[0, 1]`; that is fine for
/// the kernel (the prediction falls back to the prior away from the data).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MinMaxScaler {
    /// Per-feature minimum over the training set.
    pub min: Vec<f64>,
    /// Per-feature maximum over the training set.
    pub max: Vec<f64>,
}

impl MinMaxScaler {
    /// Fits the scaler to `rows` (already checked: same length, finite).
    ///
    /// A feature with zero range is a [`GprError::ConstantFeature`], named by
    /// `names[k]` when given, else by its column index.
    pub fn fit<R: AsRef<[f64]>>(rows: &[R], names: Option<&[String]>) -> Result<Self, GprError> {
        let (_, d) = super::check_rows(rows, "training inputs")?;
        let mut min = vec![f64::INFINITY; d];
        let mut max = vec![f64::NEG_INFINITY; d];
        for r in rows {
            for (k, &v) in r.as_ref().iter().enumerate() {
                min[k] = min[k].min(v);
                max[k] = max[k].max(v);
            }
        }
        let scaler = Self { min, max };
        scaler.validate(names)?;
        Ok(scaler)
    }

    /// Checks the stored bounds: finite, same length, positive range.
    pub fn validate(&self, names: Option<&[String]>) -> Result<(), GprError> {
        if self.min.len() != self.max.len() {
            return Err(GprError::LengthMismatch {
                what: "scaling maxima for the minima",
                expected: self.min.len(),
                found: self.max.len(),
            });
        }
        for k in 0..self.min.len() {
            let range = self.max[k] - self.min[k];
            // A range that is not finite (overflow) cannot be inverted either.
            if !(range > 0.0 && range.is_finite()) {
                let feature = names
                    .and_then(|n| n.get(k).cloned())
                    .unwrap_or_else(|| format!("#{k}"));
                return Err(GprError::ConstantFeature { feature });
            }
        }
        Ok(())
    }

    /// Number of features.
    pub fn dim(&self) -> usize {
        self.min.len()
    }

    /// Scales one sample into `out` (same length as the scaler).
    pub fn transform_into(&self, row: &[f64], out: &mut [f64]) {
        for (k, (o, &v)) in out.iter_mut().zip(row).enumerate() {
            *o = (v - self.min[k]) / (self.max[k] - self.min[k]);
        }
    }

    /// Scales one sample.
    pub fn transform(&self, row: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; row.len()];
        self.transform_into(row, &mut out);
        out
    }
}

/// Standardisation of the targets: `(z - mean) / std` with the population
/// standard deviation, so the GP prior mean of eq. (9) can be zero.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Standardiser {
    /// Mean of the training targets.
    pub mean: f64,
    /// Population standard deviation of the training targets.
    pub std: f64,
}

impl Standardiser {
    /// Fits to `y` (already checked finite). All-equal targets are a
    /// [`GprError::ConstantTarget`].
    pub fn fit(y: &[f64]) -> Result<Self, GprError> {
        if y.is_empty() {
            return Err(GprError::Empty { what: "no samples" });
        }
        let n = y.len() as f64;
        let mean = y.iter().sum::<f64>() / n;
        let var = y.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        let s = Self {
            mean,
            std: var.sqrt(),
        };
        s.validate()?;
        Ok(s)
    }

    /// Checks the stored values: finite mean, positive finite deviation.
    pub fn validate(&self) -> Result<(), GprError> {
        if !self.mean.is_finite() {
            return Err(GprError::InvalidModel("target mean is not finite".into()));
        }
        // Relative to the mean: targets equal up to rounding are constant too.
        if !(self.std > 1e-12 * self.mean.abs().max(f64::MIN_POSITIVE) && self.std.is_finite()) {
            return Err(GprError::ConstantTarget);
        }
        Ok(())
    }

    /// Target units to standardised units.
    pub fn forward(&self, z: f64) -> f64 {
        (z - self.mean) / self.std
    }

    /// Standardised units back to target units.
    pub fn inverse(&self, u: f64) -> f64 {
        self.mean + self.std * u
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_max_maps_training_range_to_unit_interval() {
        let x = vec![vec![1.0, -2.0], vec![3.0, 2.0], vec![2.0, 0.0]];
        let s = MinMaxScaler::fit(&x, None).unwrap();
        assert_eq!(s.transform(&[1.0, -2.0]), vec![0.0, 0.0]);
        assert_eq!(s.transform(&[3.0, 2.0]), vec![1.0, 1.0]);
        assert_eq!(s.transform(&[2.0, 0.0]), vec![0.5, 0.5]);
        assert_eq!(s.transform(&[5.0, 4.0]), vec![2.0, 1.5]);
    }

    #[test]
    fn constant_feature_is_named() {
        let x = vec![vec![1.0, 5.0], vec![2.0, 5.0]];
        let names = vec!["entropy".to_string(), "tenengrad".to_string()];
        match MinMaxScaler::fit(&x, Some(&names)) {
            Err(GprError::ConstantFeature { feature }) => assert_eq!(feature, "tenengrad"),
            other => panic!("expected ConstantFeature, got {other:?}"),
        }
        match MinMaxScaler::fit(&x, None) {
            Err(GprError::ConstantFeature { feature }) => assert_eq!(feature, "#1"),
            other => panic!("expected ConstantFeature, got {other:?}"),
        }
    }

    #[test]
    fn standardiser_round_trips_and_rejects_constant_targets() {
        let s = Standardiser::fit(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert!((s.mean - 2.5).abs() < 1e-15);
        assert!((s.std - 1.25f64.sqrt()).abs() < 1e-15);
        assert!((s.inverse(s.forward(3.7)) - 3.7).abs() < 1e-14);
        assert!(matches!(
            Standardiser::fit(&[48.0, 48.0, 48.0]),
            Err(GprError::ConstantTarget)
        ));
    }
}
