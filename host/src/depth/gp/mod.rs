//! The Gaussian process regressor: fit and predict (paper 1, eqs. 8-9).
//!
//! Fit. With `K = K_f + sigma_n^2 I` the training covariance of eq. (8) and
//! `y` the standardised depths, one evaluation at hyperparameters `theta`
//! factors `K = L L^T` (Cholesky), solves `alpha = K^-1 y`, and gives the log
//! marginal likelihood
//!
//! `log p(y | X, theta) = -1/2 y^T alpha - sum_i ln L_ii - n/2 ln(2 pi)`
//!
//! and its gradient `d/d theta_p = 1/2 tr((alpha alpha^T - K^-1) dK/d theta_p)`
//! (Rasmussen and Williams 2006, eqs. 2.30 and 5.9: paper 1's ref. 33). The
//! hyperparameters maximise it by bounded L-BFGS ([`super::optimise`]) from
//! several deterministic starts.
//!
//! Predict. Eq. (9): for a query `x*` with cross-covariances `k* = K(X, x*)`,
//! the mean is `k*^T alpha` and the variance `k(x*, x*) - v^T v` with
//! `v = L^-1 k*`. The model keeps `alpha`, `L` packed by rows and the training
//! inputs divided by their length scales, by feature, so a mean costs `n`
//! kernel evaluations and a sigma one triangular solve. A caller that needs only to
//! know the latent sigma is below a limit (the calibration-range check, when the filter
//! is sent the measurement sigma) gets that from an upper bound over the query's 48
//! neighbours in depth ([`GpModel::predict_bounded`], the `local` module): a tenth of the cost.
//!
//! Measurement sigma. A model fitted here also carries a calibration of how the noise of
//! the query's own features moves the mean ([`MeasurementNoise`], [`measurement`]): the
//! gradient of the mean with respect to the raw features,
//!
//! `d mu / d x_j = s_y sum_i alpha_i k*_i (z_ij - q_j) / (l_j (max_j - min_j))`
//!
//! (`q`, `z_i` the query and training inputs min-max scaled and divided by the length
//! scales, `s_y` the targets' standard deviation), costs one more pass over `k*`, and
//! gives [`Prediction::sigma_measurement`]. The mean alone ([`GpModel::predict_mean`])
//! does not compute it.
//!
//! This module owns the numerics of one GP; feature names, scenes and poses
//! belong to [`super::model`].

use serde::{Deserialize, Serialize};

use super::kernel::{self, Columns, Hyperparameters};
use super::scaling::{MinMaxScaler, Standardiser};
use super::vector::{dot, dot_simd, project_rows, simd_fn, LowerRows};
use super::GprError;

mod file;
mod fit;
mod local;
pub mod measurement;

pub(crate) use file::GpModelFile;
use fit::Workspace;
pub use fit::{workspace_bytes, FitOptions, FitReport, MAX_TRAINING_SAMPLES, NOISE_FLOOR_LIMIT};
use local::LocalVariance;
pub use measurement::MeasurementNoise;

/// One prediction (eq. 9), in target units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// Predictive mean.
    pub mean: f64,
    /// Standard deviation of a new measurement at the query: the posterior
    /// variance of `f` plus the noise `sigma_n^2` (scikit-learn's `std` for
    /// this kernel). Use this one to weigh a depth estimate.
    pub sigma: f64,
    /// Standard deviation of the latent `f` alone (eq. 9's covariance).
    pub sigma_f: f64,
    /// The standard deviation to weigh a depth estimate with in a filter: the model's
    /// calibrated floor and the input-noise term, the noise of the query's features
    /// propagated through the mean ([`MeasurementNoise`]). Unlike `sigma` it follows the
    /// real error, small where the mean is flat in feature space and large where it is
    /// steep. `None` for a model without the calibration (files from before it, or fewer
    /// than three training samples), and for a [`GpModel::predict_difference`]: callers
    /// then fall back to `sigma` ([`Prediction::filter_sigma`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_measurement: Option<f64>,
}

impl Prediction {
    /// [`sigma_measurement`](Self::sigma_measurement) where the model has it, else
    /// [`sigma`](Self::sigma).
    pub fn filter_sigma(&self) -> f64 {
        self.sigma_measurement.unwrap_or(self.sigma)
    }
}

/// What [`GpModel::predict_bounded`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Bounded {
    /// The latent sigma is certainly within the limit; its value was not computed.
    Within {
        /// Predictive mean, target units (bit for bit [`Prediction::mean`]).
        mean: f64,
        /// As [`Prediction::sigma_measurement`].
        sigma_measurement: Option<f64>,
    },
    /// It could not be certified: the whole prediction.
    Exact(Prediction),
}

/// Queries per block of [`GpModel::predict_batch`].
const BATCH: usize = 8;

simd_fn! {
    /// With `k` the cross-covariances of a query (padded to
    /// [`LowerRows::padded_len`] with zeros): the mean's `k . alpha`, and
    /// `|L^-1 k|^2` for its variance (`k` is overwritten with `L^-1 k`).
    fn solve_for_sigma<'a>(alpha: &'a [f64], l: &'a LowerRows, k: &'a mut [f64]) -> (f64, f64) {
        let mean = dot(alpha, k);
        l.forward(k);
        (mean, dot(k, k))
    }
}

simd_fn! {
    /// [`LowerRows::forward_panel`] for [`BATCH`] right-hand sides.
    fn forward_panel<'a>(l: &'a LowerRows, panel: &'a mut [f64]) -> () {
        l.forward_panel::<BATCH>(panel)
    }
}

/// A fitted Gaussian process: scaling, hyperparameters, training set and the
/// caches that make prediction cheap.
///
/// Build one with [`GpModel::fit`], or load one with [`GpModel::from_json`];
/// the JSON holds the training set and hyperparameters and the caches are
/// rebuilt from them, so a round trip predicts bit for bit the same.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "GpModelFile", into = "GpModelFile")]
pub struct GpModel {
    scaler: MinMaxScaler,
    target: Standardiser,
    hyper: Hyperparameters,
    lml: f64,
    fit: FitReport,
    train_x: Vec<Vec<f64>>,
    train_y: Vec<f64>,
    /// Scaled training inputs divided by the length scales, by feature.
    z: Columns,
    /// `1 / l_k`, applied to scaled queries.
    inv_length: Vec<f64>,
    /// `K^-1 y` (standardised units).
    alpha: Vec<f64>,
    /// `c * alpha`, for the mean alone.
    alpha_c: Vec<f64>,
    /// Cholesky factor `L`, by rows for forward substitution.
    l_rows: LowerRows,
    /// The leading eigenvectors of `K`, for fast predictive variances (built on request
    /// by [`GpModel::prepare_fast_variance`]).
    basis: Option<VarianceBasis>,
    /// Windows of neighbouring training points, for a cheap upper bound on the latent
    /// variance ([`GpModel::predict_bounded`]).
    local: Option<LocalVariance>,
    /// The calibration of the measurement sigma (`None`: files from before it).
    measurement: Option<MeasurementNoise>,
}

/// The leading part of the eigendecomposition `K = U diag(lambda) U^T` of the training
/// covariance (noise included), for the predictive variance `k*^T K^-1 k* =
/// sum_i (u_i . k*)^2 / lambda_i` (eq. 9).
///
/// Only the eigenvectors whose RBF part `lambda_i - sigma_n^2` exceeds
/// [`VarianceBasis::KEEP`] `* sigma_n^2` are kept (about 150 of 1000 for a typical focus
/// sweep: the RBF spectrum decays fast). What the others would add is at most
/// `(|k*|^2 - sum_kept (u_i . k*)^2) / sigma_n^2`, since every `lambda_i >= sigma_n^2`;
/// each prediction computes that bound and uses the exact forward substitution instead
/// whenever it exceeds [`VarianceBasis::TOLERANCE`] `* sigma_n^2`. So the variance is
/// within `1e-4 sigma_n^2` of the exact one, always.
#[derive(Debug, Clone, PartialEq)]
struct VarianceBasis {
    /// Kept eigenvectors, one row of `n` each.
    u: Vec<f64>,
    /// Their eigenvalues (noise included).
    lambda: Vec<f64>,
}

