//! Whether a depth estimate lies within its model's calibration (issue 16).
//!
//! A GP far from its training inputs returns its prior: a mean near the training
//! targets' mean (about 0 um, "in focus") with a sigma only a few times the in-range one.
//! A loop that trusted that mean would claim focus it does not have. A
//! [`CalibrationRange`] is built once from a model's training set and checks each query:
//!
//! 1. **Features inside the calibration's box**: every feature, min-max scaled by the
//!    model's own scaler, within `[-margin, 1 + margin]` (the training set spans `[0, 1]`).
//! 2. **Latent sigma against the in-range sigma**: eq. 9's `sigma_f` at the query at most
//!    `sigma_factor` times the largest `sigma_f` seen between neighbouring training
//!    points (the midpoints of consecutive targets), which is how uncertain the model is
//!    anywhere inside its calibration. Off the training curve but inside the box, `sigma_f`
//!    grows to the prior's `sqrt(c)`, far above that.
//! 3. **Mean inside the calibrated targets** (plus the same margin of their span).
//!
//! The first failed check is the reason. This module owns the check only; what a loop does
//! with an out-of-range estimate is the loop's business (see `crate::autofocus`).

use serde::Serialize;

use super::gp::{Bounded, GpModel, Prediction};
use super::GprError;

/// How strict the check is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeOptions {
    /// Allowed excursion beyond the training set's span, as a fraction of it (features
    /// and targets).
    pub margin: f64,
    /// Allowed `sigma_f` as a multiple of the largest in-range one.
    pub sigma_factor: f64,
}

impl Default for RangeOptions {
    /// 10 % beyond the span, 3 x the in-range latent sigma.
    fn default() -> Self {
        RangeOptions {
            margin: 0.1,
            sigma_factor: 3.0,
        }
    }
}

/// Why an estimate is outside the calibration.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum OutOfRange {
    /// A feature lies outside the calibration's span.
    Feature {
        /// Which feature (its position among the model's inputs).
        index: usize,
        /// Its value scaled so that the training set spans 0..1.
        scaled: f64,
    },
    /// The model is much less certain here than anywhere inside its calibration.
    Uncertain {
        /// Latent sigma here, in target units.
        sigma_f: f64,
        /// The largest allowed, in target units.
        bound: f64,
    },
    /// The mean lies beyond the calibrated targets.
    Target {
        /// The mean, in target units.
        mean: f64,
        /// The calibrated targets' span, widened by the margin.
        lo: f64,
        /// The calibrated targets' span, widened by the margin.
        hi: f64,
    },
}

impl std::fmt::Display for OutOfRange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            OutOfRange::Feature { index, scaled } => write!(
                f,
                "feature {index} at {scaled:.3} of the calibration's span (0..1)"
            ),
            OutOfRange::Uncertain { sigma_f, bound } => write!(
                f,
                "latent sigma {sigma_f:.4} above the in-range bound {bound:.4}"
            ),
            OutOfRange::Target { mean, lo, hi } => {
                write!(
                    f,
                    "estimate {mean:.3} outside the calibrated {lo:.3}..{hi:.3}"
                )
            }
        }
    }
}

/// A prediction with its validity.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CheckedPrediction {
    /// Mean and sigmas (eq. 9).
    pub prediction: Prediction,
    /// `None` when inside the calibration; else why not.
    pub out_of_range: Option<OutOfRange>,
}

impl CheckedPrediction {
    /// Whether the estimate may be trusted.
    pub fn in_range(&self) -> bool {
        self.out_of_range.is_none()
    }
}

/// The calibration's extent, for checking queries (see the module doc).
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationRange {
    options: RangeOptions,
    /// The largest latent sigma between neighbouring training points, target units.
    in_range_sigma_f: f64,
    target_lo: f64,
    target_hi: f64,
}

