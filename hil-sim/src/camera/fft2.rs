//! Two-dimensional FFTs on row-major complex frames, built from `rustfft`'s 1-D plans.
//!
//! Owns the plans and the transposes; knows nothing about optics. Frames are
//! `height` rows of `width` samples (`data[y * width + x]`). Transforms are
//! unnormalised, as `rustfft`'s: `inverse(forward(u)) = width * height * u`.

use std::sync::Arc;

use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};

/// Forward and inverse 2-D plans for one frame size.
pub(crate) struct Fft2 {
    width: usize,
    height: usize,
    row_forward: Arc<dyn Fft<f32>>,
    row_inverse: Arc<dyn Fft<f32>>,
    col_forward: Arc<dyn Fft<f32>>,
    col_inverse: Arc<dyn Fft<f32>>,
}

impl Fft2 {
    /// Plans for frames of `width` x `height` (both >= 1).
    pub(crate) fn new(width: usize, height: usize) -> Self {
        let mut planner = FftPlanner::<f32>::new();
        Self {
            width,
            height,
            row_forward: planner.plan_fft_forward(width),
            row_inverse: planner.plan_fft_inverse(width),
            col_forward: planner.plan_fft_forward(height),
            col_inverse: planner.plan_fft_inverse(height),
        }
    }

    /// Length of the scratch buffer every method here needs.
    pub(crate) fn scratch_len(&self) -> usize {
        [
            &self.row_forward,
            &self.row_inverse,
            &self.col_forward,
            &self.col_inverse,
        ]
        .iter()
        .map(|f| f.get_inplace_scratch_len())
        .max()
        .unwrap_or(0)
    }

    /// In-place forward 2-D transform; `tmp` holds one frame.
    pub(crate) fn forward(
        &self,
        data: &mut [Complex32],
        tmp: &mut [Complex32],
        scratch: &mut [Complex32],
    ) {
        self.full(data, tmp, scratch, true);
    }

    /// In-place inverse 2-D transform (unnormalised); `tmp` holds one frame.
    #[cfg(test)]
    pub(crate) fn inverse(
        &self,
        data: &mut [Complex32],
        tmp: &mut [Complex32],
        scratch: &mut [Complex32],
    ) {
        self.full(data, tmp, scratch, false);
    }

    fn full(
        &self,
        data: &mut [Complex32],
        tmp: &mut [Complex32],
        scratch: &mut [Complex32],
        forward: bool,
    ) {
        let (row, col) = if forward {
            (&self.row_forward, &self.col_forward)
        } else {
            (&self.row_inverse, &self.col_inverse)
        };
        row.process_with_scratch(data, scratch);
        transpose(data, tmp, self.height, self.width);
        col.process_with_scratch(tmp, scratch);
        transpose(tmp, data, self.width, self.height);
    }

    /// Filters `data` in place by a transfer function: forward transform, multiply by
    /// `transfer_t`, inverse transform. `transfer_t` is in transposed (column-major)
    /// frequency order, `transfer_t[p * height + q]` for column bin `p` and row bin `q`,
    /// which saves two of the four transposes.
    pub(crate) fn filter(
        &self,
        data: &mut [Complex32],
        transfer_t: &[Complex32],
        tmp: &mut [Complex32],
        scratch: &mut [Complex32],
    ) {
        self.row_forward.process_with_scratch(data, scratch);
        transpose(data, tmp, self.height, self.width);
        self.col_forward.process_with_scratch(tmp, scratch);
        for (u, h) in tmp.iter_mut().zip(transfer_t) {
            *u *= *h;
        }
        self.col_inverse.process_with_scratch(tmp, scratch);
        transpose(tmp, data, self.width, self.height);
        self.row_inverse.process_with_scratch(data, scratch);
    }

    /// Inverse 2-D transform of a spectrum whose only non-zero rows are the half-open
    /// row ranges `rows`. The rows of `data` in `rows` are transformed in place (rows
    /// outside them must be zero and stay untouched); the result goes to `out`
    /// transposed: `out[x * height + y]`.
    pub(crate) fn inverse_sparse_rows_transposed(
        &self,
        data: &mut [Complex32],
        rows: &[(usize, usize)],
        out: &mut [Complex32],
        scratch: &mut [Complex32],
    ) {
        let w = self.width;
        for &(lo, hi) in rows {
            if hi > lo {
                self.row_inverse
                    .process_with_scratch(&mut data[lo * w..hi * w], scratch);
            }
        }
        transpose(data, out, self.height, self.width);
        self.col_inverse.process_with_scratch(out, scratch);
    }
}

