//! The spec's `spectral` focus measure (`../shared/spec/focus-measures.md`; seed
//! paper 2, "2D discrete Fourier transform method"): with `F = DFT2(I - mu)`
//! over the whole view and `r(u, v) = sqrt(fu^2 + fv^2)`, `fu` and `fv` the
//! signed frequencies of numpy's `fftfreq(W)` and `fftfreq(H)` (cycles per
//! pixel), `spectral = sum r |F|^2 / sum |F|^2`, and 0 when `sum |F|^2 == 0`.
//!
//! How: the input is real, so two rows go through one complex FFT (as real and
//! imaginary part) and are split apart after, and only the columns
//! `u = 0..=W/2` of the 2D spectrum are transformed: for real input
//! `|F(W-u, H-v)| = |F(u, v)|`, and `r` depends on `|fu|` and `|fv|` only, so
//! each column `0 < u < W/2` stands for itself and its mirror (weight 2).
//! Everything is `f64` (rustfft); the plans and buffers are kept between frames.

use std::fmt;
use std::sync::Arc;

use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

use super::image::{Rows, RowsView};

/// FFT plans and buffers for [`Spectrum::spectral`], reused frame after frame.
pub(crate) struct Spectrum {
    planner: FftPlanner<f64>,
    /// Row-pair spectra: `ceil(H/2)` rows of `W`.
    rows: Vec<Complex<f64>>,
    /// The half spectrum, column-major: `W/2 + 1` columns of `H`.
    cols: Vec<Complex<f64>>,
    scratch: Vec<Complex<f64>>,
    /// `r(u, v)` of the half spectrum, column-major like `cols`, for the size in
    /// `radius_size` (recomputed when the size changes).
    radius: Vec<f64>,
    radius_size: (usize, usize),
}

impl fmt::Debug for Spectrum {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Spectrum").finish_non_exhaustive()
    }
}

impl Spectrum {
    pub(crate) fn new() -> Self {
        Spectrum {
            planner: FftPlanner::new(),
            rows: Vec::new(),
            cols: Vec::new(),
            scratch: Vec::new(),
            radius: Vec::new(),
            radius_size: (0, 0),
        }
    }

    /// `spectral` of a view of at least 1 x 1 pixels (the caller checks 3 x 3).
    pub(crate) fn spectral(&mut self, view: RowsView) -> f64 {
        let (w, h) = match view {
            RowsView::U8(r) => (r.width, r.height),
            RowsView::U16(r) => (r.width, r.height),
        };
        let half = w / 2 + 1;
        let row_fft = self.planner.plan_fft_forward(w);
        let col_fft = self.planner.plan_fft_forward(h);
        let scratch_len = row_fft
            .get_inplace_scratch_len()
            .max(col_fft.get_inplace_scratch_len());
        let zero = Complex::new(0.0, 0.0);
        self.rows.clear();
        self.rows.resize(h.div_ceil(2) * w, zero);
        self.cols.clear();
        self.cols.resize(half * h, zero);
        self.scratch.resize(scratch_len, zero);
        if self.radius_size != (w, h) {
            self.radius = (0..half)
                .flat_map(|u| {
                    let fu = abs_fftfreq(u, w);
                    (0..h).map(move |v| (fu * fu + abs_fftfreq(v, h).powi(2)).sqrt())
                })
                .collect();
            self.radius_size = (w, h);
        }

        match view {
            RowsView::U8(r) => pack_row_pairs(&r, &mut self.rows),
            RowsView::U16(r) => pack_row_pairs(&r, &mut self.rows),
        }
        process(&row_fft, &mut self.rows, &mut self.scratch);

        // Each pair's spectrum Z = A + iB splits into A = (Z[u] + conj Z[W-u]) / 2
        // and B = (Z[u] - conj Z[W-u]) / 2i, written column-major.
        for (k, z) in self.rows.chunks_exact(w).enumerate() {
            for u in 0..half {
                let zu = z[u];
                let zm = z[(w - u) % w].conj();
                self.cols[u * h + 2 * k] = (zu + zm) * 0.5;
                if 2 * k + 1 < h {
                    self.cols[u * h + 2 * k + 1] = (zu - zm) * Complex::new(0.0, -0.5);
                }
            }
        }
        process(&col_fft, &mut self.cols, &mut self.scratch);

        let (mut num, mut den) = (0.0f64, 0.0f64);
        for (u, (col, r)) in self
            .cols
            .chunks_exact(h)
            .zip(self.radius.chunks_exact(h))
            .enumerate()
        {
            let weight = if u != 0 && 2 * u != w { 2.0 } else { 1.0 };
            let (mut cn, mut cd) = (0.0, 0.0);
            for (f, &r) in col.iter().zip(r) {
                let p = f.norm_sqr();
                cn += r * p;
                cd += p;
            }
            num += weight * cn;
            den += weight * cd;
        }
        // A constant view gives I - mu == 0 exactly (see `pack_row_pairs`), so the
        // spectrum is exactly zero: the spec's 0, not 0/0.
        if den == 0.0 {
            0.0
        } else {
            num / den
        }
    }
}

fn process(fft: &Arc<dyn Fft<f64>>, buf: &mut [Complex<f64>], scratch: &mut [Complex<f64>]) {
    fft.process_with_scratch(buf, &mut scratch[..fft.get_inplace_scratch_len()]);
}

/// `|fftfreq(n)[k]|`: `min(k, n - k) / n` cycles per pixel.
fn abs_fftfreq(k: usize, n: usize) -> f64 {
    k.min(n - k) as f64 / n as f64
}

/// Rows `2k` and `2k + 1` minus the mean as the real and imaginary parts of row
/// `k` of `out` (the imaginary part 0 for a last, unpaired row).
fn pack_row_pairs<T: Copy + Into<f64>>(rows: &Rows<T>, out: &mut [Complex<f64>]) {
    let (w, h) = (rows.width, rows.height);
    // Integer values summed in f64 are exact below 2^53 (any 16-bit frame under
    // 1.4e11 pixels), so `mu` is the exact mean rounded once, and a constant view
    // gives I - mu == 0 exactly.
    let total: f64 = (0..h)
        .map(|y| rows.row(y).iter().map(|&v| v.into()).sum::<f64>())
        .sum();
    let mu = total / (w * h) as f64;
    for (k, dst) in out.chunks_exact_mut(w).enumerate() {
        let re = rows.row(2 * k);
        match (2 * k + 1 < h).then(|| rows.row(2 * k + 1)) {
            Some(im) => {
                for ((d, &a), &b) in dst.iter_mut().zip(re).zip(im) {
                    *d = Complex::new(a.into() - mu, b.into() - mu);
                }
            }
            None => {
                for (d, &a) in dst.iter_mut().zip(re) {
                    *d = Complex::new(a.into() - mu, 0.0);
                }
            }
        }
    }
}
