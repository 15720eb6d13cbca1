//! The Gaussian filter of paper 1's "2D Position Estimation" ("a Gaussian filter
//! is applied to remove the noises"), separable, and the owned `f32` image it
//! returns ([`FloatImage`]).
//!
//! Borders: no padding is invented. Near a border the kernel is cut to the taps
//! that fall inside the image and renormalised to sum 1, so a constant image
//! stays constant and a blob near the edge is not pulled towards a made-up
//! background.

use super::image::{GrayImage, RowsView};
use super::VisionError;

/// An owned `width x height` image of `f32` values, row-major, top row first.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatImage {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// `width * height` values.
    pub data: Vec<f32>,
}

impl FloatImage {
    /// The value at column `x`, row `y`, or `None` outside.
    pub fn get(&self, x: usize, y: usize) -> Option<f32> {
        (x < self.width && y < self.height).then(|| self.data[y * self.width + x])
    }

    /// Row `y` (`width` values). Panics if `y >= height` (an internal invariant of
    /// callers that loop over `0..height`).
    pub fn row(&self, y: usize) -> &[f32] {
        &self.data[y * self.width..][..self.width]
    }
}

/// Taps of a Gaussian of standard deviation `sigma_px`, radius `ceil(3 sigma)`
/// (99.7 % of the mass), not normalised (each output pixel is normalised by the
/// taps it uses).
pub fn gaussian_kernel(sigma_px: f64) -> Result<Vec<f32>, VisionError> {
    if !sigma_px.is_finite() || sigma_px < 0.0 {
        return Err(VisionError::InvalidSigma { sigma: sigma_px });
    }
    if sigma_px == 0.0 {
        return Ok(vec![1.0]);
    }
    // A sigma of millions of pixels still gives a finite, if silly, kernel; cap the
    // radius so that the length stays allocatable.
    let radius = (3.0 * sigma_px).ceil().min(1.0e6) as usize;
    let r = radius as isize;
    Ok((-r..=r)
        .map(|i| (-(i as f64).powi(2) / (2.0 * sigma_px * sigma_px)).exp() as f32)
        .collect())
}

/// `img` smoothed by a separable Gaussian of standard deviation `sigma_px`
/// (0 copies the image). Values stay in gray levels (not scaled).
pub fn gaussian_filter(img: &GrayImage, sigma_px: f64) -> Result<FloatImage, VisionError> {
    let kernel = gaussian_kernel(sigma_px)?;
    let (w, h) = (img.width(), img.height());
    let radius = kernel.len() / 2;

    // Horizontal pass, row by row, into `tmp`.
    let mut tmp = vec![0.0f32; w * h];
    let mut row = vec![0.0f32; w];
    for y in 0..h {
        match img.rows() {
            RowsView::U8(r) => row
                .iter_mut()
                .zip(r.row(y))
                .for_each(|(d, &v)| *d = f32::from(v)),
            RowsView::U16(r) => row
                .iter_mut()
                .zip(r.row(y))
                .for_each(|(d, &v)| *d = f32::from(v)),
        }
        convolve_line(&row, &kernel, radius, &mut tmp[y * w..(y + 1) * w]);
    }

    // Vertical pass: output row y is a weighted sum of whole rows of `tmp`, which
    // keeps the inner loop over contiguous memory.
    let mut out = vec![0.0f32; w * h];
    for (y, dst) in out.chunks_exact_mut(w).enumerate() {
        let (lo, hi) = tap_range(y, radius, h);
        let mut norm = 0.0f32;
        for yy in lo..hi {
            let k = kernel[yy + radius - y];
            norm += k;
            for (d, &s) in dst.iter_mut().zip(&tmp[yy * w..(yy + 1) * w]) {
                *d += k * s;
            }
        }
        let inv = 1.0 / norm;
        dst.iter_mut().for_each(|d| *d *= inv);
    }
    Ok(FloatImage {
        width: w,
        height: h,
        data: out,
    })
}

/// Rows (or columns) `lo..hi` of a `len`-long line that a kernel of `radius`
/// centred on `i` covers.
fn tap_range(i: usize, radius: usize, len: usize) -> (usize, usize) {
    (i.saturating_sub(radius), (i + radius + 1).min(len))
}

/// One line convolved with the kernel, taps outside the line dropped and the rest
/// renormalised.
fn convolve_line(src: &[f32], kernel: &[f32], radius: usize, dst: &mut [f32]) {
    let n = src.len();
    for (i, d) in dst.iter_mut().enumerate() {
        let (lo, hi) = tap_range(i, radius, n);
        let taps = &kernel[lo + radius - i..hi + radius - i];
        let (acc, norm) = src[lo..hi]
            .iter()
            .zip(taps)
            .fold((0.0f32, 0.0f32), |(a, s), (&v, &k)| (a + k * v, s + k));
        *d = acc / norm;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_stays_constant_and_sigma_zero_copies() {
        let px = vec![77u8; 15 * 9];
        let img = GrayImage::new_u8(15, 9, &px).unwrap();
        let f = gaussian_filter(&img, 2.5).unwrap();
        assert!(f.data.iter().all(|&v| (v - 77.0).abs() < 1e-4));
        let px: Vec<u16> = (0..40).map(|i| i * 1000).collect();
        let img = GrayImage::new_u16(8, 5, &px).unwrap();
        let f = gaussian_filter(&img, 0.0).unwrap();
        assert_eq!(f.data, img.to_f32());
        assert_eq!(f.get(7, 4), Some(39000.0));
        assert_eq!(f.get(8, 4), None);
    }

    #[test]
    fn impulse_gives_a_symmetric_normalised_gaussian() {
        let mut px = vec![0u16; 21 * 21];
        px[10 * 21 + 10] = 10000;
        let img = GrayImage::new_u16(21, 21, &px).unwrap();
        let f = gaussian_filter(&img, 1.5).unwrap();
        let total: f32 = f.data.iter().sum();
        assert!((total - 10000.0).abs() < 0.5, "{total}");
        for d in 1..5 {
            let c = f.get(10, 10 + d).unwrap();
            for v in [f.get(10, 10 - d), f.get(10 + d, 10), f.get(10 - d, 10)] {
                assert!((v.unwrap() - c).abs() < 1e-3);
            }
        }
        // Second moment of the response ~ sigma^2 along x.
        let var: f32 = (0..21)
            .map(|x| f.row(10)[x] * (x as f32 - 10.0).powi(2))
            .sum::<f32>()
            / f.row(10).iter().sum::<f32>();
        assert!((var - 2.25).abs() < 0.05, "{var}");
    }

    #[test]
    fn bad_sigma_is_an_error() {
        for s in [-1.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                gaussian_kernel(s),
                Err(VisionError::InvalidSigma { .. })
            ));
        }
    }
}