impl Fft2 {
    /// Inverse 2-D transform of a spectrum whose only non-zero rows are `rows`
    /// (ascending), adding `weight * |field|^2` over a window of the result to `acc`.
    ///
    /// `fill(i, row)` must write every sample of row `rows[i]` of the spectrum. Rows are
    /// filled and transformed [`TILE_ROWS`] at a time while they are in cache, and each
    /// tile is written transposed into `data` (`data[x * height + row]`, one cache line
    /// per column), so the column transforms read `data` in order. Only the window's
    /// columns are written and transformed, and only the listed rows: the other rows of
    /// `data` must be (and stay) zero. The window is `window.2` columns from column
    /// `window.0` and `window.3` rows from row `window.1`; `acc` holds it transposed,
    /// `acc[(x - x0) * window.3 + (y - y0)]`. `block` holds at least [`Self::block_len`]
    /// samples.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn inverse_rows_accumulate<F: FnMut(usize, &mut [Complex32])>(
        &self,
        data: &mut [Complex32],
        rows: &[usize],
        mut fill: F,
        weight: f32,
        acc: &mut [f32],
        window: (usize, usize, usize, usize),
        block: &mut [Complex32],
        scratch: &mut [Complex32],
    ) {
        let (w, h) = (self.width, self.height);
        let (x0, y0, wc, hr) = window;
        debug_assert!(x0 + wc <= w && y0 + hr <= h && acc.len() >= wc * hr);
        let (tile, cols) = block.split_at_mut(TILE_ROWS * w);
        for (t, chunk) in rows.chunks(TILE_ROWS).enumerate() {
            for k in 0..chunk.len() {
                let row = &mut tile[k * w..(k + 1) * w];
                fill(t * TILE_ROWS + k, row);
                self.row_inverse.process_with_scratch(row, scratch);
            }
            let n = chunk.len();
            let r0 = chunk[0];
            if chunk[n - 1] - r0 == n - 1 {
                for x in x0..x0 + wc {
                    let dst = &mut data[x * h + r0..x * h + r0 + n];
                    for (k, d) in dst.iter_mut().enumerate() {
                        *d = tile[k * w + x];
                    }
                }
            } else {
                for x in x0..x0 + wc {
                    for (k, &r) in chunk.iter().enumerate() {
                        data[x * h + r] = tile[k * w + x];
                    }
                }
            }
        }
        for c0 in (x0..x0 + wc).step_by(COLUMN_BLOCK) {
            let c1 = (c0 + COLUMN_BLOCK).min(x0 + wc);
            let block = &mut cols[..(c1 - c0) * h];
            block.copy_from_slice(&data[c0 * h..c1 * h]);
            self.col_inverse.process_with_scratch(block, scratch);
            for (c, col) in block.chunks_exact(h).enumerate() {
                let x = c0 - x0 + c;
                for (a, e) in acc[x * hr..(x + 1) * hr].iter_mut().zip(&col[y0..y0 + hr]) {
                    *a += weight * e.norm_sqr();
                }
            }
        }
    }

    /// Length of the `block` buffer [`Self::inverse_rows_accumulate`] needs.
    pub(crate) fn block_len(&self) -> usize {
        TILE_ROWS * self.width + COLUMN_BLOCK * self.height
    }
}

/// Rows per tile in [`Fft2::inverse_rows_accumulate`]: 8 complex samples, one cache line
/// per column when the tile is written transposed.
pub(crate) const TILE_ROWS: usize = 8;

/// Columns per block in [`Fft2::inverse_rows_accumulate`].
pub(crate) const COLUMN_BLOCK: usize = 8;