impl CalibrationRange {
    /// Measures `gp`'s calibration: one prediction per pair of neighbouring training
    /// targets (`O(n^3)` in all; about 0.1 s for 300 samples).
    pub fn new(gp: &GpModel, options: RangeOptions) -> Result<CalibrationRange, GprError> {
        if !(options.margin.is_finite() && options.margin >= 0.0) {
            return Err(GprError::InvalidOption(format!(
                "range margin {} must be finite and at least 0",
                options.margin
            )));
        }
        if !(options.sigma_factor.is_finite() && options.sigma_factor >= 1.0) {
            return Err(GprError::InvalidOption(format!(
                "range sigma factor {} must be finite and at least 1",
                options.sigma_factor
            )));
        }
        let (x, y) = gp.training_set();
        let mut order: Vec<usize> = (0..y.len()).collect();
        order.sort_by(|&a, &b| y[a].total_cmp(&y[b]));
        let mut in_range_sigma_f: f64 = 0.0;
        let mut mid = vec![0.0; gp.dim()];
        for w in order.windows(2) {
            for (m, (a, b)) in mid.iter_mut().zip(x[w[0]].iter().zip(&x[w[1]])) {
                *m = 0.5 * (a + b);
            }
            in_range_sigma_f = in_range_sigma_f.max(gp.predict(&mid)?.sigma_f);
        }
        let (target_lo, target_hi) = y
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        Ok(CalibrationRange {
            options,
            in_range_sigma_f,
            target_lo,
            target_hi,
        })
    }

    /// The largest latent sigma inside the calibration, target units.
    pub fn in_range_sigma_f(&self) -> f64 {
        self.in_range_sigma_f
    }

    /// The calibrated targets' span, `(lo, hi)`, target units.
    pub fn target_span(&self) -> (f64, f64) {
        (self.target_lo, self.target_hi)
    }

    /// Checks the query `x` (model feature order) and its prediction `p` from `gp`.
    pub fn check(&self, gp: &GpModel, x: &[f64], p: Prediction) -> CheckedPrediction {
        let out_of_range = self
            .feature_outside(gp, x)
            .or_else(|| self.uncertain(p.sigma_f))
            .or_else(|| self.target_outside(p.mean));
        CheckedPrediction {
            prediction: p,
            out_of_range,
        }
    }

    /// Check 1: the first feature outside the calibration's box.
    fn feature_outside(&self, gp: &GpModel, x: &[f64]) -> Option<OutOfRange> {
        let m = self.options.margin;
        let scaled = gp.scaler().transform(x);
        scaled
            .iter()
            .enumerate()
            .find(|(_, &s)| !(s >= -m && s <= 1.0 + m))
            .map(|(index, &s)| OutOfRange::Feature { index, scaled: s })
    }

    /// The largest latent sigma check 2 allows, target units.
    fn sigma_f_bound(&self) -> f64 {
        self.options.sigma_factor * self.in_range_sigma_f
    }

    /// Check 2, on a latent sigma.
    fn uncertain(&self, sigma_f: f64) -> Option<OutOfRange> {
        let bound = self.sigma_f_bound();
        (sigma_f > bound).then_some(OutOfRange::Uncertain { sigma_f, bound })
    }

    /// Check 3, on a mean.
    fn target_outside(&self, mean: f64) -> Option<OutOfRange> {
        let pad = self.options.margin * (self.target_hi - self.target_lo);
        let (lo, hi) = (self.target_lo - pad, self.target_hi + pad);
        (!(mean >= lo && mean <= hi)).then_some(OutOfRange::Target { mean, lo, hi })
    }

    /// Predicts at `x` and checks it.
    pub fn predict(&self, gp: &GpModel, x: &[f64]) -> Result<CheckedPrediction, GprError> {
        let p = gp.predict(x)?;
        Ok(self.check(gp, x, p))
    }

    /// [`predict`](Self::predict) without eq. 9's variance where the check can do without
    /// it (issue 23: it is most of a prediction's cost, and a filter fed the measurement
    /// sigma has no other use for it): a query inside the box whose latent sigma
    /// [`GpModel::predict_bounded`] certifies within check 2's bound, and whose mean
    /// passes check 3, is in range, and only its mean and measurement sigma are computed.
    /// Every other query gets the whole [`predict`](Self::predict) and the same verdict,
    /// so the two never disagree on whether a query is in range.
    pub fn predict_lazily(&self, gp: &GpModel, x: &[f64]) -> Result<LazyCheck, GprError> {
        if self.feature_outside(gp, x).is_none() {
            if let Bounded::Within {
                mean,
                sigma_measurement,
            } = gp.predict_bounded(x, self.sigma_f_bound())?
            {
                if self.target_outside(mean).is_none() {
                    return Ok(LazyCheck::InRange {
                        mean,
                        sigma_measurement,
                    });
                }
            }
        }
        // Out of range (or not certified): the caller needs the whole prediction.
        Ok(LazyCheck::Checked(self.predict(gp, x)?))
    }
}