impl VarianceBasis {
    /// Keep eigenvectors whose RBF eigenvalue exceeds this times the noise level.
    const KEEP: f64 = 1e-6;
    /// Largest allowed bound on the neglected variance, times the noise level.
    const TOLERANCE: f64 = 1e-4;
}

impl GpModel {
    /// Builds the model and its prediction caches from a training set and
    /// hyperparameters: one Cholesky factorisation.
    fn assemble(
        train_x: Vec<Vec<f64>>,
        train_y: Vec<f64>,
        scaler: MinMaxScaler,
        target: Standardiser,
        hyper: Hyperparameters,
        fit: FitReport,
    ) -> Result<GpModel, GprError> {
        let d = scaler.dim();
        let xs = scaled_columns(&scaler, &train_x, d);
        let ys: Vec<f64> = train_y.iter().map(|&v| target.forward(v)).collect();
        let n = xs.n;
        let mut ws = Workspace::new(&xs, &ys);
        let lml = ws.lml(&hyper).ok_or(GprError::NotPositiveDefinite)?;
        let l_rows = LowerRows::from_col_major(&ws.l, n);
        let alpha = ws.alpha.clone();
        let alpha_c = alpha.iter().map(|a| a * hyper.constant).collect();
        let z = ws.z.clone();
        let inv_length = hyper.length_scales.iter().map(|l| 1.0 / l).collect();
        drop(ws);
        let local = LocalVariance::new(&z, &train_y, hyper.constant, hyper.noise_level);
        Ok(GpModel {
            scaler,
            target,
            hyper,
            lml,
            fit,
            train_x,
            train_y,
            z,
            inv_length,
            alpha,
            alpha_c,
            l_rows,
            basis: None,
            local,
            measurement: None,
        })
    }

    /// Prepares fast predictive variances: [`predict`](Self::predict) then costs about
    /// a sixth of the exact forward substitution at `n = 1000` (see [`VarianceBasis`]
    /// for the guarantee: within `1e-4 sigma_n^2` of the exact variance, falling back to
    /// the exact computation where that cannot be certified). One symmetric
    /// eigendecomposition of the `n x n` covariance (about 0.3 s at `n = 1000`). A
    /// spectrum that would need more than half its eigenvectors keeps the exact
    /// computation, which is then the cheaper ([`GpModel::fast_variance_rank`]).
    pub fn prepare_fast_variance(&mut self) -> Result<(), GprError> {
        let n = self.z.n;
        let c = self.hyper.constant;
        let d = self.z.d;
        let mut col = vec![0.0; n];
        let mut q = vec![0.0; d];
        let mut k = faer::Mat::<f64>::zeros(n, n);
        for j in 0..n {
            for (f, v) in q.iter_mut().enumerate() {
                *v = self.z.data[f * n + j];
            }
            kernel::rbf_cross(c, &self.z, &q, &mut col);
            for (i, &v) in col.iter().enumerate() {
                k[(i, j)] = v;
            }
        }
        let eig = k
            .self_adjoint_eigen(faer::Side::Lower)
            .map_err(|_| GprError::NotPositiveDefinite)?;
        let noise = self.hyper.noise_level;
        let s = eig.S().column_vector();
        let uu = eig.U();
        let mut u = Vec::new();
        let mut lambda = Vec::new();
        // Eigenvalues come in increasing order; keep the largest.
        for i in (0..n).rev() {
            let mu = s[i];
            if mu.is_nan() || mu <= VarianceBasis::KEEP * noise {
                break;
            }
            lambda.push(mu + noise);
            u.extend((0..n).map(|r| uu[(r, i)]));
        }
        // Each prediction projects k* on every kept eigenvector (`rank * n` products)
        // where the forward substitution costs `n^2 / 2`: past half the spectrum the
        // exact variance is the cheaper one (a low noise floor keeps almost all of it:
        // 589 of 601 for the platforms' 4-feature model, 62 us against 36 us exact).
        self.basis = (2 * lambda.len() <= n).then_some(VarianceBasis { u, lambda });
        Ok(())
    }

    /// How many eigenvectors the fast variance keeps (`None`: not prepared, or not worth
    /// it: it would keep more than half of them, and the exact variance is then cheaper).
    pub fn fast_variance_rank(&self) -> Option<usize> {
        self.basis.as_ref().map(|b| b.lambda.len())
    }

    /// Number of input features.
    pub fn dim(&self) -> usize {
        self.scaler.dim()
    }

    /// Number of training samples.
    pub fn len(&self) -> usize {
        self.train_y.len()
    }

    /// Always false: a model has at least two training samples.
    pub fn is_empty(&self) -> bool {
        self.train_y.is_empty()
    }

    /// The fitted hyperparameters.
    pub fn hyperparameters(&self) -> &Hyperparameters {
        &self.hyper
    }

    /// Log marginal likelihood of the standardised targets at the fitted
    /// hyperparameters (natural log, including `-n/2 ln 2 pi`).
    pub fn log_marginal_likelihood(&self) -> f64 {
        self.lml
    }

    /// Log marginal likelihood of this model's training set at other
    /// hyperparameters (`None` where `K` is not positive definite).
    pub fn log_marginal_likelihood_at(&self, h: &Hyperparameters) -> Result<Option<f64>, GprError> {
        h.validate(self.dim())?;
        let xs = scaled_columns(&self.scaler, &self.train_x, self.dim());
        let ys: Vec<f64> = self
            .train_y
            .iter()
            .map(|&v| self.target.forward(v))
            .collect();
        Ok(Workspace::new(&xs, &ys).lml(h))
    }

    /// The input scaling.
    pub fn scaler(&self) -> &MinMaxScaler {
        &self.scaler
    }

    /// The target standardisation.
    pub fn standardiser(&self) -> &Standardiser {
        &self.target
    }

    /// How the fit went.
    pub fn fit_report(&self) -> &FitReport {
        &self.fit
    }

    /// Training inputs (unscaled) and targets.
    pub fn training_set(&self) -> (&[Vec<f64>], &[f64]) {
        (&self.train_x, &self.train_y)
    }

    /// The calibration of [`Prediction::sigma_measurement`] (`None`: a model loaded from
    /// a file written before it existed).
    pub fn measurement_noise(&self) -> Option<&MeasurementNoise> {
        self.measurement.as_ref()
    }

    fn check_query(&self, x: &[f64]) -> Result<(), GprError> {
        if x.len() != self.dim() {
            return Err(GprError::LengthMismatch {
                what: "features in the query",
                expected: self.dim(),
                found: x.len(),
            });
        }
        if let Some(col) = x.iter().position(|v| !v.is_finite()) {
            return Err(GprError::NonFinite {
                what: "query",
                row: 0,
                col,
            });
        }
        Ok(())
    }

    /// The query scaled and divided by the length scales (`q` has `d` slots).
    fn query_point(&self, x: &[f64], q: &mut [f64]) {
        self.scaler.transform_into(x, q);
        for (v, s) in q.iter_mut().zip(&self.inv_length) {
            *v *= s;
        }
    }

