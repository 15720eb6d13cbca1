//! The local-entropy map of paper 1, Fig. 11c ("the 2D entropy map
//! visualization"): at every pixel, the entropy of the gray-level histogram of
//! the `k x k` window centred on it, with the bins of the spec's `entropy`
//! (256 bins: the value for `u8`, `v >> 8` for `u16`) and the same formula,
//! `-sum_{p_k > 0} p_k log2 p_k` (bits, 0..=8).
//!
//! Borders: no padding. The map has the frame's size, and near a border the
//! window is cut to the pixels inside the frame (the histogram is over fewer
//! pixels), so the border values are the entropy of what is there.
//!
//! How: along each row the window's histogram slides one column at a time (a
//! column of `k` pixels in, one out), and `sum c log2 c` is updated from a table
//! of `c log2 c`, so each pixel costs `2k` table updates whatever the bins.

use super::image::{GrayImage, RowsView};
use super::VisionError;

/// A map of local entropy, one value per pixel of the frame, bits.
#[derive(Debug, Clone, PartialEq)]
pub struct EntropyMap {
    /// Width, pixels (the frame's).
    pub width: usize,
    /// Height, pixels (the frame's).
    pub height: usize,
    /// Side of the window, pixels (odd).
    pub window: usize,
    /// `width * height` entropies, bits, row-major.
    pub values: Vec<f32>,
}

impl EntropyMap {
    /// The entropy at column `x`, row `y`, bits, or `None` outside.
    pub fn get(&self, x: usize, y: usize) -> Option<f32> {
        (x < self.width && y < self.height).then(|| self.values[y * self.width + x])
    }

    /// The map as an 8-bit image for display: 0 bits is 0 and 8 bits (the most 256
    /// bins can hold) is 255, rounded.
    pub fn to_u8(&self) -> Vec<u8> {
        self.values
            .iter()
            .map(|&h| (h * (255.0 / 8.0)).round().clamp(0.0, 255.0) as u8)
            .collect()
    }
}

/// The local-entropy map of `img` with a `window x window` window (odd, e.g. 9).
pub fn entropy_map(img: &GrayImage, window: usize) -> Result<EntropyMap, VisionError> {
    if window == 0 || window % 2 == 0 {
        return Err(VisionError::InvalidWindow { size: window });
    }
    let (w, h) = (img.width(), img.height());
    // The histogram bin of every pixel, once.
    let mut bins = Vec::with_capacity(w * h);
    match img.rows() {
        RowsView::U8(r) => (0..h).for_each(|y| bins.extend_from_slice(r.row(y))),
        RowsView::U16(r) => {
            (0..h).for_each(|y| bins.extend(r.row(y).iter().map(|&v| (v >> 8) as u8)))
        }
    }
    let r = window / 2;
    // `c log2 c` for every count a window can reach.
    let max_count = window.min(w) * window.min(h);
    let clog: Vec<f64> = (0..=max_count)
        .map(|c| {
            if c == 0 {
                0.0
            } else {
                c as f64 * (c as f64).log2()
            }
        })
        .collect();

    let mut values = Vec::with_capacity(w * h);
    let mut win = Window::new(&clog);
    let bins = &bins[..];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        win.clear();
        let column = |x: usize| (y0..y1).map(move |yy| usize::from(bins[yy * w + x]));
        for x in 0..(r + 1).min(w) {
            column(x).for_each(|b| win.add(b));
        }
        for x in 0..w {
            // Out before in: the window never holds more than `k` columns, so no
            // count passes the table.
            if x > r {
                column(x - r - 1).for_each(|b| win.remove(b));
            }
            if x > 0 && x + r < w {
                column(x + r).for_each(|b| win.add(b));
            }
            values.push(win.entropy() as f32);
        }
    }
    Ok(EntropyMap {
        width: w,
        height: h,
        window,
        values,
    })
}

/// The histogram of one window and its running `sum c log2 c`.
struct Window<'t> {
    hist: [usize; 256],
    /// `c log2 c` for every count a window can reach.
    clog: &'t [f64],
    /// `sum c log2 c` over the bins.
    s: f64,
    /// Pixels in the window.
    n: usize,
    /// Bins with a count > 0.
    occupied: usize,
}

