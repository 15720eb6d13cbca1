//! A cheap upper bound on a prediction's latent variance, from the training points whose
//! targets lie nearest the query's mean (issue 23: the range check's only use of eq. 9's
//! variance on most frames is to learn that it is small).
//!
//! Conditioning on fewer observations never makes a Gaussian posterior more certain: for
//! any subset `S` of the training set, `k_S^T K_SS^-1 k_S <= k*^T K^-1 k*` (`K` with its
//! noise term; the Schur complement of `K_SS` in `K` is positive definite), so
//!
//! `var_f = c - k*^T K^-1 k*  <=  c - |L_S^-1 k_S|^2`, with `K_SS = L_S L_S^T`
//!
//! (Rasmussen and Williams 2006, eq. 2.26, the posterior variance, for the two sets). For
//! a query on the calibration's curve the points that matter are its neighbours in depth,
//! so the bound from a window of [`WIDTH`] neighbours lies within a few tens of percent of
//! the exact variance, at `WIDTH^2 / 2` products instead of the forward substitution's
//! `n^2 / 2`. Off the curve it is loose, and the caller then computes the exact variance:
//! the bound only ever certifies, it never replaces an answer.
//!
//! The windows are consecutive runs of the training set sorted by target, one every
//! [`STRIDE`] points, each with its Cholesky factor, built once.

use faer::Side;

use super::super::kernel::Columns;
use super::super::vector::{round_up, LowerRows};

/// Training points per window.
pub(super) const WIDTH: usize = 48;
/// Points between the starts of neighbouring windows: a query's nearest training target
/// then lies at least `(WIDTH - STRIDE) / 2` points from its window's ends.
pub(super) const STRIDE: usize = 12;

/// The windows and their factors (see the module doc).
#[derive(Debug, Clone, PartialEq)]
pub(super) struct LocalVariance {
    /// Training targets sorted, target units.
    sorted_targets: Vec<f64>,
    /// Training indices in that order.
    order: Vec<usize>,
    /// Points per window (`WIDTH`, or all of a smaller set).
    width: usize,
    /// Each window's first position in `order`, and the factor of its `K_SS`.
    windows: Vec<(usize, LowerRows)>,
}

impl LocalVariance {
    /// Builds the windows of the training inputs `z` (scaled, divided by the length
    /// scales) with targets `y`, for the kernel constant `c` and noise level `noise`.
    /// `None` where a window's covariance cannot be factored (it always can: the noise
    /// term keeps it positive definite).
    pub(super) fn new(z: &Columns, y: &[f64], c: f64, noise: f64) -> Option<LocalVariance> {
        let n = z.n;
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| y[a].total_cmp(&y[b]));
        let sorted_targets = order.iter().map(|&i| y[i]).collect();
        let width = WIDTH.min(n);
        // One window every STRIDE points, the last ending at the last point.
        let last = n - width;
        let mut starts: Vec<usize> = (0..=last).step_by(STRIDE).collect();
        if starts.last() != Some(&last) {
            starts.push(last);
        }
        let mut windows = Vec::with_capacity(starts.len());
        for &start in &starts {
            let idx = &order[start..start + width];
            let k = faer::Mat::<f64>::from_fn(width, width, |a, b| {
                let (i, j) = (idx[a], idx[b]);
                let d2: f64 = (0..z.d)
                    .map(|f| {
                        let e = z.data[f * n + i] - z.data[f * n + j];
                        e * e
                    })
                    .sum();
                c * (-0.5 * d2).exp() + if a == b { noise } else { 0.0 }
            });
            let l = k.llt(Side::Lower).ok()?;
            let l = l.L();
            let mut cm = vec![0.0; width * width];
            for j in 0..width {
                for i in j..width {
                    cm[j * width + i] = l[(i, j)];
                }
            }
            windows.push((start, LowerRows::from_col_major(&cm, width)));
        }
        Some(LocalVariance {
            sorted_targets,
            order,
            width,
            windows,
        })
    }

    /// An upper bound on the latent variance (standardised units, like `c`) at a query
    /// with mean `mean` (target units) and cross-covariances `k` (`n` of them).
    pub(super) fn upper_bound(&self, c: f64, mean: f64, k: &[f64]) -> f64 {
        // The window centred nearest the mean's place among the sorted targets.
        let r = self.sorted_targets.partition_point(|&t| t < mean);
        let want = r as f64 - self.width as f64 / 2.0;
        let w = ((want / STRIDE as f64).round().max(0.0) as usize).min(self.windows.len() - 1);
        let (start, l) = &self.windows[w];
        let mut v = [0.0; round_up(WIDTH)];
        let v = &mut v[..l.padded_len()];
        for (a, &i) in self.order[*start..*start + self.width].iter().enumerate() {
            v[a] = k[i];
        }
        l.forward(v);
        let explained: f64 = v.iter().map(|x| x * x).sum();
        (c - explained).max(0.0)
    }
}