    /// The gradient of the predictive mean with respect to the raw (unscaled) features,
    /// in target units per feature unit:
    /// `d mu / d x_j = s_y sum_i alpha_i k*_i (z_ij - q_j) / (l_j (max_j - min_j))`
    /// (see the module doc). `n` kernel evaluations and one more pass over them.
    pub fn mean_gradient(&self, x: &[f64]) -> Result<Vec<f64>, GprError> {
        self.check_query(x)?;
        let mut q = vec![0.0; self.dim()];
        self.query_point(x, &mut q);
        let mut k = vec![0.0; self.z.n];
        kernel::rbf_cross(self.hyper.constant, &self.z, &q, &mut k);
        let mut g = vec![0.0; self.dim()];
        self.raw_mean_gradient(&q, &k, &mut g);
        Ok(g)
    }

    /// [`mean_gradient`](Self::mean_gradient) from the query point `q` (scaled, divided by
    /// the length scales) and its cross-covariances `k` (`n` of them, constant included,
    /// as [`kernel::rbf_cross`] gives them): `g` has `d` slots.
    fn raw_mean_gradient(&self, q: &[f64], k: &[f64], g: &mut [f64]) {
        // In standardised units per unit of q; alpha with k (constant included) is the
        // same sum as alpha_c with the bare exponentials of predict_mean.
        kernel::rbf_mean_gradient(&self.z, q, &k[..self.z.n], &self.alpha, g);
        // q_j = (x_j - min_j) / (max_j - min_j) / l_j, and the mean is s_y times the sum.
        let s = self.target.std;
        for (j, v) in g.iter_mut().enumerate() {
            let range = self.scaler.max[j] - self.scaler.min[j];
            *v *= s * self.inv_length[j] / range;
        }
    }

    /// The measurement sigma at a query with point `q` and cross-covariances `k` (see
    /// [`raw_mean_gradient`](Self::raw_mean_gradient)); `None` without the calibration.
    fn sigma_measurement(&self, q: &[f64], k: &[f64]) -> Option<f64> {
        let m = self.measurement.as_ref()?;
        let mut g = [0.0; 16];
        let mut g_heap;
        let g = if self.dim() <= g.len() {
            &mut g[..self.dim()]
        } else {
            g_heap = vec![0.0; self.dim()];
            &mut g_heap[..]
        };
        self.raw_mean_gradient(q, k, g);
        Some(m.sigma(g))
    }

    /// Predictive mean only (eq. 9), in target units: `n` kernel evaluations.
    pub fn predict_mean(&self, x: &[f64]) -> Result<f64, GprError> {
        self.check_query(x)?;
        let mut q = [0.0; 16];
        let mut q_heap;
        let q = if self.dim() <= q.len() {
            &mut q[..self.dim()]
        } else {
            q_heap = vec![0.0; self.dim()];
            &mut q_heap[..]
        };
        self.query_point(x, q);
        let sum = kernel::rbf_weighted_sum(&self.z, q, &self.alpha_c);
        Ok(self.target.inverse(sum))
    }

    /// Predictive mean and standard deviations (eq. 9), in target units.
    pub fn predict(&self, x: &[f64]) -> Result<Prediction, GprError> {
        self.check_query(x)?;
        let mut q = vec![0.0; self.dim()];
        self.query_point(x, &mut q);
        // k* padded with zeros to whole blocks for the forward substitution.
        let mut k = vec![0.0; self.l_rows.padded_len()];
        kernel::rbf_cross(self.hyper.constant, &self.z, &q, &mut k[..self.z.n]);
        let sigma_measurement = self.sigma_measurement(&q, &k[..self.z.n]);
        Ok(self.predict_from(&mut k, sigma_measurement))
    }

    /// [`predict`](Self::predict) from the query's cross-covariances `k` (padded to
    /// [`LowerRows::padded_len`] with zeros; overwritten) and its measurement sigma.
    fn predict_from(&self, k: &mut [f64], sigma_measurement: Option<f64>) -> Prediction {
        let n = self.z.n;
        let c = self.hyper.constant;
        let fast = self.basis.as_ref().and_then(|b| {
            let (explained, captured) = project_rows(&b.u, &b.lambda, &k[..n]);
            let noise = self.hyper.noise_level;
            let neglected = (dot_simd(&k[..n], &k[..n]) - captured).max(0.0) / noise;
            (neglected <= VarianceBasis::TOLERANCE * noise)
                .then(|| (dot_simd(&self.alpha, &k[..n]), explained))
        });
        let (mean_std, explained) = match fast {
            Some(v) => v,
            None => solve_for_sigma(&self.alpha, &self.l_rows, k),
        };
        // Rounding can push the difference below zero near the data.
        let var_f = (c - explained).max(0.0);
        let s = self.target.std;
        Prediction {
            mean: self.target.inverse(mean_std),
            sigma: (var_f + self.hyper.noise_level).sqrt() * s,
            sigma_f: var_f.sqrt() * s,
            sigma_measurement,
        }
    }

    /// The prediction, unless its latent sigma is certainly at most `sigma_f_limit`
    /// (target units): then only the mean and the measurement sigma, without eq. 9's
    /// variance. The certificate is the `local` module's upper bound on the variance, from the
    /// training points nearest the query in depth (`48^2 / 2` products against the
    /// forward substitution's `n^2 / 2`), with room for the fast variance's tolerance and
    /// for rounding: whatever [`predict`](Self::predict) would have said of the
    /// comparison, this says too, and where the bound cannot certify it (off the
    /// calibration's curve, or a sigma near the limit) it gives that whole prediction.
    pub fn predict_bounded(&self, x: &[f64], sigma_f_limit: f64) -> Result<Bounded, GprError> {
        self.check_query(x)?;
        let n = self.z.n;
        let c = self.hyper.constant;
        let mut q = vec![0.0; self.dim()];
        self.query_point(x, &mut q);
        let mut k = vec![0.0; self.l_rows.padded_len()];
        kernel::rbf_cross(c, &self.z, &q, &mut k[..n]);
        let sigma_measurement = self.sigma_measurement(&q, &k[..n]);
        if let Some(local) = &self.local {
            // The same bits as predict's mean, on either of its paths.
            let mean = self.target.inverse(dot_simd(&self.alpha, &k[..n]));
            let bound = local.upper_bound(c, mean, &k[..n]);
            let noise = self.hyper.noise_level;
            // predict's fast variance may exceed the exact one by its tolerance.
            let slack = 1.01 * VarianceBasis::TOLERANCE * noise + 1e-10 * c;
            let limit = sigma_f_limit / self.target.std;
            if bound + slack <= limit * limit {
                return Ok(Bounded::Within {
                    mean,
                    sigma_measurement,
                });
            }
        }
        Ok(Bounded::Exact(self.predict_from(&mut k, sigma_measurement)))
    }

    /// The change `f(x1) - f(x2)` between two queries from their joint posterior (eq. 9 with
    /// two test points): mean `m1 - m2`, and `sigma` from `var1 + var2 - 2 cov12` of the
    /// latent `f` plus the noise of both observations (`sigma_f` without it). Near each
    /// other in feature space the two are strongly correlated, so the change is known much
    /// better than either value (paper 1's depth increment). No `sigma_measurement`: the
    /// calibration is of single estimates, and how the floor's errors of two frames
    /// correlate is not known.
    pub fn predict_difference(&self, x1: &[f64], x2: &[f64]) -> Result<Prediction, GprError> {
        self.check_query(x1)?;
        self.check_query(x2)?;
        let n = self.z.n;
        let c = self.hyper.constant;
        let mut q1 = vec![0.0; self.dim()];
        let mut q2 = vec![0.0; self.dim()];
        self.query_point(x1, &mut q1);
        self.query_point(x2, &mut q2);
        let mut k1 = vec![0.0; self.l_rows.padded_len()];
        let mut k2 = vec![0.0; self.l_rows.padded_len()];
        kernel::rbf_cross(c, &self.z, &q1, &mut k1[..n]);
        kernel::rbf_cross(c, &self.z, &q2, &mut k2[..n]);
        // v = L^-1 k: k*^T K^-1 k* = v1 . v2.
        let (m1, e1) = solve_for_sigma(&self.alpha, &self.l_rows, &mut k1);
        let (m2, e2) = solve_for_sigma(&self.alpha, &self.l_rows, &mut k2);
        let e12: f64 = k1[..n].iter().zip(&k2[..n]).map(|(a, b)| a * b).sum();
        let d2: f64 = q1.iter().zip(&q2).map(|(a, b)| (a - b) * (a - b)).sum();
        let k12 = c * (-0.5 * d2).exp();
        // var(f1 - f2) = (c - e1) + (c - e2) - 2 (k12 - e12); rounding can push it below 0.
        let var_f = ((c - e1) + (c - e2) - 2.0 * (k12 - e12)).max(0.0);
        let s = self.target.std;
        Ok(Prediction {
            mean: (m1 - m2) * s,
            sigma: (var_f + 2.0 * self.hyper.noise_level).sqrt() * s,
            sigma_f: var_f.sqrt() * s,
            sigma_measurement: None,
        })
    }