/// Cache-blocked transpose of a `rows` x `cols` row-major matrix into `dst`
/// (`cols` x `rows`): `dst[c * rows + r] = src[r * cols + c]`.
pub(crate) fn transpose<T: Copy>(src: &[T], dst: &mut [T], rows: usize, cols: usize) {
    const B: usize = 32;
    debug_assert!(src.len() >= rows * cols && dst.len() >= rows * cols);
    for r0 in (0..rows).step_by(B) {
        let r1 = (r0 + B).min(rows);
        for c0 in (0..cols).step_by(B) {
            let c1 = (c0 + B).min(cols);
            for r in r0..r1 {
                let src_row = &src[r * cols..r * cols + cols];
                for c in c0..c1 {
                    dst[c * rows + r] = src_row[c];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: usize, h: usize) -> Vec<Complex32> {
        (0..w * h)
            .map(|i| Complex32::new((i as f32 * 0.37).sin(), (i as f32 * 0.11).cos()))
            .collect()
    }

    #[test]
    fn forward_then_inverse_is_identity_times_n() {
        let (w, h) = (24, 20);
        let f = Fft2::new(w, h);
        let orig = frame(w, h);
        let mut data = orig.clone();
        let mut tmp = vec![Complex32::default(); w * h];
        let mut scratch = vec![Complex32::default(); f.scratch_len()];
        f.forward(&mut data, &mut tmp, &mut scratch);
        f.inverse(&mut data, &mut tmp, &mut scratch);
        let n = (w * h) as f32;
        for (a, b) in data.iter().zip(&orig) {
            assert!((a / n - b).norm() < 1e-5);
        }
    }

    #[test]
    fn sparse_inverse_matches_full_inverse() {
        let (w, h) = (16, 12);
        let f = Fft2::new(w, h);
        let mut spec = frame(w, h);
        // Rows 3..9 are zero.
        for v in &mut spec[3 * w..9 * w] {
            *v = Complex32::default();
        }
        let mut full = spec.clone();
        let mut tmp = vec![Complex32::default(); w * h];
        let mut scratch = vec![Complex32::default(); f.scratch_len()];
        f.inverse(&mut full, &mut tmp, &mut scratch);
        let mut out = vec![Complex32::default(); w * h];
        f.inverse_sparse_rows_transposed(&mut spec, &[(0, 3), (9, 12)], &mut out, &mut scratch);
        for y in 0..h {
            for x in 0..w {
                assert!((full[y * w + x] - out[x * h + y]).norm() < 1e-4);
            }
        }
    }

    #[test]
    fn the_windowed_accumulation_matches_the_full_inverse() {
        let (w, h) = (40, 30);
        let f = Fft2::new(w, h);
        let mut spec = frame(w, h);
        let rows: Vec<usize> = (0..h).filter(|r| !(5..20).contains(r)).collect();
        for r in 5..20 {
            spec[r * w..(r + 1) * w].fill(Complex32::default());
        }
        let mut full = spec.clone();
        let mut tmp = vec![Complex32::default(); w * h];
        let mut scratch = vec![Complex32::default(); f.scratch_len()];
        f.inverse(&mut full, &mut tmp, &mut scratch);
        let (x0, y0, wc, hr) = (7, 3, 21, 17); // two column blocks, the second partial
        let mut acc = vec![1.0f32; wc * hr];
        let mut data = vec![Complex32::default(); w * h];
        let mut block = vec![Complex32::default(); f.block_len()];
        f.inverse_rows_accumulate(
            &mut data,
            &rows,
            |i, row| row.copy_from_slice(&spec[rows[i] * w..(rows[i] + 1) * w]),
            0.5,
            &mut acc,
            (x0, y0, wc, hr),
            &mut block,
            &mut scratch,
        );
        for x in 0..wc {
            for y in 0..hr {
                let e = full[(y + y0) * w + x + x0].norm_sqr();
                let a = acc[x * hr + y];
                assert!((a - 1.0 - 0.5 * e).abs() < 1e-3 * (1.0 + e), "{x} {y}");
            }
        }
    }

    #[test]
    fn a_plane_wave_lands_in_its_bin() {
        let (w, h) = (8, 8);
        let f = Fft2::new(w, h);
        let (p, q) = (2usize, 7usize); // fx = 2 / 8, fy = -1 / 8
        let mut data: Vec<Complex32> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                let ph = 2.0
                    * std::f32::consts::PI
                    * (p as f32 * x / w as f32 + q as f32 * y / h as f32);
                Complex32::from_polar(1.0, ph)
            })
            .collect();
        let mut tmp = vec![Complex32::default(); w * h];
        let mut scratch = vec![Complex32::default(); f.scratch_len()];
        f.forward(&mut data, &mut tmp, &mut scratch);
        assert!((data[q * w + p].re - 64.0).abs() < 1e-3);
    }
}