impl<'t> Window<'t> {
    fn new(clog: &'t [f64]) -> Self {
        Window {
            hist: [0; 256],
            clog,
            s: 0.0,
            n: 0,
            occupied: 0,
        }
    }

    fn clear(&mut self) {
        self.hist.fill(0);
        (self.s, self.n, self.occupied) = (0.0, 0, 0);
    }

    fn add(&mut self, bin: usize) {
        let c = self.hist[bin];
        self.s += self.clog[c + 1] - self.clog[c];
        self.hist[bin] = c + 1;
        self.n += 1;
        self.occupied += usize::from(c == 0);
    }

    fn remove(&mut self, bin: usize) {
        let c = self.hist[bin];
        self.s += self.clog[c - 1] - self.clog[c];
        self.hist[bin] = c - 1;
        self.n -= 1;
        self.occupied -= usize::from(c == 1);
    }

    /// `-sum (c/n) log2 (c/n) = log2 n - s / n`; exactly 0 for one occupied bin
    /// (where the subtraction would leave rounding), never negative.
    fn entropy(&self) -> f64 {
        if self.occupied <= 1 {
            return 0.0;
        }
        let n = self.n as f64;
        (n.log2() - self.s / n).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::test_images::random_u8;

    /// The entropy of the clipped window at `(x, y)`, from scratch.
    fn brute(px: &[u8], w: usize, h: usize, x: usize, y: usize, k: usize) -> f64 {
        let r = k / 2;
        let mut hist = [0u32; 256];
        let mut n = 0;
        for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
            for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                hist[usize::from(px[yy * w + xx])] += 1;
                n += 1;
            }
        }
        hist.iter()
            .filter(|&&c| c > 0)
            .map(|&c| f64::from(c) / f64::from(n))
            .fold(0.0, |s, p| s - p * p.log2())
    }

    #[test]
    fn half_flat_half_noise() {
        let (w, h) = (60, 40);
        let noise = random_u8(w, h, 21);
        let px: Vec<u8> = (0..w * h)
            .map(|i| if i % w < w / 2 { 90 } else { noise[i] })
            .collect();
        let img = GrayImage::new_u8(w, h, &px).unwrap();
        let map = entropy_map(&img, 9).unwrap();
        assert_eq!((map.width, map.height, map.values.len()), (w, h, w * h));
        for y in 0..h {
            for x in 0..w {
                let v = map.get(x, y).unwrap();
                if x + 4 < w / 2 {
                    assert_eq!(v, 0.0, "flat side ({x}, {y})");
                }
                if (w / 2 + 4..w - 4).contains(&x) && (4..h - 4).contains(&y) {
                    // 81 draws from 256 values: nearly all distinct.
                    assert!(v > 5.5, "noisy side ({x}, {y}): {v}");
                }
                let want = brute(&px, w, h, x, y, 9);
                assert!(
                    (f64::from(v) - want).abs() < 1e-5,
                    "({x}, {y}): {v} vs {want}"
                );
            }
        }
        let shown = map.to_u8();
        assert_eq!(shown[0], 0);
        assert!(shown[20 * w + w - 10] > 170);
    }

    #[test]
    fn sixteen_bit_windows_and_odd_sizes() {
        let (w, h) = (7, 5);
        let px16: Vec<u16> = (0..w * h)
            .map(|i| (i as u16).wrapping_mul(4099) ^ 0x5a5a)
            .collect();
        let px8: Vec<u8> = px16.iter().map(|&v| (v >> 8) as u8).collect();
        let img = GrayImage::new_u16(w, h, &px16).unwrap();
        for k in [1, 3, 5, 11] {
            let map = entropy_map(&img, k).unwrap();
            for y in 0..h {
                for x in 0..w {
                    let want = brute(&px8, w, h, x, y, k);
                    assert!((f64::from(map.get(x, y).unwrap()) - want).abs() < 1e-5);
                }
            }
        }
        assert_eq!(entropy_map(&img, 1).unwrap().values, vec![0.0; w * h]);
        for k in [0, 4] {
            assert_eq!(
                entropy_map(&img, k),
                Err(VisionError::InvalidWindow { size: k })
            );
        }
    }
}