    /// [`predict_mean`](Self::predict_mean) for each row.
    pub fn predict_mean_batch<R: AsRef<[f64]>>(&self, rows: &[R]) -> Result<Vec<f64>, GprError> {
        rows.iter().map(|r| self.predict_mean(r.as_ref())).collect()
    }

    /// [`predict`](Self::predict) for each row. Queries go through the
    /// triangular solve eight at a time, so `L` is read once per eight
    /// (the solve is bound by memory bandwidth at `n = 1000`); the results
    /// agree with [`predict`](Self::predict) to rounding (the sums run in
    /// another order).
    pub fn predict_batch<R: AsRef<[f64]>>(&self, rows: &[R]) -> Result<Vec<Prediction>, GprError> {
        for (row, r) in rows.iter().enumerate() {
            self.check_query(r.as_ref()).map_err(|e| match e {
                GprError::NonFinite { what, col, .. } => GprError::NonFinite { what, row, col },
                other => other,
            })?;
        }
        let n = self.z.n;
        let c = self.hyper.constant;
        let mut q = vec![0.0; self.dim()];
        let mut k = vec![0.0; n];
        let mut panel = vec![0.0; n * BATCH];
        let mut means = [0.0; BATCH];
        let mut sigma_m = [None; BATCH];
        let mut out = Vec::with_capacity(rows.len());
        for block in rows.chunks(BATCH) {
            for (b, r) in block.iter().enumerate() {
                self.query_point(r.as_ref(), &mut q);
                kernel::rbf_cross(c, &self.z, &q, &mut k);
                means[b] = dot_simd(&k, &self.alpha);
                sigma_m[b] = self.sigma_measurement(&q, &k);
                for (i, &v) in k.iter().enumerate() {
                    panel[i * BATCH + b] = v;
                }
            }
            forward_panel(&self.l_rows, &mut panel);
            let mut explained = [0.0; BATCH];
            for row in panel.chunks_exact(BATCH) {
                for (e, v) in explained.iter_mut().zip(row) {
                    *e += v * v;
                }
            }
            let s = self.target.std;
            for b in 0..block.len() {
                let var_f = (c - explained[b]).max(0.0);
                out.push(Prediction {
                    mean: self.target.inverse(means[b]),
                    sigma: (var_f + self.hyper.noise_level).sqrt() * s,
                    sigma_f: var_f.sqrt() * s,
                    sigma_measurement: sigma_m[b],
                });
            }
        }
        Ok(out)
    }
}

/// Training inputs min-max scaled, by feature.
fn scaled_columns<R: AsRef<[f64]>>(scaler: &MinMaxScaler, x: &[R], d: usize) -> Columns {
    let mut row = vec![0.0; d];
    let scaled: Vec<Vec<f64>> = x
        .iter()
        .map(|r| {
            scaler.transform_into(r.as_ref(), &mut row);
            row.clone()
        })
        .collect();
    Columns::from_rows(&scaled, d)
}

#[cfg(test)]
mod tests {
    use super::fit::stratified_subset;
    use super::*;
    use crate::depth::kernel::HyperBounds;
    use crate::rng::SplitMix64;

    fn noisy_sine(n: usize, noise: f64, seed: u64) -> (Vec<Vec<f64>>, Vec<f64>) {
        let mut r = SplitMix64::new(seed);
        let mut x = Vec::new();
        let mut y = Vec::new();
        for _ in 0..n {
            let t = r.next_f64();
            // Box-Muller from two uniforms.
            let (u1, u2) = (r.next_f64().max(1e-300), r.next_f64());
            let e = (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
            x.push(vec![t]);
            y.push((2.0 * std::f64::consts::PI * t).sin() + noise * e);
        }
        (x, y)
    }

    fn single_thread() -> FitOptions {
        FitOptions {
            threads: Some(1),
            ..FitOptions::default()
        }
    }

    /// The gpr bench's four focus-measure-like features of the defocus `z` (um), each
    /// with Gaussian noise of deviation `sd`.
    fn focus_features(z: f64, sd: f64, r: &mut SplitMix64) -> Vec<f64> {
        [
            (-z * z / 2.0).exp(),
            1.0 / (1.0 + (z / 1.5).powi(2)),
            0.6 + 0.3 * (z / 1.2).tanh(),
            0.5 + 0.2 * z / 3.0 + 0.1 * (-(z - 1.0).powi(2)).exp(),
        ]
        .iter()
        .map(|v| v + sd * r.normal())
        .collect()
    }

    /// A calibration sweep: `n` frames evenly spaced over +-3 um.
    fn focus_sweep(n: usize, sd: f64, seed: u64) -> (Vec<Vec<f64>>, Vec<f64>) {
        let mut r = SplitMix64::new(seed);
        let z: Vec<f64> = (0..n)
            .map(|i| -3.0 + 6.0 * i as f64 / (n - 1) as f64)
            .collect();
        let x = z.iter().map(|&z| focus_features(z, sd, &mut r)).collect();
        (x, z)
    }

    /// One calibrated model for the measurement-sigma tests (fitted once per test binary).
    fn calibrated() -> &'static (GpModel, f64) {
        static MODEL: std::sync::OnceLock<(GpModel, f64)> = std::sync::OnceLock::new();
        MODEL.get_or_init(|| {
            let sd = 0.01;
            let (x, z) = focus_sweep(301, sd, 11);
            (GpModel::fit(&x, &z, &single_thread()).unwrap(), sd)
        })
    }

    #[test]
    fn mean_gradient_matches_finite_differences_of_the_mean() {
        let (m, sd) = calibrated();
        let mut r = SplitMix64::new(12);
        let (lo, hi) = (&m.scaler().min, &m.scaler().max);
        // On the sweep, between its frames, and beyond the calibrated range.
        let queries: Vec<Vec<f64>> = [-2.95, -1.3, -0.2, 0.0, 0.4, 1.7, 2.9, 3.5]
            .iter()
            .map(|&z| focus_features(z, *sd, &mut r))
            .chain(std::iter::once(m.training_set().0[17].clone()))
            .collect();
        let mut worst: f64 = 0.0;
        for q in &queries {
            let g = m.mean_gradient(q).unwrap();
            let scale = g.iter().fold(0.0f64, |a, v| a.max(v.abs()));
            assert!(scale > 0.0 && scale.is_finite(), "{g:?}");
            for j in 0..m.dim() {
                let h = 1e-5 * (hi[j] - lo[j]);
                let (mut up, mut down) = (q.clone(), q.clone());
                up[j] += h;
                down[j] -= h;
                let fd =
                    (m.predict_mean(&up).unwrap() - m.predict_mean(&down).unwrap()) / (2.0 * h);
                let err = (g[j] - fd).abs() / scale;
                worst = worst.max(err);
                assert!(
                    err < 1e-6,
                    "query {q:?} feature {j}: analytic {} vs finite difference {fd}",
                    g[j]
                );
            }
        }
        println!("mean gradient: worst |analytic - finite difference| / |g|_max {worst:.1e}");
        assert!(worst > 0.0, "finite differences cannot be exact");
        assert!(matches!(
            m.mean_gradient(&[0.1]),
            Err(GprError::LengthMismatch { .. })
        ));
    }