/// What [`CalibrationRange::predict_lazily`] found.
#[derive(Debug, Clone, PartialEq)]
pub enum LazyCheck {
    /// Inside the calibration, without the variance.
    InRange {
        /// Predictive mean, target units.
        mean: f64,
        /// As [`Prediction::sigma_measurement`].
        sigma_measurement: Option<f64>,
    },
    /// The whole prediction and its verdict.
    Checked(CheckedPrediction),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth::FitOptions;

    /// Two features of a depth in [-3, 3], as focus measures behave: both fall off with
    /// |z|, one is odd (an asymmetry that tells the sign).
    fn sweep() -> GpModel {
        let mut x = Vec::new();
        let mut y = Vec::new();
        for i in 0..=60 {
            let z = -3.0 + 0.1 * f64::from(i);
            x.push(vec![(-z * z / 4.0).exp(), z / (1.0 + z * z)]);
            y.push(z);
        }
        GpModel::fit(
            &x,
            &y,
            &FitOptions {
                starts: 2,
                threads: Some(1),
                ..FitOptions::default()
            },
        )
        .expect("fit")
    }

    #[test]
    fn in_range_queries_pass_and_far_ones_fail_with_their_reason() {
        let gp = sweep();
        let r = CalibrationRange::new(&gp, RangeOptions::default()).unwrap();
        assert!(r.in_range_sigma_f() > 0.0 && r.in_range_sigma_f() < 0.1);
        for z in [-2.95, -1.23, 0.0, 0.77, 2.9] {
            let x = [(-z * z / 4.0f64).exp(), z / (1.0 + z * z)];
            let c = r.predict(&gp, &x).unwrap();
            assert!(c.in_range(), "z {z}: {c:?}");
            assert!((c.prediction.mean - z).abs() < 0.05, "z {z}: {c:?}");
        }
        // Far beyond the sweep: the first feature falls below the calibration's span.
        let z: f64 = 8.0;
        let far = r
            .predict(&gp, &[(-z * z / 4.0).exp(), z / (1.0 + z * z)])
            .unwrap();
        assert!(
            matches!(far.out_of_range, Some(OutOfRange::Feature { index: 0, .. })),
            "{far:?}"
        );
        // Inside the box but off the training curve: the latent sigma gives it away.
        let off = r.predict(&gp, &[0.5, -0.5]).unwrap();
        assert!(
            matches!(off.out_of_range, Some(OutOfRange::Uncertain { .. })),
            "{off:?}"
        );
    }

    #[test]
    fn the_lazy_check_gives_every_query_the_same_verdict() {
        let gp = sweep();
        let r = CalibrationRange::new(&gp, RangeOptions::default()).unwrap();
        let feat = |z: f64| [(-z * z / 4.0f64).exp(), z / (1.0 + z * z)];
        let mut queries: Vec<[f64; 2]> = (0..=120)
            .map(|i| feat(-3.6 + 0.06 * f64::from(i)))
            .collect();
        // Off the curve inside the box, beyond the box, and a mean beyond the targets.
        queries.extend([
            [0.5, -0.5],
            [0.2, 0.45],
            [-2.0, 0.0],
            [0.02, -0.31],
            [0.02, 0.31],
        ]);
        let mut lazy = 0;
        for (i, x) in queries.iter().enumerate() {
            let whole = r.predict(&gp, x).unwrap();
            match r.predict_lazily(&gp, x).unwrap() {
                LazyCheck::InRange {
                    mean,
                    sigma_measurement,
                } => {
                    assert!(whole.in_range(), "query {i} {x:?}: {whole:?}");
                    assert_eq!(mean.to_bits(), whole.prediction.mean.to_bits());
                    assert_eq!(sigma_measurement, whole.prediction.sigma_measurement);
                    lazy += 1;
                }
                LazyCheck::Checked(c) => assert_eq!(c, whole, "query {i} {x:?}"),
            }
        }
        // Most queries inside the calibration need no variance.
        let inside = queries
            .iter()
            .filter(|x| r.predict(&gp, *x).unwrap().in_range())
            .count();
        assert!(
            lazy * 10 >= inside * 8,
            "{lazy} of {inside} in range without the variance"
        );
        assert!(inside < queries.len());
    }

    #[test]
    fn bad_options_are_refused() {
        let gp = sweep();
        for o in [
            RangeOptions {
                margin: -0.1,
                ..RangeOptions::default()
            },
            RangeOptions {
                sigma_factor: 0.5,
                ..RangeOptions::default()
            },
            RangeOptions {
                sigma_factor: f64::NAN,
                ..RangeOptions::default()
            },
        ] {
            assert!(CalibrationRange::new(&gp, o).is_err(), "{o:?}");
        }
    }
}