    /// Pearson correlation of two equally long samples.
    fn correlation(a: &[f64], b: &[f64]) -> f64 {
        let n = a.len() as f64;
        let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
        let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
        for (x, y) in a.iter().zip(b) {
            sab += (x - ma) * (y - mb);
            saa += (x - ma) * (x - ma);
            sbb += (y - mb) * (y - mb);
        }
        sab / (saa * sbb).sqrt()
    }

    /// New frames of the model's sweep (another seed, inside the calibrated range): the
    /// measurement sigma is calibrated on them and follows their error.
    fn check_measurement_sigma_on_new_frames(m: &GpModel, sd: f64, seed: u64) {
        let noise = m.measurement_noise().expect("a fit calibrates");
        // The sweep's own estimate of its features' noise (to about 8 % from 301 frames:
        // see the measurement module's tests).
        for (j, s) in noise.feature_sd.iter().enumerate() {
            assert!((s / sd - 1.0).abs() < 0.25, "feature {j}: {s} vs {sd}");
        }
        // The errors here are the features' noise through the mean: k near 1.
        assert!(
            noise.floor > 0.0 && (0.7..1.4).contains(&noise.gradient_scale),
            "{noise:?}"
        );
        let mut r = SplitMix64::new(seed);
        let trials = 400;
        let (mut err, mut sm, mut sg) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..trials {
            let z = -2.9 + 5.8 * r.next_f64();
            let x = focus_features(z, sd, &mut r);
            let p = m.predict(&x).unwrap();
            let s = p.sigma_measurement.unwrap();
            assert_eq!(p.filter_sigma(), s);
            err.push(p.mean - z);
            sm.push(s);
            sg.push(p.sigma);
        }
        let rms = |s: &[f64]| {
            (err.iter().zip(s).map(|(e, s)| (e / s).powi(2)).sum::<f64>() / trials as f64).sqrt()
        };
        let (rms_m, rms_gp) = (rms(&sm), rms(&sg));
        let within = err
            .iter()
            .zip(&sm)
            .filter(|(e, s)| e.abs() <= 2.0 * *s)
            .count();
        let frac = within as f64 / trials as f64;
        let abs_err: Vec<f64> = err.iter().map(|e| e.abs()).collect();
        let (c_m, c_gp) = (correlation(&abs_err, &sm), correlation(&abs_err, &sg));
        let lo = sm.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = sm.iter().copied().fold(0.0, f64::max);
        println!(
            "sd {sd}: {noise:?}: rms(e / sigma_m) {rms_m:.3}, rms(e / sigma) {rms_gp:.3}, \
             within 2 sigma_m {frac:.3}, corr(|e|, sigma_m) {c_m:.2}, corr(|e|, sigma) \
             {c_gp:.2}, sigma_m {lo:.4}..{hi:.4}"
        );
        assert!((0.8..1.25).contains(&rms_m), "rms(e / sigma_m) {rms_m}");
        assert!((0.9..0.99).contains(&frac), "within 2 sigma_m: {frac}");
        // It follows the slope of the mean: several times larger in the steep bands, and
        // closer to the error than the GP's own sigma is.
        assert!(hi > 3.0 * lo, "sigma_m {lo}..{hi}");
        assert!(c_m > 0.3 && c_m > c_gp + 0.1, "{c_m} vs {c_gp}");
    }

    #[test]
    fn the_measurement_sigma_follows_the_error_on_new_frames() {
        let (m, sd) = calibrated();
        check_measurement_sigma_on_new_frames(m, *sd, 13);
        check_measurement_sigma_on_new_frames(m, *sd, 16);
        // A neighbour: another sweep, with a third of the noise.
        let sd = 0.003;
        let (x, z) = focus_sweep(301, sd, 17);
        let m = GpModel::fit(&x, &z, &single_thread()).unwrap();
        check_measurement_sigma_on_new_frames(&m, sd, 18);
    }

    #[test]
    fn json_round_trip_keeps_the_measurement_noise() {
        let (m, sd) = calibrated();
        let json = m.to_json().unwrap();
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            [
                "scaling",
                "kernel",
                "log_marginal_likelihood",
                "fit",
                "measurement_noise",
                "training"
            ]
        );
        let back = GpModel::from_json(&json).unwrap();
        assert_eq!(&back, m);
        let mut r = SplitMix64::new(14);
        for z in [-2.0, 0.3, 2.5] {
            let x = focus_features(z, *sd, &mut r);
            let p = back.predict(&x).unwrap();
            assert!(p.sigma_measurement.is_some());
            assert_eq!(p, m.predict(&x).unwrap());
        }
    }

    #[test]
    fn a_file_without_measurement_noise_loads_and_predicts_as_before() {
        let (m, sd) = calibrated();
        let mut v: serde_json::Value = serde_json::from_str(&m.to_json().unwrap()).unwrap();
        v.as_object_mut()
            .unwrap()
            .remove("measurement_noise")
            .unwrap();
        let old = GpModel::from_json(&v.to_string()).unwrap();
        assert_eq!(old.measurement_noise(), None);
        // Written back, it stays in the old form.
        assert!(!old.to_json().unwrap().contains("measurement_noise"));
        let mut r = SplitMix64::new(15);
        let q: Vec<Vec<f64>> = [-2.0, 0.3, 2.5, 4.0]
            .iter()
            .map(|&z| focus_features(z, *sd, &mut r))
            .collect();
        for (x, b) in q.iter().zip(old.predict_batch(&q).unwrap()) {
            let (p, new) = (old.predict(x).unwrap(), m.predict(x).unwrap());
            assert_eq!(p.sigma_measurement, None);
            assert_eq!(b.sigma_measurement, None);
            assert_eq!(p.filter_sigma(), p.sigma);
            assert_eq!(
                Prediction {
                    sigma_measurement: None,
                    ..new
                },
                p
            );
        }
    }

    #[test]
    fn a_bad_measurement_noise_section_is_rejected_on_load() {
        let (m, _) = calibrated();
        let v: serde_json::Value = serde_json::from_str(&m.to_json().unwrap()).unwrap();
        let with = |path: &str, value: serde_json::Value| {
            let mut v = v.clone();
            v["measurement_noise"][path] = value;
            GpModel::from_json(&v.to_string())
        };
        assert!(matches!(
            with("feature_sd", serde_json::json!([0.01, 0.01, 0.01])),
            Err(GprError::LengthMismatch {
                expected: 4,
                found: 3,
                ..
            })
        ));
        for (field, value) in [
            ("feature_sd", serde_json::json!([0.01, -0.01, 0.01, 0.01])),
            ("gradient_scale", serde_json::json!(-0.5)),
            ("floor", serde_json::json!(0.0)),
            ("floor", serde_json::json!(-0.002)),
        ] {
            match with(field, value.clone()) {
                Err(GprError::InvalidModel(msg)) => assert!(msg.contains(field), "{msg}"),
                other => panic!("{field} = {value}: {other:?}"),
            }
        }
        // JSON has no NaN or infinity: they arrive as null or out-of-range numbers.
        assert!(matches!(
            with("floor", serde_json::Value::Null),
            Err(GprError::Json(_))
        ));
        let huge = v
            .to_string()
            .replace("\"floor\":", "\"floor\":1e999,\"was\":");
        assert!(matches!(GpModel::from_json(&huge), Err(GprError::Json(_))));
        // The section is optional but not free-form.
        let mut missing = v.clone();
        missing["measurement_noise"]
            .as_object_mut()
            .unwrap()
            .remove("floor");
        assert!(matches!(
            GpModel::from_json(&missing.to_string()),
            Err(GprError::Json(_))
        ));
        // A feature without noise is allowed (k then has nothing to scale there).
        assert!(with("feature_sd", serde_json::json!([0.0, 0.01, 0.01, 0.01])).is_ok());
    }

    #[test]
    fn a_spectrum_that_needs_most_eigenvectors_keeps_the_exact_variance() {
        // Five periods of a sine on 30 points: the fitted length scale is about the
        // points' spacing, so the covariance is nearly diagonal and every eigenvalue
        // counts. Projecting on them all would cost more than the forward substitution.
        let x: Vec<Vec<f64>> = (0..30).map(|i| vec![f64::from(i) / 29.0]).collect();
        let y: Vec<f64> = x
            .iter()
            .map(|v| (2.0 * std::f64::consts::PI * 5.0 * v[0]).sin())
            .collect();
        let exact = GpModel::fit(&x, &y, &single_thread()).unwrap();
        let mut prepared = exact.clone();
        prepared.prepare_fast_variance().unwrap();
        assert_eq!(prepared.fast_variance_rank(), None, "{:?}", exact.hyper);
        for i in 0..50 {
            let q = [f64::from(i) / 49.0];
            assert_eq!(exact.predict(&q).unwrap(), prepared.predict(&q).unwrap());
        }
    }

    #[test]
    fn fast_variance_agrees_with_the_exact_solve() {
        // A focus-sweep-like set: two features of the depth z in [-3, 3] with 1 % noise.
        let mut r = SplitMix64::new(21);
        let z: Vec<f64> = (0..400).map(|_| -3.0 + 6.0 * r.next_f64()).collect();
        let feat = |z: f64, r: &mut SplitMix64| {
            vec![
                (-z * z / 2.0).exp() * (1.0 + 0.01 * (r.next_f64() - 0.5)),
                (0.6 + 0.3 * (z / 1.2).tanh()) * (1.0 + 0.01 * (r.next_f64() - 0.5)),
            ]
        };
        let x: Vec<Vec<f64>> = z.iter().map(|&v| feat(v, &mut r)).collect();
        let exact = GpModel::fit(&x, &z, &single_thread()).unwrap();
        let mut fast = exact.clone();
        fast.prepare_fast_variance().unwrap();
        let rank = fast.fast_variance_rank().unwrap();
        assert!(rank > 0 && rank < 200, "kept {rank} of 400 eigenvectors");
        let noise_var = exact.hyper.noise_level * exact.target.std * exact.target.std;
        // Queries on and between the training depths, and beyond the calibrated range.
        for i in 0..200 {
            let q = feat(-3.6 + 7.2 * f64::from(i) / 199.0, &mut r);
            let (a, b) = (exact.predict(&q).unwrap(), fast.predict(&q).unwrap());
            assert!(
                (a.mean - b.mean).abs() < 1e-9,
                "query {i}: mean {} vs {}",
                a.mean,
                b.mean
            );
            let dv = (a.sigma * a.sigma - b.sigma * b.sigma).abs();
            assert!(
                dv <= 1e-4 * noise_var,
                "query {i}: variance off by {dv} (noise {noise_var})"
            );
        }
        // Far outside, k* vanishes: both give the prior variance.
        let far = [40.0, -40.0];
        assert_eq!(fast.predict(&far).unwrap(), exact.predict(&far).unwrap());
    }

    /// Queries for the bound's tests: on the calibration's curve with its own feature noise
    /// and three times it, and anywhere in its box (mostly off the curve).
    fn bound_queries(m: &GpModel, sd: f64, seed: u64) -> Vec<Vec<f64>> {
        let mut r = SplitMix64::new(seed);
        let mut out = Vec::new();
        for i in 0..600 {
            let z = -3.0 + 6.0 * r.next_f64();
            out.push(match i % 3 {
                0 => focus_features(z, sd, &mut r),
                1 => focus_features(z, 3.0 * sd, &mut r),
                _ => (0..m.dim())
                    .map(|j| m.scaler.min[j] + (m.scaler.max[j] - m.scaler.min[j]) * r.next_f64())
                    .collect(),
            });
        }
        out
    }

    #[test]
    fn the_local_bound_never_falls_below_the_exact_latent_variance() {
        let (m, sd) = calibrated();
        let local = m.local.as_ref().unwrap();
        let (n, c) = (m.z.n, m.hyper.constant);
        let (mut tight, mut on_curve) = (0, 0);
        for (i, x) in bound_queries(m, *sd, 31).iter().enumerate() {
            let p = m.predict(x).unwrap();
            let var_f = (p.sigma_f / m.target.std).powi(2);
            let mut q = vec![0.0; m.dim()];
            m.query_point(x, &mut q);
            let mut k = vec![0.0; n];
            kernel::rbf_cross(c, &m.z, &q, &mut k);
            let bound = local.upper_bound(c, p.mean, &k);
            assert!(
                bound >= var_f - 1e-12 * c,
                "query {i}: bound {bound} < {var_f}"
            );
            if i % 3 == 0 {
                on_curve += 1;
                tight += usize::from(bound <= 2.0 * var_f);
            }
        }
        // On the curve the 48 neighbours in depth know nearly all the rest do.
        assert!(
            tight * 10 >= on_curve * 8,
            "{tight} of {on_curve} within 2 x"
        );
    }

    #[test]
    fn a_bounded_prediction_certifies_only_what_the_whole_one_confirms() {
        let (m, sd) = calibrated();
        let mut fast = m.clone();
        fast.prepare_fast_variance().unwrap();
        assert!(fast.fast_variance_rank().is_some());
        // CalibrationRange's bound: 3 x the largest latent sigma between neighbours.
        let largest = crate::depth::CalibrationRange::new(m, Default::default())
            .unwrap()
            .in_range_sigma_f();
        let limit = 3.0 * largest;
        for model in [m, &fast] {
            let (mut certified, mut below) = (0, 0);
            for (i, x) in bound_queries(m, *sd, 32).iter().enumerate() {
                let p = model.predict(x).unwrap();
                below += usize::from(i % 3 == 0 && p.sigma_f <= limit);
                match model.predict_bounded(x, limit).unwrap() {
                    Bounded::Within {
                        mean,
                        sigma_measurement,
                    } => {
                        assert!(p.sigma_f <= limit, "query {i}: {p:?} certified");
                        assert_eq!(mean.to_bits(), p.mean.to_bits(), "query {i}");
                        assert_eq!(sigma_measurement, p.sigma_measurement);
                        certified += usize::from(i % 3 == 0);
                    }
                    Bounded::Exact(e) => assert_eq!(e, p, "query {i}"),
                }
            }
            assert!(
                certified * 10 >= below * 9,
                "{certified} of {below} on-curve queries within the limit certified"
            );
        }
        // A limit nothing meets certifies nothing.
        let q = focus_features(0.3, *sd, &mut SplitMix64::new(3));
        assert!(matches!(
            m.predict_bounded(&q, 0.0).unwrap(),
            Bounded::Exact(_)
        ));
        assert!(matches!(
            m.predict_bounded(&[f64::NAN, 0.0, 0.0, 0.0], 1.0),
            Err(GprError::NonFinite { .. })
        ));
    }

    #[test]
    fn lml_gradient_matches_finite_differences() {
        let (n, d) = (40, 3);
        let mut r = SplitMix64::new(9);
        let rows: Vec<Vec<f64>> = (0..n)
            .map(|_| (0..d).map(|_| r.next_f64()).collect())
            .collect();
        let y: Vec<f64> = rows
            .iter()
            .map(|x| (3.0 * x[0]).sin() + x[1] * x[1] + 0.1 * (r.next_f64() - 0.5))
            .collect();
        let xs = Columns::from_rows(&rows, d);
        let mut ws = Workspace::new(&xs, &y);
        for theta in [
            vec![0.2, -1.0, -0.3, 0.5, -3.0],
            vec![-0.5, 0.1, -2.0, 1.0, -6.0],
        ] {
            ws.lml(&Hyperparameters::from_log(&theta)).unwrap();
            let mut grad = vec![0.0; d + 2];
            ws.lml_gradient(&mut grad);
            for p in 0..d + 2 {
                let h = 1e-5;
                let mut tp = theta.clone();
                tp[p] += h;
                let mut tm = theta.clone();
                tm[p] -= h;
                let fp = ws.lml(&Hyperparameters::from_log(&tp)).unwrap();
                let fm = ws.lml(&Hyperparameters::from_log(&tm)).unwrap();
                let fd = (fp - fm) / (2.0 * h);
                assert!(
                    (grad[p] - fd).abs() <= 1e-5 * fd.abs().max(1e-2),
                    "theta {theta:?} p {p}: analytic {} fd {fd}",
                    grad[p]
                );
            }
        }
    }

    #[test]
    fn cholesky_ignores_the_upper_triangle() {
        // The workspace only writes the lower triangle; faer must not read
        // the other half.
        let rows: Vec<Vec<f64>> = (0..20).map(|i| vec![i as f64 / 19.0]).collect();
        let y: Vec<f64> = rows.iter().map(|x| x[0] * x[0]).collect();
        let xs = Columns::from_rows(&rows, 1);
        let h = Hyperparameters {
            constant: 1.0,
            length_scales: vec![0.3],
            noise_level: 1e-2,
        };
        let mut ws = Workspace::new(&xs, &y);
        let clean = ws.lml(&h).unwrap();
        ws.kf.fill(f64::NAN);
        ws.l.fill(f64::NAN);
        assert_eq!(ws.lml(&h).unwrap(), clean);
    }

    #[test]
    fn recovers_a_sine_to_the_noise_level() {
        let noise = 0.1;
        let (x, y) = noisy_sine(120, noise, 1);
        let m = GpModel::fit(&x, &y, &single_thread()).unwrap();
        let grid: Vec<Vec<f64>> = (0..200)
            .map(|i| vec![0.02 + 0.96 * i as f64 / 199.0])
            .collect();
        let rmse_truth = (grid
            .iter()
            .map(|g| {
                let e = m.predict_mean(g).unwrap() - (2.0 * std::f64::consts::PI * g[0]).sin();
                e * e
            })
            .sum::<f64>()
            / 200.0)
            .sqrt();
        // Against the noiseless function the error is well below the noise.
        assert!(rmse_truth < 0.5 * noise, "rmse {rmse_truth}");
        // The fitted noise level is close to the true one (standardised units).
        let s = m.standardiser().std;
        let sigma_n = m.hyperparameters().noise_level.sqrt() * s;
        assert!((sigma_n - noise).abs() < 0.03, "sigma_n {sigma_n}");
        // Predictive sigma at a training point is about the noise.
        let p = m.predict(&x[10]).unwrap();
        assert!((p.sigma - noise).abs() < 0.04, "{p:?}");
        assert!(p.sigma_f < p.sigma);
    }

    /// Issue 16: the noise floor is the data's to choose. Nearly noiseless data (noise
    /// 1e-4 of a unit sine, far below the configured floor's sigma of 0.003 in
    /// standardised units) drives the optimum onto the configured floor; the fit then
    /// lowers it and ends at a noise level the data set, with a higher likelihood than
    /// the same hyperparameters held at the floor.
    #[test]
    fn a_binding_noise_floor_is_lowered_to_what_the_data_say() {
        let (x, y) = noisy_sine(120, 1e-4, 5);
        let free = GpModel::fit(&x, &y, &single_thread()).unwrap();
        let floor = HyperBounds::default().noise_level.0;
        let lowered = free
            .fit_report()
            .noise_floor
            .expect("the floor was lowered");
        assert!(lowered < floor, "{lowered}");
        assert!(free.hyperparameters().noise_level < floor);
        assert!(free.hyperparameters().noise_level >= NOISE_FLOOR_LIMIT);
        // The same hyperparameters held at the configured floor: a lower likelihood.
        let mut h = free.hyperparameters().clone();
        h.noise_level = floor;
        let held = free.log_marginal_likelihood_at(&h).unwrap().unwrap();
        assert!(free.log_marginal_likelihood() > held + 1.0);
        // Moderate noise leaves the floor alone.
        let (x, y) = noisy_sine(120, 0.1, 5);
        let noisy = GpModel::fit(&x, &y, &single_thread()).unwrap();
        assert_eq!(noisy.fit_report().noise_floor, None);
    }

    #[test]
    fn the_difference_of_two_queries_uses_their_joint_posterior() {
        let (x, y) = noisy_sine(120, 0.1, 3);
        let m = GpModel::fit(&x, &y, &single_thread()).unwrap();
        let (a, b) = (vec![0.3], vec![0.31]);
        let (pa, pb) = (m.predict(&a).unwrap(), m.predict(&b).unwrap());
        let d = m.predict_difference(&a, &b).unwrap();
        assert!((d.mean - (pa.mean - pb.mean)).abs() < 1e-9, "{d:?}");
        // Close queries are strongly correlated: the change is known far better than
        // either value, but never better than the two observations' noise.
        let independent = pa.sigma_f.hypot(pb.sigma_f);
        assert!(d.sigma_f < 0.2 * independent, "{d:?} vs {independent}");
        let s = m.standardiser().std;
        let sigma_n = m.hyperparameters().noise_level.sqrt() * s;
        assert!((d.sigma - d.sigma_f.hypot(sigma_n * 2f64.sqrt())).abs() < 1e-9);
        // A query against itself: no latent change at all.
        let z = m.predict_difference(&a, &a).unwrap();
        assert!(z.mean.abs() < 1e-12 && z.sigma_f < 1e-6 * s, "{z:?}");
        // Far apart, the two are nearly independent.
        let far = m.predict_difference(&[0.05], &[0.95]).unwrap();
        let (p1, p2) = (m.predict(&[0.05]).unwrap(), m.predict(&[0.95]).unwrap());
        assert!(
            (far.sigma_f - p1.sigma_f.hypot(p2.sigma_f)).abs() < 0.05 * far.sigma_f.max(1e-9),
            "{far:?}"
        );
        assert!(m.predict_difference(&[f64::NAN], &a).is_err());
    }

    #[test]
    fn tiny_noise_interpolates_training_points() {
        let x: Vec<Vec<f64>> = (0..15).map(|i| vec![i as f64 / 14.0]).collect();
        let y: Vec<f64> = x.iter().map(|v| (3.0 * v[0]).cos() + v[0]).collect();
        let opts = FitOptions {
            bounds: HyperBounds {
                noise_level: (1e-10, 1e-8),
                ..HyperBounds::default()
            },
            ..single_thread()
        };
        let m = GpModel::fit(&x, &y, &opts).unwrap();
        for (xi, yi) in x.iter().zip(&y) {
            let p = m.predict(xi).unwrap();
            assert!((p.mean - yi).abs() < 1e-4, "{} vs {yi}", p.mean);
            assert!(p.sigma_f < 1e-3, "{p:?}");
            // With tiny noise alpha is large and cancels: the two summation
            // orders of the mean agree to rounding of that size only.
            assert!((m.predict_mean(xi).unwrap() - p.mean).abs() < 1e-7);
        }
    }

    #[test]
    fn sigma_grows_away_from_the_data() {
        let (x, y) = noisy_sine(60, 0.05, 2);
        let x: Vec<Vec<f64>> = x.into_iter().map(|v| vec![0.5 * v[0]]).collect();
        let m = GpModel::fit(&x, &y, &single_thread()).unwrap();
        let mut last = 0.0;
        for t in [0.25, 0.6, 0.8, 1.2, 3.0] {
            let p = m.predict(&[t]).unwrap();
            assert!(p.sigma_f >= last - 1e-12, "t {t}: {p:?}");
            last = p.sigma_f;
        }
        // Far away: the prior (signal plus noise), and the prior mean.
        let far = m.predict(&[1e6]).unwrap();
        let h = m.hyperparameters();
        let s = m.standardiser();
        assert!((far.sigma - (h.constant + h.noise_level).sqrt() * s.std).abs() < 1e-9);
        assert!((far.mean - s.mean).abs() < 1e-9);
    }

    #[test]
    fn json_round_trip_predicts_identically() {
        let (x, y) = noisy_sine(50, 0.1, 3);
        let m = GpModel::fit(&x, &y, &single_thread()).unwrap();
        let back = GpModel::from_json(&m.to_json().unwrap()).unwrap();
        assert_eq!(back, m);
        for t in [0.0, 0.13, 0.5, 0.77, 1.4] {
            assert_eq!(back.predict(&[t]).unwrap(), m.predict(&[t]).unwrap());
            assert_eq!(
                back.predict_mean(&[t]).unwrap(),
                m.predict_mean(&[t]).unwrap()
            );
        }
    }

    #[test]
    fn tampered_json_is_rejected() {
        let (x, y) = noisy_sine(20, 0.1, 4);
        let m = GpModel::fit(&x, &y, &single_thread()).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&m.to_json().unwrap()).unwrap();
        v["training"]["targets"][0] = serde_json::json!(100.0);
        assert!(matches!(
            GpModel::from_json(&v.to_string()),
            Err(GprError::InvalidModel(_))
        ));
        let mut v: serde_json::Value = serde_json::from_str(&m.to_json().unwrap()).unwrap();
        v["kernel"]["length_scales"] = serde_json::json!([0.1, 0.2]);
        assert!(matches!(
            GpModel::from_json(&v.to_string()),
            Err(GprError::LengthMismatch { .. })
        ));
        assert!(matches!(GpModel::from_json("{"), Err(GprError::Json(_))));
    }

    #[test]
    fn bad_input_is_a_typed_error() {
        let x = vec![vec![0.0, 1.0], vec![1.0, 1.0], vec![0.5, 1.0]];
        let y = vec![0.0, 1.0, 2.0];
        let o = single_thread();
        assert!(matches!(
            GpModel::fit(&x, &y, &o),
            Err(GprError::ConstantFeature { .. })
        ));
        let x = vec![vec![0.0, 1.0], vec![1.0, 2.0], vec![0.5, 3.0]];
        assert!(matches!(
            GpModel::fit(&x, &y[..2], &o),
            Err(GprError::LengthMismatch { .. })
        ));
        assert!(matches!(
            GpModel::fit(&x, &[0.0, f64::NAN, 1.0], &o),
            Err(GprError::NonFinite { row: 1, .. })
        ));
        let xi = vec![vec![0.0, 1.0], vec![1.0, f64::INFINITY], vec![0.5, 3.0]];
        assert!(matches!(
            GpModel::fit(&xi, &y, &o),
            Err(GprError::NonFinite { row: 1, col: 1, .. })
        ));
        let ragged = vec![vec![0.0, 1.0], vec![1.0], vec![0.5, 3.0]];
        assert!(matches!(
            GpModel::fit(&ragged, &y, &o),
            Err(GprError::LengthMismatch { .. })
        ));
        assert!(matches!(
            GpModel::fit(&x, &[1.0, 1.0, 1.0], &o),
            Err(GprError::ConstantTarget)
        ));
        let empty: Vec<Vec<f64>> = vec![];
        assert!(matches!(
            GpModel::fit(&empty, &[], &o),
            Err(GprError::Empty { .. })
        ));
        let zero = FitOptions {
            starts: 0,
            ..o.clone()
        };
        assert!(matches!(
            GpModel::fit(&x, &y, &zero),
            Err(GprError::InvalidOption(_))
        ));
        let m = GpModel::fit(&x, &y, &o).unwrap();
        assert!(matches!(
            m.predict(&[0.5]),
            Err(GprError::LengthMismatch { .. })
        ));
        assert!(matches!(
            m.predict_mean(&[0.5, f64::NAN]),
            Err(GprError::NonFinite { col: 1, .. })
        ));
        assert!(matches!(
            m.predict_batch(&[[0.5, 1.0], [f64::NAN, 1.0]]),
            Err(GprError::NonFinite { row: 1, col: 0, .. })
        ));
        // Huge but finite queries give the prior, not NaN.
        let p = m.predict(&[1e308, -1e308]).unwrap();
        assert!(p.mean.is_finite() && p.sigma.is_finite());
    }

    #[test]
    fn screening_finds_the_full_search_optimum() {
        let (x, y) = noisy_sine(160, 0.1, 5);
        let full = GpModel::fit(
            &x,
            &y,
            &FitOptions {
                screen_points: None,
                ..single_thread()
            },
        )
        .unwrap();
        let screened = GpModel::fit(
            &x,
            &y,
            &FitOptions {
                screen_points: Some(40),
                ..single_thread()
            },
        )
        .unwrap();
        assert_eq!(screened.fit_report().screen_points, Some(40));
        let (a, b) = (
            full.log_marginal_likelihood(),
            screened.log_marginal_likelihood(),
        );
        assert!(b >= a - 1e-6 * a.abs(), "screened {b} vs full {a}");
    }

    #[test]
    fn fit_is_deterministic_and_thread_independent() {
        let (x, y) = noisy_sine(80, 0.1, 6);
        let a = GpModel::fit(&x, &y, &single_thread()).unwrap();
        let b = GpModel::fit(
            &x,
            &y,
            &FitOptions {
                threads: Some(2),
                ..FitOptions::default()
            },
        )
        .unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn batch_agrees_with_single_predictions() {
        let (x, y) = noisy_sine(30, 0.1, 7);
        let m = GpModel::fit(&x, &y, &single_thread()).unwrap();
        let q: Vec<[f64; 1]> = (0..7).map(|i| [i as f64 / 6.0]).collect();
        let batch = m.predict_batch(&q).unwrap();
        let means = m.predict_mean_batch(&q).unwrap();
        assert_eq!(batch.len(), 7);
        for ((p, mu), qi) in batch.iter().zip(&means).zip(&q) {
            let single = m.predict(qi).unwrap();
            assert_eq!(p.mean, single.mean);
            assert!(
                (p.sigma - single.sigma).abs() <= 1e-9 * single.sigma,
                "{p:?} {single:?}"
            );
            assert!(
                (p.sigma_f - single.sigma_f).abs() <= 1e-6 * single.sigma,
                "{p:?} {single:?}"
            );
            assert!((p.mean - mu).abs() < 1e-12);
            assert_eq!(p.sigma_measurement, single.sigma_measurement);
            assert!(p.sigma_measurement.is_some());
        }
    }

    #[test]
    fn stratified_subset_spans_the_targets() {
        let y: Vec<f64> = (0..100).map(|i| ((i * 37) % 100) as f64).collect();
        let idx = stratified_subset(&y, 10);
        assert_eq!(idx.len(), 10);
        let mut picked: Vec<f64> = idx.iter().map(|&i| y[i]).collect();
        picked.sort_by(f64::total_cmp);
        assert_eq!(
            picked,
            vec![5.0, 15.0, 25.0, 35.0, 45.0, 55.0, 65.0, 75.0, 85.0, 95.0]
        );
    }
}
